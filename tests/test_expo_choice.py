"""EXPO-FT's choice among K edited samples of the base by Q(s, A-bar, U) (`EditChoice`), in
training and in `parts eval`; every other method's networks and runtime as they were."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from eval_fakes import (
    ProgressBackend,
    constant_actor,
    progress_session,
    trained_run,
    write_contract,
)
from rollout_fakes import SPEC, FakeBase, make_contract

from parts_cli import baselines
from parts_cli.backends.protocol import Observation
from parts_cli.baselines import (
    EpisodeStartSelector,
    NoReset,
    TerminalProgressVerifier,
    baseline_contract,
    resume_baseline_run,
    start_baseline_run,
    with_baseline_programs,
)
from parts_cli.checkpoints import current_checkpoint, load_critic, read_config
from parts_cli.errors import InputError
from parts_cli.evaluation.episodes import EvalTarget
from parts_cli.evaluation.episodes import run_target as run_episodes
from parts_cli.evaluation.journal import fingerprint as policy_fingerprint
from parts_cli.evaluation.targets import run_target
from parts_cli.learner.backbone import read_backbone_file
from parts_cli.learner.online import TrainConfig
from parts_cli.policy.base import BasePolicyConfig, FlowBasePolicy
from parts_cli.policy.base_model import FlowPolicyConfig, FlowPolicyNet
from parts_cli.policy.edit_choice import EditChoice
from parts_cli.policy.protocol import BaseChunk
from parts_cli.policy.residual import ResidualActor, ResidualDims, TwinCritic
from parts_cli.replay import ReplayStore
from parts_cli.rollout.session import Session

K = 8


class NoiseBase(FakeBase):
    """The fake base, its x offset the mean of the first column of its initial noise."""

    def __init__(self) -> None:
        super().__init__()
        self.noises: list[np.ndarray] = []

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        assert noise is not None  # the choice always hands the base its x_0
        self.noises.append(noise.copy())
        chunk = super().infer(obs)
        chunk.actions[:, 0] += 0.01 * float(noise[:, 0].mean())
        return chunk


class PreferredX(TwinCritic):
    """A critic rigged to value the sample whose nominal x (row 0) is highest, the edit aside."""

    def forward(
        self, state: torch.Tensor, residual: torch.Tensor, nominal: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        assert nominal is not None
        value = nominal[:, 0, 0]  # (K,)
        return value, value + 1.0  # the twin-min is Q_1


def test_the_choice_runs_the_sample_the_critic_values_most_edited_by_the_actor() -> None:
    base = NoiseBase()
    contract = baseline_contract("expo-ft", make_contract(), SPEC)
    backend = ProgressBackend()
    dims = dataclasses.replace(progress_session().residual_dims(contract), critic_sees_nominal=True)
    actor = constant_actor(ResidualActor(dims), 0.5)  # +0.5 x 2 cm on every coordinate
    choice = EditChoice(base, actor, PreferredX(dims), K, seed=0)
    session = Session(
        SPEC, backend, choice, [contract], EpisodeStartSelector(contract.name),  # type: ignore[arg-type]
        {contract.name: TerminalProgressVerifier(backend, 20.0, 30.0)},  # type: ignore[arg-type]
        {contract.name: NoReset()},
    )  # fmt: skip
    run_episodes(EvalTarget("expo_ft", session, {"expo_ft": actor}), [1000], max_episode_s=1.0)
    queries = len(base.noises) // K
    assert queries >= 2 and len(base.noises) == K * queries  # K samples at every query
    for query in range(queries):
        noises = np.stack(base.noises[query * K : (query + 1) * K])  # (K, C, A)
        assert len({noise.tobytes() for noise in noises}) == K  # distinct draws
    # what ran: the sample of the highest x (the critic's pick), edited by the actor's +1 cm
    commands = np.array(session.backend.commands)  # type: ignore[attr-defined]
    for query in range(queries):
        noises = np.stack(base.noises[query * K : (query + 1) * K])
        best = 0.1 + 0.01 * noises[:, :, 0].mean(axis=1).max()
        rows = commands[query * base.execute_steps : (query + 1) * base.execute_steps, 0]
        assert np.allclose(rows, best + 0.5 * 0.02, atol=1e-6)
    assert choice.values is not None and choice.values.shape == (K,)


def test_the_same_episode_seed_draws_the_same_samples_and_a_plain_critic_is_refused() -> None:
    contract = baseline_contract("expo-ft", make_contract(), SPEC)
    dims = dataclasses.replace(progress_session().residual_dims(contract), critic_sees_nominal=True)
    first, second = NoiseBase(), NoiseBase()
    obs = ProgressBackend().observe()
    for base in (first, second):
        choice = EditChoice(base, ResidualActor(dims), PreferredX(dims), K, seed=3)
        choice.reseed(1000)
        choice.infer(obs)
    assert all(np.array_equal(a, b) for a, b in zip(first.noises, second.noises, strict=True))
    plain = dataclasses.replace(dims, critic_sees_nominal=False)
    with pytest.raises(ValueError, match="Q\\(s, A-bar, U\\)"):
        EditChoice(first, ResidualActor(plain), TwinCritic(plain), K)


class InputBackend(ProgressBackend):
    """The fake task with a policy input (its proprioception) for a flow base policy."""

    def observe(self) -> Observation:
        obs = super().observe()
        return dataclasses.replace(obs, policy_input=obs.proprio.copy())


def flow_policy() -> FlowBasePolicy:
    """A small real flow-matching base policy for the fake task (weights seeded: every session
    of a run opens the same one)."""
    torch.manual_seed(0)
    network = FlowPolicyConfig(
        observation_dim=6, action_dim=5, chunk_size=4, feature_dim=8, encoder_hidden=16,
        head_hidden=32, time_embedding=8, flow_steps=2,
    )  # fmt: skip
    config = BasePolicyConfig(
        task=SPEC.name, action_names=SPEC.action_names(), action_low=[-1.0] * 5,
        action_high=[1.0] * 5, control_hz=30.0, execute_steps=2, policy_input_dim=6,
        proprio_dim=6, input_indices=list(range(6)), use_proprio=False, relative_axes=[],
        observation_mean=[0.0] * 6, observation_std=[1.0] * 6, action_scale=[0.0] * 5,
        action_mean=[0.0, 0.0, 0.05, 0.0, 0.7], action_std=[0.01] * 5, network=network,
    )  # fmt: skip
    return FlowBasePolicy(config, FlowPolicyNet(network))


def flow_factory(paths: Any, *args: Any, **kwargs: Any) -> Session:
    session = progress_session(paths)
    session = dataclasses.replace(session, backend=InputBackend(), base_policy=flow_policy())
    return with_baseline_programs(session)


def fast_expo(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(
        baselines, "BASELINE_LEARNER", {"updates_per_attempt": 4, "warmup_attempts": 1}
    )
    monkeypatch.setattr(
        baselines, "BACKBONE", baselines.BackboneSettings(updates_per_attempt=2, batch_size=8)
    )


def test_expo_ft_trains_with_the_choice_and_its_eval_deploys_the_critic(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.set_num_threads(1)
    fast_expo(monkeypatch)
    contract = write_contract(tmp_path)
    config = TrainConfig(contracts=[str(contract)], budget_s=40.0, seed=0)
    trainer = start_baseline_run(
        "expo-ft", contract, config, tmp_path, "e1", session_factory=flow_factory, spec=SPEC
    )
    log = trainer.session.base_policy
    assert isinstance(log.source, EditChoice)  # type: ignore[attr-defined]
    nets, dims = trainer.networks["expo_ft"], trainer.dims["expo_ft"]
    assert dims.critic_sees_nominal
    sizes = dims.state_dim + dims.chunk_size * (dims.residual_dim + dims.action_dim)
    assert nets.critic.q1.net[0][0].in_features == sizes  # Q(s, A-bar, U)
    trainer.run()
    run = tmp_path / "e1"
    assert json.loads((run / "baseline.json").read_text())["candidates"] == K
    records = ReplayStore(run / "replay" / "expo_ft").load()
    assert len(records) >= 2 and nets.updates > 0
    for record in records:  # the replay holds the chosen chunks, which the base is tuned toward
        arrays = read_backbone_file(
            run / "backbone" / "expo_ft" / f"attempt_{record.attempt_id:06d}.npz"
        )
        assert np.array_equal(arrays["nominal"], record.nominal)
    checkpoint = current_checkpoint(run)
    assert checkpoint is not None
    assert read_config(checkpoint / "expo_ft")["dims"]["critic_sees_nominal"] is True

    target = run_target(run, flow_factory)
    choice = target.session.base_policy
    assert isinstance(choice, EditChoice) and choice.candidates == K
    saved = load_critic(run, "expo_ft", checkpoint).state_dict()
    assert all(torch.equal(choice.critic.state_dict()[k], v) for k, v in saved.items())
    calls: list[int] = []
    choice.critic.register_forward_hook(lambda module, args, out: calls.append(len(args[0])))
    summary = run_episodes(target, [1000], max_episode_s=1.0)
    assert len(summary.episodes) == 1 and calls and set(calls) == {K}  # the critic ranked K
    fingerprint = policy_fingerprint(target, 1.0)
    with torch.no_grad():
        choice.critic.q1.net[-1].bias.add_(1.0)
    assert policy_fingerprint(target, 1.0) != fingerprint  # its critic is part of the policy

    resumed = resume_baseline_run(tmp_path, "e1", 60.0, session_factory=flow_factory)
    assert isinstance(resumed.session.base_policy.source, EditChoice)  # type: ignore[attr-defined]
    resumed.run()
    assert len(ReplayStore(run / "replay" / "expo_ft").load()) > len(records)


def test_an_expo_ft_run_from_before_the_choice_is_not_resumed_but_still_evaluated(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run without `candidates` (and a critic of U alone): resume is refused in one line
    (exit 2), `parts eval` deploys it as it was trained, its base's own samples."""
    torch.set_num_threads(1)
    fast_expo(monkeypatch)
    monkeypatch.setattr(baselines, "EXPO_CANDIDATES", K)
    contract = write_contract(tmp_path)
    config = TrainConfig(contracts=[str(contract)], budget_s=20.0, seed=0)
    start_baseline_run(
        "expo-ft", contract, config, tmp_path, "old", session_factory=flow_factory, spec=SPEC
    ).run()
    run = tmp_path / "old"
    record = json.loads((run / "baseline.json").read_text())
    del record["candidates"]
    (run / "baseline.json").write_text(json.dumps(record))
    with pytest.raises(InputError, match="before EXPO's choice") as error:
        resume_baseline_run(tmp_path, "old", 40.0, session_factory=flow_factory)
    assert error.value.exit_code == 2 and not error.value.problems
    assert "\n" not in error.value.message
    target = run_target(run, flow_factory)
    assert isinstance(target.session.base_policy, FlowBasePolicy) and not target.notes


