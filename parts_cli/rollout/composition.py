"""Composition of the executed command from the base action and a residual row.

The paper's Eq. (residual):

    a_t = C( a-bar_t + 1[g_t = k] * B_k * M_k * u_{k,t} )

`u_{k,t}` is the current row of the normalised residual chunk U in [-1, 1]^(C x d_k)
after temporal smoothing, embedded in the robot's action coordinates by the mask M_k;
`C` clips the masked coordinates to the contract's clip range (or the coordinate's own
range). Unmasked coordinates are copied from the base action bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract


@dataclass(frozen=True)
class ActionLayout:
    """Where bottleneck k's residual lands in the robot's action vector."""

    mask_index: np.ndarray  # (d_k,) int: indices of M_k's coordinates in spec.actions order
    bounds: np.ndarray  # (d_k,) float64: B_k in each coordinate's own unit
    clip_low: np.ndarray  # (d_k,) float64: lower end of C on the masked coordinates
    clip_high: np.ndarray  # (d_k,) float64: upper end of C on the masked coordinates
    smoothing: float  # s in u_t = s * u_{t-1} + (1 - s) * u_raw
    action_dim: int  # A

    @property
    def residual_dim(self) -> int:
        """d_k, the number of masked coordinates."""
        return int(self.mask_index.shape[0])


def action_layout(contract: Contract, spec: TaskSpec) -> ActionLayout:
    """The layout of a (validated) contract's mask, bounds and clip ranges."""
    names = spec.action_names()
    index, bounds, low, high = [], [], [], []
    for name in contract.action.mask:
        coordinate = spec.coordinate(name)
        if coordinate is None:
            raise ValueError(f"{contract.name}: mask coordinate {name!r} not in {names}")
        clip = contract.action.clip.get(name, (coordinate.low, coordinate.high))
        index.append(names.index(name))
        bounds.append(float(contract.action.bounds[name]))
        low.append(float(clip[0]))
        high.append(float(clip[1]))
    return ActionLayout(
        mask_index=np.asarray(index, dtype=np.int64),
        bounds=np.asarray(bounds, dtype=np.float64),
        clip_low=np.asarray(low, dtype=np.float64),
        clip_high=np.asarray(high, dtype=np.float64),
        smoothing=float(contract.action.smoothing),
        action_dim=len(names),
    )


def compose_command(
    base_action: np.ndarray, residual_row: np.ndarray, layout: ActionLayout
) -> np.ndarray:
    """a_t = clip(a-bar_t + B_k * M_k * u_t) on the masked coordinates; the rest is a-bar_t.

    `base_action` (A,), `residual_row` (d_k,) in [-1, 1], values past it cut to it (or stacks
    of them, (..., A) and (..., d_k): whole chunks). Returns a new array of the base's shape and
    dtype; unmasked entries are exact copies of the base's. A masked entry that is not finite (NaN or an
    infinite base value) stays NaN rather than clipped to a bound, so the command is held,
    never sent.
    """
    command = np.array(base_action, copy=True)
    idx = layout.mask_index
    # u past [-1, 1] is cut to it here too, so no caller sends more than B_k; a NaN or an
    # infinite u is NaN, held like any other non-finite command
    raw = residual_row.astype(np.float64)
    residual = np.where(np.isfinite(raw), np.clip(raw, -1.0, 1.0), np.nan)
    corrected = base_action[..., idx].astype(np.float64) + layout.bounds * residual
    clipped = np.clip(corrected, layout.clip_low, layout.clip_high)
    command[..., idx] = np.where(np.isfinite(corrected), clipped, np.nan)
    return command


class ResidualSmoother:
    """Exponential smoothing of the residual rows of one attempt; starts from zero."""

    def __init__(self, smoothing: float, residual_dim: int) -> None:
        self.smoothing = smoothing
        self.previous = np.zeros(residual_dim, dtype=np.float64)

    def reset(self) -> None:
        self.previous = np.zeros_like(self.previous)

    def __call__(self, raw_row: np.ndarray) -> np.ndarray:
        """u_t = s * u_{t-1} + (1 - s) * u_raw; with s = 0 the raw row itself."""
        if self.smoothing == 0.0:
            row = raw_row.astype(np.float64)
        else:
            row = self.smoothing * self.previous + (1.0 - self.smoothing) * raw_row
        self.previous = row
        return row


def is_finite(values: np.ndarray) -> bool:
    """True when no entry is NaN or infinite (the guard before anything reaches a backend)."""
    return bool(np.all(np.isfinite(values)))
