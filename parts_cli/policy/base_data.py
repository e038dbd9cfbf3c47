"""Demonstrations -> (observation, action chunk) training pairs for the base policy.

A demonstration folder (written by `parts base demos`, see `parts_cli.demos`) holds
`meta.json` and one `.npz` per episode with `policy_input` (T, O), `actions` (T, A),
`proprio` (T, P) and `time` (T,). Training reads the episodes meta.json lists under
`episodes` (a folder of other origin, whose meta.json lists none: every `.npz` in it).
Each step t gives one training pair:

    o_t = [policy_input_t (, proprio_t)]            the observation at the query
    chunk_t = actions[t : t + C] - offset(o_t)      C actions, the last one repeated past the end

where `offset` subtracts the current end-effector pose from the position coordinates
(`relative_axes`), so that chunks are expressed relative to where the arm is.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from parts_cli.errors import InputError, Problem, damaged_file
from parts_cli.runs import NPZ_READ_ERRORS
from parts_cli.writes import settle_folder

EPISODE_KEYS = ("policy_input", "actions", "proprio")


@dataclass
class DemoEpisode:
    """One recorded episode."""

    name: str
    policy_input: np.ndarray  # (T, O)
    actions: np.ndarray  # (T, A)
    proprio: np.ndarray  # (T, P)
    phase: np.ndarray | None = None  # (T,) demonstrator phase index, where recorded


@dataclass
class DemoSet:
    """A folder of demonstrations and its metadata."""

    folder: Path
    meta: dict[str, Any]
    episodes: list[DemoEpisode] = field(default_factory=list)

    @property
    def action_names(self) -> list[str]:
        return [str(name) for name in self.meta.get("action_names", [])]

    @property
    def steps(self) -> int:
        return sum(len(episode.actions) for episode in self.episodes)


def _read_meta(folder: Path) -> dict[str, Any]:
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        raise InputError(
            f"{folder}: not a demonstration folder",
            [
                Problem(
                    what="meta.json is missing",
                    where=str(meta_path),
                    hint="record one with `parts base demos`",
                )
            ],
        )
    try:
        meta = json.loads(meta_path.read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError) as error:  # not UTF-8, not JSON, nested deep
        raise InputError(
            f"{meta_path}: unreadable metadata", [Problem(what=str(error), where=str(meta_path))]
        ) from None
    names = meta.get("action_names") if isinstance(meta, dict) else None
    if isinstance(names, list) and not all(isinstance(name, str) for name in names):
        names = None
    if not isinstance(meta, dict) or not isinstance(names, list) or not names:
        raise InputError(
            f"{meta_path}: metadata lacks `action_names`",
            [
                Problem(
                    what="expected a JSON object with `action_names`",
                    where=str(meta_path),
                    field="action_names",
                )
            ],
        )
    return meta


def _episode_paths(folder: Path, meta: dict[str, Any]) -> list[Path]:
    """The episodes to train on: those meta.json lists (as `parts base demos` writes it), in
    its order; every `*.npz` only where the metadata lists none. A listed file that is missing,
    or an episode file that the list leaves out, is an input error: the checkpoint records the
    metadata's seeds, so it must be trained on exactly those episodes."""
    on_disk = sorted(folder.glob("*.npz"))
    records = meta.get("episodes")
    if records is None:
        return on_disk
    where = str(folder / "meta.json")
    if not isinstance(records, list) or not all(
        isinstance(record, dict)
        and isinstance(record.get("file"), str)
        and Path(record["file"]).name == record["file"]  # a name in the folder, not a path
        for record in records
    ):
        raise InputError(
            f"{where}: `episodes` is not a list of {{file: NAME.npz}} records",
            [Problem(what="malformed episode list", where=where, field="episodes")],
        )
    listed = [folder / record["file"] for record in records]
    twice = sorted({str(path) for path in listed if listed.count(path) > 1})
    if twice:
        raise InputError(
            f"{where}: an episode is listed twice",
            [Problem(what="listed twice in meta.json", where=path) for path in twice],
        )
    problems = [
        Problem(what="listed in meta.json but missing", where=str(path))
        for path in listed
        if not path.is_file()
    ]
    problems += [
        Problem(
            what="not listed in meta.json",
            where=str(path),
            hint="move it aside, or record the demonstrations again",
        )
        for path in sorted(set(on_disk) - set(listed))
    ]
    if problems:
        raise InputError(f"{folder}: episode files disagree with meta.json", problems)
    return listed


