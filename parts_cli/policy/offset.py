"""The base policy with fixed offsets on some action coordinates, at every step of the task.

`parts eval --offset right.gripper=-0.05` evaluates this beside the base: the correction a
person would try first if the base's failure were a calibration offset (a gripper that
closes a few millimetres short of where the policy means). It differs from `--constant`,
a fixed *residual*, which the contract's selector switches in only inside the bottleneck:
an offset also acts while the base approaches, transports and places, on every chunk.

    a_t = clip(A-bar_t + offset, low, high)     every row of every chunk

When an offset helps as much as a learned residual, the base's failure was an offset; when
it peaks low and collapses as it grows, the failure depends on what the policy observes
and does, which is what PARTS corrects.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import TaskSpec, coordinate_value
from parts_cli.errors import InputError
from parts_cli.policy.protocol import BaseChunk, BasePolicy

OFFSET_POLICY = "offset"  # its name in the results


def parse_offsets(spec: TaskSpec, texts: Sequence[str]) -> dict[str, float]:
    """`COORD=VALUE` -> coordinate -> value; InputError naming the text for a malformed one,
    a coordinate the task does not have, or a value as wide as the coordinate's range (a
    coordinate given twice is refused by the CLI's `unique_coordinates`)."""
    offsets: dict[str, float] = {}
    for text in texts:
        name, value = coordinate_value(text, "--offset", "right.gripper=-0.05")
        coordinate = spec.coordinate(name)
        if coordinate is None:
            known = ", ".join(spec.action_names())
            raise InputError(
                f"--offset {text}: {spec.name} has no action coordinate {name} ({known})"
            )
        span = coordinate.high - coordinate.low
        if abs(value) >= span:
            raise InputError(
                f"--offset {text}: {value:g} is as wide as {name}'s whole range "
                f"[{coordinate.low:g}, {coordinate.high:g}]"
            )
        offsets[name] = value
    return offsets


def describe_offsets(offsets: dict[str, float]) -> str:
    return ", ".join(f"{name} {value:+g}" for name, value in offsets.items())


class OffsetPolicy:
    """A BasePolicy whose every chunk carries `offsets` (clipped to the action space); the
    session has already checked `inner` against the task's action space."""

    def __init__(self, inner: BasePolicy, spec: TaskSpec, offsets: dict[str, float]) -> None:
        self.inner = inner
        self.chunk_size = inner.chunk_size
        self.execute_steps = inner.execute_steps
        self.feature_dim = inner.feature_dim
        self.action_dim = inner.action_dim
        self._delta = np.zeros(inner.action_dim, dtype=np.float32)
        for name, value in offsets.items():
            self._delta[spec.action_index(name)] = value
        self._low = np.array([c.low for c in spec.actions], dtype=np.float32)
        self._high = np.array([c.high for c in spec.actions], dtype=np.float32)

    def reset(self) -> None:
        self.inner.reset()

    def reseed(self, seed: int) -> None:
        reseed = getattr(self.inner, "reseed", None)
        if reseed is not None:
            reseed(seed)

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        chunk = self.inner.infer(obs, noise)
        # NaN stays NaN through the sum and the clip, so the runtime's guard still sees it.
        shifted = np.clip(chunk.actions + self._delta, self._low, self._high)
        return dataclasses.replace(chunk, actions=shifted.astype(np.float32))
