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
    # the verifier agrees with the ground truth on every attempt, and one of them is a grasp
    assert matrix.false_positive == 0 and matrix.false_negative == 0
    assert matrix.true_positive > 0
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


@needs_base
@pytest.mark.slow
def test_a_deployed_zero_residual_is_the_shipped_base_step_for_step() -> None:
    """Issue 5: a run whose residual outputs zero equals the base. On the real sim with the
    shipped flow base (its noise reseeded per episode), the untrained actor's entries fall
    inside the base's chunks, and the episode is the base's own, attempt for attempt."""
    from parts_cli.policy.residual import ResidualActor
    from parts_cli.rollout.loop import RolloutMode, Runtime

    outcomes = []
    for deployed in (True, False):
        session = open_session([CONTRACT])
        (contract,) = session.contracts
        actors = (
            {contract.name: ResidualActor(session.residual_dims(contract))} if deployed else None
        )
        runtime = Runtime(
            session.backend, session.base_policy, session.selector, session.bottlenecks(actors),
            RolloutMode.eval, max_episode_s=30.0,
        )  # fmt: skip
        result = runtime.run_episode(1000)
        starts = [(a.start_s, a.steps, a.success) for a in result.attempts]
        outcomes.append((np.asarray(session.backend.observe().proprio), starts))
        session.backend.close()  # type: ignore[attr-defined]
    (deployed_proprio, deployed_attempts), (base_proprio, base_attempts) = outcomes
    assert base_attempts and deployed_attempts == base_attempts
    assert np.array_equal(deployed_proprio, base_proprio)


@needs_base
@pytest.mark.slow
def test_expo_ft_fine_tunes_the_shipped_base_resumes_it_and_deploys_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """EXPO-FT on the real sim: the base's weights move, a resumed run goes on from the
    checkpoint's base with every attempt's queries, and `parts eval` deploys that base."""
    from parts_cli import baselines
    from parts_cli.baselines import resume_baseline_run, start_baseline_run
    from parts_cli.checkpoints import current_checkpoint
    from parts_cli.evaluation.targets import run_target
    from parts_cli.learner.backbone import BackboneSettings, read_backbone_file
    from parts_cli.policy.base import load_base_policy
    from parts_cli.replay import ReplayStore

    monkeypatch.setattr(baselines, "BACKBONE", BackboneSettings(updates_per_attempt=20))
    learner = {"updates_per_attempt": 20, "warmup_attempts": 1, "lambda_minus": 2.5}
    monkeypatch.setattr(baselines, "BASELINE_LEARNER", learner)
    config = TrainConfig(contracts=[str(CONTRACT)], budget_s=150.0, seed=0)
    trainer = start_baseline_run("expo-ft", CONTRACT, config, tmp_path, "expo")
    trainer.run()
    trainer.session.backend.close()  # type: ignore[attr-defined]
    run = tmp_path / "expo"

    def tuned_weights() -> dict[str, torch.Tensor]:
        checkpoint = current_checkpoint(run)
        assert checkpoint is not None
        return load_base_policy(checkpoint / "base_policy").net.state_dict()

    shipped = load_base_policy().net.state_dict()
    first = tuned_weights()
    assert any(not torch.equal(first[key], shipped[key]) for key in shipped)

    trainer = resume_baseline_run(tmp_path, "expo", 300.0)
    resumed = trainer.session.base_policy.net.state_dict()  # type: ignore[attr-defined]
    assert all(torch.equal(resumed[key], first[key]) for key in first)  # from the checkpoint
    trainer.run()
    trainer.session.backend.close()  # type: ignore[attr-defined]
    records = ReplayStore(run / "replay" / "expo_ft").load()
    assert len(records) == 2  # one attempt per episode, none lost
    for record in records:
        arrays = read_backbone_file(
            run / "backbone" / "expo_ft" / f"attempt_{record.attempt_id:06d}.npz"
        )
        assert np.array_equal(arrays["nominal"], record.nominal)  # every query of the attempt
    checkpoint = current_checkpoint(run)
    assert checkpoint is not None
    assert json_updates(checkpoint) == 40  # 20 per episode, counted across the resume

    target = run_target(run)
    deployed = target.session.base_policy.net.state_dict()  # type: ignore[attr-defined]
    assert all(torch.equal(deployed[key], tuned_weights()[key]) for key in deployed)
    assert target.name == "expo_ft" and target.base_policy.endswith("base_policy")
    target.session.backend.close()  # type: ignore[attr-defined]

    # evaluated alone, from a folder without the task's contracts: the base row is the base the
    # run started from, running the contract the run was built from (copied into the run)
    from parts_cli.evaluation.plan import plan_evaluation

    monkeypatch.chdir(tmp_path)
    plan = plan_evaluation(tmp_path, ["expo"], 2, None, False, None, [], "sim", None, None)
    base = plan.targets[0]
    assert base.name == "base" and base.base_policy in (None, "shipped")
    assert [contract.name for contract in base.session.contracts] == ["lego_grasp"]
    shipped_now = base.session.base_policy.net.state_dict()  # type: ignore[attr-defined]
    assert all(torch.equal(shipped_now[key], shipped[key]) for key in shipped)
    for target in plan.targets:
        target.session.backend.close()  # type: ignore[attr-defined]


def json_updates(checkpoint: Path) -> int:
    import json

    return int(json.loads((checkpoint / "backbone.json").read_text())["updates"])
