"""Run folders: one self-describing folder per run, its budget ledger and its history.

    runs/NAME/
      config.json          the run's TrainConfig (resolved), contracts/ (YAML + resolved JSON)
      robot_config.yaml    a copy of its --robot-config file (an in-process robot), made at
                           its start: what --resume and `parts eval --run` apply
      programs/            the selector/verifier/reset programs used, with hashes
      replay/<contract>/   one file per attempt (see parts_cli.replay)
      checkpoints/         safetensors state dicts + JSON config; `current` names the latest
      state.json           budget ledger: total and spent rollout seconds, episodes
      history.json         the run's phases (online, retrain, ...)
      metrics.jsonl, tb/   per-attempt metrics; TensorBoard event files
      learning_curve.png   local success against rollout budget spent
      eval/                `parts eval`: report.md, results.png, evaluation.json, journal/
      .lock                flocked by the one process working in the folder, naming it (`RunLock`)
    runs/latest -> NAME    (a symlink; a `latest.txt` pointer where links are not possible)

Every file is written atomically (`parts_cli.writes`: temporary name, fsync, `os.replace`, fsync
of the folder; a folder that replaces a folder goes through `replace_folder`); an evaluation's
journal is appended a fsynced line per episode instead (see parts_cli.evaluation.journal). Every JSON file of a run
is read through `read_run_json` (or `read_run_model`, `read_history`, `BudgetLedger.load` ...):
one that is missing, not UTF-8, not JSON or of the wrong shape is an input error naming it.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import functools
import json
import logging
import os
import re
import shutil
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, TypeVar

from pydantic import BaseModel, ValidationError

from parts_cli.errors import InputError, Problem, damaged_file
from parts_cli.writes import write_atomic, write_json

log = logging.getLogger("parts.runs")
_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(h|m|min|s|sec)?\s*$")
_FACTORS = {"h": 3600.0, "m": 60.0, "min": 60.0, "s": 1.0, "sec": 1.0, None: 1.0}


MAX_DURATION_S = 1000 * 3600.0  # 1000 h of robot time; beyond it a typo (or 9e400 = inf)


def parse_duration(text: str, flag: str = "--budget") -> float:
    """'20m' -> 1200.0, '90s' -> 90.0, '1.5h' -> 5400.0, '45' -> 45.0 seconds; at most 1000 h."""
    match = _DURATION.match(text)
    if match is None or float(match.group(1)) <= 0:
        raise InputError(f"{flag}: {text!r} is not a positive duration (write e.g. 20m, 90s, 1h)")
    seconds = float(match.group(1)) * _FACTORS[match.group(2)]  # inf for 400 nines
    if not seconds <= MAX_DURATION_S:
        shown = text.strip() if len(text.strip()) <= 24 else f"{text.strip()[:20]}..."
        raise InputError(f"{flag}: {shown!r} is longer than the limit of 1000h")
    return seconds


class RunLock:
    """A hold on `folder/.lock` (an flock) from its making until `release()`: a second `parts`
    process working in the same folder is refused (an InputError, before it reads or writes
    anything) instead of interleaving its writes. The kernel drops an flock with the process
    that holds it, kill -9 too, so a dead holder never blocks the folder.

    With `join`, a hold this process already has on the folder (`exclusive` around a library
    call, a trainer's) is shared instead of refused; the flock goes with the last holder.
    """

    _hold: _Hold | None = None  # None: released (or never taken)

    def __init__(self, folder: Path, what: str, *, join: bool = False) -> None:
        self._key = os.path.realpath(folder)
        hold = _HOLDS.get(self._key) if join else None
        if hold is None:
            hold = _Hold(_flock(folder, what))  # refused where held, by this process too
            _HOLDS[self._key] = hold
        else:
            hold.holders += 1
        self._hold = hold

    @property
    def held(self) -> bool:
        return self._hold is not None

    def release(self) -> None:
        hold, self._hold = self._hold, None
        if hold is None:
            return
        hold.holders -= 1
        if hold.holders == 0:
            hold.handle.truncate(0)  # still held: the holder's line goes, a free lock is empty
            hold.handle.close()
            if _HOLDS.get(self._key) is hold:
                del _HOLDS[self._key]

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    __del__ = release  # a holder dropped without `release()` (a trainer never run) lets go


@dataclass
class _Hold:
    handle: IO[str]  # the open `.lock`: closing it drops the flock
    holders: int = 1


_HOLDS: dict[str, _Hold] = {}  # this process's holds, by the folder's real path


def _flock(folder: Path, what: str) -> IO[str]:
    """`folder/.lock` open and flocked, naming its holder; held elsewhere: an InputError."""
    import fcntl

    folder.mkdir(parents=True, exist_ok=True)
    handle = open(folder / ".lock", "a+")  # noqa: SIM115 - open for as long as the lock is held
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        pid, _, doing = handle.read().strip().partition(" ")
        handle.close()
        holder = f"process {pid} is {doing}" if doing else "process is working"
        raise InputError(
            f"{folder}: another parts {holder} there, so this one cannot start "
            f"{what} (wait for it, or stop it first)"
        ) from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()} {what}\n")  # who holds it, for the refusal's message
    handle.flush()
    return handle


@contextlib.contextmanager
def exclusive(folder: Path, what: str) -> Iterator[None]:
    """Hold `folder/.lock` for the block (a `RunLock`; refused where any other holder has it)."""
    with RunLock(folder, what):
        yield


# What numpy raises reading a damaged .npz: truncated, empty, not a zip, a bad CRC or deflate
# stream, an array missing or not an array (see parts_cli.replay, parts_cli.demos).
NPZ_READ_ERRORS = (
    OSError,
    ValueError,
    KeyError,
    TypeError,
    EOFError,
    zipfile.BadZipFile,
    zlib.error,
    MemoryError,  # a member whose header declares a shape no memory holds
)
RUN_FILE_HINT = "restore it from a backup, or start a new run"
_SHAPES: dict[type, str] = {dict: "a JSON object", list: "a JSON list"}


def read_run_json(
    path: Path, what: str = "a run file", *, shape: type | None = None, hint: str = RUN_FILE_HINT
) -> Any:
    """The JSON that `path` (a file of a run or output folder, described by `what`) holds: a file
    that is missing, unreadable, not UTF-8, not JSON or not of `shape` is an input error naming it."""
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise damaged_file(path, ValueError("no such file"), f"{what} is missing", hint) from None
    except (OSError, ValueError, RecursionError) as error:  # not UTF-8, not JSON, nested deep
        raise damaged_file(path, error, f"{what} is damaged", hint) from None
    if shape is not None and not isinstance(data, shape):
        expected = _SHAPES.get(shape, shape.__name__)
        found = ValueError(f"expected {expected}, found {type(data).__name__}")
        raise damaged_file(path, found, f"{what} is damaged", hint)
    return data


Model = TypeVar("Model", bound=BaseModel)


def read_run_model(
    path: Path, model: type[Model], what: str = "the run's configuration", hint: str = RUN_FILE_HINT
) -> Model:
    """`path`'s JSON object as a `model`; each field that does not validate is a Problem."""
    data = read_run_json(path, what, shape=dict, hint=hint)
    try:
        return model.model_validate(data)
    except ValidationError as error:
        problems = [
            Problem(what=item["msg"], where=str(path), field=".".join(str(p) for p in item["loc"]))
            for item in error.errors()
        ]
        raise InputError(f"{path}: {what} is damaged (not a {model.__name__})", problems) from None


def run_contract_names(run_dir: Path) -> list[str]:
    """The run's contracts in order (contracts/order.json: a non-empty list of names)."""
    path = run_dir / "contracts" / "order.json"
    names = read_run_json(path, "the run's list of contracts", shape=list)
    if not names or not all(isinstance(name, str) and name for name in names):
        found = ValueError(f"expected a non-empty list of contract names, found {names!r:.80}")
        raise damaged_file(path, found, "the run's list of contracts is damaged", RUN_FILE_HINT)
    return names


RUN_ROBOT_CONFIG = "robot_config.yaml"  # the run's copy of the file --robot-config named


def run_robot_config(run_dir: Path, recorded: str | None) -> Path | None:
    """The robot configuration file a run applies (None: the run has none): its own copy,
    made as it started, so that editing or moving the file it came from (`recorded`, the path
    config.json names) changes nothing; in a run folder from before copies were made, that
    file. Where the file it came from still exists and now differs from the copy, one warning
    line says so (the copy wins)."""
    if recorded is None:
        return None
    copy = run_dir / RUN_ROBOT_CONFIG
    if not copy.is_file():
        return Path(recorded)
    try:
        changed = Path(recorded).read_bytes() != copy.read_bytes()
    except OSError:  # moved, deleted or unreadable: the copy is what there is (read as such)
        changed = False
    if changed:
        _warn_robot_config_changed(str(copy), recorded)
    return copy


@functools.cache  # once per process: a run's sessions may be opened more than once
def _warn_robot_config_changed(copy: str, recorded: str) -> None:
    log.warning(
        "warning: %s has changed since the run started; the run applies its copy, %s",
        recorded,
        copy,
    )


def read_history(run_dir: Path) -> list[dict[str, Any]]:
    """history.json's phases (none before the first phase ends): a list of JSON objects."""
    path = run_dir / "history.json"
    if not path.exists():
        return []
    phases = read_run_json(path, "the run's history", shape=list)
    if not all(isinstance(phase, dict) for phase in phases):
        found = ValueError("expected a list of JSON objects (one per phase)")
        raise damaged_file(path, found, "the run's history is damaged", RUN_FILE_HINT)
    return phases


def new_run_name() -> str:
    return dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def check_new_run(root: Path, name: str | None) -> str:
    """The name a new run will get; a bad or taken name is an input error."""
    name = new_run_name() if name is None else name
    if "/" in name or name.startswith(".") or name.strip() in ("", "latest", "latest.txt"):
        raise InputError(f"--run: {name!r} is not a usable run name")
    if (root / name).exists() and not interrupted_set_up(root / name):
        problem = Problem(
            what="the run folder is already there",
            where="--run",
            hint=f"resume it with `parts train --resume {name}`, or pick another name",
        )
        raise InputError(f"run {root / name} exists", [problem])
    return name


SETTING_UP = ".setting-up"  # in a run folder from its making until its config.json is written


def interrupted_set_up(path: Path) -> bool:
    """A folder whose `parts train` was stopped (kill -9 too) while setting the run up: no
    config.json, and the set-up's marker or nothing but the lock and staging files. Nothing
    was recorded there yet, so a new run of that name starts it over."""
    if not path.is_dir() or (path / "config.json").exists():
        return False
    names = [entry.name for entry in path.iterdir()]
    return SETTING_UP in names or all(n == ".lock" or n.startswith(".tmp-") for n in names)


def create_run(root: Path, name: str | None) -> Path:
    """A fresh run folder, marked as being set up; `runs/latest` points at it. An existing
    name is an input error, but for a set-up that was interrupted: that folder is emptied
    (under its lock, so a set-up still under way elsewhere is refused) and used again."""
    name = check_new_run(root, name)
    path = root / name
    if path.exists():
        with RunLock(path, "setting up a run"):
            for entry in path.iterdir():
                if entry.name == ".lock":
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
    path.mkdir(parents=True, exist_ok=True)
    (path / SETTING_UP).touch()
    point_latest(root, name)
    return path


def finish_set_up(path: Path) -> None:
    """The run's config.json is written: the folder is a run, no longer a set-up."""
    (path / SETTING_UP).unlink(missing_ok=True)


def point_latest(root: Path, name: str) -> None:
    """Make `runs/latest` name this run (symlink swapped atomically, else a pointer file)."""
    link = root / "latest"
    temp = root / f".latest-{os.getpid()}"
    try:
        temp.unlink(missing_ok=True)
        os.symlink(name, temp)
        os.replace(temp, link)
    except OSError:
        write_atomic(root / "latest.txt", name.encode())


def resolve_run(root: Path, name: str | None) -> Path:
    """The run folder named `name` (a name under `root` or a path), or the latest run."""
    if name:
        candidate = Path(name)
        under_root = root / name
        # a path given as such (`runs/foo`, `/data/foo`) is that path, never root/runs/foo
        path = under_root if under_root.is_dir() or len(candidate.parts) == 1 else candidate
        if candidate.is_dir() and (candidate / "config.json").exists():
            path = candidate
    elif (root / "latest").exists():
        path = (root / "latest").resolve()
    elif (root / "latest.txt").exists():
        path = root / (root / "latest.txt").read_bytes().decode(errors="replace").strip()
    else:
        raise InputError(
            f"no run yet: {root}/latest does not exist (start one with `parts train`, or name "
            "a run folder)"
        )
    if not path.is_dir():
        raise InputError(f"{path}: no such run folder")
    if interrupted_set_up(path):
        raise InputError(
            f"{path} is not a run folder: its `parts train` stopped while setting it up",
            [
                Problem(
                    what="no config.json, nothing recorded",
                    where=str(path),
                    hint=f"start it again: `parts train --contract ... --run {path.name}`",
                )
            ],
        )
    if not (path / "config.json").exists():
        raise InputError(f"{path} is not a run folder (no config.json)")
    return path


BUDGET_TOLERANCE_S = 1e-6  # robot seconds: sums of step times are not exact


class BudgetLedger:
    """Total and spent rollout budget (seconds of robot time), persisted in state.json.

    Spent time is saved after every attempt and at least every `save_every_s` of charged
    time, so a kill -9 loses at most that much of the accounting.
    """

    def __init__(
        self, path: Path, total_s: float, spent_s: float = 0.0, save_every_s: float = 1.0
    ) -> None:
        self.path = path
        self.total_s = total_s
        self.spent_s = spent_s
        self.episodes = 0
        self.save_every_s = save_every_s
        self._saved_at = spent_s

    @classmethod
    def load(cls, path: Path) -> BudgetLedger:
        """The ledger in `path`; a missing or damaged state.json is an input error naming it."""
        state = read_run_json(path, "the run's budget ledger", shape=dict)
        try:
            ledger = cls(path, float(state["total_s"]), float(state["spent_s"]))
            ledger.episodes = int(state.get("episodes", 0))
        except (KeyError, TypeError, ValueError, OverflowError) as error:
            detail = ValueError(f"missing {error}") if isinstance(error, KeyError) else error
            hint = RUN_FILE_HINT
            raise damaged_file(path, detail, "the run's budget ledger is damaged", hint) from None
        return ledger

    @property
    def left_s(self) -> float:
        return max(self.total_s - self.spent_s, 0.0)

    @property
    def exhausted(self) -> bool:
        # Charged time is a sum of control periods: allow its rounding (a microsecond of robot time).
        return self.spent_s >= self.total_s - BUDGET_TOLERANCE_S

    def charge(self, seconds: float) -> None:
        self.spent_s += seconds
        if self.spent_s - self._saved_at >= self.save_every_s:
            self.save()

    def save(self) -> None:
        write_json(
            self.path, {"total_s": self.total_s, "spent_s": self.spent_s, "episodes": self.episodes}
        )
        self._saved_at = self.spent_s


def append_history(run_dir: Path, phase: dict[str, Any]) -> None:
    """Add or replace (same `id`) one phase in history.json."""
    path = run_dir / "history.json"
    phases = [p for p in read_history(run_dir) if p.get("id") != phase.get("id")] + [phase]
    write_json(path, phases)
