"""A small fake grasp task (backend + base policy) for the rollout, learner and resume tests.

Not a test module. The fake is simple but keeps what matters to PARTS: the base policy
lowers the gripper onto a brick and closes to a fixed openness of 0.45; the brick is held
only while the measured opening lies in a width-dependent band (0.25..0.53 for wide
bricks, 0..0.28 for narrow ones), so the base grasps about half the bricks and the right
correction depends on what the policy observes (the width is in its features z).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np
import yaml

from parts_cli.backends.protocol import Backend, MotionResult, Observation, TaskReport
from parts_cli.catalogue import STANDARD_PRIMITIVES, Signal, TaskSpec, arm_actions
from parts_cli.contract.models import Contract
from parts_cli.policy.protocol import BaseChunk
from parts_cli.programs.compose import TaskSelector
from parts_cli.programs.reset import ContractReset
from parts_cli.programs.selector import ContractSelector
from parts_cli.programs.verifier import ContractVerifier
from parts_cli.rollout.session import Session

HZ = 30.0
GRIPPER = 4  # index of right.gripper in the action vector
HOLD_BANDS = {0: (0.25, 0.53), 1: (0.0, 0.28)}  # brick kind -> openings that hold it

SPEC = TaskSpec(
    name="toy_grasp",
    description="A fake single-brick grasp for runtime tests.",
    arms=("right",),
    signals=(
        Signal(name="ee.z", unit="m", description="ee z", per_arm=True),
        Signal(name="gripper.opening", unit="1", description="measured openness", per_arm=True),
        Signal(name="brick.held", unit="bool", description="the brick is held"),
        Signal(name="task.time", unit="s", description="robot time"),
    ),
    actions=arm_actions("right"),
    primitives=STANDARD_PRIMITIVES,
    subtasks=("grasp",),
    control_hz=HZ,
    deadline_s=20.0,
)

CONTRACT: dict[str, Any] = {
    "name": "toy_grasp",
    "task": "toy_grasp",
    "subtask": "grasp",
    "arm": "right",
    "entry": {"when": "gripper.opening >= 0.8 and ee.z <= 2.5 cm", "frames": 1},
    "action": {
        "mask": ["right.gripper"],
        "bounds": {"right.gripper": 0.5},
        "clip": {"right.gripper": [0.0, 1.0]},
    },
    "success": {
        "gates": ["gripper.opening <= 0.6"],
        "postcondition": "brick.held and ee.z - at_entry(ee.z) >= 2 cm",
        "hold_s": 0.2,
    },
    "budget": {"max_s": 1.5},
    "reset": {
        "after_success": [],  # a success restages: a new brick
        "after_failure": [{"primitive": "open", "max_steps": 5}],
        "retry_in_place": True,
        "max_retries": 1,
        "fallback": "restage",
    },
    "compose": {"recurs": True},
    "learner": {
        "batch_size": 64,
        "hidden": 64,
        "updates_per_attempt": 8,
        "warmup_attempts": 2,
        "exploration_noise": 0.25,
        "exploration_correlation_s": 2.0,  # the fake needs a consistent offset over an attempt
    },
}


def make_contract(**overrides: Any) -> Contract:
    data = {**CONTRACT, **overrides}
    return Contract.model_validate(data)


def write_contract(folder: Path, **overrides: Any) -> Path:
    path = folder / "toy_grasp.yaml"
    path.write_text(yaml.safe_dump({**CONTRACT, **overrides}))
    return path


class FakeHuman:
    def __init__(self, backend: FakeBackend, wrong: bool = False) -> None:
        self.backend = backend
        self.wrong = wrong  # always answer the opposite of the truth (review tests)
        self.labels = 0
        self.restores = 0

    def label(self, subtask: str, evidence: dict[str, Any]) -> bool:
        self.labels += 1
        truth = bool(self.backend.ground_truth(subtask, "right"))
        return not truth if self.wrong else truth

    def restore_scene(self, subtask: str, reason: str) -> bool:
        self.restores += 1
        self.backend.restage(subtask, self.backend.seed + 1)
        return True


class FakeBackend:
    """Kinematic toy: z follows the command, the gripper opening lags its command."""

    def __init__(self, task: str = "toy_grasp", kind: int | None = None) -> None:
        self.spec = SPEC
        self.human = FakeHuman(self)
        self.fixed_kind = kind
        self.commands: list[np.ndarray] = []  # every action the runtime sent
        self.primitives: list[str] = []
        self.restages = 0
        self.seed = 0
        self.steps = 0
        self.reset(0)

    def _scene(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.kind = self.fixed_kind if self.fixed_kind is not None else int(rng.integers(2))
        self.z, self.command, self.opening = 0.06, 1.0, 1.0
        self.entry_z: float | None = None

    def reset(self, seed: int) -> Observation:
        self.seed, self.successes = seed, 0
        self._scene(seed)
        return self.observe()

    def restage(self, subtask: str, seed: int) -> Observation:
        self.restages += 1
        self.seed = seed
        self._scene(seed)
        self.z = 0.02
        return self.observe()

    @property
    def held(self) -> bool:
        low, high = HOLD_BANDS[self.kind]
        return low <= self.opening <= high

    def observe(self) -> Observation:
        time = self.steps / HZ
        signals = {
            "right.ee.z": self.z,
            "right.gripper.opening": self.opening,
            "brick.held": float(self.held),
            "task.time": time,
        }
        proprio = np.array([0.0, 0.0, self.z, 0.0, self.command, self.opening], dtype=np.float32)
        return Observation(
            time, proprio, signals, dict.fromkeys(signals, time), info={"kind": self.kind}
        )

    def step(self, action: np.ndarray) -> Observation:
        action = np.asarray(action, dtype=np.float64)
        assert action.shape == (5,) and np.all(np.isfinite(action)), action
        self.commands.append(action.copy())
        self.z = float(np.clip(action[2], 0.0, 0.2))
        self.command = float(action[GRIPPER])
        self.opening += 0.5 * (self.command - self.opening)
        self.steps += 1
        return self.observe()

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        self.primitives.append(name)
        if name == "open":
            self.command = self.opening = 1.0
        elif name in ("move_ee_to", "lower_until_contact"):
            self.z = float(params["z"])
        return MotionResult(ok=True, steps=3)

    def robot_time(self) -> float:
        return self.steps / HZ

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        return self.held and self.z >= 0.035

    def task_report(self) -> TaskReport:
        return TaskReport(progress=0.0, success=False, completion_s=None, stages={})

    def close(self) -> None:
        pass


class FakeBase:
    """Lower to 2 cm, close to 0.45, lift to 8 cm: an open-loop plan of C steps from obs."""

    def __init__(self, chunk_size: int = 4, execute_steps: int = 2) -> None:
        self.chunk_size, self.execute_steps = chunk_size, execute_steps
        self.feature_dim, self.action_dim = 4, 5
        self.queries = 0

    def reset(self) -> None:
        pass

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        self.queries += 1
        z, opening = float(obs.proprio[2]), float(obs.proprio[5])
        rows = []
        for _ in range(self.chunk_size):
            if opening > 0.62 and z > 0.021:
                z, gripper = max(z - 0.01, 0.02), 1.0
            elif opening > 0.62:
                gripper = 0.45
                opening += 0.5 * (gripper - opening)
            else:
                z, gripper = min(z + 0.01, 0.08), 0.45
            rows.append([0.1, -0.1, z, 0.0, gripper])
        kind = float(obs.info.get("kind", 0))
        features = np.array(
            [kind, 1.0 - kind, float(obs.proprio[5]), float(obs.proprio[2]) * 10], dtype=np.float32
        )
        return BaseChunk(actions=np.array(rows, dtype=np.float32), features=features)


def fake_session(contract: Contract | None = None, backend: FakeBackend | None = None) -> Session:
    """A Session over the fake task with the library's generated programs."""
    contract = contract or make_contract()
    backend = backend or FakeBackend()
    selector = TaskSelector([contract], {contract.name: ContractSelector(contract, SPEC)})
    return Session(
        spec=SPEC,
        backend=cast(Backend, backend),
        base_policy=FakeBase(),
        contracts=[contract],
        selector=selector,
        verifiers={contract.name: ContractVerifier(contract, SPEC)},
        resets={contract.name: ContractReset(contract, SPEC)},
    )


def fake_session_factory(
    paths: list[Path], backend: str, base_policy: str | None, seed: int, program_paths: Any = None
) -> Session:
    """Stands in for `open_session` in train/resume tests: the contract file, the fake task."""
    data = yaml.safe_load(Path(paths[0]).read_text())
    return fake_session(Contract.model_validate(data))


class Budget:
    """A rollout budget of `total` robot seconds (a `ChargedBudget`)."""

    def __init__(self, total: float) -> None:
        self.total, self.spent = total, 0.0

    @property
    def exhausted(self) -> bool:
        return self.spent >= self.total

    def charge(self, seconds: float) -> None:
        self.spent += seconds