def _read_episode(path: Path, action_dim: int) -> DemoEpisode:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {
                key: np.asarray(data[key], dtype=np.float32) for key in EPISODE_KEYS if key in data
            }
    except NPZ_READ_ERRORS as error:  # truncated, empty, not a zip archive
        raise _unreadable(path, error) from None
    missing = [key for key in EPISODE_KEYS if key not in arrays]
    if missing:
        raise InputError(
            f"{path}: episode lacks {', '.join(missing)}",
            [Problem(what=f"missing array {key!r}", where=str(path), field=key) for key in missing],
        )
    length = len(arrays["actions"]) if arrays["actions"].ndim else 0  # 0-d: refused below
    problems = [
        Problem(
            what=f"expected (T, ...) with T = {length}, got {arrays[key].shape}",
            where=str(path),
            field=key,
        )
        for key in EPISODE_KEYS
        if arrays[key].ndim != 2 or len(arrays[key]) != length
    ]
    if arrays["actions"].ndim == 2 and arrays["actions"].shape[1] != action_dim:
        problems.append(
            Problem(
                what=f"{arrays['actions'].shape[1]} action columns",
                where=str(path),
                field="actions",
                hint=f"meta.json names {action_dim} actions",
            )
        )
    if not problems and not all(np.isfinite(array).all() for array in arrays.values()):
        problems.append(Problem(what="contains NaN or inf", where=str(path)))
    if problems or length == 0:
        raise InputError(
            f"{path}: malformed episode",
            problems or [Problem(what="empty episode", where=str(path))],
        )
    phase = _read_phase(path, length)
    return DemoEpisode(
        path.stem, arrays["policy_input"], arrays["actions"], arrays["proprio"], phase
    )


def _read_phase(path: Path, length: int) -> np.ndarray | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            if "phase" not in data.files:
                return None
            phase = np.asarray(data["phase"]).astype(np.int64)
    except NPZ_READ_ERRORS as error:
        raise _unreadable(path, error) from None
    return phase if phase.shape == (length,) else None


def _unreadable(path: Path, error: BaseException) -> InputError:
    hint = "record the demonstrations again, or move the file aside"
    return damaged_file(path, error, "not a readable .npz episode", hint)


APPROACH_PHASES = ("hover", "descend", "close")


def deliberate_misses(
    episode: DemoEpisode, meta: dict[str, Any], tolerance: float = 0.01
) -> np.ndarray:
    """(T,) True where the demonstrator aims off its target on purpose.

    The recorder misaligns some approaches deliberately so that the demonstrations
    contain missed grasps and their recoveries. Those aims are not behaviour to
    imitate: like DART, we keep the states they lead to (the recoveries) and drop
    the deliberate mistakes as labels. A step is one when the demonstrator is
    approaching (`hover`, `descend`, `close`) and its commanded x, y lies more than
    `tolerance` from the target's centre.
    """
    flagged = np.zeros(len(episode.actions), dtype=bool)
    layout, phases = meta.get("policy_input_layout"), meta.get("phase_names")
    actions = [str(name) for name in meta.get("action_names", [])]
    if episode.phase is None or not layout or not phases:
        return flagged
    approach = np.isin(episode.phase, [phases.index(p) for p in APPROACH_PHASES if p in phases])
    for arm in sorted({name.split(".")[0] for name in actions}):
        needed = [f"{arm}.{k}" for k in ("ee.x", "ee.y", "target.dx", "target.dy", "target.valid")]
        if not all(name in layout for name in needed) or f"{arm}.x" not in actions:
            continue
        ex, ey, dx, dy, valid = (episode.policy_input[:, layout.index(name)] for name in needed)
        aim = episode.actions[:, [actions.index(f"{arm}.x"), actions.index(f"{arm}.y")]]
        off_target = np.hypot(aim[:, 0] - (ex + dx), aim[:, 1] - (ey + dy)) > tolerance
        flagged |= approach & (valid > 0.5) & off_target
    return flagged


