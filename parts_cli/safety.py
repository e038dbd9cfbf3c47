"""The last guard on every command sent to a robot, from the robot's configuration.

Whatever the base policy and the residuals say, each coordinate of the final command is
checked in this order (in the spirit of HIL-SERL's safety box):

1. NaN, infinite, or outside the coordinate's commandable range (the catalogue's
   `low`/`high`): the coordinate holds its previous command;
2. outside the workspace box of the robot configuration: clipped to the box;
3. a change from the previous command larger than `max_step_change`: limited to it.

An e-stop holds everything until every source that engaged it (the operator at the
robot, the client) has released it. With no previous command to hold (the first step) an
invalid value holds the whole command: `GuardedCommand.action` is None and the caller
sends nothing; otherwise a hold re-sends the previous command. Every change is reported
(`GuardedCommand.corrections`).

`GuardedBackend` puts the guard in front of any backend (what `parts robot serve` and an
in-process `--backend module:Class` robot run behind): commands pass `check`; motion
primitives get only finite targets inside the box (`open` and `close` target the ends of
the gripper's range); while the e-stop is engaged nothing moves (no step, primitive, reset,
restage or scene restore, and a step holds the robot where it is, not
where its last command was taking it); after anything that moved the robot the step limit
counts from where it is now, and a robot that cannot say where it is may not have one.
While the operator's pause (`pause`, the `p` key) is on, a call that would move the robot
(a step, primitive, reset, restage or scene restore) waits for the resume, the robot holding
still (its optional `hold()`); robot time that passes meanwhile is left out of `robot_time()`,
so the wait is never charged to the rollout budget. `stop_requested` (the `s` key) asks the
run to stop at its next safe point (`parts_cli.backends.protocol.operator_stop_requested`).
"""

from __future__ import annotations

import contextlib
import difflib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError

from parts_cli.backends.protocol import Backend, Human, MotionResult, Observation, TaskReport
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.source import YamlFile, read_yaml_mapping
from parts_cli.errors import InputError, PartsError, PartsRuntimeError, ProblemList, RobotFault
from parts_cli.human import OperatorPause

_REPORT_TOLERANCE = 1e-6  # changes smaller than float32 rounding are applied, not reported
_FLOAT32_RELATIVE = 2.0**-22  # twice float32's relative rounding: a limit rounded to float32


class SafetyConfig(BaseModel):
    """Limits on the final command."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    workspace: dict[str, tuple[float, float]] = Field(default_factory=dict)
    """Per coordinate (e.g. `right.z`), the box [low, high] commands are clipped to."""
    max_step_change: dict[str, float] = Field(default_factory=dict)
    """Per coordinate, the largest change of the command from one control step to the next."""
    max_consecutive_reset_failures: int = Field(default=3, ge=1)
    """The run stops itself, everything saved, after this many reset failures in a row."""


class RobotConfig(BaseModel):
    """A robot's configuration as `--robot-config FILE` gives it (`parts robot serve`, and
    `parts train`, `dry-run` and `eval --base-only` for an in-process robot)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    name: str = "robot"
    """A name for logs and reports."""
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    """The command guard's limits."""
    _source: str = PrivateAttr(default="")  # the file it was read from, for messages

    @property
    def source(self) -> str:
        """The file `load_robot_config` read it from ("" when built in code)."""
        return self._source


ROBOT_CONFIG_FILE = YamlFile(
    empty="empty robot configuration: no safety limits",
    empty_hint="write `safety: {}` to run without limits",
    mapping_hint="write `name: ...`, `safety: {workspace: ..., max_step_change: ...}`",
    folder_hint="give the robot configuration's YAML file",
)


def load_robot_config(path: Path, spec: TaskSpec | None = None) -> RobotConfig:
    """Read a robot configuration, and check it against `spec`'s action coordinates if given
    (`parts robot serve` reads the file before it builds anything; its guard then checks the
    limits against the catalogue of the backend it built, naming the file: a driver's
    coordinates are its own).

    Read like a contract (`parts_cli.contract.source`): a duplicate key, which would drop a
    safety box, an empty file, which would mean no limits, and bad YAML are input errors
    naming file:line:col."""
    located = read_yaml_mapping(path, ROBOT_CONFIG_FILE)
    if located.problems:
        raise InputError(f"invalid robot configuration {path}", located.problems)
    try:
        config = RobotConfig.model_validate(located.data)
    except ValidationError as error:
        problems = [
            located.problem(tuple(item["loc"]), "unknown field", key=True)
            if item["type"] == "extra_forbidden"
            else located.problem(tuple(item["loc"]), item["msg"][0].lower() + item["msg"][1:])
            for item in error.errors()
        ]
        raise InputError(f"invalid robot configuration {path}", problems) from None
    config._source = str(path)
    if spec is not None:
        check_safety(config.safety, spec, where=str(path))
    return config


