"""Chunk-level TD3+BC (paper Sec. III-B, "TD3+BC learner").

With bars for target networks, target noise eps, mask M and a minibatch B of chunk
transitions (s, A-bar, U, r_0..r_{C-1}, d, s', A-bar'):

    U'  = M * clip(f_target(s', A-bar') + eps, -1, 1)        eps ~ clip(N(0, sigma), -c, c)
    y   = sum_{tau < C} gamma^tau r_tau + (1 - d) gamma^n min_j Q_target_j(s', U')
    L_Q = sum_j mean_B (Q_j(s, U) - y)^2
    L_pi = -lambda_Q mean_B Q_1(s, U_hat) + lambda_+ <||U_hat - U||^2>_B+ + lambda_- <||U_hat||^2>_B-

EXPO-FT's critic also sees the nominal chunk (`ResidualDims.critic_sees_nominal`): Q_j(s, A-bar, U)
above, with A-bar' (the chunk chosen at the next query) in the target and A-bar (not its
reference dropout) in L_pi; every other critic is handed A-bar and does not read it.

U is stored in the mask's own coordinates (C, d_k), so M is the identity there. n is the
number of control steps the chunk actually ran before the next query (n = C when the
runtime executes whole chunks, E <= C otherwise, fewer at an attempt's end); with n = C
this is the paper's gamma^C. lambda_Q multiplies Q / max(mean|Q|, 1) (detached): TD3+BC's
normalisation, so the BC weights mean the same whatever the reward scale, but never an
amplification of a critic that is still near zero (sparse 0/1 rewards, no success yet).
Reference dropout zeroes A-bar in a random subset of the batch's rows of the actor's input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from parts_cli.contract.models import Learner as LearnerConfig
from parts_cli.errors import PartsRuntimeError, Problem
from parts_cli.policy.residual import ResidualActor, TwinCritic


@dataclass
class ChunkBatch:
    """A minibatch of chunk transitions (B rows)."""

    state: torch.Tensor  # (B, S)      s = (z, p) at the query
    nominal: torch.Tensor  # (B, C, A)   A-bar, the base's nominal chunk
    residual: torch.Tensor  # (B, C, d)  U, the executed normalised residual chunk
    rewards: torch.Tensor  # (B, C)      r_tau, zero after the steps that ran
    steps: torch.Tensor  # (B,)          n, control steps the chunk ran
    done: torch.Tensor  # (B,)           d, 1.0 on an attempt's last chunk
    next_state: torch.Tensor  # (B, S)   s' at the next query
    next_nominal: torch.Tensor  # (B, C, A)
    success: torch.Tensor  # (B,)        1.0 when the chunk's attempt succeeded (B+), else B-


@dataclass
class Networks:
    """One bottleneck's actor, twin critics, their targets and optimisers."""

    actor: ResidualActor
    critic: TwinCritic
    actor_target: ResidualActor
    critic_target: TwinCritic
    actor_optim: torch.optim.Optimizer
    critic_optim: torch.optim.Optimizer
    updates: int = 0  # critic updates so far


def td_target(
    batch: ChunkBatch,
    actor_target: ResidualActor,
    critic_target: TwinCritic,
    gamma: float,
    target_noise: torch.Tensor,
) -> torch.Tensor:
    """y (B,): the chunk's discounted reward plus the bootstrapped twin-min target value."""
    with torch.no_grad():
        next_residual = (actor_target(batch.next_state, batch.next_nominal) + target_noise).clamp(
            -1, 1
        )
        q1, q2 = critic_target(batch.next_state, next_residual, batch.next_nominal)  # (B,), (B,)
        chunk_len = batch.rewards.shape[1]  # C
        discounts = gamma ** torch.arange(chunk_len, dtype=batch.rewards.dtype)  # (C,)
        chunk_return = (batch.rewards * discounts).sum(dim=1)  # (B,)
        bootstrap = (1.0 - batch.done) * gamma ** batch.steps.to(batch.rewards.dtype)
        return chunk_return + bootstrap * torch.min(q1, q2)


