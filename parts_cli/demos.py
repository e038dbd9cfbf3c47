"""Demonstration episodes for the SFT base policy: record them with the scripted demonstrator, read them back.

Folder format (`parts-demos/1`), written atomically (a fsynced temp folder put in place by
`parts_cli.writes.replace_folder`: a kill -9 leaves the old demonstrations or the new ones,
and a temp folder that the next recording to the same place removes):

    DIR/meta.json            task, control_hz, action_names, policy_input_layout, proprio_layout,
                             brick_size, brick_widths, seeds, seed_ranges, demonstrator config,
                             phase_names, and per episode {file, seed, steps, progress, success, stages}
    DIR/episode_0000.npz     policy_input (T, O) float32   the base policy's input at step t
                             actions      (T, A) float32   the action executed after observing t
                             proprio      (T, P) float32   ee x, y, z, yaw, gripper command, gap
                             time         (T,)   float64   robot time of the observation (s)
                             phase        (T,)   int8      demonstrator phase (index into phase_names)

An episode ends when every brick is sorted or at the task's deadline (cable_insert: the
connector seated and let go, then `CableSimBackend.demo_tail_s` of the retreat).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from parts_cli.errors import InputError, damaged_file
from parts_cli.runs import NPZ_READ_ERRORS
from parts_cli.writes import replace_folder, settle_folder, staging_folder, strict_json

if TYPE_CHECKING:
    from parts_cli.backends.sim.cable import CableConfig
    from parts_cli.backends.sim.config import SimConfig

ConfigT = TypeVar("ConfigT", "SimConfig", "CableConfig")

FORMAT = "parts-demos/1"
ARRAYS = ("policy_input", "actions", "proprio", "time", "phase")
DEFAULT_IMPERFECT_RATE = 0.2  # deliberately misaligned approaches, so recoveries are demonstrated
DEFAULT_PERTURB_RATE = 0.3  # DART perturbations per second of approach (executed, not labelled)


@dataclass
class Episode:
    """One demonstration episode's arrays (see the module docstring for shapes)."""

    seed: int
    policy_input: np.ndarray
    actions: np.ndarray
    proprio: np.ndarray
    time: np.ndarray
    phase: np.ndarray


def record_episode(backend: Any, demonstrator: Any, seed: int) -> tuple[Episode, dict[str, Any]]:
    """Run the demonstrator for one episode of `seed`; return its arrays and its task report."""
    phases = list(type(demonstrator.phase).__members__.values())
    obs = backend.reset(seed)
    demonstrator.reset()
    deadline = backend.config.deadline_s
    rows: dict[str, list[Any]] = {name: [] for name in ARRAYS}
    tail_s = getattr(backend, "demo_tail_s", 0.0)  # recorded past completion (cable: the retreat)

    def going_on() -> bool:
        done = backend.tracker.completion_s
        return backend.data.time < deadline - 1e-9 and (
            done is None or backend.data.time < done + tail_s - 1e-9
        )

    while going_on():
        action = demonstrator.act()
        rows["policy_input"].append(obs.policy_input)
        rows["actions"].append(action.astype(np.float32))
        rows["proprio"].append(obs.proprio)
        rows["time"].append(obs.time)
        rows["phase"].append(phases.index(demonstrator.phase))
        obs = backend.step(demonstrator.perturb(action))
    report = backend.task_report()
    episode = Episode(
        seed=seed,
        policy_input=np.asarray(rows["policy_input"], dtype=np.float32),
        actions=np.asarray(rows["actions"], dtype=np.float32),
        proprio=np.asarray(rows["proprio"], dtype=np.float32),
        time=np.asarray(rows["time"], dtype=np.float64),
        phase=np.asarray(rows["phase"], dtype=np.int8),
    )
    summary = {
        "seed": seed,
        "steps": len(episode.time),
        "progress": report.progress,
        "success": report.success,
        "stages": {k: list(v) for k, v in report.stages.items()},
    }
    return episode, summary


def _resolve_seeds(episodes: int, seeds: Sequence[int] | None) -> list[int]:
    from parts_cli.backends.sim.seeds import SEED_RANGES, check_seeds

    if seeds is None:
        if not 1 <= episodes <= len(SEED_RANGES["demonstrations"]):
            raise InputError(
                f"--episodes: {episodes} is not in 1..{len(SEED_RANGES['demonstrations'])}"
            )
        return list(SEED_RANGES["demonstrations"][:episodes])
    chosen = [int(s) if isinstance(s, np.integer) else s for s in seeds]
    if not chosen:
        raise InputError("--seeds: no seed given")
    if len(set(chosen)) != len(chosen):
        raise InputError("--seeds: a seed is repeated")
    return check_seeds(chosen, "demonstrations")


def _write_npz(path: Path, episode: Episode) -> None:
    arrays = {name: getattr(episode, name) for name in ARRAYS}
    with open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)  # type: ignore[arg-type]


