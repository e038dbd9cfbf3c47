"""Chunk-level TD3+BC: the target, both losses and reference dropout against hand computations."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from parts_cli.contract.models import Learner
from parts_cli.learner.networks import make_networks
from parts_cli.learner.td3bc import (
    ChunkBatch,
    actor_loss,
    critic_loss,
    polyak,
    reference_dropout,
    td3bc_update,
    td_target,
)
from parts_cli.policy.residual import ResidualActor, ResidualDims

torch.set_num_threads(1)  # tiny networks: one thread is several times faster on a shared CPU


class ConstantActor(nn.Module):
    """Outputs a fixed (B, C, d) tensor whatever the input (a parameter, so it has gradients)."""

    def __init__(self, value: torch.Tensor) -> None:
        super().__init__()
        self.value = nn.Parameter(value.clone())

    def forward(self, state: torch.Tensor, nominal: torch.Tensor) -> torch.Tensor:
        return (
            self.value.expand(state.shape[0], *self.value.shape[1:])
            if self.value.shape[0] == 1
            else self.value
        )


class SumCritic(nn.Module):
    """Q(s, U) = sum(U) + offset; Q(s, A-bar, U) = that + sum(A-bar) where it sees A-bar."""

    def __init__(self, offset: float, sees_nominal: bool = False) -> None:
        super().__init__()
        self.offset, self.sees_nominal = offset, sees_nominal

    def forward(
        self, state: torch.Tensor, residual: torch.Tensor, nominal: torch.Tensor | None = None
    ) -> torch.Tensor:
        value = residual.sum(dim=(1, 2)) + self.offset
        if self.sees_nominal:
            assert nominal is not None
            value = value + nominal.sum(dim=(1, 2))
        return value


class Twin(nn.Module):
    def __init__(self, sees_nominal: bool = False) -> None:
        super().__init__()
        self.q1, self.q2 = SumCritic(1.0, sees_nominal), SumCritic(0.5, sees_nominal)

    def forward(
        self, state: torch.Tensor, residual: torch.Tensor, nominal: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.q1(state, residual, nominal), self.q2(state, residual, nominal)


def tiny_batch() -> ChunkBatch:
    """B = 2, S = 2, C = 2, A = 1, d = 1."""
    return ChunkBatch(
        state=torch.zeros(2, 2),
        nominal=torch.ones(2, 2, 1),
        residual=torch.tensor([[[0.1], [0.2]], [[-0.5], [0.0]]]),
        rewards=torch.tensor([[0.0, 1.0], [0.0, 0.0]]),
        steps=torch.tensor([2, 1]),
        done=torch.tensor([1.0, 0.0]),
        next_state=torch.zeros(2, 2),
        next_nominal=torch.ones(2, 2, 1),
        success=torch.tensor([1.0, 0.0]),
    )


def test_td_target_matches_hand_computation() -> None:
    # U' = clip(0.8 + eps, -1, 1): row 0 eps = +0.5 -> 1.0, 1.0; row 1 eps = -0.3 -> 0.5, 0.5
    actor = ConstantActor(torch.full((1, 2, 1), 0.8))
    noise = torch.tensor([[[0.5], [0.5]], [[-0.3], [-0.3]]])
    target = td_target(tiny_batch(), actor, Twin(), gamma=0.9, target_noise=noise)  # type: ignore[arg-type]
    # row 0: r_0 + 0.9 r_1 = 0.9; terminal, no bootstrap.
    # row 1: no reward; min(sum U' + 1, sum U' + 0.5) = 1.5, discounted by 0.9^(n=1).
    assert target.tolist() == pytest.approx([0.9, 0.9 * 1.5])


def test_a_critic_of_the_nominal_chunk_sees_a_bar_prime_in_the_target_and_a_bar_elsewhere() -> None:
    """EXPO-FT's Q(s, A-bar, U): the next query's chosen chunk in y, the recorded one in L_Q, and
    the undropped one in L_pi (reference dropout is the actor's input only)."""
    batch = tiny_batch()
    batch.nominal = torch.full((2, 2, 1), 0.25)  # sum 0.5
    batch.next_nominal = torch.full((2, 2, 1), 1.0)  # sum 2.0
    actor = ConstantActor(torch.full((1, 2, 1), 0.8))
    noise = torch.tensor([[[0.5], [0.5]], [[-0.3], [-0.3]]])
    target = td_target(batch, actor, Twin(True), gamma=0.9, target_noise=noise)  # type: ignore[arg-type]
    assert target.tolist() == pytest.approx([0.9, 0.9 * (1.5 + 2.0)])  # row 1 bootstraps
    _, info = critic_loss(Twin(True), batch, target)  # type: ignore[arg-type]
    assert info["q1"] == pytest.approx((1.3 + 0.5) / 2 + 0.5)  # Q1 = sum U + 1 + sum A-bar
    config = Learner(lambda_q=1.0, lambda_plus=0.0, lambda_minus=0.0)
    dropped = torch.zeros_like(batch.nominal)
    _, info = actor_loss(actor, Twin(True), batch, dropped, config)  # type: ignore[arg-type]
    assert info["actor_q"] == pytest.approx(1.6 + 1.0 + 0.5)


def test_critic_loss_matches_hand_computation() -> None:
    target = torch.tensor([0.9, 1.35])
    loss, info = critic_loss(Twin(), tiny_batch(), target)  # type: ignore[arg-type]
    # Q1 = sum U + 1 = [1.3, 0.5]; Q2 = sum U + 0.5 = [0.8, 0.0]
    q1_term = ((1.3 - 0.9) ** 2 + (0.5 - 1.35) ** 2) / 2
    q2_term = ((0.8 - 0.9) ** 2 + (0.0 - 1.35) ** 2) / 2
    assert loss.item() == pytest.approx(q1_term + q2_term)
    assert info["critic_loss"] == pytest.approx(q1_term + q2_term)


def test_actor_loss_matches_hand_computation() -> None:
    predicted = torch.tensor([[[0.2], [0.4]], [[-0.1], [0.3]]])
    actor = ConstantActor(predicted)
    config = Learner(lambda_q=1.0, lambda_plus=2.5, lambda_minus=0.1)
    batch = tiny_batch()
    loss, info = actor_loss(actor, Twin(), batch, batch.nominal, config)  # type: ignore[arg-type]
    # Q1(U_hat) = [1.6, 1.2]: mean 1.4 over mean|Q| 1.4 -> value term -1.
    # B+ = row 0: ||U_hat - U||^2 = 0.1^2 + 0.2^2 = 0.05.  B- = row 1: ||U_hat||^2 = 0.01 + 0.09.
    assert info["bc_plus"] == pytest.approx(0.05)
    assert info["anchor_minus"] == pytest.approx(0.10)
    assert loss.item() == pytest.approx(-1.0 + 2.5 * 0.05 + 0.1 * 0.10)
    loss.backward()
    # d/dU_hat of -Q/|Q|.detach()/B is -1/(1.4*2) everywhere; BC and anchor add 2*lambda*(...).
    expected = torch.tensor(
        [[[2.5 * 2 * 0.1], [2.5 * 2 * 0.2]], [[0.1 * 2 * -0.1], [0.1 * 2 * 0.3]]]
    )
    expected -= 1.0 / (1.4 * 2)
    assert actor.value.grad is not None
    assert torch.allclose(actor.value.grad, expected, atol=1e-6)


def test_the_q_filter_clones_only_the_successes_the_critic_prefers() -> None:
    """`bc_q_filter`: a successful residual is cloned only where Q_1(s, U) > Q_1(s, U_hat)."""
    predicted = torch.tensor([[[0.2], [0.4]], [[-0.1], [0.3]]])  # Q_1(U_hat) = 1.6, 1.2
    batch = tiny_batch()
    batch.residual = torch.tensor([[[0.1], [0.2]], [[0.5], [0.5]]])  # Q_1(U) = 1.3, 2.0
    batch.success = torch.tensor([1.0, 1.0])
    plain = Learner(lambda_q=1.0, lambda_plus=2.5, lambda_minus=0.1)
    _, info = actor_loss(ConstantActor(predicted), Twin(), batch, batch.nominal, plain)  # type: ignore[arg-type]
    assert info["bc_plus"] == pytest.approx((0.05 + 0.40) / 2)  # both successes
    filtered = Learner(lambda_q=1.0, lambda_plus=2.5, lambda_minus=0.1, bc_q_filter=True)
    _, info = actor_loss(ConstantActor(predicted), Twin(), batch, batch.nominal, filtered)  # type: ignore[arg-type]
    # row 1 only: on row 0 the actor's own chunk is the better one
    assert info["bc_plus"] == pytest.approx(0.6**2 + 0.2**2)
    assert info["anchor_minus"] == 0.0  # a filtered success is not a failure


def test_reference_dropout_zeroes_exactly_the_chosen_rows() -> None:
    nominal = torch.rand(500, 4, 3) + 0.5
    dropped_nominal, dropped = reference_dropout(nominal, 0.3, torch.Generator().manual_seed(0))
    assert torch.all(dropped_nominal[dropped] == 0)
    assert torch.equal(dropped_nominal[~dropped], nominal[~dropped])
    assert 0.22 < dropped.float().mean().item() < 0.38
    assert not reference_dropout(nominal, 0.0)[1].any()
    assert reference_dropout(nominal, 1.0)[1].all()


def test_untrained_actor_outputs_exactly_zero() -> None:
    dims = ResidualDims(
        feature_dim=8, proprio_dim=6, chunk_size=4, action_dim=5, residual_dim=2, hidden=16
    )
    actor = ResidualActor(dims)
    out = actor(torch.randn(7, 14) * 100, torch.randn(7, 4, 5))
    assert out.shape == (7, 4, 2)
    assert torch.count_nonzero(out) == 0


def test_polyak_moves_targets_by_tau() -> None:
    source, target = nn.Linear(2, 2), nn.Linear(2, 2)
    before = copy.deepcopy(target)
    polyak(target, source, 0.25)
    for t, b, s in zip(target.parameters(), before.parameters(), source.parameters(), strict=True):
        assert torch.allclose(t, 0.75 * b + 0.25 * s)


def test_update_delays_the_actor_and_learns_a_reward() -> None:
    dims = ResidualDims(
        feature_dim=2, proprio_dim=1, chunk_size=2, action_dim=1, residual_dim=1, hidden=32
    )
    config = Learner(policy_delay=2, batch_size=32, learning_rate=3e-3)
    nets = make_networks(dims, config, seed=0)
    generator = torch.Generator().manual_seed(0)
    state = torch.randn(32, 3)
    # Reward 1 when the executed residual is positive: the actor must learn to go positive.
    residual = torch.rand(32, 2, 1) * 2 - 1
    rewards = torch.zeros(32, 2)
    rewards[:, 1] = (residual.mean(dim=(1, 2)) > 0).float()
    batch = ChunkBatch(
        state=state,
        nominal=torch.zeros(32, 2, 1),
        residual=residual,
        rewards=rewards,
        steps=torch.full((32,), 2),
        done=torch.ones(32),
        next_state=state,
        next_nominal=torch.zeros(32, 2, 1),
        success=rewards[:, 1],
    )
    first = td3bc_update(nets, batch, config, generator)
    assert "actor_loss" not in first and nets.updates == 1  # delayed
    second = td3bc_update(nets, batch, config, generator)
    assert "actor_loss" in second
    for _ in range(300):
        td3bc_update(nets, batch, config, generator)
    assert nets.actor(state, batch.nominal).mean().item() > 0.3


def test_value_term_is_not_amplified_when_the_critic_is_near_zero() -> None:
    class SmallTwin(Twin):
        def __init__(self) -> None:
            super().__init__()
            self.q1 = SumCritic(0.05)

    actor = ConstantActor(torch.zeros(2, 2, 1))
    config = Learner(lambda_q=1.0, lambda_plus=0.0, lambda_minus=0.0)
    batch = tiny_batch()
    loss, info = actor_loss(actor, SmallTwin(), batch, batch.nominal, config)  # type: ignore[arg-type]
    # Q1 = 0.05 everywhere: divided by max(mean|Q|, 1) = 1, not by 0.05.
    assert loss.item() == pytest.approx(-0.05)


def test_a_diverged_update_is_a_runtime_error_naming_the_bottleneck_and_the_loss() -> None:
    """A non-finite reward (a stand-in for any divergence) makes the losses NaN: the check stops
    the run with a message, instead of a checkpoint or a log line of NaN networks."""
    from parts_cli.errors import PartsRuntimeError
    from parts_cli.learner.td3bc import check_finite

    dims = ResidualDims(
        feature_dim=2, proprio_dim=1, chunk_size=2, action_dim=1, residual_dim=1, hidden=8
    )
    config = Learner(policy_delay=1)
    nets = make_networks(dims, config, seed=0)
    batch = tiny_batch()
    batch.state, batch.next_state = torch.zeros(2, 3), torch.zeros(2, 3)
    check_finite(td3bc_update(nets, batch, config), nets, "lego_grasp")  # finite: passes
    batch.rewards = torch.tensor([[0.0, float("nan")], [0.0, 0.0]])
    info = td3bc_update(nets, batch, config)
    with pytest.raises(PartsRuntimeError, match="lego_grasp: TD3[+]BC diverged at update 2: "):
        check_finite(info, nets, "lego_grasp")
