"""The LEGO grasp programs against the real MuJoCo sim: entry, verdicts vs ground truth, resets.

The in-place tests run the paper's contract (entry: the gripper open over a brick); the last
one runs the default contract, whose entry is the moment the base starts closing.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import numpy as np
import pytest

from parts_cli.contract.load import load_contract
from parts_cli.programs.interfaces import Judgement, Verdict
from parts_cli.programs.loader import ProgramSet, load_programs

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "contracts" / "lego_grasp_paper.yaml"
DEFAULT = ROOT / "contracts" / "lego_grasp.yaml"
GRIPPER, Z = 4, 2  # action indices of right.gripper, right.z


@pytest.fixture
def sim():  # type: ignore[no-untyped-def]
    from parts_cli.backends.sim import SimBackend

    backend = SimBackend("lego_sort")
    yield backend
    backend.close()


def enter(sim, programs: ProgramSet, name: str = "lego_grasp_paper") -> np.ndarray:  # type: ignore[no-untyped-def]
    """Hold still at the restaged entry until the selector activates; returns the held command."""
    hold = sim.hold_command().reshape(-1).copy()
    for _ in range(6):
        obs = sim.step(hold)
        if programs.selector.select(obs) == name:
            programs.start_attempt(name, obs)
            return hold
    raise AssertionError("the entry never activated at the restaged entry state")


def attempt(sim, programs: ProgramSet, hold: np.ndarray, grasp_z: float) -> Judgement:  # type: ignore[no-untyped-def]
    """A scripted attempt: lower to `grasp_z`, close, lift; until the verifier's verdict."""
    verifier = next(iter(programs.verifiers.values()))
    for step in range(1, 400):
        action = hold.copy()
        action[Z] = grasp_z if step < 35 else min(grasp_z + 0.004 * (step - 35), 0.2)
        action[GRIPPER] = hold[GRIPPER] if step < 15 else 0.0
        judgement = verifier.verify(sim.step(action), step)
        if judgement.verdict is not Verdict.PENDING:
            return judgement
    raise AssertionError("no verdict within the motion budget")


def test_grasp_success_then_reset_in_place(sim) -> None:  # type: ignore[no-untyped-def]
    contract = load_contract(PAPER)
    programs = load_programs([contract], sim.spec)
    sim.restage("grasp", 3)
    hold = enter(sim, programs)
    judgement = attempt(sim, programs, hold, grasp_z=0.008)
    assert judgement.verdict is Verdict.SUCCESS, judgement.reason
    assert sim.ground_truth("grasp", "right") is True
    assert judgement.evidence["evidence_held_s"] >= 1.0
    programs.selector.attempt_ended("lego_grasp_paper", True)
    result = programs.resets["lego_grasp_paper"].reset(sim, sim.observe(), True, 0, False)
    assert result.ok and result.action == "retry", result.message
    assert sim.ground_truth("grasp", "right") is False  # lowered and released
    programs.selector.rearm("lego_grasp_paper")
    enter(sim, programs)  # the next attempt starts in place


def test_closing_on_nothing_fails_and_retries_in_place(sim) -> None:  # type: ignore[no-untyped-def]
    contract = load_contract(PAPER)
    programs = load_programs([contract], sim.spec)
    sim.restage("grasp", 3)
    hold = enter(sim, programs)
    judgement = attempt(sim, programs, hold, grasp_z=float(hold[Z]))  # closes above the brick
    assert judgement.verdict is Verdict.FAILURE and "failure predicate" in judgement.reason
    assert sim.ground_truth("grasp", "right") is False
    result = programs.resets["lego_grasp_paper"].reset(sim, sim.observe(), False, 0, False)
    assert result.ok and result.action == "retry", result.message


def test_default_entry_fires_when_the_base_starts_closing_and_a_miss_restages(sim) -> None:  # type: ignore[no-untyped-def]
    programs = load_programs([load_contract(DEFAULT)], sim.spec)
    sim.restage("grasp", 3)
    hold = sim.hold_command().reshape(-1).copy()
    for _ in range(10):  # open over the brick: not yet the bottleneck
        assert programs.selector.select(sim.step(hold)) is None
    closing = hold.copy()
    closing[GRIPPER] = 0.7
    for _ in range(6):
        obs = sim.step(closing)
        if programs.selector.select(obs) == "lego_grasp":
            break
    else:
        raise AssertionError("the entry never activated once the gripper began to close")
    programs.start_attempt("lego_grasp", obs)
    judgement = attempt(sim, programs, closing, grasp_z=float(hold[Z]))  # closes above the brick
    assert judgement.verdict is Verdict.FAILURE and "failure predicate" in judgement.reason
    result = programs.resets["lego_grasp"].reset(sim, sim.observe(), False, 0, True)
    # Reopened, the gripper no longer meets the closing entry: the next attempt is restaged.
    assert result.ok and result.action == "restage", result.message
    assert "entry no longer holds" in result.message