def demos(
    out: Path,
    episodes: int = 50,
    seeds: Sequence[int] | None = None,
    brick_size: str = "demo",
    *,
    imperfect_rate: float = DEFAULT_IMPERFECT_RATE,
    perturb_rate: float = DEFAULT_PERTURB_RATE,
    notice_distance: float | None = None,
    deadline_s: float | None = None,
    overwrite: bool = False,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    task: str = "lego_sort",
) -> dict[str, Any]:
    """Record demonstrations of `task` into `out`; returns the meta written to meta.json.

    `cable_insert`: `brick_size` names the router model instead (`demo`: the port at its
    case's centre; `test`: the shifted port), and only `perturb_rate` applies of the rest.

    `seeds` (demonstration range 0..999) overrides `episodes`. `brick_size` is `demo`
    (large bricks, what the SFT base is trained on) or `test` (for the control recipe).
    `perturb_rate` (per second of approach) executes DART perturbations whose
    corrections are recorded, not the perturbations themselves. `notice_distance` (m)
    makes the demonstrator see a lost brick only that far along the carry (see
    `Demonstrator`); None sees it at the top of the lift.
    `deadline_s` shortens episodes (tests); `on_episode` receives each episode's summary.
    """
    from parts_cli.backends.sim import SIM_TASKS, SimBackend, SimConfig, policy_input
    from parts_cli.backends.sim.demonstrator import DemoConfig, Demonstrator, Phase

    if task not in SIM_TASKS:
        raise InputError(f"--task: {task!r} has no sim scene (sim tasks: {', '.join(SIM_TASKS)})")
    if brick_size not in ("demo", "test"):
        raise InputError(f"--brick-size/--router: {brick_size!r} is not `demo` or `test`")
    if not 0.0 <= imperfect_rate <= 1.0:
        raise InputError(f"--imperfect-rate: {imperfect_rate} is not in [0, 1]")
    if not 0.0 <= perturb_rate <= 10.0:
        raise InputError(f"--perturb-rate: {perturb_rate} is not in [0, 10] per second")
    if notice_distance is not None and not 0.0 < notice_distance <= 0.5:
        raise InputError(f"--notice-distance: {notice_distance} m is not in (0, 0.5]")
    out = Path(out)
    existing = settle_folder(out)  # the old demonstrations too, where a kill left them aside
    if existing.exists() and (not existing.is_dir() or any(existing.iterdir())):
        if not overwrite:
            raise InputError(
                f"{out}: exists and is not empty (choose another --out, or pass --overwrite)"
            )
        if not _is_demo_folder(existing):  # --overwrite replaces demonstrations, nothing else
            raise InputError(
                f"{out}: exists and is not a demonstration folder (no {FORMAT} meta.json); "
                "--overwrite replaces only demonstrations: choose another --out"
            )
    chosen = _resolve_seeds(episodes, seeds)
    if task == "cable_insert":
        return _cable_demos(out, chosen, brick_size, perturb_rate, deadline_s, on_episode)
    full = SimConfig(brick_size=brick_size, evidence=False)  # type: ignore[arg-type]
    sim_config = _shortened(full, deadline_s)
    backend = SimBackend("lego_sort", sim_config)
    config = DemoConfig(
        imperfect_rate=imperfect_rate, perturb_rate=perturb_rate, notice_distance=notice_distance
    )
    meta = {
        "task": "lego_sort",
        "policy_input_layout": policy_input.layout(backend.spec.arms),
        "brick_size": brick_size,
        "brick_widths": list(backend.config.brick_widths()),
        "demonstrator": config.model_dump(mode="json"),
        "phase_names": [p.value for p in Phase],
    }
    return _record_folder(
        out,
        backend,
        lambda seed: Demonstrator(backend, config, seed=seed),
        chosen,
        meta,
        on_episode,
    )


def _cable_demos(
    out: Path,
    chosen: list[int],
    router: str,
    perturb_rate: float,
    deadline_s: float | None,
    on_episode: Callable[[dict[str, Any]], None] | None,
) -> dict[str, Any]:
    """`demos` for `cable_insert` (the same folder format; `router` instead of brick sizes)."""
    from parts_cli.backends.sim.cable import POLICY_FIELDS, CableConfig, CableSimBackend
    from parts_cli.backends.sim.cable_demonstrator import (
        CableDemoConfig,
        CableDemonstrator,
        CablePhase,
    )

    full_cable = CableConfig(router=router, evidence=False)  # type: ignore[arg-type]
    sim_config = _shortened(full_cable, deadline_s)
    backend = CableSimBackend("cable_insert", sim_config)
    config = CableDemoConfig(perturb_rate=perturb_rate)
    arm = backend.spec.arms[0]
    meta = {
        "task": "cable_insert",
        "policy_input_layout": [f"{arm}.{name}" for name in POLICY_FIELDS],
        "router": router,
        "demonstrator": config.model_dump(mode="json"),
        "phase_names": [p.value for p in CablePhase],
    }
    return _record_folder(
        out,
        backend,
        lambda seed: CableDemonstrator(backend, config, seed=seed),
        chosen,
        meta,
        on_episode,
    )


