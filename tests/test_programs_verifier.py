"""Verifier: gates, hold_s on evidence capture times, stale/out-of-order evidence, budget."""

from __future__ import annotations

import math
from collections.abc import Callable

from programs_fakes import HZ, SPEC, make_contract, observation

from parts_cli.contract.models import Contract
from parts_cli.programs.interfaces import Judgement, Verdict, Verifier
from parts_cli.programs.verifier import ContractVerifier

START_Z = 0.10


def camera_10hz(time: float) -> float:
    """Capture time of a 10 Hz camera's latest frame."""
    return math.floor(time * 10 + 1e-9) / 10


def attempt(
    contract: Contract,
    seconds: float,
    *,
    held: Callable[[float], bool] = lambda capture: True,
    capture: Callable[[float], float] = camera_10hz,
    lift: Callable[[float], float] = lambda t: 0.06,
    gripper: Callable[[float], float] = lambda t: 0.5,
    **signals: Callable[[float], float],
) -> list[Judgement]:
    """Run one attempt; `held` is a function of the evidence's capture time. Stops at a verdict."""
    verifier = ContractVerifier(contract, SPEC)
    assert isinstance(verifier, Verifier)
    verifier.start(observation(0.0, right__ee__z=START_Z))
    judgements = []
    for step in range(1, int(round(seconds * HZ)) + 1):
        time = step / HZ
        shot = capture(time)
        values = {name: fn(time) for name, fn in signals.items()}
        obs = observation(
            time,
            times={"held": shot},
            right__ee__z=START_Z + lift(time),
            right__gripper__opening=gripper(time),
            held=float(held(shot)),
            **values,
        )
        judgements.append(verifier.verify(obs, step))
        if judgements[-1].verdict is not Verdict.PENDING:
            break
    return judgements


def finished_at(judgements: list[Judgement]) -> tuple[Verdict, float]:
    last = judgements[-1]
    return last.verdict, last.evidence["elapsed_s"]


def test_success_after_hold_on_capture_times() -> None:
    verdict, when = finished_at(attempt(make_contract(), 3.0))
    assert verdict is Verdict.SUCCESS
    # the first positive capture is at 0.0 s, but captures before the physical hold
    # (from 1/30 s) are rejected: the interval starts at the 0.1 s frame and needs 1.0 s
    assert 1.1 - 1e-6 <= when <= 1.1 + 1 / HZ + 1e-6


def test_reading_a_cached_sample_again_does_not_extend_the_hold() -> None:
    # the camera stalls at its 0.3 s frame: obs time goes on, the capture time does not
    judgements = attempt(make_contract(), 3.0, capture=lambda t: min(camera_10hz(t), 0.3))
    assert all(j.verdict is Verdict.PENDING for j in judgements[:-1])
    assert finished_at(judgements)[0] is not Verdict.SUCCESS
    assert any(j.evidence["evidence_held_s"] is not None for j in judgements)
    assert max(j.evidence["evidence_held_s"] or 0.0 for j in judgements) < 1.0


def test_stale_evidence_is_rejected() -> None:
    # evidence always 0.5 s old (max_age 0.25 s): never counted
    judgements = attempt(make_contract(), 3.0, capture=lambda t: max(camera_10hz(t) - 0.5, 0.0))
    assert all(j.verdict is not Verdict.SUCCESS for j in judgements)
    assert judgements[-1].evidence["rejected"]["stale"] > 0


def test_a_negative_clears_the_interval() -> None:
    # positive, one negative frame at 0.8 s, positive again: the hold restarts after it
    verdict, when = finished_at(attempt(make_contract(), 4.0, held=lambda c: abs(c - 0.8) > 1e-6))
    assert verdict is Verdict.SUCCESS
    assert when >= 1.9 - 1e-6


def test_out_of_order_evidence_is_rejected() -> None:
    # every third step a capture from the past arrives; it is rejected, not counted
    def jittery(time: float) -> float:
        step = round(time * HZ)
        return camera_10hz(time) - (0.2 if step % 3 == 2 else 0.0)

    judgements = attempt(make_contract(), 3.0, capture=jittery)
    assert judgements[-1].evidence["rejected"]["out_of_order"] > 0
    assert finished_at(judgements)[0] is Verdict.SUCCESS


def test_physical_part_must_hold_continuously() -> None:
    # the lift drops below 5 cm for a moment at 0.6 s: both clocks restart
    dip = lambda t: 0.02 if abs(t - 0.6) < 0.02 else 0.06  # noqa: E731
    verdict, when = finished_at(attempt(make_contract(), 4.0, lift=dip))
    assert verdict is Verdict.SUCCESS
    assert when >= 1.6 - 1e-6


def test_at_entry_snapshot_is_taken_at_start() -> None:
    judgements = attempt(make_contract(), 3.0, lift=lambda t: 0.04)  # 4 cm above entry: too low
    assert all(j.verdict is not Verdict.SUCCESS for j in judgements)
    assert judgements[-1].evidence["at_entry"] == {"right.ee.z": START_Z}