def critic_loss(
    critic: TwinCritic, batch: ChunkBatch, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_Q = sum_j mean (Q_j(s, U) - y)^2."""
    q1, q2 = critic(batch.state, batch.residual, batch.nominal)  # (B,), (B,)
    loss = ((q1 - target) ** 2).mean() + ((q2 - target) ** 2).mean()
    return loss, {
        "critic_loss": loss.item(),
        "q1": q1.mean().item(),
        "td_target": target.mean().item(),
    }


def actor_loss(
    actor: ResidualActor,
    critic: TwinCritic,
    batch: ChunkBatch,
    actor_nominal: torch.Tensor,
    config: LearnerConfig,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_pi = -lambda_Q Q_1(s, U_hat)/max(mean|Q_1|, 1) + lambda_+ BC on B+ + lambda_- ||U_hat||^2 on B-.

    `actor_nominal` (B, C, A) is the batch's A-bar after reference dropout.
    """
    predicted = actor(batch.state, actor_nominal)  # (B, C, d) U_hat
    q = critic.q1(batch.state, predicted, batch.nominal)  # (B,) on the undropped A-bar
    # TD3+BC's normalisation, floored at 1: local rewards are 0/1, so |Q| <= 1 is common, and
    # dividing a near-zero critic (no success yet) by its own size would amplify its noise.
    q_scale = q.abs().mean().detach().clamp_min(1.0)
    value_term = -config.lambda_q * q.mean() / q_scale
    positive = batch.success > 0.5  # (B,) rows of B+
    negative = ~positive
    if config.bc_q_filter:  # only the successes the critic prefers to the actor's own chunk
        with torch.no_grad():
            executed = critic.q1(batch.state, batch.residual, batch.nominal)  # (B,)
        positive = positive & (executed > q.detach())
    bc_term = _masked_mean(((predicted - batch.residual) ** 2).sum(dim=(1, 2)), positive)
    anchor_term = _masked_mean((predicted**2).sum(dim=(1, 2)), negative)
    loss = value_term + config.lambda_plus * bc_term + config.lambda_minus * anchor_term
    info = {
        "actor_loss": loss.item(),
        "actor_q": q.mean().item(),
        "bc_plus": bc_term.item(),
        "anchor_minus": anchor_term.item(),
    }
    return loss, info


def _masked_mean(values: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Mean of `values` (B,) over the selected rows; zero when none is selected."""
    count = rows.sum()
    if count == 0:
        return values.sum() * 0.0
    return (values * rows).sum() / count


def reference_dropout(
    nominal: torch.Tensor, rate: float, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero A-bar in a random subset of rows: (B, C, A) -> same shape, plus the (B,) dropped mask."""
    dropped = torch.rand(nominal.shape[0], generator=generator) < rate  # (B,)
    return nominal * (~dropped).to(nominal.dtype)[:, None, None], dropped


def polyak(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """theta_target <- (1 - tau) theta_target + tau theta."""
    with torch.no_grad():
        for target_param, param in zip(target.parameters(), source.parameters(), strict=True):
            target_param.mul_(1.0 - tau).add_(param, alpha=tau)


def td3bc_update(
    nets: Networks,
    batch: ChunkBatch,
    config: LearnerConfig,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """One critic step; every `policy_delay` critic steps, one actor step and Polyak targets."""
    # Target policy smoothing: eps ~ clip(N(0, sigma), -c, c), shape (B, C, d).
    noise = torch.randn(batch.residual.shape, generator=generator) * config.target_noise
    noise = noise.clamp(-config.target_noise_clip, config.target_noise_clip)
    target = td_target(batch, nets.actor_target, nets.critic_target, config.gamma, noise)  # (B,)

    loss_q, info = critic_loss(nets.critic, batch, target)
    nets.critic_optim.zero_grad(set_to_none=True)
    loss_q.backward()
    nets.critic_optim.step()
    nets.updates += 1

    if nets.updates % config.policy_delay == 0:
        # Reference dropout: the actor must also work without copying A-bar.
        actor_nominal, _ = reference_dropout(batch.nominal, config.reference_dropout, generator)
        loss_pi, actor_info = actor_loss(nets.actor, nets.critic, batch, actor_nominal, config)
        nets.actor_optim.zero_grad(set_to_none=True)
        loss_pi.backward()
        nets.actor_optim.step()
        polyak(nets.critic_target, nets.critic, config.tau)
        polyak(nets.actor_target, nets.actor, config.tau)
        info.update(actor_info)
    return info


def check_finite(info: dict[str, float], nets: Networks, contract: str) -> None:
    """A NaN or infinite loss or value means the networks have diverged: a runtime error naming
    the bottleneck, the figure and the update, before a checkpoint or a log line holds it."""
    for key, value in info.items():
        if not math.isfinite(value):
            raise PartsRuntimeError(
                f"{contract}: TD3+BC diverged at update {nets.updates}: {key} is {value}",
                [
                    Problem(
                        what="the networks are no longer finite; no checkpoint was written from "
                        "them, and every attempt is kept in the replay",
                        where=contract,
                        hint="lower the contract's learner.learning_rate (or raise "
                        "lambda_plus) and train a new run",
                    )
                ],
            )