def check_safety(safety: SafetyConfig, spec: TaskSpec, where: str = "") -> None:
    """Every named coordinate exists; every box is ordered; every step limit is positive."""
    problems = ProblemList()
    names = spec.action_names()
    for section, entries in (
        ("workspace", safety.workspace),
        ("max_step_change", safety.max_step_change),
    ):
        for name in entries:
            if name not in names:
                close = difflib.get_close_matches(name, names, n=1)
                hint = f"did you mean {close[0]}?" if close else f"coordinates: {', '.join(names)}"
                problems.add(
                    f"unknown action coordinate {name!r}",
                    where=where,
                    field=f"safety.{section}.{name}",
                    hint=hint,
                )
    ranges = {c.name: (c.low, c.high) for c in spec.actions}
    for name, (low, high) in safety.workspace.items():
        if not low <= high:
            problems.add(
                f"box low {low} exceeds high {high}", where=where, field=f"safety.workspace.{name}"
            )
        elif name in ranges and (high < ranges[name][0] or low > ranges[name][1]):
            lo, hi = ranges[name]
            problems.add(
                f"box [{low:g}, {high:g}] lies outside the coordinate's range [{lo:g}, {hi:g}]",
                where=where,
                field=f"safety.workspace.{name}",
                hint="no command could satisfy both",
            )
    for name, limit in safety.max_step_change.items():
        if not limit > 0:
            problems.add("must be positive", where=where, field=f"safety.max_step_change.{name}")
    problems.raise_if_any("the robot's safety limits do not fit the task's action coordinates")


@dataclass
class Correction:
    """One coordinate the guard changed, and why."""

    coordinate: str
    reason: str  # "not_finite", "out_of_range", "workspace", "step_limit", "estop"
    requested: float
    sent: float


@dataclass
class GuardedCommand:
    action: np.ndarray | None  # (A,) float32 to send; None: nothing to hold yet, send nothing
    corrections: list[Correction] = field(default_factory=list)
    held: bool = False  # the whole command was replaced by a hold (e-stop, or nothing valid)