def test_every_other_method_keeps_its_critic_of_the_residual_alone(tmp_path: Path) -> None:
    """PARTS (and the other baselines) keep Q(s, U): the same input size, a checkpoint's dims
    without the new field, and the runtime's base the session's own (no choice)."""
    run = trained_run(tmp_path, budget_s=6.0)
    checkpoint = current_checkpoint(run)
    assert checkpoint is not None
    saved = read_config(checkpoint / "toy_grasp")["dims"]
    assert set(saved) == {
        "feature_dim",
        "proprio_dim",
        "chunk_size",
        "action_dim",
        "residual_dim",
        "hidden",
    }
    dims = ResidualDims.from_json(saved)
    assert not dims.critic_sees_nominal
    critic = load_critic_plain(run, checkpoint)
    assert critic.q1.net[0][0].in_features == dims.state_dim + dims.chunk_size * dims.residual_dim
    for kind in ("full-task", "full-task-masked", "dsrl"):
        session = with_baseline_programs(
            dataclasses.replace(
                progress_session(), contracts=[baseline_contract(kind, make_contract(), SPEC)]
            )
        )
        assert not session.residual_dims(session.contracts[0]).critic_sees_nominal
        assert isinstance(session.base_policy, FakeBase)
    state, residual = torch.zeros(3, dims.state_dim), torch.zeros(3, 4, dims.residual_dim)
    nominal = torch.ones(3, 4, dims.action_dim)
    assert torch.equal(critic.q1(state, residual), critic.q1(state, residual, nominal))  # unread
    with pytest.raises(InputError, match="damaged checkpoint") as error:
        load_critic(run, "toy_grasp", checkpoint)  # what EXPO's choice asks of a checkpoint
    assert "critic_sees_nominal" in error.value.problems[0].what


def load_critic_plain(run: Path, checkpoint: Path) -> TwinCritic:
    from parts_cli.checkpoints import load_networks
    from parts_cli.contract.models import Learner

    return load_networks(run, "toy_grasp", Learner(), checkpoint)[0].critic


def test_dims_record_the_nominal_critic_only_where_it_is_set() -> None:
    dims = ResidualDims(feature_dim=2, proprio_dim=1, chunk_size=4, action_dim=5, residual_dim=5)
    assert "critic_sees_nominal" not in dims.to_json()
    nominal = dataclasses.replace(dims, critic_sees_nominal=True)
    assert ResidualDims.from_json(nominal.to_json()) == nominal
    with pytest.raises(ValueError, match="not true or false"):
        ResidualDims.from_json({**dims.to_json(), "critic_sees_nominal": 1})
