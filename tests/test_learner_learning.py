"""Learning, not merely running: trained residuals beat the untrained one on held-out seeds.

The fake grasp task (tests/rollout_fakes.py) needs a width-dependent correction, so a
constant residual cannot solve it; the real LEGO sim test lives in test_train_sim.py.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from rollout_fakes import fake_session, fake_session_factory, write_contract

from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import start_run
from parts_cli.rollout.local_eval import evaluate_local

torch.set_num_threads(1)

MARGIN = 0.25  # trained local success must beat the zero residual's by this much


@pytest.mark.slow
def test_trained_residual_beats_the_untrained_one_on_held_out_seeds(tmp_path: Path) -> None:
    config = TrainConfig(
        contracts=[str(write_contract(tmp_path))], budget_s=100.0, checkpoint_every=50
    )
    trainer = start_run(config, tmp_path / "runs", "learn", fake_session_factory)
    trainer.run()
    actor = trainer.networks["toy_grasp"].actor.eval()
    untrained = evaluate_local(fake_session(), None, attempts=40)["toy_grasp"]
    trained = evaluate_local(fake_session(), {"toy_grasp": actor}, attempts=40)["toy_grasp"]
    assert untrained.attempts >= 40 and trained.attempts >= 40
    assert 0.3 < untrained.success_rate < 0.8  # the fake's base fails on narrow bricks
    assert trained.success_rate >= untrained.success_rate + MARGIN, (
        untrained.success_rate,
        trained.success_rate,
    )
    assert trained.true_success_rate >= untrained.true_success_rate + MARGIN
