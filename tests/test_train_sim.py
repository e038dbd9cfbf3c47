"""On the real MuJoCo LEGO sim with the shipped base policy: the loop runs, and it learns.

Both tests need the shipped base-policy checkpoint (parts_cli/assets/base_policy/).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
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


class _ZeroNoise:
    """The shipped base drawing x_0 = 0 for every chunk (what an untrained DSRL actor picks)."""

    def __init__(self, base: object) -> None:
        self.base = base

    def __getattr__(self, name: str) -> object:
        return getattr(self.base, name)

    def infer(self, obs, noise=None):  # type: ignore[no-untyped-def]
        shape = (self.base.chunk_size, self.base.action_dim)  # type: ignore[attr-defined]
        return self.base.infer(obs, noise=np.zeros(shape, dtype=np.float32))  # type: ignore[attr-defined]


@needs_base
@pytest.mark.slow
def test_dsrl_steers_the_shipped_flow_head_on_the_sim(tmp_path: Path) -> None:
    """The untrained DSRL actor (U = 0) runs exactly the base drawing x_0 = 0, on the real sim."""
    from parts_cli.baselines import baseline_session, write_baseline_contract
    from parts_cli.policy.residual import ResidualActor
    from parts_cli.rollout.loop import RolloutMode, Runtime

    synthetic = write_baseline_contract("dsrl", CONTRACT, tmp_path)
    trajectories = []
    for steered in (True, False):
        session = baseline_session([synthetic])
        (contract,) = session.contracts
        actors = {contract.name: ResidualActor(session.residual_dims(contract))} if steered else {}
        base = session.base_policy if steered else _ZeroNoise(session.base_policy)
        # unsteered: the same whole-episode bottleneck, passive (zero residual, the base's chunk)
        passive = dataclasses.replace(session, noise_steering={})
        bottlenecks = session.bottlenecks(actors) if steered else passive.bottlenecks()
        runtime = Runtime(
            session.backend, base, session.selector, bottlenecks, RolloutMode.eval,  # type: ignore[arg-type]
            max_episode_s=8.0,
        )  # fmt: skip
        result = runtime.run_episode(1000)
        trajectories.append(np.asarray(session.backend.observe().proprio))
        assert result.steps == 8 * 30
        session.backend.close()  # type: ignore[attr-defined]
    assert np.array_equal(trajectories[0], trajectories[1])
