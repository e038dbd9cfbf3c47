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


def _grasp_then_lose(command_at_loss: float, *, lift_to: float = 0.04) -> LegoTracker:
    """Brick 0 (2.3 cm) entered, closed on (command 0.3), lifted in the pads, then it leaves them
    with the command at `command_at_loss`; the policy then reopens (the attempt ends)."""
    tracker = LegoTracker(
        colour=np.array([0, 1]),
        deadline_s=150.0,
        group=("2.3 cm", "2.6 cm"),
        widths=np.array([0.023, 0.026]),
        max_gap=0.05,
    )
    xy = [(0.0, 0.0), (0.2, 0.0)]
    hand = np.array([0.0, 0.0, 0.01])
    t = 0.0
    tracker.update(t, bricks(xy), hand, opening=0.9, command=0.9)  # the entry
    held = bricks(xy)
    held.touch[0] = True
    for lift in (0.0, 0.0, lift_to / 2, lift_to):  # closes, then lifts in the pads
        t += DT
        held.lift[0] = lift
        tracker.update(t, held, hand, opening=0.46, command=0.3)
    t += DT
    dropped = bricks(xy)
    tracker.update(t, dropped, hand, opening=0.46, command=command_at_loss)
    t += DT
    tracker.update(t, dropped, hand, opening=0.9, command=0.9)
    return tracker


def test_a_failed_grasp_is_told_a_slip_from_a_release_by_the_commanded_gap() -> None:
    """Lost while the command still squeezes (gap 1.5 cm < 2.3 cm): slipped. Lost once the
    command had opened the fingers to the brick's width (0.46 x 5 cm = 2.3 cm): released, the
    policy let go. Never held between both pads: missed."""
    slipped = _grasp_then_lose(0.3)
    assert [a["cause"] for a in slipped.attempts] == ["slipped"]
    assert slipped.report().failures == {"grasp": {"missed": 0, "slipped": 1, "released": 0}}
    released = _grasp_then_lose(0.45)  # 2.25 cm: within 1.5 mm of the brick
    assert released.report().failures["grasp"] == {"missed": 0, "slipped": 0, "released": 1}
    on_the_table = _grasp_then_lose(0.3, lift_to=0.0)  # held, never lifted: still a slip
    assert on_the_table.report().failures["grasp"]["slipped"] == 1

    missed = LegoTracker(colour=np.array([0, 1]), deadline_s=150.0, widths=np.array([0.023, 0.026]), max_gap=0.05)  # fmt: skip
    state, hand = bricks([(0.0, 0.0), (0.2, 0.0)]), np.array([0.0, 0.0, 0.01])
    for t, command in enumerate((0.9, 0.3, 0.3, 0.9)):  # enter, close on nothing, reopen
        missed.update(t * DT, state, hand, opening=0.9 if command > 0.5 else 0.3, command=command)
    assert missed.report().failures["grasp"] == {"missed": 1, "slipped": 0, "released": 0}
    # without the bricks' widths no cause is given (a release cannot be told from a slip)
    unknown = LegoTracker(colour=np.array([0, 1]), deadline_s=150.0)
    for t, command in enumerate((0.9, 0.3, 0.3, 0.9)):
        unknown.update(t * DT, state, hand, opening=0.9 if command > 0.5 else 0.3, command=command)
    assert unknown.attempts[0]["cause"] is None and unknown.report().failures == {}
    # the causes add up to the stage's failures
    for tracker in (slipped, released, on_the_table, missed):
        ok, trials = tracker.report().stages["grasp"]
        assert sum(tracker.report().failures["grasp"].values()) == trials - ok == 1


def test_a_held_grasp_has_no_cause() -> None:
    tracker = _grasp_then_lose(0.3)
    tracker.attempts.clear()
    xy = [(0.0, 0.0), (0.2, 0.0)]
    hand = np.array([0.0, 0.0, 0.01])
    t = 1.0
    tracker.update(t, bricks(xy), hand, opening=0.9, command=0.9)
    held = bricks(xy)
    held.touch[0] = True
    held.lift[0] = 0.04
    while not tracker.attempts:
        t += DT
        tracker.update(t, held, hand, opening=0.46, command=0.3)
    assert tracker.attempts[0]["success"] and tracker.attempts[0]["cause"] is None
    assert tracker.report().failures["grasp"] == {"missed": 0, "slipped": 0, "released": 0}
