"""On the real MuJoCo LEGO sim with the shipped base policy: the loop runs, and it learns.

Both tests need the shipped base-policy checkpoint (parts_cli/assets/base_policy/).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from parts_cli.learner.online import TrainConfig  # noqa: E402
from parts_cli.learner.train import start_run  # noqa: E402
from parts_cli.policy.base import SHIPPED_CHECKPOINT  # noqa: E402
from parts_cli.rollout.dry_run import dry_run  # noqa: E402
from parts_cli.rollout.local_eval import evaluate_local  # noqa: E402
from parts_cli.rollout.session import open_session  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONTRACT = ROOT / "contracts" / "lego_grasp.yaml"
needs_base = pytest.mark.skipif(
    not (SHIPPED_CHECKPOINT / "config.json").exists(), reason="no shipped base policy yet"
)
torch.set_num_threads(1)

# The budget: 20 min of simulated rollouts (about 2 min of wall-clock here). Measured with
# this seed (`parts train --budget 20m --eval-attempts 80`, the shipped base): 0.60 -> 0.91 on 80
# held-out attempts; seeds 1-5 gave 0.90, 0.90, 0.80, 0.86, 0.85.
LEARNING_BUDGET_S = 1200.0
HELD_OUT_ATTEMPTS = 40
MARGIN = 0.10  # trained local success must beat the zero residual's by this much


@needs_base
@pytest.mark.slow
def test_dry_run_on_the_sim_reaches_the_grasp_and_judges_it() -> None:
    report = dry_run(open_session([CONTRACT]), episodes=1, max_episode_s=40.0)
    matrix = report.confusion["lego_grasp"]
    assert (
        matrix.true_positive + matrix.false_negative + matrix.true_negative + matrix.false_positive
        > 0
    )
    assert not any("never fired" in flag for flag in report.flags)


@needs_base
@pytest.mark.slow
def test_trained_residual_beats_the_base_grasp_on_held_out_seeds(tmp_path: Path) -> None:
    config = TrainConfig(contracts=[str(CONTRACT)], budget_s=LEARNING_BUDGET_S, seed=0)
    trainer = start_run(config, tmp_path / "runs", "learn")
    status = trainer.run()
    assert status.end_reason == "budget" and status.updates > 0
    actors = {name: nets.actor.eval() for name, nets in trainer.networks.items()}
    untrained = evaluate_local(trainer.session, None, HELD_OUT_ATTEMPTS)["lego_grasp"]
    trained = evaluate_local(trainer.session, actors, HELD_OUT_ATTEMPTS)["lego_grasp"]
    assert trained.attempts >= HELD_OUT_ATTEMPTS and untrained.attempts >= HELD_OUT_ATTEMPTS
    for result in (untrained, trained):  # every attempt split by the size of its brick
        assert set(result.groups) == {"2.6 cm", "2.3 cm"}
        assert sum(counts.attempts for counts in result.groups.values()) == result.attempts
        assert sum(counts.successes for counts in result.groups.values()) == result.successes
    assert trained.success_rate >= untrained.success_rate + MARGIN, (
        untrained.to_json(),
        trained.to_json(),
    )
