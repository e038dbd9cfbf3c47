"""Entry selector and task-level selector: frame counting, latching, re-arming, composition."""

from __future__ import annotations

from programs_fakes import HZ, SPEC, make_contract, observation

from parts_cli.programs.compose import TaskSelector
from parts_cli.programs.interfaces import Selector
from parts_cli.programs.selector import ContractSelector


class Stream:
    """Observations at control rate, one per call."""

    def __init__(self) -> None:
        self.step = 0

    def __call__(self, **signals: float):  # type: ignore[no-untyped-def]
        self.step += 1
        return observation(self.step / HZ, **signals)


def run(selector: Selector, stream: Stream, pattern: str, **extra: float) -> list[str | None]:
    """Feed `ready` per character of `pattern` (T/F); returns what select() said."""
    return [selector.select(stream(ready=float(c == "T"), **extra)) for c in pattern]


def test_entry_needs_consecutive_frames() -> None:
    selector = ContractSelector(make_contract(), SPEC)
    assert isinstance(selector, Selector)
    assert run(selector, Stream(), "TTFTTT") == [None, None, None, None, None, "grab"]


def test_gap_in_time_restarts_the_count() -> None:
    selector = ContractSelector(make_contract(), SPEC)
    assert selector.select(observation(0.0, ready=1)) is None
    assert selector.select(observation(1 / HZ, ready=1)) is None
    assert selector.select(observation(5.0, ready=1)) is None  # frames in between were not seen
    assert selector.select(observation(5.0 + 1 / HZ, ready=1)) is None
    assert selector.select(observation(5.0 + 2 / HZ, ready=1)) == "grab"


def test_latches_until_attempt_ended_then_rearms_only_after_entry_went_false() -> None:
    selector, stream = ContractSelector(make_contract(), SPEC), Stream()
    assert run(selector, stream, "TTT")[-1] == "grab"
    # the residual acts, the entry stops holding: still active
    assert run(selector, stream, "FFFF") == ["grab"] * 4
    selector.attempt_ended("grab", success=False)
    assert run(selector, stream, "TTTTTT") == [None] * 6  # never went false since the attempt
    assert run(selector, stream, "FTTT") == [None, None, None, "grab"]


def test_non_recurring_succeeds_once_per_episode_recurring_again() -> None:
    once = ContractSelector(make_contract(), SPEC)
    again = ContractSelector(make_contract(compose={"recurs": True}), SPEC)
    for selector in (once, again):
        stream = Stream()
        assert run(selector, stream, "TTT")[-1] == "grab"
        selector.attempt_ended("grab", success=True)
    assert run(once, Stream(), "FTTTTT") == [None] * 6
    assert run(again, Stream(), "FTTT")[-1] == "grab"
    once.reset()
    assert run(once, Stream(), "TTT")[-1] == "grab"


def test_rearm_lets_an_entry_that_still_holds_activate_again() -> None:
    selector, stream = ContractSelector(make_contract(), SPEC), Stream()
    run(selector, stream, "TTT")
    selector.attempt_ended("grab", success=False)
    selector.rearm("grab")  # retry in place: the entry still holds
    assert run(selector, stream, "TTT") == [None, None, "grab"]


def _task(*contracts):  # type: ignore[no-untyped-def]
    return TaskSelector(list(contracts), {c.name: ContractSelector(c, SPEC) for c in contracts})


def test_requires_chain_waits_for_the_required_success() -> None:
    first = make_contract(name="first")
    second = make_contract(name="second", entry={"when": "other"}, compose={"requires": ["first"]})
    selector, stream = _task(first, second), Stream()
    assert (
        run(selector, stream, "FFFFF", other=1) == [None] * 5
    )  # second's entry holds, first not done
    assert run(selector, stream, "TTT", other=1)[-1] == "first"
    selector.attempt_ended("first", success=False)
    assert run(selector, stream, "FFFF", other=1) == [None] * 4  # a failure does not advance
    assert run(selector, stream, "TTT")[-1] == "first"
    selector.attempt_ended("first", success=True)
    assert run(selector, stream, "FFF", other=1) == [None, None, "second"]


def test_alternatives_highest_priority_wins_and_group_is_done_after_a_success() -> None:
    low = make_contract(name="low", compose={"alternatives": "grasp", "priority": 1})
    high = make_contract(name="high", compose={"alternatives": "grasp", "priority": 5})
    selector, stream = _task(low, high), Stream()
    assert run(selector, stream, "TTT")[-1] == "high"
    selector.attempt_ended("high", success=True)
    assert run(selector, stream, "FTTTTT") == [None] * 6  # the group already succeeded


def test_alternative_whose_entry_alone_holds_is_chosen() -> None:
    low = make_contract(name="low", compose={"alternatives": "grasp", "priority": 1})
    high = make_contract(
        name="high", entry={"when": "other"}, compose={"alternatives": "grasp", "priority": 5}
    )
    assert run(_task(low, high), Stream(), "TTT")[-1] == "low"


def test_task_rearm_counts_requirements_as_met() -> None:
    first = make_contract(name="first")
    second = make_contract(name="second", entry={"when": "other"}, compose={"requires": ["first"]})
    selector, stream = _task(first, second), Stream()
    selector.rearm("second")  # restaged at second's entry: first is done
    assert run(selector, stream, "FFF", other=1) == [None, None, "second"]
