"""Reset program: the retry-or-reset rule, primitive arguments, budgets, reported failures."""

from __future__ import annotations

from typing import Any

from programs_fakes import SPEC, make_contract, observation

from parts_cli.programs.interfaces import ResetProgram
from parts_cli.programs.reset import ContractReset
from parts_cli.programs.smoke import SmokeBackend

ENTRY = observation(0.0, ready=1, right__ee__z=0.02)
AFTER_FAILURE = [{"primitive": "open", "max_steps": 30}]
AFTER_SUCCESS = [
    {"primitive": "lower_until_contact", "args": {"z": "at_entry(ee.z)"}, "max_steps": 90},
    {"primitive": "open", "max_steps": 30},
    {
        "primitive": "move_ee_to",
        "args": {"x": "ee.x", "y": 0.05, "z": "at_entry(ee.z) + 1 cm"},
        "max_steps": 60,
    },
]


def program(**reset: Any) -> ContractReset:
    rule = {"after_success": AFTER_SUCCESS, "after_failure": AFTER_FAILURE, **reset}
    contract = make_contract(reset=rule)
    reset_program = ContractReset(contract, SPEC)
    assert isinstance(reset_program, ResetProgram)
    reset_program.start(ENTRY)
    return reset_program


def backend(ready: bool = True, fail: set[str] | None = None) -> SmokeBackend:
    now = observation(3.0, ready=float(ready), right__ee__z=0.09, right__ee__x=0.2)
    return SmokeBackend(SPEC, now, fail)


def test_failure_retries_in_place_while_entry_holds() -> None:
    fake = backend(ready=True)
    result = program().reset(fake, fake.obs, success=False, retries=0, entry_holds=False)
    # entry_holds was False at the verdict (gripper closed), but after `open` it holds again
    assert result.ok and result.action == "retry"
    assert [call[0] for call in fake.calls] == ["open"] and fake.restaged == []


def test_failure_restages_when_entry_is_gone_or_retries_are_used_up() -> None:
    gone = backend(ready=False)
    result = program().reset(gone, gone.obs, success=False, retries=0, entry_holds=True)
    assert result.ok and result.action == "restage" and gone.restaged == [("grasp", 0)]
    assert "no longer holds" in result.message
    used_up = backend(ready=True)
    reset_program = program(max_retries=2)
    result = reset_program.reset(used_up, used_up.obs, success=False, retries=2, entry_holds=True)
    assert result.action == "restage" and "2 in-place retries" in result.message
    reset_program.reset(used_up, used_up.obs, success=False, retries=2, entry_holds=True)
    assert [seed for _, seed in used_up.restaged] == [0, 1]  # a new seed per restage


def test_no_retry_in_place_and_fallbacks() -> None:
    fake = backend(ready=True)
    result = program(retry_in_place=False, fallback="human").reset(fake, fake.obs, False, 0, True)
    assert (
        result.ok and result.action == "human" and fake.human.calls == [("restore_scene", "grasp")]
    )
    result = program(retry_in_place=False, fallback="stop").reset(fake, fake.obs, False, 0, True)
    assert not result.ok and "stop" in result.message


def test_after_success_arguments_use_at_entry_snapshot_and_current_signals() -> None:
    fake = backend()
    result = program().reset(fake, fake.obs, success=True, retries=0, entry_holds=False)
    assert result.ok and result.action == "retry" and result.steps == 9
    lower, opened, move = fake.calls
    assert lower == (
        "lower_until_contact",
        "right",
        90,
        {"z": 0.02},
    )  # entry height, not the current 0.09
    assert opened[0] == "open"
    assert move[0] == "move_ee_to" and move[3]["x"] == 0.2 and move[3]["y"] == 0.05
    assert abs(move[3]["z"] - 0.03) < 1e-9


def test_success_without_reset_steps_restages() -> None:
    fake = backend()
    result = program(after_success=[]).reset(fake, fake.obs, True, 0, False)
    assert result.ok and result.action == "restage" and fake.restaged


def test_failing_primitive_is_a_reported_failure_not_an_exception() -> None:
    fake = backend(fail={"open"})
    result = program().reset(fake, fake.obs, success=True, retries=0, entry_holds=False)
    assert not result.ok
    assert "after_success[1] open" in result.message and "open blocked" in result.message
    assert [call[0] for call in fake.calls] == ["lower_until_contact", "open"]  # stopped there


def test_reset_budget_limits_each_primitive_and_the_total() -> None:
    fake = backend(fail={"lower_until_contact"})
    result = program(budget_steps=50).reset(fake, fake.obs, True, 0, False)
    assert fake.calls[0][2] == 50  # max_steps 90 capped by the 50 left in the budget
    assert not result.ok and result.steps == 50
    tight = backend()
    result = program(budget_steps=5).reset(tight, tight.obs, True, 0, False)
    assert not result.ok and "reset budget of 5 steps spent" in result.message


def test_backend_exception_is_reported() -> None:
    class Broken(SmokeBackend):
        def restage(self, subtask: str, seed: int):  # type: ignore[no-untyped-def]
            raise RuntimeError("scene cannot be restaged")

    fake = Broken(SPEC, observation(1.0, ready=0))
    result = program().reset(fake, fake.obs, success=False, retries=0, entry_holds=False)
    assert not result.ok and "scene cannot be restaged" in result.message