def load_demos(folder: Path) -> DemoSet:
    """Read and check a demonstration folder; any problem is an `InputError` (exit 2)."""
    folder = settle_folder(folder)  # a kill while re-recording them left the old ones aside
    if folder.exists() and not folder.is_dir():
        raise InputError(
            f"--demos: {folder} is a file, not a demonstration folder",
            [
                Problem(
                    what="a file", where="--demos", hint="give the folder `parts base demos` wrote"
                )
            ],
        )
    if not folder.is_dir():
        raise InputError(
            f"demonstration folder {folder} does not exist",
            [
                Problem(
                    what="no such directory",
                    where="--demos",
                    hint="record one with `parts base demos --out DIR`",
                )
            ],
        )
    meta = _read_meta(folder)
    paths = _episode_paths(folder, meta)
    if not paths:
        raise InputError(
            f"{folder}: no episodes", [Problem(what="no .npz episode files", where=str(folder))]
        )
    action_dim = len(meta["action_names"])
    episodes = [_read_episode(path, action_dim) for path in paths]
    widths = {(ep.policy_input.shape[1], ep.proprio.shape[1]) for ep in episodes}
    if len(widths) > 1:
        raise InputError(
            f"{folder}: episodes disagree on observation sizes {sorted(widths)}",
            [
                Problem(
                    what="policy_input / proprio widths differ between episodes", where=str(folder)
                )
            ],
        )
    _check_layouts(folder / "meta.json", meta, episodes)
    return DemoSet(folder=folder, meta=meta, episodes=episodes)


def _check_layouts(where: Path, meta: dict[str, Any], episodes: list[DemoEpisode]) -> None:
    """What meta.json says of the arrays must be true of them: a layout names every column of
    its array (the policy reads its inputs by those names), the brick widths are numbers."""
    problems = []
    for name, width in (
        ("policy_input_layout", episodes[0].policy_input.shape[1]),
        ("proprio_layout", episodes[0].proprio.shape[1]),
    ):
        layout = meta.get(name)
        if layout is None:
            continue
        if not isinstance(layout, list) or not all(isinstance(name, str) for name in layout):
            problems.append(Problem(what="not a list of names", where=str(where), field=name))
        elif len(layout) != width:
            problems.append(
                Problem(
                    what=f"names {len(layout)} columns, the episodes have {width}",
                    where=str(where),
                    field=name,
                )
            )
    widths = meta.get("brick_widths")
    if widths is not None and not (
        isinstance(widths, list)
        and all(
            isinstance(w, int | float) and not isinstance(w, bool) and np.isfinite(w)
            for w in widths
        )
    ):
        problems.append(
            Problem(what="not a list of widths in metres", where=str(where), field="brick_widths")
        )
    if problems:
        raise InputError(f"{where}: the metadata does not describe its episodes", problems)


def observation_vector(
    policy_input: np.ndarray, proprio: np.ndarray, use_proprio: bool, keep: list[int] | None = None
) -> np.ndarray:
    """The network's raw input: [policy_input (, proprio)] (..., O'), restricted to `keep`."""
    raw = np.concatenate([policy_input, proprio], axis=-1) if use_proprio else policy_input
    return raw if keep is None else raw[..., keep]


def kept_inputs(names: list[str], ignore: tuple[str, ...]) -> list[int]:
    """Indices of the input names that do not end with an ignored suffix.

    Ignoring `gripper.command` (the policy's own last command) avoids the copycat
    failure of behaviour cloning: a policy that sees its previous action learns to
    repeat it and misses the moments where the demonstrator switches.
    """
    return [
        i for i, name in enumerate(names) if not any(name.endswith(suffix) for suffix in ignore)
    ]


def action_offset(
    proprio: np.ndarray, relative_axes: list[tuple[int, int]], action_dim: int
) -> np.ndarray:
    """What is subtracted from absolute actions: (..., P) -> (..., A), zero where absolute."""
    offset = np.zeros((*proprio.shape[:-1], action_dim), dtype=np.float32)
    for action_index, proprio_index in relative_axes:
        offset[..., action_index] = proprio[..., proprio_index]
    return offset


def input_names(demos: DemoSet, use_proprio: bool) -> list[str]:
    """Names of the raw input entries (from meta.json's layouts; positional where absent)."""
    first = demos.episodes[0]
    layout = demos.meta.get("policy_input_layout") or [
        f"policy_input.{i}" for i in range(first.policy_input.shape[1])
    ]
    if not use_proprio:
        return [str(name) for name in layout]
    proprio = demos.meta.get("proprio_layout") or [
        f"proprio.{i}" for i in range(first.proprio.shape[1])
    ]
    return [str(name) for name in [*layout, *proprio]]


