"""`parts robot bench`: what the network boundary costs per control step, over loopback.

1. One control step through the robot server (`RemoteBackend.step` -> guard -> backend
   -> observation back) with a 14-D action and no images; goal p99 <= 2 ms.
2. The same with three 224x224 RGB images in every observation; goal p99 <= 10 ms.
   The images are captured once beforehand: rendering or capture time is not counted.
3. One openpi query to `parts base serve`'s protocol: the client's own overhead
   (round trip minus the server's reported `infer_ms`) beside that inference time.

The backend of 1 and 2 is `FixedBackend`, a robot whose step costs nothing, so the
figures are the server, the guard, the codec and the socket alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from parts_cli.backends.protocol import Human, MotionResult, Observation, TaskReport
from parts_cli.catalogue import ActionCoordinate, TaskSpec
from parts_cli.policy.protocol import BaseChunk, BasePolicy
from parts_cli.serve.openpi_client import connect_openpi_policy
from parts_cli.serve.openpi_mapping import OpenPIMapping
from parts_cli.serve.policy_server import host_policy
from parts_cli.serve.remote_backend import RemoteBackend
from parts_cli.serve.robot_server import host_robot

TOKEN = "bench"
CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def bench_spec() -> TaskSpec:
    """A bimanual robot with 7 commanded coordinates per arm (14-D, as ALOHA)."""
    actions = tuple(
        ActionCoordinate(
            name=f"{arm}.{axis}", unit="rad" if axis != "gripper" else "1", low=-3.2, high=3.2
        )
        for arm in ("left", "right")
        for axis in ("j0", "j1", "j2", "j3", "j4", "j5", "gripper")
    )
    return TaskSpec(
        name="loopback_bench",
        description="A free robot for timing the link.",
        arms=("left", "right"),
        signals=(),
        actions=actions,
        primitives=(),
        control_hz=50.0,
    )


class FixedBackend:
    """A robot whose step costs nothing and returns one pre-captured observation."""

    def __init__(self, images: int) -> None:
        self.spec = bench_spec()
        self.human: Human = _NoHuman()
        rng = np.random.default_rng(0)
        frames = {
            name: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for name in CAMERAS[:images]
        }
        self._obs = Observation(
            time=0.0,
            proprio=np.zeros(14, np.float32),
            signals={"ee.z": 0.1},
            signal_times={"ee.z": 0.0},
            images=frames,
            policy_input=np.zeros(17, np.float32),
        )
        self._steps = 0

    def reset(self, seed: int) -> Observation:
        self._steps = 0
        return self.observe()

    def observe(self) -> Observation:
        self._obs.time = self._steps / self.spec.control_hz
        return self._obs

    def step(self, action: np.ndarray) -> Observation:
        self._steps += 1
        return self.observe()

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        return MotionResult(ok=False, steps=0, message="no primitives")

    def restage(self, subtask: str, seed: int) -> Observation:
        return self.reset(seed)

    def robot_time(self) -> float:
        return self._steps / self.spec.control_hz

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        return None

    def task_report(self) -> TaskReport:
        return TaskReport(progress=0.0, success=False, completion_s=None, stages={})

    def close(self) -> None:
        pass


class _NoHuman:
    def label(self, subtask: str, evidence: dict) -> bool:
        return False

    def restore_scene(self, subtask: str, reason: str) -> bool:
        return False


@dataclass
class BenchRow:
    name: str
    samples: int
    p50_ms: float
    p99_ms: float
    mean_ms: float
    goal_p99_ms: float | None = None
    note: str = ""

    @property
    def met(self) -> bool | None:
        return None if self.goal_p99_ms is None else self.p99_ms <= self.goal_p99_ms


def _row(name: str, samples_ms: list[float], goal: float | None = None, note: str = "") -> BenchRow:
    data = np.asarray(samples_ms)
    return BenchRow(
        name,
        data.size,
        float(np.percentile(data, 50)),
        float(np.percentile(data, 99)),
        float(data.mean()),
        goal,
        note,
    )


def _timed(call: Callable[[], object], steps: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        call()
    samples = []
    for _ in range(steps):
        started = time.perf_counter()
        call()
        samples.append((time.perf_counter() - started) * 1000.0)
    return samples


def robot_step_row(images: int, steps: int, goal_ms: float) -> BenchRow:
    """p50/p99 of one `step` round trip through a loopback robot server."""
    server, service = host_robot(lambda: FixedBackend(images), TOKEN)
    with server:
        robot = RemoteBackend(server.url.replace("ws://", "remote://"), TOKEN)
        robot.reset(0)
        action = np.linspace(-0.5, 0.5, 14, dtype=np.float32)
        samples = _timed(lambda: robot.step(action), steps, warmup=min(100, steps))
        robot.close()
    service.close()
    label = "14-D action, no images" if images == 0 else f"14-D action, {images} x 224x224 RGB"
    return _row(f"robot step: {label}", samples, goal_ms)


class _FreePolicy:
    """A policy that answers instantly (when the bundled checkpoint is not installed)."""

    chunk_size, execute_steps, feature_dim, action_dim = 16, 8, 64, 5

    def reset(self) -> None:
        pass

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        return BaseChunk(np.zeros((16, 5), np.float32), np.zeros(64, np.float32))


def openpi_rows(
    policy: BasePolicy | None, spec: TaskSpec, obs: Observation, steps: int
) -> list[BenchRow]:
    """The openpi client's overhead per query beside the server's reported inference time."""
    note = "" if policy is not None else "bundled checkpoint missing: an instant stand-in policy"
    served = policy or _FreePolicy()
    overhead, inference = [], []
    with host_policy(served) as server:
        remote = connect_openpi_policy(
            server.url, spec, OpenPIMapping(embedding_key="embedding", noise_key="noise")
        )

        def query() -> None:
            chunk = remote.infer(obs)
            overhead.append(remote.last_client_overhead_ms)
            inference.append(chunk.infer_ms)

        _timed(query, steps, warmup=min(20, steps))
        remote.close()
    warm = min(20, steps)
    images = f", {len(obs.images)} x 224x224 RGB" if obs.images else ""
    return [
        _row(f"openpi query: client overhead{images}", overhead[warm:], note=note),
        _row("openpi query: server infer_ms (reported)", inference[warm:], note=note),
    ]
