"""The backend protocol: what the runtime needs from a robot, simulated or real.

A real robot implements this class in Python (in-process with
`--backend module:Class`, or behind `parts robot serve`). Contract it must honour:

- Timing: `step` blocks for one control period (1 / `spec.control_hz` s of robot time)
  and returns the observation at its end. `robot_time()` is monotonic seconds of robot
  time since `reset`; in sim it is simulated time.
- Units: actions are in `spec.actions` order and units (m, rad, gripper openness in
  [0, 1]); signals in the units their catalogue entry declares.
- Evidence: every signal carries the capture time of the data it was computed from
  (`Observation.signal_times`); a slow signal (an image-derived one) keeps its older
  capture time until it is recomputed.
- Primitives: `primitive()` runs a named motion primitive to completion or until its
  step budget ends, and reports failure instead of raising.
- Safety: the backend never receives NaN (the runtime's guard holds the last command).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from parts_cli.catalogue import TaskSpec


@dataclass
class Observation:
    """One observation of the robot and scene."""

    time: float  # robot time (s) at which proprioception was read
    proprio: np.ndarray  # (P,) float32: per arm ee x, y, z, yaw, gripper command, finger gap
    signals: dict[str, float]  # named signals from the task's catalogue (bools as 0.0 / 1.0)
    signal_times: dict[str, float]  # capture time (s) of each signal's evidence
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (H, W, 3) uint8
    policy_input: np.ndarray | None = None  # (O,) float32 state input of the sim's base policy
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class MotionResult:
    """What a motion primitive reports."""

    ok: bool
    steps: int
    message: str = ""


@dataclass
class TaskReport:
    """Ground-truth measures of one full-task episode (from the simulator or a human)."""

    progress: float  # task progress score in [0, 1]
    success: bool  # full-task success
    completion_s: float | None  # when the task was completed (s from the reset), None if not
    # stage -> (successes, trials) as the task counts them (lego_sort: per brick, each stage
    # conditional on the one before; cable_insert: per episode, as in the paper)
    stages: dict[str, tuple[int, int]]
    details: dict[str, Any] = field(default_factory=dict)
    # stage -> group -> (successes, trials): a stage's trials split by a property of the
    # object (the sim: grasp per brick size); a stage's groups sum to its counts
    stage_groups: dict[str, dict[str, tuple[int, int]]] = field(default_factory=dict)
    # stage -> cause -> failed trials: why a stage's trials failed, where the backend can tell
    # (the sim: a grasp missed, slipped or released); a stage's causes sum to its failures
    failures: dict[str, dict[str, int]] = field(default_factory=dict)


@runtime_checkable
class Human(Protocol):
    """Where a contract asks for a person: labels and resets the robot cannot do."""

    def label(self, subtask: str, evidence: dict[str, Any]) -> bool:
        """Return whether the attempt succeeded."""
        ...

    def restore_scene(self, subtask: str, reason: str) -> bool:
        """Restore the scene so that the subtask can be practised again; False if not done."""
        ...


@runtime_checkable
class Backend(Protocol):
    """The robot, simulated or real, as the runtime drives it.

    Optional, outside the protocol, where a backend can tell: `safety` (the robot's limits),
    `hold()` (keep still when the client goes away), `interrupt()` (stop a motion primitive
    under way; called from another thread, by an e-stop or a client gone, so it should only set
    a flag that the primitive's loop reads), `hold_command()` (A,) (the command it
    holds now, which step limits count from) and `still_command()` (A,) (the command that stops
    it where it is, which an e-stop sends; without one, the pose observed) and
    `ground_truth_group(subtask, arm) -> str | None`, read as an attempt starts, which labels
    what the attempt acts on (the sim: the brick's width) so that local success is split by it,
    and `stop_requested` (bool: the robot's operator asked the run to stop; see
    `operator_stop_requested`).
    """

    spec: TaskSpec
    human: Human

    def reset(self, seed: int) -> Observation:
        """Reset to the task's initial state, seeded."""
        ...

    def observe(self) -> Observation: ...

    def step(self, action: np.ndarray) -> Observation:
        """Execute one control period with `action` (A,) in `spec.actions` order."""
        ...

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        """Run a named motion primitive (see `spec.primitives`)."""
        ...

    def restage(self, subtask: str, seed: int) -> Observation:
        """Bring the scene to an entry state of `subtask` for local practice."""
        ...

    def robot_time(self) -> float: ...

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        """Whether `subtask` is achieved right now by ground truth; None where unknown."""
        ...

    def task_report(self) -> TaskReport:
        """Ground-truth measures of the episode so far."""
        ...

    def close(self) -> None: ...


def operator_stop_requested(backend: object) -> bool:
    """Whether the robot's operator asked the run to stop (`s` + Enter at the robot server's
    terminal, or at an in-process robot's): the run then stops at its next safe point, as
    after a first Ctrl-C."""
    return getattr(backend, "stop_requested", False) is True