def test_gates_must_latch_before_the_postcondition_counts() -> None:
    # the gripper closes (gate) only at 2.0 s; the lift and holding evidence hold from the start
    verdict, when = finished_at(
        attempt(make_contract(), 5.0, gripper=lambda t: 0.5 if t >= 2.0 else 1.0)
    )
    assert verdict is Verdict.SUCCESS
    assert when >= 3.0 - 1e-6
    # the gate stays latched when the gripper reopens later
    verdict, _ = finished_at(
        attempt(make_contract(), 5.0, gripper=lambda t: 0.5 if 0.5 <= t < 0.6 else 1.0)
    )
    assert verdict is Verdict.SUCCESS


def test_failure_predicate_ends_with_failure() -> None:
    judgements = attempt(make_contract(), 3.0, fallen=lambda t: float(t >= 0.5))
    verdict, when = finished_at(judgements)
    assert verdict is Verdict.FAILURE and abs(when - 0.5) < 1e-6
    assert "failure predicate" in judgements[-1].reason


def test_budget_ends_with_failure_or_uncertain() -> None:
    never = make_contract(budget={"max_s": 2.0})
    verdict, when = finished_at(attempt(never, 5.0, held=lambda c: False))
    assert verdict is Verdict.FAILURE and abs(when - 2.0) < 1e-6
    unsure = make_contract(budget={"max_s": 2.0}, success={"uncertain": "unsure"})
    assert (
        finished_at(attempt(unsure, 5.0, held=lambda c: False, unsure=lambda t: 1.0))[0]
        is Verdict.UNCERTAIN
    )
    assert (
        finished_at(attempt(unsure, 5.0, held=lambda c: False, unsure=lambda t: 0.0))[0]
        is Verdict.FAILURE
    )


def test_step_budget_used_without_max_s() -> None:
    contract = make_contract(budget={"max_s": None, "max_steps": 15})
    judgements = attempt(contract, 5.0, held=lambda c: False)
    assert judgements[-1].verdict is Verdict.FAILURE and judgements[-1].evidence["steps"] == 15


def test_without_evidence_signals_hold_is_on_observation_time() -> None:
    contract = make_contract(
        success={"postcondition": "ee.z - at_entry(ee.z) >= 5 cm", "evidence": {"signals": []}}
    )
    verdict, when = finished_at(attempt(contract, 3.0))
    assert verdict is Verdict.SUCCESS and abs(when - (1.0 + 1 / HZ)) < 1e-6


def test_verdict_is_final_and_evidence_reports_what_was_seen() -> None:
    judgements = attempt(make_contract(), 3.0)
    evidence = judgements[-1].evidence
    assert evidence["gates"] == {"gripper.opening <= 0.6": 1 / HZ}
    assert evidence["evidence_held_s"] >= 1.0 and evidence["physical_held_s"] >= 1.0
    assert evidence["rejected"]["before_hold"] == 1  # the 0.0 s frame predates the lift


def test_postcondition_is_split_at_top_level_and_only() -> None:
    from parts_cli.programs.expressions import split_conjuncts

    text = "ee.z - at_entry(ee.z) >= 5 cm and (held or fallen) and not unsure"
    assert split_conjuncts(text) == [
        "ee.z - at_entry(ee.z) >= 5 cm",
        "(held or fallen)",
        "not unsure",
    ]
    assert split_conjuncts("ready or held and other") == ["ready or held and other"]
    assert split_conjuncts("brick.in_band and android") == ["brick.in_band", "android"]


def test_a_time_budget_ends_at_the_runtime_s_step_count_even_if_the_clock_lags() -> None:
    """A clock that adds up a little short (MuJoCo's) still ends a `max_s` attempt at the step
    count the runtime ends it at, so `uncertain` is asked there, not skipped."""
    unsure = make_contract(budget={"max_s": 2.0}, success={"uncertain": "unsure"})
    verifier = ContractVerifier(unsure, SPEC)
    verifier.start(observation(0.0))
    steps = round(2.0 * HZ)
    for step in range(1, steps + 1):
        lagging = step / HZ - 1e-9  # never quite 2.0 s by the clock
        judgement = verifier.verify(observation(lagging, unsure=1.0), step)
    assert judgement.verdict is Verdict.UNCERTAIN and judgement.evidence["steps"] == steps


def test_evidence_from_the_future_is_rejected_not_kept() -> None:
    """One sample stamped later than its observation (a clock fault) is refused; it neither
    counts toward the hold nor makes every later, honest sample look out of order."""
    contract = make_contract()
    fault = {1.0}

    def capture(time: float) -> float:
        return 100.0 if round(time, 6) in fault else camera_10hz(time)

    verdict, _ = finished_at(attempt(contract, 6.0, capture=capture))
    assert verdict is Verdict.SUCCESS