def chunk_pairs(
    demos: DemoSet,
    chunk_size: int,
    use_proprio: bool,
    relative_axes: list[tuple[int, int]],
    keep: list[int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """All training pairs: observations (N, O') and relative chunks (N, C, A)."""
    observations, chunks = [], []
    steps = np.arange(chunk_size)
    for episode in demos.episodes:
        length, action_dim = episode.actions.shape
        index = np.minimum(np.arange(length)[:, None] + steps[None, :], length - 1)  # (T, C)
        chunk = episode.actions[index]  # (T, C, A)
        chunk = chunk - action_offset(episode.proprio, relative_axes, action_dim)[:, None, :]
        usable = ~deliberate_misses(episode, demos.meta)[index].any(axis=1)  # (T,)
        observation = observation_vector(episode.policy_input, episode.proprio, use_proprio, keep)
        observations.append(observation[usable])
        chunks.append(chunk[usable])
    return np.concatenate(observations).astype(np.float32), np.concatenate(chunks).astype(
        np.float32
    )


def normalisation(values: np.ndarray, min_std: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Per-coordinate mean and std over all but the last axis."""
    flat = values.reshape(-1, values.shape[-1]).astype(np.float64)
    return flat.mean(axis=0).astype(np.float32), np.maximum(flat.std(axis=0), min_std).astype(
        np.float32
    )


def symlog(values: np.ndarray) -> np.ndarray:
    """sign(x) log(1 + |x|): fine near zero, compressed far from it (as DreamerV3 encodes inputs)."""
    return np.sign(values) * np.log1p(np.abs(values))


def symexp(values: np.ndarray) -> np.ndarray:
    return np.sign(values) * np.expm1(np.abs(values))


@dataclass
class ChunkCodec:
    """Raw observations and relative chunks <-> the network's normalised space.

    Observation: o_net = [(o - mean) / std, symlog(fine_gain * o / std)]: the second half
    resolves millimetres near zero (a target straight below the fingers), which plain
    z-scores of metre-scale inputs blur. Chunk: each relative coordinate k is first
    compressed, y = symlog(a_k / scale_k) (scale_k = 0: left linear), then z-scored.
    """

    observation_mean: np.ndarray  # (O',)
    observation_std: np.ndarray  # (O',)
    fine_gain: float  # 0: no fine channel
    action_scale: np.ndarray  # (A,) symlog scale per coordinate, 0 = linear
    action_mean: np.ndarray  # (A,) of the compressed chunk
    action_std: np.ndarray  # (A,)

    def encode_observation(self, raw: np.ndarray) -> np.ndarray:
        """(..., O') raw -> (..., O' or 2 O') network input."""
        coarse = (raw - self.observation_mean) / self.observation_std
        if self.fine_gain <= 0:
            return coarse.astype(np.float32)
        fine = symlog(self.fine_gain * raw / self.observation_std)
        return np.concatenate([coarse, fine], axis=-1).astype(np.float32)

    def compress(self, chunk: np.ndarray) -> np.ndarray:
        """(..., A) relative actions -> compressed (not yet normalised)."""
        scaled = np.where(
            self.action_scale > 0,
            chunk / np.where(self.action_scale > 0, self.action_scale, 1.0),
            chunk,
        )
        return np.where(self.action_scale > 0, symlog(scaled), chunk)

    def encode_chunk(self, chunk: np.ndarray) -> np.ndarray:
        return ((self.compress(chunk) - self.action_mean) / self.action_std).astype(np.float32)

    def decode_chunk(self, normalised: np.ndarray) -> np.ndarray:
        """(..., A) network output -> relative actions."""
        compressed = normalised * self.action_std + self.action_mean
        return np.where(
            self.action_scale > 0, symexp(compressed) * self.action_scale, compressed
        ).astype(np.float32)


def fit_codec(
    observations: np.ndarray,
    chunks: np.ndarray,
    relative_axes: list[tuple[int, int]],
    fine_gain: float,
    fine_fraction: float,
) -> ChunkCodec:
    """Statistics from the training pairs; relative coordinates get a symlog scale of `fine_fraction` x std."""
    obs_mean, obs_std = normalisation(observations)
    _, raw_std = normalisation(chunks)
    scale = np.zeros(chunks.shape[-1], dtype=np.float32)
    if fine_fraction > 0:
        for action_index, _ in relative_axes:
            scale[action_index] = fine_fraction * raw_std[action_index]
    codec = ChunkCodec(
        obs_mean, obs_std, fine_gain, scale, np.zeros_like(scale), np.ones_like(scale)
    )
    act_mean, act_std = normalisation(codec.compress(chunks))
    codec.action_mean, codec.action_std = act_mean, act_std
    return codec