class CommandGuard:
    """Checks each final command (A,) against the catalogue and the robot's safety limits."""

    def __init__(self, spec: TaskSpec, safety: SafetyConfig | None = None, where: str = "") -> None:
        """`where`: the file the limits came from, named when they do not fit `spec`."""
        safety = safety or SafetyConfig()
        check_safety(safety, spec, where=where)
        self.names = spec.action_names()
        self.low = np.array([c.low for c in spec.actions], dtype=np.float64)
        self.high = np.array([c.high for c in spec.actions], dtype=np.float64)
        # float32 rounding of a value at each limit (float32 keeps 24 bits: 2**-23 relative)
        self._slack_low = _FLOAT32_RELATIVE * np.maximum(1.0, np.abs(self.low))
        self._slack_high = _FLOAT32_RELATIVE * np.maximum(1.0, np.abs(self.high))
        inf = np.full(len(self.names), np.inf)
        self.box_low, self.box_high = -inf.copy(), inf.copy()
        for name, (low, high) in safety.workspace.items():
            index = self.names.index(name)
            self.box_low[index], self.box_high[index] = low, high
        self.max_change = inf.copy()
        for name, limit in safety.max_step_change.items():
            self.max_change[self.names.index(name)] = limit
        self.previous: np.ndarray | None = None
        self.stopped_by: set[str] = set()  # who engaged the e-stop: "operator", "client"
        self.counts: Counter[str] = Counter()  # corrections by reason, over the guard's life

    def reset(self, current: np.ndarray | None = None) -> None:
        """The robot moved (a reset, a primitive): `current` (A,) is the command it holds now,
        if known. One that is not finite, or of another shape, counts as unknown."""
        held = None if current is None else np.asarray(current, dtype=np.float64).copy()
        valid = held is not None and held.shape == self.low.shape and bool(np.isfinite(held).all())
        self.previous = held if valid else None

    @property
    def stopped(self) -> bool:
        return bool(self.stopped_by)

    def estop(self, source: str = "operator") -> None:
        """Hold every command until `source` (and any other that engaged it) releases it."""
        self.stopped_by.add(source)

    def release(self, source: str = "operator") -> None:
        self.stopped_by.discard(source)

    def box(self, name: str) -> tuple[float, float]:
        """The values coordinate `name` may be sent: its range, narrowed by the workspace box."""
        index = self.names.index(name)
        low = max(self.low[index], self.box_low[index])
        high = min(self.high[index], self.box_high[index])
        return float(low), float(high)

    def check(self, action: np.ndarray) -> GuardedCommand:
        requested = np.asarray(action, dtype=np.float64)
        if requested.shape != (len(self.names),):
            raise PartsRuntimeError(
                f"command has shape {requested.shape}, the robot takes ({len(self.names)},)"
            )
        if self.stopped:
            return self._hold_all(requested, "estop")
        invalid = ~np.isfinite(requested)
        # A command clipped to a limit in float32 (the runtime's chunks, the wire) may lie past
        # the float64 limit by its rounding: that is the limit, sent as such, not out of range.
        rounded = (requested >= self.low - self._slack_low) & (
            requested <= self.high + self._slack_high
        )  # false for NaN
        requested = np.where(rounded, np.clip(requested, self.low, self.high), requested)
        out_of_range = ~invalid & ((requested < self.low) | (requested > self.high))
        if (invalid | out_of_range).any() and self.previous is None:
            return self._hold_all(requested, "not_finite" if invalid.any() else "out_of_range")
        sent = requested.copy()
        reasons: dict[int, str] = {}
        for mask, reason in ((invalid, "not_finite"), (out_of_range, "out_of_range")):
            for index in np.flatnonzero(mask):
                sent[index] = self.previous[index]  # type: ignore[index]
                reasons[int(index)] = reason
        boxed = np.clip(sent, self.box_low, self.box_high)
        for index in np.flatnonzero(np.abs(boxed - sent) > _REPORT_TOLERANCE):
            reasons.setdefault(int(index), "workspace")
        sent = boxed
        if self.previous is not None:
            limited = np.clip(
                sent, self.previous - self.max_change, self.previous + self.max_change
            )
            for index in np.flatnonzero(np.abs(limited - sent) > _REPORT_TOLERANCE):
                reasons.setdefault(int(index), "step_limit")
            sent = limited
        corrections = [
            Correction(self.names[i], reason, float(requested[i]), float(sent[i]))
            for i, reason in sorted(reasons.items())
        ]
        self.counts.update(c.reason for c in corrections)
        self.previous = sent
        return GuardedCommand(sent.astype(np.float32), corrections)

    def _hold_all(self, requested: np.ndarray, reason: str) -> GuardedCommand:
        self.counts[reason] += 1
        held = self.previous if self.previous is not None else np.full(len(self.names), np.nan)
        corrections = [
            Correction(name, reason, float(requested[i]), float(held[i]))
            for i, name in enumerate(self.names)
        ]
        action = None if self.previous is None else self.previous.astype(np.float32)
        return GuardedCommand(action, corrections, held=True)


class EStopEngaged(PartsRuntimeError):
    """The e-stop is engaged: the robot does not move until it is released."""


def current_command(backend: Any, obs: Observation | None) -> np.ndarray | None:
    """(A,) the command the robot holds now: the backend's own `hold_command()` where it has
    one, else read off the observation (`<arm>.ee.x|y|z|yaw`, `<arm>.gripper.command` for
    the coordinates `<arm>.x|y|z|yaw|gripper`); None where neither gives every coordinate."""
    hold_command = getattr(backend, "hold_command", None)
    if callable(hold_command):
        held = np.asarray(hold_command(), dtype=np.float64)
        if held.shape == (len(backend.spec.actions),) and np.isfinite(held).all():
            return held
    return observed_command(backend.spec, obs)


def still_command(backend: Any) -> np.ndarray | None:
    """(A,) the command that keeps the robot where it is now, which an e-stop holds: the
    backend's own `still_command()` where it has one, else its measured pose read off a fresh
    observation (never the last command, which a rate-limited arm may still be moving toward);
    None where neither gives every coordinate."""
    still = getattr(backend, "still_command", None)
    if callable(still):
        held = np.asarray(still(), dtype=np.float64)
        if held.shape == (len(backend.spec.actions),) and np.isfinite(held).all():
            return held
    return observed_command(backend.spec, backend.observe())


def observed_command(spec: TaskSpec, obs: Observation | None) -> np.ndarray | None:
    """(A,) the pose an observation reports, as a command; None where a coordinate is missing."""
    if obs is None:
        return None
    values = []
    for name in spec.action_names():
        arm, _, axis = name.rpartition(".")
        signal = f"{arm}.gripper.command" if axis == "gripper" else f"{arm}.ee.{axis}"
        value = obs.signals.get(signal)
        if value is None or not np.isfinite(value):
            return None
        values.append(float(value))
    return np.asarray(values, dtype=np.float64)


