"""Full-task baselines: the same runtime and learner, a whole-episode bottleneck, progress reward."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from eval_fakes import constant_actor, progress_session, write_contract
from rollout_fakes import SPEC, FakeBase, make_contract

from parts_cli import baselines
from parts_cli.backends.protocol import Observation
from parts_cli.baselines import (
    SUCCESS_PROGRESS,
    baseline_contract,
    resume_baseline_run,
    start_baseline_run,
    with_baseline_programs,
)
from parts_cli.errors import InputError
from parts_cli.evaluation.episodes import run_target
from parts_cli.evaluation.targets import run_target as target_of_run
from parts_cli.learner.curation import read_online_replay
from parts_cli.learner.metrics import terminal_progress
from parts_cli.learner.online import TrainConfig
from parts_cli.policy.protocol import BaseChunk
from parts_cli.rollout.session import Session


def baseline_factory(paths: Any, *args: Any, **kwargs: Any) -> Session:
    return with_baseline_programs(progress_session(paths))


def test_synthetic_contracts() -> None:
    contract = make_contract()
    full = baseline_contract("full-task", contract, SPEC)
    masked = baseline_contract("full-task-masked", contract, SPEC)
    assert full.name == "full_task_rl" and masked.name == "full_task_rl_masked"
    assert full.action.mask == SPEC.action_names()
    assert full.action.bounds["right.x"] == 0.02 and full.action.bounds["right.gripper"] == 0.5
    assert (
        masked.action.mask == contract.action.mask
        and masked.action.bounds == contract.action.bounds
    )
    steps = SPEC.deadline_s * SPEC.control_hz  # type: ignore[operator]
    for synthetic in (full, masked):
        assert synthetic.budget.max_s == SPEC.deadline_s
        assert synthetic.learner.gamma == pytest.approx(1 - 1 / steps)
    dsrl = baseline_contract("dsrl", contract, SPEC)
    assert dsrl.name == "dsrl" and dsrl.action.mask == SPEC.action_names()  # the whole noise
    assert dsrl.learner.lambda_q == baselines.DSRL_LEARNER["lambda_q"]
    assert dsrl.learner.lambda_minus == baselines.BASELINE_LEARNER["lambda_minus"]
    with pytest.raises(InputError):
        baseline_contract("rlt", contract, SPEC)


@pytest.mark.parametrize("kind", ["full-task", "full-task-masked", "dsrl"])
def test_baseline_trains_on_whole_episodes_with_the_progress_reward(
    tmp_path: Path, kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.set_num_threads(1)
    monkeypatch.setattr(
        baselines, "BASELINE_LEARNER", {"updates_per_attempt": 4, "warmup_attempts": 1}
    )
    contract = write_contract(tmp_path)
    config = TrainConfig(contracts=[str(contract)], budget_s=45.0, seed=0)
    trainer = start_baseline_run(
        kind, contract, config, tmp_path, "b1", session_factory=baseline_factory, spec=SPEC
    )
    trainer.run()
    run = tmp_path / "b1"
    name = json.loads((run / "baseline.json").read_text())["name"]
    records = read_online_replay(run / "replay" / name)
    assert len(records) >= 2  # one attempt per episode
    # an attempt is a whole episode, so each one is checkpointed: a kill loses no learning
    assert trainer.config.checkpoint_every == 1
    assert (run / "checkpoints" / "ckpt_000001" / name).is_dir()
    for record in records:
        steps = int(record.steps.sum())
        # the residual was active for the whole episode: to the deadline, or to task completion
        assert steps == 20 * 30 or (record.meta["progress"] == 1.0 and steps % 30 == 0)
        assert record.rewards.sum() == pytest.approx(record.meta["progress"])
        assert record.success == (record.meta["progress"] >= SUCCESS_PROGRESS)
    assert trainer.networks[name].updates > 0
    # the learning curve shows each episode's reward, the terminal progress
    progress = terminal_progress(records)
    assert progress is not None and progress.tolist() == [r.meta["progress"] for r in records]
    assert (run / "learning_curve.png").stat().st_size > 0
    target = target_of_run(run, baseline_factory)
    assert target.name == name
    resumed = resume_baseline_run(tmp_path, "b1", 70.0, session_factory=baseline_factory)
    resumed.run()
    assert len(read_online_replay(run / "replay" / name)) > len(records)


def test_full_task_residual_is_active_over_the_whole_episode() -> None:
    contract = baseline_contract("full-task", make_contract(), SPEC)
    session = progress_session()
    session = with_baseline_programs(
        Session(
            session.spec, session.backend, session.base_policy, [contract], session.selector, {}, {}
        )
    )
    from parts_cli.policy.residual import ResidualActor

    actor = constant_actor(ResidualActor(session.residual_dims(contract)), 0.5)
    from parts_cli.evaluation.episodes import EvalTarget

    summary = run_target(EvalTarget("full_task_rl", session, {contract.name: actor}), [1000])
    commands = np.array(session.backend.commands)  # type: ignore[attr-defined]
    assert len(commands) == 20 * 30 and summary.episodes[0].attempts[0][0] == "full_task_rl"
    assert np.all(
        commands[:, 0] == pytest.approx(0.1 + 0.5 * 0.02)
    )  # x: base 0.1 + B * u on every step


class NoiseBase(FakeBase):
    """The fake base, its x offset the mean of its initial noise (a fresh draw when none)."""

    def __init__(self) -> None:
        super().__init__()
        self.noises: list[np.ndarray | None] = []
        self.rng = np.random.default_rng(0)

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        self.noises.append(None if noise is None else noise.copy())
        chunk = super().infer(obs)
        drawn = self.rng.standard_normal((self.chunk_size, self.action_dim))
        x_0 = drawn if noise is None else noise
        chunk.actions[:, 0] += 0.01 * x_0[:, 0].astype(np.float32)
        return chunk


def dsrl_session(base: FakeBase) -> Session:
    contract = baseline_contract("dsrl", make_contract(), SPEC)
    session = progress_session()
    return with_baseline_programs(
        Session(session.spec, session.backend, base, [contract], session.selector, {}, {})
    )


def test_dsrl_runs_the_chunk_the_base_generates_from_the_chosen_noise() -> None:
    base = NoiseBase()
    session = dsrl_session(base)
    from parts_cli.evaluation.episodes import EvalTarget
    from parts_cli.policy.residual import ResidualActor

    actor = constant_actor(ResidualActor(session.residual_dims(session.contracts[0])), 0.5)
    run_target(EvalTarget("dsrl", session, {"dsrl": actor}), [1000])
    commands = np.array(session.backend.commands)  # type: ignore[attr-defined]
    # Each chunk: one query with the base's own noise (for z), one from x_0 = 1.5 * U.
    assert base.noises[0::2] == [None] * (len(base.noises) // 2)
    steered = base.noises[1::2]
    assert len(steered) == len(commands) // base.execute_steps > 0
    assert all(np.allclose(n, baselines.NOISE_BOUND * 0.5) for n in steered)  # type: ignore[arg-type]
    # What runs is the base's own action from that noise: x = 0.1 + 0.01 * 0.75, nothing added.
    assert np.allclose(commands[:, 0], 0.1 + 0.01 * baselines.NOISE_BOUND * 0.5)


def test_dsrl_refuses_a_base_whose_action_is_not_the_task_s() -> None:
    base = NoiseBase()
    base.action_dim = 4
    with pytest.raises(InputError, match="noise cannot be steered"):
        dsrl_session(base)


def test_rlt_hands_over_once_at_the_entry_and_never_hands_back() -> None:
    contract = baseline_contract("rlt", make_contract(compose={"recurs": False}), SPEC)
    assert contract.entry == make_contract().entry  # the handoff is the contract's own entry
    session = progress_session()
    session = with_baseline_programs(
        Session(
            session.spec, session.backend, session.base_policy, [contract], session.selector, {}, {}
        )
    )
    from parts_cli.evaluation.episodes import EvalTarget
    from parts_cli.policy.residual import ResidualActor

    actor = constant_actor(ResidualActor(session.residual_dims(contract)), 0.5)
    summary = run_target(EvalTarget("rlt", session, {"rlt": actor}), [1000])
    x = np.array(session.backend.commands)[:, 0]  # type: ignore[attr-defined]
    corrected = np.flatnonzero(~np.isclose(x, 0.1))
    handoff = int(corrected[0])
    assert handoff > 0  # the base alone until the entry held
    assert np.allclose(x[handoff:], 0.1 + 0.5 * 0.02)  # then RL on every step to the end
    assert [a[0] for a in summary.episodes[0].attempts] == ["rlt"]  # one handoff, no handback


def test_rlt_refuses_a_recurring_bottleneck() -> None:
    with pytest.raises(InputError, match="recurs"):
        baseline_contract("rlt", make_contract(), SPEC)


def test_rlt_trains_from_the_handoff_to_the_deadline(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.set_num_threads(1)
    monkeypatch.setattr(
        baselines, "BASELINE_LEARNER", {"updates_per_attempt": 4, "warmup_attempts": 1}
    )
    contract = write_contract(tmp_path, compose={"recurs": False})
    config = TrainConfig(contracts=[str(contract)], budget_s=45.0, seed=0)
    trainer = start_baseline_run(
        "rlt", contract, config, tmp_path, "r1", session_factory=baseline_factory, spec=SPEC
    )
    assert trainer.config.approach_timeout_s is None  # full-task episodes, never restaged
    trainer.run()
    records = read_online_replay(tmp_path / "r1" / "replay" / "rlt")
    assert records
    for record in records:
        steps = int(record.steps.sum())
        handoff = 20 * 30 - steps  # the attempt ends with the episode, wherever it began
        assert 0 < handoff < 20 * 30 or record.meta["progress"] == 1.0
        assert record.rewards.sum() == pytest.approx(record.meta["progress"])


def test_a_baseline_run_killed_while_being_set_up_is_no_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """baseline.json is written before config.json: a kill between the two can never leave a
    folder that resumes as a PARTS run of the synthetic contract."""
    from parts_cli.learner import train

    contract = write_contract(tmp_path)
    written: list[str] = []
    real_write = train.write_json

    def killed_at_config(path: Path, content: object) -> None:
        if path.name == "config.json":
            raise KeyboardInterrupt  # the kill, as the last file is being written
        written.append(path.name)
        real_write(path, content)

    monkeypatch.setattr(train, "write_json", killed_at_config)
    config = TrainConfig(contracts=[str(contract)], budget_s=45.0, seed=0, checkpoint_every=5)
    with pytest.raises(KeyboardInterrupt):
        start_baseline_run(
            "full-task", contract, config, tmp_path, "k1", baseline_factory, spec=SPEC
        )
    assert "baseline.json" in written
    monkeypatch.undo()
    with pytest.raises(InputError, match="stopped while setting it up"):
        resume_baseline_run(tmp_path, "k1", None, session_factory=baseline_factory)
    # a cadence stated for a baseline is kept
    trainer = start_baseline_run(
        "full-task", contract, config, tmp_path, "k2", baseline_factory, spec=SPEC
    )
    trainer.lock.release()
    assert trainer.config.checkpoint_every == 5
