"""Per-bottleneck replay D_k, structured by attempt, stored in the run folder.

    runs/NAME/replay/<contract>/attempt_000000.npz   one file per recorded attempt

Each file holds one attempt's chunk transitions (one per base query inside the attempt)
and its outcome with the label's source. A file is written under a temporary name,
fsync-ed and renamed (`os.replace`) into place, so an attempt is either there whole or
not at all: a kill -9 during the write leaves only a `.tmp-*` file, which loading
discards. Loading never unpickles (`allow_pickle=False`).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from parts_cli.errors import damaged_file
from parts_cli.learner.td3bc import ChunkBatch
from parts_cli.runs import NPZ_READ_ERRORS
from parts_cli.writes import fault_pause, strict_json

LABEL_SOURCES = (
    "verifier", "human", "reviewed", "override", "budget", "guard", "deadline", "link",
)  # fmt: skip


@dataclass
class AttemptRecord:
    """One attempt of one bottleneck: n chunk transitions and the attempt's outcome."""

    contract: str
    states: np.ndarray  # (n, S) float32: s = (z, p) at each query
    nominal: np.ndarray  # (n, C, A) float32: A-bar at each query
    residual: np.ndarray  # (n, C, d) float32: executed normalised residual chunk U
    rewards: np.ndarray  # (n, C) float32: per-step rewards, summing to the local reward
    steps: np.ndarray  # (n,) int32: control steps each chunk ran
    done: np.ndarray  # (n,) float32: terminal flag (1 on the last chunk)
    next_states: np.ndarray  # (n, S) float32: s' (the last row repeats s: it is terminal)
    next_nominal: np.ndarray  # (n, C, A) float32
    success: bool
    source: str  # one of LABEL_SOURCES
    meta: dict[str, Any] = field(default_factory=dict)  # seed, episode, reason, budget ...
    attempt_id: int = -1  # assigned when written

    @property
    def transitions(self) -> int:
        return int(self.states.shape[0])

    @property
    def local_reward(self) -> float:
        return float(self.rewards.sum())

    def finite(self) -> bool:
        """Every state, chunk and reward is finite (a NaN from the base or a sensor is not)."""
        return all(bool(np.isfinite(getattr(self, name)).all()) for name in _ARRAYS)

    @property
    def cut_short(self) -> bool:
        """Ended by a robot fault or a lost link (label source `link`): its failure says nothing
        of the residual, and its last chunk never saw its outcome. Kept, never learned from."""
        return self.source == LINK_SOURCE

    @property
    def learnable(self) -> bool:
        """What the learner trains on and curation draws from: not cut short, all finite."""
        return not self.cut_short and self.finite()


LINK_SOURCE = "link"  # parts_cli.rollout.labels.link_label's source


_ARRAYS = (
    "states",
    "nominal",
    "residual",
    "rewards",
    "steps",
    "done",
    "next_states",
    "next_nominal",
)


class ReplayStore:
    """The attempt files of one bottleneck in a run folder."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        self._next_id = 1 + max((attempt_id_of(path) for path in self._files()), default=-1)

    def _files(self) -> list[Path]:
        return attempt_files(self.directory)

    @property
    def next_id(self) -> int:
        """The id the next `write` gives its attempt."""
        return self._next_id

    def write(self, record: AttemptRecord) -> int:
        """Durably add one attempt; returns its id."""
        attempt_id = self._next_id
        payload = {name: getattr(record, name) for name in _ARRAYS}
        meta = {"contract": record.contract, "success": record.success, "source": record.source}
        meta.update(record.meta)
        final = self.directory / f"attempt_{attempt_id:06d}.npz"
        payload["meta"] = np.array(strict_json(meta, str(final)))
        temp = self.directory / f".tmp-{attempt_id:06d}-{os.getpid()}.npz"
        with open(temp, "wb") as handle:
            np.savez(handle, **payload)  # type: ignore[arg-type]
            handle.flush()
            fault_pause("replay")
            os.fsync(handle.fileno())
        os.replace(temp, final)
        _fsync_directory(self.directory)
        self._next_id = attempt_id + 1
        record.attempt_id = attempt_id
        return attempt_id

    def load(self) -> list[AttemptRecord]:
        """Every complete attempt, in order; leftover temporary files are removed."""
        for temp in self.directory.glob(".tmp-*"):
            temp.unlink(missing_ok=True)
        return [read_attempt(path) for path in self._files()]

    def __len__(self) -> int:
        return len(self._files())


def read_attempt(path: Path) -> AttemptRecord:
    """One recorded attempt; a damaged file is an input error that names it (it is never
    skipped silently: an attempt missing from the replay would be a lost attempt)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: np.array(data[name]) for name in _ARRAYS}
            meta = json.loads(str(data["meta"]))
        if not isinstance(meta, dict):
            raise ValueError(f"its meta is {type(meta).__name__}, not a map")
        contract = meta.pop("contract")
        success = bool(meta.pop("success"))
        source = str(meta.pop("source"))
    except NPZ_READ_ERRORS as error:
        hint = "restore it from a backup, or move it aside"
        raise damaged_file(path, error, "a damaged attempt file", hint) from None
    return AttemptRecord(
        contract=contract,
        success=success,
        source=source,
        meta=meta,
        attempt_id=attempt_id_of(path),
        **arrays,
    )


