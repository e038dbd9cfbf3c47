"""Building one bottleneck's networks (actor, twin critics, targets, optimisers)."""

from __future__ import annotations

import copy

import torch

from parts_cli.contract.models import Learner as LearnerConfig
from parts_cli.learner.td3bc import Networks
from parts_cli.policy.residual import ResidualActor, ResidualDims, TwinCritic


def make_networks(dims: ResidualDims, config: LearnerConfig, seed: int = 0) -> Networks:
    """Fresh networks: a zero-output actor, twin critics, target copies and Adam optimisers."""
    torch.manual_seed(seed)
    actor = ResidualActor(dims)
    critic = TwinCritic(dims)
    actor_target = copy.deepcopy(actor).requires_grad_(False)
    critic_target = copy.deepcopy(critic).requires_grad_(False)
    return Networks(
        actor=actor,
        critic=critic,
        actor_target=actor_target,
        critic_target=critic_target,
        actor_optim=torch.optim.Adam(actor.parameters(), lr=config.learning_rate),
        critic_optim=torch.optim.Adam(critic.parameters(), lr=config.learning_rate),
    )
