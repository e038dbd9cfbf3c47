"""Ground-truth bookkeeping of one `lego_sort` episode: targets, stages, progress.

The task rule targets one brick at a time: it keeps the current target while that brick
is held, or loose on the table with fewer than MAX_FAILURES failed grasps in a row; else
it picks the nearest loose brick not deferred that way (all, once every one is). A target
for which the arm neither reaches the entry state, nor closes the gripper, nor holds a brick
for TARGET_TIMEOUT_S is deferred the same way and counts as a failed approach (a brick
dropped just behind a bin's wall, where the base policy hovers and never descends, would
otherwise hold the rule, and the episode, until the deadline).
Per-brick stages, each conditional on the one before (from simulator truth only):

    approach   entry state reached          / bricks targeted
    grasp      lifted >= 3 cm, held 1 s      / grasp attempts (closings after entry)
    transport  held above the right bin      / successful grasps
    place      resting in the right bin      / transports

Only resolved trials count: a stage still in progress when the episode ends (the brick
being approached, the attempt, transport or placement under way at the deadline) is
neither a success nor a trial.

Each failed grasp attempt also gets a cause (`TaskReport.failures["grasp"]`, where the tracker
knows the bricks' widths), from the commanded finger gap at the moment the brick left the pads:

    missed     never held between both pads (closed on nothing, or pushed the brick away)
    slipped    held, then lost while the fingers were still commanded onto it (a closure
               too weak for the lift)
    released   held, then lost after the command had opened the fingers to within
               RELEASE_CLEARANCE of the brick's width or wider (the policy let go of it)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np

from parts_cli.backends.protocol import TaskReport
from parts_cli.backends.sim.bricks import HELD_LIFT, BrickState, held_by

ENTRY_OPENING = 0.8  # measured openness at entry
ENTRY_HEIGHT = (0.004, 0.06)  # fingertip height band above the table (m)
ENTRY_DISTANCE = 0.02  # planar distance from the fingertips to the target (m)
CLOSE_BELOW = 0.6  # a gripper command below this after entry starts a grasp attempt
REOPEN_ABOVE = 0.75  # a command above this ends the attempt
GRASP_HOLD_S = 1.0  # held and lifted for this long = grasp success
ATTEMPT_TIMEOUT_S = 10.0
DROP_STEPS = 4  # contact lost this many control steps in a row = dropped
MAX_FAILURES = 3  # failed grasps in a row after which the rule moves on to another brick
# A commanded gap this close to the brick's width squeezes it with under 0.06 N per finger
# (the sim's fingers: 75 N/m each), so a brick lost there was let go, not squeezed out.
RELEASE_CLEARANCE = 0.0015
GRASP_FAILURES = ("missed", "slipped", "released")
TARGET_TIMEOUT_S = 15.0  # a target not engaged this long is deferred (an approach takes ~5 s)


class AttemptRecord(TypedDict):
    """One ended grasp attempt, as the report's details list it."""

    brick: int
    start: float
    end: float
    success: bool
    cause: str | None  # GRASP_FAILURES' name for a failure, None for a success


@dataclass
class Attempt:
    brick: int
    start: float
    held_since: float | None = None
    touched: bool = False  # held between both pads at some point
    was_held: bool = False  # both pads on the brick at the last step
    lost_clearance: float | None = None  # commanded gap - brick width when it last left the pads


