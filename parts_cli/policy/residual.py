"""The residual actor f_theta(z, p, A-bar) -> U in [-1, 1]^(C x d_k) and twin critics Q_j(s, U).

The RL state is s = (z, p): the base policy's features z and proprioception p. The actor
also sees the nominal chunk A-bar (C, A), flattened; the critics see it only where the dims
say so (`critic_sees_nominal`, EXPO-FT's Q(s, A-bar, U), which ranks the base's samples). Its last layer starts at zero and its
output goes through tanh, so an untrained actor outputs exactly zero (tanh(0) = 0): the
base policy is what runs until the learner has moved it. A LayerNorm after the first layer
makes the networks indifferent to the scale of z, which differs between base policies.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

import torch
from torch import nn


@dataclass(frozen=True)
class ResidualDims:
    """Sizes of one bottleneck's networks (recorded with every checkpoint)."""

    feature_dim: int  # Z: base-policy features z
    proprio_dim: int  # P: proprioception p
    chunk_size: int  # C
    action_dim: int  # A: the robot's action coordinates (nominal chunk rows)
    residual_dim: int  # d_k: masked coordinates
    hidden: int = 256
    critic_sees_nominal: bool = False  # Q(s, A-bar, U) (EXPO-FT) rather than Q(s, U)

    @property
    def state_dim(self) -> int:
        return self.feature_dim + self.proprio_dim

    def to_json(self) -> dict[str, int | bool]:
        """The sizes; `critic_sees_nominal` only where set, so that the checkpoints of every
        other run read exactly as before it existed."""
        sizes: dict[str, int | bool] = asdict(self)
        if not self.critic_sees_nominal:
            del sizes["critic_sees_nominal"]
        return sizes

    @classmethod
    def from_json(cls, raw: object) -> ResidualDims:
        """The sizes `to_json` wrote; ValueError naming the first field that is missing,
        unknown, or not a positive integer (a damaged checkpoint must not reach nn.Linear)."""
        if not isinstance(raw, dict):
            raise ValueError(f"'dims' must be a map of sizes, not {type(raw).__name__}")
        names = [item.name for item in fields(cls)]
        unknown = sorted(str(key) for key in raw if key not in names)
        if unknown:
            raise ValueError(f"dims: unknown field {unknown[0]!r}")
        for name in names:
            if name == "critic_sees_nominal":
                if not isinstance(raw.get(name, False), bool):
                    raise ValueError(f"dims.{name} is {raw[name]!r}, not true or false")
                continue
            if name not in raw and name != "hidden":
                raise ValueError(f"dims.{name} is missing")
            value = raw.get(name, 1)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"dims.{name} is {value!r}, not a positive integer")
        return cls(**raw)


def _trunk(in_dim: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.LayerNorm(hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
    )


class ResidualActor(nn.Module):
    """f_theta(z, p, A-bar): a normalised residual chunk for the masked coordinates."""

    def __init__(self, dims: ResidualDims) -> None:
        super().__init__()
        self.dims = dims
        in_dim = dims.state_dim + dims.chunk_size * dims.action_dim
        self.trunk = _trunk(in_dim, dims.hidden)
        self.head = nn.Linear(dims.hidden, dims.chunk_size * dims.residual_dim)
        nn.init.zeros_(self.head.weight)  # untrained actor: exactly zero residual
        nn.init.zeros_(self.head.bias)

    @classmethod
    def constant(cls, dims: ResidualDims, residual: Sequence[float]) -> ResidualActor:
        """An actor that outputs `residual` (d_k values in [-1, 1]) at every step, whatever it
        sees: the fixed correction a learned residual has to beat."""
        values = torch.as_tensor(list(residual), dtype=torch.float32)
        if values.shape != (dims.residual_dim,) or not bool(torch.isfinite(values).all()):
            raise ValueError(f"a constant residual needs {dims.residual_dim} finite values")
        with torch.random.fork_rng():  # the trunk is unused (zero head weights); seeded, the
            torch.manual_seed(0)  # same constant is the same weights, so one fingerprint
            actor = cls(dims)
        inside = values.clamp(-1.0 + 1e-6, 1.0 - 1e-6)  # tanh never reaches +-1 exactly
        with torch.no_grad():
            actor.head.bias.copy_(torch.atanh(inside).repeat(dims.chunk_size))
        return actor

    def forward(self, state: torch.Tensor, nominal: torch.Tensor) -> torch.Tensor:
        """state (B, S), nominal (B, C, A) -> U (B, C, d_k) in [-1, 1]."""
        flat = torch.cat([state, nominal.flatten(1)], dim=-1)  # (B, S + C*A)
        out = torch.tanh(self.head(self.trunk(flat)))  # (B, C*d_k)
        return out.view(-1, self.dims.chunk_size, self.dims.residual_dim)


class Critic(nn.Module):
    """Q_psi(s, U): the value of executing residual chunk U in state s; Q_psi(s, A-bar, U) of
    editing nominal chunk A-bar by U where `dims.critic_sees_nominal` (otherwise A-bar, when
    given, is not read)."""

    def __init__(self, dims: ResidualDims) -> None:
        super().__init__()
        self.sees_nominal = dims.critic_sees_nominal
        in_dim = dims.state_dim + dims.chunk_size * dims.residual_dim
        if self.sees_nominal:
            in_dim += dims.chunk_size * dims.action_dim
        self.net = nn.Sequential(_trunk(in_dim, dims.hidden), nn.Linear(dims.hidden, 1))

    def forward(
        self, state: torch.Tensor, residual: torch.Tensor, nominal: torch.Tensor | None = None
    ) -> torch.Tensor:
        """state (B, S), residual (B, C, d_k), nominal (B, C, A) -> Q (B,)."""
        inputs = [state, residual.flatten(1)]  # (B, S + C*d_k)
        if self.sees_nominal:
            if nominal is None:
                raise ValueError("this critic is Q(s, A-bar, U): it needs the nominal chunk")
            inputs.append(nominal.flatten(1))  # (B, S + C*d_k + C*A)
        return self.net(torch.cat(inputs, dim=-1)).squeeze(-1)


class TwinCritic(nn.Module):
    """Q_1 and Q_2 (TD3's clipped double-Q)."""

    def __init__(self, dims: ResidualDims) -> None:
        super().__init__()
        self.q1 = Critic(dims)
        self.q2 = Critic(dims)

    def forward(
        self, state: torch.Tensor, residual: torch.Tensor, nominal: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.q1(state, residual, nominal), self.q2(state, residual, nominal)


def rl_state(features: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    """s = (z, p): (B, Z), (B, P) -> (B, Z + P)."""
    return torch.cat([features, proprio], dim=-1)
