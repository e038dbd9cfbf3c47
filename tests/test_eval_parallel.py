"""Evaluation in worker processes gives exactly the serial results, on the real sim."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from eval_fakes import constant_actor, progress_session, trained_run

from parts_cli.checkpoints import save_checkpoint
from parts_cli.evaluation.evaluate import evaluate_targets
from parts_cli.evaluation.parallel import can_parallelise
from parts_cli.evaluation.targets import base_target, run_target
from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import start_run
from parts_cli.policy.base import SHIPPED_CHECKPOINT
from parts_cli.rollout.session import open_session

ROOT = Path(__file__).resolve().parent.parent
CONTRACT = ROOT / "contracts" / "lego_grasp.yaml"
SEEDS = [1000, 1001]


def _sim_run_with_a_constant_residual(root: Path) -> Path:
    """A real sim run folder whose current checkpoint closes the gripper by u = -0.6."""
    config = TrainConfig(contracts=[str(CONTRACT)], budget_s=5.0, seed=0)
    trainer = start_run(config, root, "closing", session_factory=open_session)
    trainer.run()
    nets = trainer.networks["lego_grasp"]
    constant_actor(nets.actor, -0.6)
    save_checkpoint(root / "closing", "constant", trainer.networks, trainer.dims, {})
    return root / "closing"


def _episodes(evaluation: object, name: str) -> list[dict[str, object]]:
    episodes = [outcome.to_json() for outcome in evaluation.policies[name].episodes]  # type: ignore[attr-defined]
    for episode in episodes:
        episode.pop("wall_s")  # the only field allowed to differ
    return episodes


@pytest.mark.slow
@pytest.mark.skipif(not (SHIPPED_CHECKPOINT / "config.json").exists(), reason="no base policy")
def test_two_workers_give_the_serial_results(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    run_dir = _sim_run_with_a_constant_residual(tmp_path / "runs")
    targets = [base_target(open_session([CONTRACT])), run_target(run_dir)]
    assert can_parallelise(targets, video=False)
    assert not can_parallelise(targets, video=True)  # films are written serially
    serial, _ = evaluate_targets(targets, SEEDS, tmp_path / "serial", workers=1)
    seen: list[tuple[str, int]] = []
    parallel, paths = evaluate_targets(
        targets,
        SEEDS,
        tmp_path / "parallel",
        on_episode=lambda name, seed, outcome: seen.append((name, seed)),
        workers=2,
    )
    for name in ("base", targets[1].name):
        assert _episodes(parallel, name) == _episodes(serial, name)
        assert [o.seed for o in parallel.policies[name].episodes] == SEEDS  # seed order kept
    assert sorted(seen) == sorted((t.name, seed) for t in targets for seed in SEEDS)
    # The residual really is switched in inside the workers: it changes the episodes.
    assert _episodes(parallel, targets[1].name) != _episodes(parallel, "base")
    assert paths["report"].is_file()


def test_targets_without_a_recipe_run_serially(tmp_path: Path) -> None:
    run_dir = trained_run(tmp_path, budget_s=10.0)
    fake = run_target(run_dir, progress_session)  # a test's session factory: not rebuildable
    assert fake.recipe is None and not can_parallelise([fake], video=False)
    evaluation, _ = evaluate_targets([fake], [1000, 1001], tmp_path / "eval", workers=4)
    assert [o.seed for o in evaluation.policies[fake.name].episodes] == [1000, 1001]