# `attempt_{id:06d}.npz` exactly: six digits, or more without a leading zero past a million.
_ATTEMPT_NAME = re.compile(r"attempt_([0-9]{6}|[1-9][0-9]{6,})\.npz")


def attempt_files(folder: Path) -> list[Path]:
    """The attempt files of a replay folder, in id order. Other files (`attempt_old.npz`,
    a copy, a backup) are not attempts: left where they are, never read or removed."""
    found = [path for path in folder.glob("attempt_*.npz") if _ATTEMPT_NAME.fullmatch(path.name)]
    return sorted(found, key=attempt_id_of)


def attempt_id_of(path: Path) -> int:
    match = _ATTEMPT_NAME.fullmatch(path.name)
    if match is None:
        raise ValueError(f"{path.name} is not named like an attempt file (attempt_000000.npz)")
    return int(match.group(1))


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ReplayBuffer:
    """The transitions of a bottleneck's attempts, sampled uniformly for the learner."""

    def __init__(self) -> None:
        self.attempts: list[AttemptRecord] = []
        self.left_out = 0  # attempts with non-finite data: kept on disk, never learned from
        self._cache: dict[str, torch.Tensor] | None = None

    def add(self, record: AttemptRecord) -> bool:
        """Add an attempt to learn from; False (and left out) when any of its data is not
        finite, since one NaN in a batch would make every network weight NaN, or when a robot
        fault cut it short (`AttemptRecord.cut_short`)."""
        if not record.learnable:
            if not record.cut_short:  # non-finite data: counted as left out
                self.left_out += 1
            return False
        self.attempts.append(record)
        self._cache = None
        return True

    @property
    def transitions(self) -> int:
        return sum(record.transitions for record in self.attempts)

    def successes(self) -> int:
        return sum(record.success for record in self.attempts)

    def _tensors(self) -> dict[str, torch.Tensor]:
        if self._cache is None:
            columns = {
                name: np.concatenate([getattr(r, name) for r in self.attempts]) for name in _ARRAYS
            }
            success = np.concatenate(
                [np.full(r.transitions, float(r.success), dtype=np.float32) for r in self.attempts]
            )
            cache = {name: torch.as_tensor(value) for name, value in columns.items()}
            cache["success"] = torch.as_tensor(success)
            self._cache = cache
        return self._cache

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> ChunkBatch:
        """A uniform minibatch (with replacement) of chunk transitions."""
        data = self._tensors()
        rows = torch.randint(0, data["states"].shape[0], (batch_size,), generator=generator)
        return self._rows(rows)

    def everything(self) -> ChunkBatch:
        """Every chunk transition once, in attempt order (what candidates are scored on)."""
        return self._rows(torch.arange(self.transitions))

    def _rows(self, rows: torch.Tensor) -> ChunkBatch:
        data = self._tensors()
        return ChunkBatch(
            state=data["states"][rows].float(),
            nominal=data["nominal"][rows].float(),
            residual=data["residual"][rows].float(),
            rewards=data["rewards"][rows].float(),
            steps=data["steps"][rows],
            done=data["done"][rows].float(),
            next_state=data["next_states"][rows].float(),
            next_nominal=data["next_nominal"][rows].float(),
            success=data["success"][rows],
        )