# The backend protocol's `open` and `close` drive the gripper to its range's high and low end:
# targets the workspace box must allow, like any primitive's explicit ones.
IMPLIED_GRIPPER_TARGETS = {"open": 1, "close": 0}


@contextlib.contextmanager
def _driver(call: str) -> Iterator[None]:
    """A fault the robot's driver raises in `call` (anything but our own errors) is a
    `RobotFault`: the attempt in progress is recorded failed, the command ends with exit 1."""
    try:
        yield
    except PartsError:
        raise
    except Exception as error:
        raise RobotFault(
            f"the robot's driver failed in {call}: {type(error).__name__}: {error}"
        ) from error


class GuardedBackend:
    """`backend` behind a `CommandGuard` (see the module docstring); the rest passes through."""

    def __init__(
        self, backend: Backend, safety: SafetyConfig | None = None, where: str = ""
    ) -> None:
        self.inner = backend
        self.spec: TaskSpec = backend.spec
        self.safety = safety or SafetyConfig()  # the runtime reads its reset-failure limit
        self.guard = CommandGuard(backend.spec, self.safety, where)
        self.last: GuardedCommand | None = None  # the guard's verdict on the last step
        self.pause = OperatorPause()  # the operator's `p`: calls that move the robot wait
        # Asked while a call waits on the pause: False gives the call up (the server's client left).
        self.on_pause: Callable[[], bool] | None = None
        self.last_paused_s = 0.0  # seconds the last call that moves the robot waited on the pause
        self.stop_requested = False  # the operator's `s`: the run stops at its next safe point
        self._paused_robot_s = 0.0  # robot time that passed while paused, since the last reset

    @property
    def human(self) -> Human:
        """The robot's human, through whom a restored scene counts as the robot having moved."""
        return _RestoringHuman(self.inner.human, self)

    @human.setter
    def human(self, value: Human) -> None:
        self.inner.human = value.human if isinstance(value, _RestoringHuman) else value

    def estop(self, source: str) -> None:
        """Engage the e-stop for `source`: every command is held from now on, and a motion
        primitive under way is interrupted where the robot can be (its optional `interrupt()`,
        which may be called from another thread than the one running the primitive)."""
        self.guard.estop(source)
        self.interrupt()

    def release(self, source: str) -> None:
        self.guard.release(source)

    def interrupt(self) -> None:
        """Stop a motion primitive under way, where the robot can (see `estop`)."""
        interrupt = getattr(self.inner, "interrupt", None)
        if callable(interrupt):
            interrupt()

    def _wait_while_paused(self, what: str) -> None:
        """Hold `what` (a call that moves the robot) while the operator's pause is on; the robot
        time that passes meanwhile is left out of `robot_time()`."""
        self.last_paused_s = 0.0
        if not self.pause.paused:
            return
        with _driver("robot_time"):
            before = self.inner.robot_time()
        hold = getattr(self.inner, "hold", None)
        if callable(hold):
            with _driver("hold"):
                hold()
        self.last_paused_s, given_up = self.pause.hold(self.on_pause)
        with _driver("robot_time"):
            self._paused_robot_s += max(self.inner.robot_time() - before, 0.0)
        if given_up:
            raise PartsRuntimeError(f"{what} given up: the robot is paused and its client left")

    def _refuse_if_stopped(self, what: str) -> None:
        if self.guard.stopped:
            by = " and ".join(sorted(self.guard.stopped_by))
            raise EStopEngaged(f"{what} refused: the e-stop is engaged (by the {by})")

    def _moved(self, obs: Observation | None) -> None:
        """The robot moved: the guard's previous command is where it is now (its own
        `hold_command`, else read off `obs`, observed here only when needed and not given)."""
        held = current_command(self.inner, obs)
        if held is None and obs is None:
            held = current_command(self.inner, self.inner.observe())
        if held is None and np.isfinite(self.guard.max_change).any():
            arm = self.spec.arms[0]
            raise PartsRuntimeError(
                "the robot's safety limits set max_step_change, but the robot does not say "
                f"where it is (no hold_command(), no {arm}.ee.* and {arm}.gripper.command "
                "signals), so the first command after it moved could not be limited"
            )
        self.guard.reset(held)

    def reset(self, seed: int) -> Observation:
        self._wait_while_paused("reset")
        self._refuse_if_stopped("reset")
        with _driver("reset"):
            obs = self.inner.reset(seed)
        self._paused_robot_s = 0.0  # robot time counts from the reset again
        self._moved(obs)
        return obs

    def restage(self, subtask: str, seed: int) -> Observation:
        self._wait_while_paused("restage")
        self._refuse_if_stopped("restage")
        with _driver("restage"):
            obs = self.inner.restage(subtask, seed)
        self._paused_robot_s = 0.0
        self._moved(obs)
        return obs

    def step(self, action: np.ndarray) -> Observation:
        self._wait_while_paused("step")
        if self.guard.stopped:  # hold where the robot is now, not where it was heading
            still = still_command(self.inner)
            if still is not None:  # else the last command stays the step limit's reference
                self.guard.reset(still)
        self.last = self.guard.check(action)
        with _driver("step"):
            if self.last.action is None:
                return self.inner.observe()
            return self.inner.step(self.last.action)

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        """Run a primitive whose targets are finite and inside the box; else report why not.
        The pause holds it before it starts; one under way runs on (the e-stop interrupts it)."""
        self._wait_while_paused(f"primitive {name}")
        if self.guard.stopped:
            return MotionResult(False, 0, f"{name}: the e-stop is engaged")
        targets = dict(params)
        gripper = f"{arm}.gripper"
        if name in IMPLIED_GRIPPER_TARGETS and gripper in self.guard.names:  # the protocol's
            index = self.guard.names.index(gripper)  # open and close: the range's ends
            ends = (self.guard.low[index], self.guard.high[index])
            targets["gripper"] = float(ends[IMPLIED_GRIPPER_TARGETS[name]])
        for key, value in targets.items():
            if not np.isfinite(value):
                return MotionResult(False, 0, f"{name}: parameter {key}={value} is not finite")
            coordinate = f"{arm}.{key}"
            if coordinate in self.guard.names:
                low, high = self.guard.box(coordinate)
                if not low <= value <= high:
                    return MotionResult(
                        False, 0, f"{name}: {coordinate}={value:g} is outside [{low:g}, {high:g}]"
                    )
        try:
            with _driver(f"primitive {name}"):
                return self.inner.primitive(name, arm, max_steps, **params)
        finally:  # it may have moved the robot before failing
            self._moved(None)

    def observe(self) -> Observation:
        with _driver("observe"):
            return self.inner.observe()

    def robot_time(self) -> float:
        """The robot's time, less what passed while a call waited on the pause."""
        with _driver("robot_time"):
            return self.inner.robot_time() - self._paused_robot_s

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        with _driver("ground_truth"):
            return self.inner.ground_truth(subtask, arm)

    def task_report(self) -> TaskReport:
        with _driver("task_report"):
            return self.inner.task_report()

    def hold_command(self) -> np.ndarray | None:
        return None if self.guard.previous is None else self.guard.previous.copy()

    def __getattr__(self, name: str) -> Any:  # hold(), render(), info() ... of the robot itself
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def close(self) -> None:
        self.inner.close()