def _shortened(config: ConfigT, deadline_s: float | None) -> ConfigT:
    """`config` with episodes cut at `deadline_s` (at most the task's own deadline)."""
    if deadline_s is None:
        return config
    if not 0 < deadline_s <= config.deadline_s:
        raise InputError(f"deadline {deadline_s} s is not in (0, {config.deadline_s}]")
    return config.model_copy(update={"deadline_s": float(deadline_s)})


def _record_folder(
    out: Path,
    backend: Any,
    demonstrator_for: Callable[[int], Any],
    chosen: list[int],
    task_meta: dict[str, Any],
    on_episode: Callable[[dict[str, Any]], None] | None,
) -> dict[str, Any]:
    """Record one episode per seed into a staging folder, write meta.json (the common fields,
    then `task_meta`), put the folder in place atomically and close the backend."""
    from parts_cli.backends.sim.seeds import SEED_RANGES

    staging = staging_folder(out)  # and the stale ones of a killed `parts base demos` go
    staging.chmod(0o755)
    try:
        records = []
        for index, seed in enumerate(chosen):
            episode, summary = record_episode(backend, demonstrator_for(seed), seed)
            summary["file"] = f"episode_{index:04d}.npz"
            _write_npz(staging / summary["file"], episode)
            records.append(summary)
            if on_episode is not None:
                on_episode(summary)
        arms = backend.spec.arms
        meta = {
            "format": FORMAT,
            "task": task_meta["task"],
            "control_hz": backend.spec.control_hz,
            "deadline_s": backend.config.deadline_s,
            "action_names": backend.spec.action_names(),
            "policy_input_layout": task_meta["policy_input_layout"],
            "proprio_layout": [
                f"{a}.{n}"
                for a in arms
                for n in ("ee.x", "ee.y", "ee.z", "ee.yaw", "gripper.command", "gripper.gap")
            ],
            **{k: v for k, v in task_meta.items() if k not in ("task", "policy_input_layout")},
            "seeds": chosen,
            "seed_ranges": {k: [r.start, r.stop - 1] for k, r in SEED_RANGES.items()},
            "episodes": records,
        }
        (staging / "meta.json").write_text(strict_json(meta, str(out / "meta.json"), indent=2))
        replace_folder(staging, out)
    except BaseException as error:
        shutil.rmtree(staging, ignore_errors=True)
        if isinstance(error, OSError) and error.filename is None:  # numpy's names no file
            raise OSError(error.errno, error.strerror or str(error), str(out)) from error
        raise
    finally:
        backend.close()
    return meta


_REDO = "record the demonstrations again with `parts base demos`"


def _is_demo_folder(folder: Path) -> bool:
    """A folder that `parts base demos` wrote (its meta.json says so), and nothing foreign."""
    try:
        read_meta(folder)
    except InputError:
        return False
    return all(
        path.name == "meta.json" or (path.suffix == ".npz" and path.is_file())
        for path in folder.iterdir()
    )


def read_meta(folder: Path) -> dict[str, Any]:
    """The meta.json of a demonstration folder; a missing or foreign folder is an input error."""
    folder = settle_folder(Path(folder))
    path = folder / "meta.json"
    if not folder.is_dir():
        raise InputError(f"{folder}: no such demonstration folder")
    if not path.is_file():
        raise InputError(f"{folder}: not a demonstration folder (no meta.json)")
    try:
        meta = json.loads(path.read_bytes().decode("utf-8"))
    except json.JSONDecodeError as error:
        raise InputError(
            f"{path}:{error.lineno}:{error.colno}: invalid JSON ({error.msg})"
        ) from None
    except (OSError, ValueError, RecursionError) as error:  # not UTF-8 text, nested too deep
        raise damaged_file(path, error, "unreadable metadata", _REDO) from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected a JSON object, found {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise InputError(f"{path}: format {meta.get('format')!r} is not {FORMAT!r}")
    return dict(meta)


def load_episode(folder: Path, record: dict[str, Any]) -> Episode:
    """Load one episode listed in meta.json, checking its arrays' shapes."""
    path = Path(folder) / str(record["file"])
    if not path.is_file():
        raise InputError(f"{path}: episode file listed in meta.json is missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in ARRAYS if name not in data.files]
            if missing:
                raise InputError(f"{path}: missing array(s) {', '.join(missing)}")
            arrays = {name: data[name] for name in ARRAYS}
    except NPZ_READ_ERRORS as error:  # truncated, empty, not a zip archive
        raise damaged_file(path, error, "not a readable .npz episode", _REDO) from None
    steps = len(arrays["time"])
    for name, array in arrays.items():
        if len(array) != steps:
            raise InputError(f"{path}: {name} has {len(array)} rows, time has {steps}")
    return Episode(seed=int(record["seed"]), **arrays)


def read_demos(folder: Path) -> tuple[dict[str, Any], list[Episode]]:
    """(meta, episodes) of a demonstration folder."""
    folder = settle_folder(Path(folder))
    meta = read_meta(folder)
    return meta, [load_episode(folder, record) for record in meta["episodes"]]
