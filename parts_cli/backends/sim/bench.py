"""`parts bench sim`: how fast the sim runs, measured on one scene and one trajectory.

The task's scripted demonstrator drives its scene for `steps` control steps (so bricks, or the
connector, are grasped and carried: the contacts are realistic); its actions are then replayed
open loop from the same seed, timing (best of `repeats`, because the machine may be shared):

- bare physics: `mj_step(nstep=16)` alone, in physics steps/s and control-step equivalents;
- env control steps/s without rendering (the backend's `step`: actions, physics, ground
  truth, every signal, the policy input), and its ratio to bare physics;
- the backend's own overhead per control step (env step minus physics);
- wrist-camera evidence per frame (render + OpenCV), and env steps/s with evidence on.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import mujoco
import numpy as np

from parts_cli.backends.sim import make_sim_backend
from parts_cli.backends.sim.config import SUBSTEPS


@dataclass
class SimBenchResult:
    task: str
    steps: int
    physics_steps_per_s: float  # bare mj_step, physics steps per second
    physics_control_steps_per_s: float  # the same, in control periods (16 physics steps)
    env_steps_per_s: float  # SimBackend.step without rendering
    env_to_physics_ratio: float  # env_steps_per_s / physics_control_steps_per_s
    overhead_us_per_step: float  # env step time minus physics time
    evidence_ms_per_frame: float  # one wrist frame: render + OpenCV
    render_ms_per_frame: float  # render alone
    env_steps_per_s_with_evidence: float  # evidence every 3rd step (10 Hz)

    def to_json(self) -> dict[str, float | int | str]:
        return asdict(self)


def _backend(task: str, evidence: bool) -> Any:
    if task == "cable_insert":
        from parts_cli.backends.sim.cable import CableConfig

        return make_sim_backend(task, CableConfig(evidence=evidence))
    from parts_cli.backends.sim.config import SimConfig

    return make_sim_backend(task, SimConfig(evidence=evidence))


def _demonstrator(backend: Any, seed: int) -> Any:
    if backend.spec.name == "cable_insert":
        from parts_cli.backends.sim.cable_demonstrator import CableDemonstrator

        return CableDemonstrator(backend, seed=seed)
    from parts_cli.backends.sim.demonstrator import Demonstrator

    return Demonstrator(backend, seed=seed)


def _trajectory(backend: Any, seed: int, steps: int) -> list[np.ndarray]:
    backend.reset(seed)
    demonstrator = _demonstrator(backend, seed)
    actions = []
    for _ in range(steps):
        action = demonstrator.act()
        actions.append(action)
        backend.step(action)
    return actions


def _time_env(backend: Any, seed: int, actions: list[np.ndarray]) -> float:
    backend.reset(seed)
    start = time.perf_counter()
    for action in actions:
        backend.step(action)
    return time.perf_counter() - start


def _time_physics(backend: Any, seed: int, actions: list[np.ndarray]) -> float:
    backend.reset(seed)
    model, data = backend.model, backend.data
    total = 0.0
    for action in actions:
        backend.arms.apply(data, action)
        start = time.perf_counter()
        mujoco.mj_step(model, data, nstep=SUBSTEPS)
        total += time.perf_counter() - start
    return total


def _time_evidence(backend: Any, frames: int) -> tuple[float, float]:
    """(ms per evidence frame, ms per bare render)."""
    backend.capture_evidence()  # warm up the GL context
    start = time.perf_counter()
    for _ in range(frames):
        backend.capture_evidence()
    evidence = (time.perf_counter() - start) / frames
    start = time.perf_counter()
    for _ in range(frames):
        backend.wrist_frame()
    render = (time.perf_counter() - start) / frames
    return evidence * 1e3, render * 1e3


def measure_sim(
    steps: int = 1500, repeats: int = 3, seed: int = 1000, task: str = "lego_sort"
) -> SimBenchResult:
    """Run the benchmark described in the module docstring on `task`'s scene."""
    bare = _backend(task, evidence=False)
    seen = _backend(task, evidence=True)
    try:
        actions = _trajectory(bare, seed, steps)
        env_s = min(_time_env(bare, seed, actions) for _ in range(repeats))
        physics_s = min(_time_physics(bare, seed, actions) for _ in range(repeats))
        evidence_env_s = min(_time_env(seen, seed, actions) for _ in range(repeats))
        evidence_ms, render_ms = _time_evidence(seen, frames=max(20, min(200, steps)))
    finally:
        bare.close()
        seen.close()
    physics_control = steps / physics_s
    env_rate = steps / env_s
    return SimBenchResult(
        task=task,
        steps=steps,
        physics_steps_per_s=steps * SUBSTEPS / physics_s,
        physics_control_steps_per_s=physics_control,
        env_steps_per_s=env_rate,
        env_to_physics_ratio=env_rate / physics_control,
        overhead_us_per_step=(env_s - physics_s) / steps * 1e6,
        evidence_ms_per_frame=evidence_ms,
        render_ms_per_frame=render_ms,
        env_steps_per_s_with_evidence=steps / evidence_env_s,
    )