class _RestoringHuman:
    """A `Human` whose scene restores tell the guard the robot moved (an operator, or the
    sim's simulated one, may have moved the arm): the next step is limited from there."""

    def __init__(self, human: Human, robot: GuardedBackend) -> None:
        self.human, self.robot = human, robot

    def label(self, subtask: str, evidence: dict[str, Any]) -> bool:
        return self.human.label(subtask, evidence)

    def restore_scene(self, subtask: str, reason: str) -> bool:
        self.robot._wait_while_paused("a scene restore")
        self.robot._refuse_if_stopped("a scene restore")  # it moves the robot (the sim's does)
        try:
            return self.human.restore_scene(subtask, reason)
        finally:
            self.robot._moved(None)

    def __getattr__(self, name: str) -> Any:  # a terminal human's extras (review mode, ...)
        if name in ("human", "robot"):
            raise AttributeError(name)
        return getattr(self.human, name)


class ResetFailureLimit:
    """Counts the reset program's failures in a row; `record` says when the limit is reached
    (the runtime then ends the run, everything recorded so far saved). A limit of 0: none."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.in_a_row = 0

    def record(self, ok: bool) -> bool:
        self.in_a_row = 0 if ok else self.in_a_row + 1
        return bool(self.limit) and self.in_a_row >= self.limit

    def message(self) -> str:
        return (
            f"stopping: {self.in_a_row} reset failures in a row (the robot configuration's "
            f"max_consecutive_reset_failures is {self.limit}); everything so far is saved"
        )