@dataclass
class LegoTracker:
    """Stage counters and progress of the episode, updated every control step."""

    colour: np.ndarray  # (N,) bin index per brick
    deadline_s: float
    group: tuple[str, ...] = ()  # (N,) label per brick for the report's grasp split ("2.6 cm")
    widths: np.ndarray | None = None  # (N,) true brick widths (m), for the failures' causes
    max_gap: float = 0.0  # pad gap at openness 1 (m)
    failures: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    target: int = -1
    targeted: set[int] = field(default_factory=set)
    engaged_at: float = 0.0  # last time the target was (re)chosen, at entry, closing or holding
    abandoned: set[int] = field(default_factory=set)  # targeted, then left before entry
    approached: set[int] = field(default_factory=set)
    armed: int = -1  # the brick whose entry state was reached last, until a closing books it
    attempt: Attempt | None = None
    attempts: list[AttemptRecord] = field(default_factory=list)
    grasps_ok: int = 0
    carrying: int = -1
    lost_steps: int = 0
    transports_ok: int = 0
    transports_failed: int = 0
    pending_place: set[int] = field(default_factory=set)
    places_ok: int = 0
    places_failed: int = 0
    sorted_now: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    completion_s: float | None = None
    deferrals: int = 0  # targets deferred by TARGET_TIMEOUT_S
    at_deadline: TaskReport | None = None  # the report as the deadline's step left it
    time: float = 0.0

    def __post_init__(self) -> None:
        if len(self.failures) != len(self.colour):
            self.failures = np.zeros(len(self.colour), dtype=np.int64)

    def eligible(self, state: BrickState, held: np.ndarray) -> np.ndarray:
        """(N,) bricks the rule may target: not sorted, on the table away from the bins, or held."""
        return ~self.sorted_now & ~state.off_table & ~state.near_bin & (state.bin < 0)

    def choose_target(self, state: BrickState, ee: np.ndarray, held: np.ndarray) -> int:
        eligible = self.eligible(state, held)
        current = self.target
        if current >= 0 and held[current]:
            return current
        if current >= 0 and eligible[current] and self.failures[current] < MAX_FAILURES:
            return current
        if not eligible.any():
            return -1
        fresh = eligible & (self.failures < MAX_FAILURES)
        if not fresh.any():  # every loose brick was deferred: give them all another round
            self.failures[eligible] = 0
            fresh = eligible
        offset = state.pos[:, :2] - ee[:2]
        distance = offset[:, 0] ** 2 + offset[:, 1] ** 2
        return int(np.where(fresh, distance, np.inf).argmin())

    def update(
        self, t: float, state: BrickState, ee: np.ndarray, opening: float, command: float
    ) -> None:
        """Advance the bookkeeping with the state at time `t` (arm 0's gripper)."""
        self.time = t
        held = held_by(state, 0)
        self.sorted_now = (state.bin == self.colour) & ~held
        self._completion(t)
        self._retarget(t, state, ee, held)
        if self.target >= 0:
            closing = command < CLOSE_BELOW  # trying to grasp, entry reached or not
            entered = self._entry(state, ee, opening)
            engaged = entered or closing or self.attempt is not None or bool(held.any())
            if engaged:
                self.engaged_at = t
            elif t - self.engaged_at > TARGET_TIMEOUT_S:
                self.failures[self.target] = MAX_FAILURES  # deferred like a thrice-missed brick
                self.deferrals += 1
                self._retarget(t, state, ee, held)
                self.engaged_at = t  # also when the rule comes back to it (the last loose brick)
        self._grasp(t, state, held, command)
        self._transport(state, held)
        self._place(state, held)
        if self.at_deadline is None and self._past_deadline(t):
            self.at_deadline = self._report_now()  # the deadline's step: the report freezes

    def _completion(self, t: float) -> None:
        # MuJoCo's clock sums the timestep: the deadline's own step reads 149.9999999999
        if self.completion_s is None and self.sorted_now.all() and t <= self.deadline_s + 1e-9:
            self.completion_s = t

    def _past_deadline(self, t: float) -> bool:
        return t >= self.deadline_s - 1e-9  # the deadline's own step included (see above)

    def _retarget(self, t: float, state: BrickState, ee: np.ndarray, held: np.ndarray) -> None:
        previous = self.target
        self.target = self.choose_target(state, ee, held)
        if previous >= 0 and self.target != previous and previous not in self.approached:
            self.abandoned.add(previous)  # targeted and left before its entry: a failed approach
        if self.target != previous:
            self.engaged_at = t
        if self.target >= 0:
            self.targeted.add(self.target)

    def _entry(self, state: BrickState, ee: np.ndarray, opening: float) -> bool:
        b = self.target
        height_ok = ENTRY_HEIGHT[0] <= ee[2] <= ENTRY_HEIGHT[1]
        dx, dy = float(state.pos[b, 0] - ee[0]), float(state.pos[b, 1] - ee[1])
        near = dx * dx + dy * dy <= ENTRY_DISTANCE**2
        if opening >= ENTRY_OPENING and height_ok and near and state.bin[b] < 0:
            self.approached.add(b)
            if self.attempt is None and self.carrying < 0:  # an entry arms the next closing only
                self.armed = b
            return True
        return False

    def _grasp(self, t: float, state: BrickState, held: np.ndarray, command: float) -> None:
        if self.attempt is None:
            if self.armed >= 0 and command < CLOSE_BELOW and self.carrying < 0:
                # booked against the brick whose entry was reached, even if the rule has since
                # moved its target (the closing is over that brick, not the new target)
                self.attempt = Attempt(brick=self.armed, start=t)
                self.armed = -1
            return
        attempt = self.attempt
        now_held = bool(held[attempt.brick])
        if attempt.was_held and not now_held:  # the brick left the pads
            attempt.lost_clearance = self._clearance(attempt.brick, command)
        attempt.was_held = now_held
        attempt.touched |= now_held
        lifted = held & (state.lift >= HELD_LIFT)
        if lifted.any():
            attempt.brick = int(lifted.argmax())
            attempt.touched = attempt.was_held = True
            attempt.held_since = t if attempt.held_since is None else attempt.held_since
            if t - attempt.held_since >= GRASP_HOLD_S - 1e-9:
                self._end_attempt(t, True)
                self.grasps_ok += 1
                self.carrying = attempt.brick
                self.lost_steps = 0
            return
        attempt.held_since = None
        if command > REOPEN_ABOVE or t - attempt.start > ATTEMPT_TIMEOUT_S:
            self._end_attempt(t, False)

    def _clearance(self, brick: int, command: float) -> float | None:
        """Commanded pad gap minus the brick's width (m); None where widths are not known."""
        if self.widths is None or not self.max_gap:
            return None
        return command * self.max_gap - float(self.widths[brick])

    def _cause(self, attempt: Attempt) -> str | None:
        if self.widths is None:
            return None  # a release cannot be told from a slip
        if not attempt.touched:
            return "missed"
        clearance = attempt.lost_clearance
        return (
            "released" if clearance is not None and clearance >= -RELEASE_CLEARANCE else "slipped"
        )

    def _end_attempt(self, t: float, success: bool) -> None:
        assert self.attempt is not None
        self.failures[self.attempt.brick] = 0 if success else self.failures[self.attempt.brick] + 1
        self.attempts.append(
            {
                "brick": self.attempt.brick,
                "start": self.attempt.start,
                "end": t,
                "success": success,
                "cause": None if success else self._cause(self.attempt),
            }
        )
        self.attempt = None
        self.armed = -1  # the next attempt needs an entry of its own

    def _transport(self, state: BrickState, held: np.ndarray) -> None:
        b = self.carrying
        if b < 0:
            return
        if held[b] and state.above_bin[b] == self.colour[b]:
            self.transports_ok += 1
            self.pending_place.add(b)
            self.carrying = -1
            return
        self.lost_steps = 0 if held[b] else self.lost_steps + 1
        if self.lost_steps >= DROP_STEPS:
            self.transports_failed += 1
            self.carrying = -1

    def _place(self, state: BrickState, held: np.ndarray) -> None:
        for b in list(self.pending_place):
            if self.sorted_now[b]:
                self.places_ok += 1
                self.pending_place.discard(b)
            elif not held[b] and (state.on_table[b] or state.off_table[b] or state.bin[b] >= 0):
                self.places_failed += 1
                self.pending_place.discard(b)

    def progress(self) -> float:
        if self.at_deadline is not None:
            return self.at_deadline.progress
        return float(self.sorted_now.sum()) / max(len(self.colour), 1)

    def report(self) -> TaskReport:
        """The stages now or, once the deadline has passed (a training attempt may run on past
        it), as they stood at the deadline: what is under way then is neither a success nor a
        trial, and nothing after it counts."""
        return self.at_deadline or self._report_now()

    def _report_now(self) -> TaskReport:
        success = self.completion_s is not None
        return TaskReport(
            progress=self.progress(),
            success=success,
            completion_s=self.completion_s,
            stages={
                "approach": (len(self.approached), len(self.approached | self.abandoned)),
                "grasp": (self.grasps_ok, len(self.attempts)),
                "transport": (self.transports_ok, self.transports_ok + self.transports_failed),
                "place": (self.places_ok, self.places_ok + self.places_failed),
            },
            details={
                "time_s": self.time,
                "sorted": int(self.sorted_now.sum()),
                "attempts": list(self.attempts),
                "deferred_targets": self.deferrals,
                "deadline_reached": self._past_deadline(self.time),
            },
            stage_groups={"grasp": self._grasps_by_group()} if self.group else {},
            failures={"grasp": self._grasp_failures()} if self.widths is not None else {},
        )

    def _grasp_failures(self) -> dict[str, int]:
        counts = dict.fromkeys(GRASP_FAILURES, 0)
        for attempt in self.attempts:
            if not attempt["success"]:
                counts[str(attempt["cause"])] += 1  # a failure always has one
        return counts

    def _grasps_by_group(self) -> dict[str, tuple[int, int]]:
        counts = {label: [0, 0] for label in dict.fromkeys(self.group)}  # first-seen order
        for attempt in self.attempts:
            pair = counts[self.group[attempt["brick"]]]
            pair[0] += bool(attempt["success"])
            pair[1] += 1
        return {label: (ok, n) for label, (ok, n) in counts.items()}
