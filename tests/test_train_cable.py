"""On the real MuJoCo cable_insert sim with its shipped base policy: the program review judges
the insertion, and a residual on the hand's translation learns to seat the connector.

The failure being corrected is the test router's shifted port (see parts_cli/backends/sim/cable.py):
the base aims at the case's centre and lands on the collar, and the correction turns with the
router's yaw, so no fixed offset of the hand does it.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from parts_cli.learner.online import TrainConfig  # noqa: E402
from parts_cli.learner.train import start_run  # noqa: E402
from parts_cli.policy.base import SHIPPED_CHECKPOINTS  # noqa: E402
from parts_cli.rollout.dry_run import dry_run  # noqa: E402
from parts_cli.rollout.local_eval import evaluate_local  # noqa: E402
from parts_cli.rollout.session import open_session  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONTRACT = ROOT / "contracts" / "cable_insert.yaml"
needs_base = pytest.mark.skipif(
    not (SHIPPED_CHECKPOINTS["cable_insert"] / "config.json").exists(),
    reason="no shipped cable_insert base policy",
)
torch.set_num_threads(1)

# Half the issue-4 budget: 10 min of simulated rollouts (about 2 min of wall-clock here).
# `parts train --contract contracts/cable_insert.yaml --budget 20m --eval-attempts 80 --seed N`
# measured 11% -> 65%, 71%, 79%, 70%, 69%, 74% (N = 0-5, the contract's Q-filter; without it 62%
# on average, 39% at N = 5) on 80 held-out attempts.
LEARNING_BUDGET_S = 600.0
HELD_OUT_ATTEMPTS = 40
MARGIN = 0.30  # trained local success must beat the zero residual's by this much


@needs_base
@pytest.mark.slow
def test_dry_run_on_the_cable_sim_reaches_the_insertion_and_judges_it() -> None:
    report = dry_run(open_session([CONTRACT]), episodes=2, max_episode_s=30.0)
    matrix = report.confusion["cable_insert"]
    judged = (
        matrix.true_positive + matrix.false_negative + matrix.true_negative + matrix.false_positive
    )
    assert judged > 0
    assert matrix.false_positive == 0  # the verifier never calls a connector seated that is not
    assert matrix.false_negative == 0  # nor misses one that is
    assert matrix.true_positive > 0
    assert not any("never fired" in flag for flag in report.flags)


@needs_base
@pytest.mark.slow
def test_trained_residual_seats_the_connector_more_often_on_held_out_seeds(tmp_path: Path) -> None:
    config = TrainConfig(contracts=[str(CONTRACT)], budget_s=LEARNING_BUDGET_S, seed=0)
    trainer = start_run(config, tmp_path / "runs", "learn")
    status = trainer.run()
    assert status.end_reason == "budget" and status.updates > 0
    actors = {name: nets.actor.eval() for name, nets in trainer.networks.items()}
    untrained = evaluate_local(trainer.session, None, HELD_OUT_ATTEMPTS)["cable_insert"]
    trained = evaluate_local(trainer.session, actors, HELD_OUT_ATTEMPTS)["cable_insert"]
    assert trained.attempts >= HELD_OUT_ATTEMPTS and untrained.attempts >= HELD_OUT_ATTEMPTS
    assert trained.success_rate >= untrained.success_rate + MARGIN, (
        untrained.to_json(),
        trained.to_json(),
    )
    # ground truth agrees: the connector really is seated and let go
    assert trained.true_success_rate >= untrained.true_success_rate + MARGIN
