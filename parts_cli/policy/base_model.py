"""The base policy's network: an observation encoder and a flow-matching action head.

    observation o_t (O,) --encoder--> z (Z,)                      the features the residual reads
    noise x_0 (C, A) --[Euler, K steps of v(x_tau, tau, z)]--> x_1   the normalised action chunk

Conditional flow matching (as pi0 / pi0.5 train their action expert): with x_0 ~ N(0, I)
and a demonstrated chunk x_1, the point x_tau = (1 - tau) x_0 + tau x_1 moves at the
constant velocity x_1 - x_0; the network v learns that velocity, and inference integrates
it from tau = 0 to 1 in a few Euler steps. Passing x_0 in (noise steering, as DSRL does)
makes the chunk a deterministic function of the observation and the noise.
"""

from __future__ import annotations

import math

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn


class FlowPolicyConfig(BaseModel):
    """Sizes of the base policy's network."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    observation_dim: int = Field(
        ge=1, le=100_000, description="O: length of the (normalised) observation vector."
    )
    action_dim: int = Field(ge=1, le=1000, description="A: number of action coordinates.")
    chunk_size: int = Field(
        default=16, ge=1, le=1024, description="C: actions per predicted chunk."
    )
    feature_dim: int = Field(
        default=128, ge=1, le=8192, description="Z: size of the feature vector z."
    )
    encoder_hidden: int = Field(
        default=256, ge=8, le=8192, description="Width of the encoder's hidden layers."
    )
    head_hidden: int = Field(
        default=384, ge=8, le=8192, description="Width of the velocity network's layers."
    )
    time_embedding: int = Field(
        default=32,
        ge=4,
        le=1024,
        multiple_of=2,
        description="Size of the sinusoidal tau embedding (even: a sine and a cosine each).",
    )
    flow_steps: int = Field(default=8, ge=1, le=1000, description="K: Euler steps at inference.")


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for index, (size_in, size_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(size_in, size_out))
        if index < len(sizes) - 2:
            layers.append(nn.SiLU())
    return nn.Sequential(*layers)


def time_features(tau: torch.Tensor, size: int) -> torch.Tensor:
    """Sinusoidal embedding of the flow time tau in [0, 1]: (B,) -> (B, size)."""
    half = size // 2
    frequencies = torch.exp(torch.linspace(0.0, math.log(1000.0), half, device=tau.device))
    angles = tau[:, None] * frequencies[None, :] * math.pi
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class FlowPolicyNet(nn.Module):
    """Encoder o -> z and velocity field v(x_tau, tau, z) over a normalised chunk."""

    def __init__(self, config: FlowPolicyConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoder = nn.Sequential(
            _mlp([c.observation_dim, c.encoder_hidden, c.encoder_hidden, c.feature_dim]),
            nn.LayerNorm(c.feature_dim),
        )
        chunk_flat = c.chunk_size * c.action_dim
        self.velocity = _mlp(
            [
                chunk_flat + c.feature_dim + c.time_embedding,
                c.head_hidden,
                c.head_hidden,
                c.head_hidden,
                chunk_flat,
            ]
        )

    def encode(self, observation: torch.Tensor) -> torch.Tensor:
        """(B, O) normalised observations -> (B, Z) features z."""
        return self.encoder(observation)

    def velocity_at(
        self, chunk: torch.Tensor, tau: torch.Tensor, features: torch.Tensor
    ) -> torch.Tensor:
        """v(x_tau, tau, z): (B, C, A), (B,), (B, Z) -> (B, C, A)."""
        batch = chunk.shape[0]
        inputs = torch.cat(
            [chunk.reshape(batch, -1), features, time_features(tau, self.config.time_embedding)],
            dim=-1,
        )
        return self.velocity(inputs).reshape(chunk.shape)

    def flow_loss(
        self,
        observation: torch.Tensor,
        chunk: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Conditional flow-matching loss on normalised chunks (B, C, A)."""
        noise = torch.randn(chunk.shape, generator=generator, device=chunk.device)  # x_0
        # tau skewed towards the data end (small beta-like bias), where precision matters most
        tau = torch.rand(chunk.shape[0], generator=generator, device=chunk.device).pow(0.8)
        point = (1.0 - tau)[:, None, None] * noise + tau[:, None, None] * chunk  # x_tau
        target = chunk - noise  # d x_tau / d tau
        predicted = self.velocity_at(point, tau, self.encode(observation))
        loss = (predicted - target).pow(2).mean()
        return loss, {"flow_loss": float(loss.detach())}

    def sample(
        self, observation: torch.Tensor, noise: torch.Tensor, steps: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Integrate the flow from `noise` (B, C, A): returns (chunk (B, C, A), z (B, Z))."""
        steps = steps or self.config.flow_steps
        features = self.encode(observation)
        point = noise
        delta = 1.0 / steps
        for index in range(steps):
            tau = torch.full((noise.shape[0],), index * delta, device=noise.device)
            point = point + delta * self.velocity_at(point, tau, features)
        return point, features
