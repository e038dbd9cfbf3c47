"""EXPO's on-the-fly choice (Dong et al.): K samples of the base, each edited, the best by Q runs.

    each base query   x_0^k ~ N(0, noise_scale^2 I)  (C, A), k = 1..K, distinct draws
                      A-bar^k = base(o, x_0^k)        (C, A) nominal chunks, z shared
                      U^k     = f(s, A-bar^k)         (C, d) the edit policy's edit of each
                      k*      = argmax_k min_j Q_j(s, A-bar^k, U^k)
                      -> A-bar^{k*} is the query's chunk: the runtime edits it (in training,
                         plus its exploration noise) and the replay records it

A `BasePolicy` that wraps the base, so the runtime is the one every method runs: it sees one
nominal chunk per query, as ever. The critic must be Q(s, A-bar, U) (its dims'
`critic_sees_nominal`): a critic of the residual alone cannot rank the samples.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from parts_cli.backends.protocol import Observation
from parts_cli.policy.protocol import BaseChunk, BasePolicy
from parts_cli.policy.residual import ResidualActor, TwinCritic


class EditChoice:
    """`policy`'s chunk for a query: the best of `candidates` samples by the critic's value of
    the actor's edit of each."""

    def __init__(
        self,
        policy: BasePolicy,
        actor: ResidualActor,
        critic: TwinCritic,
        candidates: int,
        seed: int = 0,
    ) -> None:
        if candidates < 1:
            raise ValueError(f"EXPO's choice needs at least one candidate, not {candidates}")
        if not critic.q1.sees_nominal:
            raise ValueError("EXPO's choice needs a critic Q(s, A-bar, U) of the nominal chunk")
        self.policy, self.actor, self.critic, self.candidates = policy, actor, critic, candidates
        self.chunk_size, self.execute_steps = policy.chunk_size, policy.execute_steps
        self.feature_dim, self.action_dim = policy.feature_dim, policy.action_dim
        self.noise_scale = float(getattr(policy, "noise_scale", 1.0))  # the base's own draw
        self.rng = np.random.default_rng([seed, candidates])
        self.values: np.ndarray | None = None  # (K,) the last query's values, for inspection

    def __getattr__(self, name: str) -> Any:  # config, net, network_input, ... of the base
        return getattr(self.__dict__["policy"], name)

    def reset(self) -> None:
        self.policy.reset()

    def reseed(self, seed: int) -> None:
        """The same episode seed draws the same K noises (paired comparisons, reproducible runs)."""
        self.rng = np.random.default_rng([seed, self.candidates])
        reseed = getattr(self.policy, "reseed", None)
        if reseed is not None:
            reseed(seed)

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        """The chosen chunk; a given `noise` (C, A) is the base's own answer to it, unchosen."""
        if noise is not None:
            return self.policy.infer(obs, noise=noise)
        shape = (self.candidates, self.chunk_size, self.action_dim)
        noises = (self.noise_scale * self.rng.standard_normal(shape)).astype(np.float32)
        samples = [self.policy.infer(obs, noise=x_0) for x_0 in noises]  # K chunks
        self.values = self.value(samples, np.asarray(obs.proprio, dtype=np.float32))
        return samples[int(np.argmax(self.values))]

    def value(self, samples: list[BaseChunk], proprio: np.ndarray) -> np.ndarray:
        """min_j Q_j(s, A-bar^k, f(s, A-bar^k)) (K,) of each sample, s = (z of it, p)."""
        state = np.stack([np.concatenate([chunk.features, proprio]) for chunk in samples])
        nominal = np.stack([chunk.actions for chunk in samples])
        with torch.no_grad():
            state_t = torch.as_tensor(state, dtype=torch.float32)  # (K, S)
            nominal_t = torch.as_tensor(nominal, dtype=torch.float32)  # (K, C, A)
            edit = self.actor(state_t, nominal_t)  # (K, C, d)
            q1, q2 = self.critic(state_t, edit, nominal_t)  # (K,), (K,)
            return torch.min(q1, q2).numpy()
