"""The LEGO task's ground-truth bookkeeping, driven with hand-made brick states."""

from __future__ import annotations

import numpy as np

from parts_cli.backends.sim.bricks import BrickState
from parts_cli.backends.sim.tracker import LegoTracker

DT = 1.0 / 30.0


def bricks(
    xy: list[tuple[float, float]],
    *,
    off: tuple[int, ...] = (),
    binned: dict[int, int] | None = None,
) -> BrickState:
    n = len(xy)
    pos = np.array([[x, y, 0.009] for x, y in xy])
    in_bin = np.full(n, -1)
    for brick, colour in (binned or {}).items():
        in_bin[brick] = colour
    off_table = np.isin(np.arange(n), off)
    return BrickState(
        pos=pos,
        yaw=np.zeros(n),
        lift=np.zeros(n),
        bin=in_bin,
        above_bin=in_bin.copy(),
        near_bin=in_bin >= 0,
        touch=np.zeros((n, 2), dtype=bool),
        off_table=off_table,
        on_table=~off_table & (in_bin < 0),
    )


def test_a_grasp_is_booked_against_the_brick_whose_entry_was_reached() -> None:
    """The target changes between the entry and the closing (its brick knocked off the table,
    the other one already sorted): the closing is still an attempt on the approached brick,
    never on brick -1 (which indexed the last brick's failures) or on one never approached."""
    tracker = LegoTracker(colour=np.array([0, 1]), deadline_s=150.0, group=("2.6 cm", "2.3 cm"))
    over_brick_0 = np.array([0.0, 0.0, 0.01])
    t = 0.0
    tracker.update(t, bricks([(0.0, 0.0), (0.2, 0.0)]), over_brick_0, opening=0.9, command=0.9)
    assert tracker.target == 0 and 0 in tracker.approached
    t += DT  # brick 0 falls off, brick 1 is in its bin: no brick left to target
    gone = bricks([(0.0, 0.0), (0.2, 0.0)], off=(0,), binned={1: 1})
    tracker.update(t, gone, over_brick_0, opening=0.9, command=0.9)
    assert tracker.target == -1
    for command in (0.3, 0.3, 0.9):  # closes on nothing, then reopens: a failed attempt
        t += DT
        tracker.update(t, gone, over_brick_0, opening=0.5, command=command)
    (attempt,) = tracker.attempts
    assert attempt["brick"] == 0 and not attempt["success"]
    assert tracker.failures.tolist() == [1, 0]
    assert tracker.report().stage_groups["grasp"] == {"2.6 cm": (0, 1), "2.3 cm": (0, 0)}


def test_an_entry_that_is_never_closed_on_books_nothing() -> None:
    tracker = LegoTracker(colour=np.array([0, 1]), deadline_s=150.0)
    state = bricks([(0.0, 0.0), (0.2, 0.0)])
    tracker.update(0.0, state, np.array([0.0, 0.0, 0.01]), opening=0.9, command=0.9)
    tracker.update(DT, state, np.array([0.0, 0.0, 0.1]), opening=0.9, command=0.9)
    assert tracker.attempts == [] and tracker.report().stages["grasp"] == (0, 0)


def test_a_closing_after_an_attempt_needs_an_entry_of_its_own() -> None:
    """The opening lags the command, so the entry still holds as the closing begins; it must
    not arm a second attempt on the same brick once the first has ended."""
    tracker = LegoTracker(colour=np.array([0, 1]), deadline_s=150.0)
    state = bricks([(0.0, 0.0), (0.2, 0.0)])
    over_brick_0 = np.array([0.0, 0.0, 0.01])
    steps = [(0.9, 0.9), (0.85, 0.3), (0.82, 0.3), (0.9, 0.9)]  # enter, close (lagging), reopen
    t = 0.0
    for opening, command in steps:
        tracker.update(t, state, over_brick_0, opening=opening, command=command)
        t += DT
    assert len(tracker.attempts) == 1
    knocked = bricks([(0.0, 0.0), (0.2, 0.0)], off=(0,))
    high_over_brick_1 = np.array([0.2, 0.0, 0.2])  # above brick 1's entry band
    for command in (0.2, 0.2, 0.9):
        tracker.update(t, knocked, high_over_brick_1, opening=0.5, command=command)
        t += DT
    assert len(tracker.attempts) == 1  # no entry since: no attempt, on either brick
    assert tracker.failures.tolist() == [1, 0]
