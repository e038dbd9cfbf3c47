"""The base policy protocol (pi_0): a frozen policy that emits action chunks.

    query at t            query at t+E
    |<------- C actions (nominal chunk A-bar) ------->|
    |<--- E executed --->|<--- E executed --->| ...

Each `infer` returns C actions and the policy's feature vector z; the runtime executes
the first E <= C of them, then queries again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from parts_cli.backends.protocol import Observation


@dataclass
class BaseChunk:
    actions: np.ndarray  # (C, A) float32 in the task's action coordinates
    features: np.ndarray  # (Z,) float32: the policy's own embedding z
    infer_ms: float = 0.0  # time the policy itself reported for this query


@runtime_checkable
class BasePolicy(Protocol):
    chunk_size: int  # C
    execute_steps: int  # E <= C
    feature_dim: int  # Z
    action_dim: int  # A

    def reset(self) -> None: ...

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        """Return the nominal chunk; `noise` (C, A) replaces the generative head's initial noise."""
        ...
