"""Run folders: one self-describing folder per run, its budget ledger and its history.

    runs/NAME/
      config.json          the run's TrainConfig (resolved), contracts/ (YAML + resolved JSON)
      programs/            the selector/verifier/reset programs used, with hashes
      replay/<contract>/   one file per attempt (see parts_cli.replay)
      checkpoints/         safetensors state dicts + JSON config; `current` names the latest
      state.json           budget ledger: total and spent rollout seconds, episodes
      history.json         the run's phases (online, retrain, ...)
      metrics.jsonl, tb/   per-attempt metrics; TensorBoard event files
      learning_curve.png   local success against rollout budget spent
      eval/                `parts eval`: report.md, results.png, evaluation.json, journal/
      .lock                held by the one process working in the folder (`exclusive`)
    runs/latest -> NAME    (a symlink; a `latest.txt` pointer where links are not possible)

Every file is written atomically (temporary name, fsync, `os.replace`); an evaluation's journal
is appended a fsynced line per episode instead (see parts_cli.evaluation.journal).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import json
import os
import re
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from parts_cli.errors import InputError, Problem

_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(h|m|min|s|sec)?\s*$")
_FACTORS = {"h": 3600.0, "m": 60.0, "min": 60.0, "s": 1.0, "sec": 1.0, None: 1.0}


def parse_duration(text: str, flag: str = "--budget") -> float:
    """'20m' -> 1200.0, '90s' -> 90.0, '1.5h' -> 5400.0, '45' -> 45.0 seconds."""
    match = _DURATION.match(text)
    if match is None or float(match.group(1)) <= 0:
        raise InputError(f"{flag}: {text!r} is not a positive duration (write e.g. 20m, 90s, 1h)")
    return float(match.group(1)) * _FACTORS[match.group(2)]


def fault_pause(point: str) -> None:
    """Test hook: PARTS_FAULT_PAUSE=seconds pauses inside atomic writes (kill -9 tests aim there)."""
    pause = os.environ.get("PARTS_FAULT_PAUSE")
    if pause:
        time.sleep(float(pause))


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write `data` to `path` so that a reader sees the old file or the new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(dir=path.parent, prefix=f".tmp-{path.name}-")
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data.encode() if isinstance(data, str) else data)
            stream.flush()
            fault_pause("write")
            os.fsync(stream.fileno())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def check_output(path: Path, flag: str, *, folder: bool = False) -> Path:
    """Refuse an output path that cannot be written before any work starts (exit 2): a file
    where a folder is wanted or the other way round, or a place that cannot be created."""
    if not folder and path.exists() and not path.is_dir() and not path.is_file():
        if not os.access(path, os.W_OK):  # a device or a pipe (/dev/stdout): written through
            raise InputError(f"{flag}: {path} is not writable")
        return path
    if folder and path.exists() and not path.is_dir():
        raise InputError(f"{flag}: {path} is a file, not a folder")
    if not folder and path.is_dir():
        raise InputError(f"{flag}: {path} is a folder; give a file name")
    existing = path if folder and path.exists() else path.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"{flag}: {existing} is a file, so {path} cannot be created")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"{flag}: {existing} is not writable, so {path} cannot be written")
    return path


def save_figure(figure: Any, path: Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    plt.close(figure)
    write_atomic(path, buffer.getvalue())
    return path


def _json_text(payload: Any) -> str:
    return json.dumps(payload, indent=2, default=str) + "\n"


def write_json(path: Path, payload: Any) -> None:
    write_atomic(path, _json_text(payload))


def write_output(path: Path, payload: Any) -> None:
    """A JSON file the user named (`--json`): atomically, except through a symlink, a device or
    a pipe (`/dev/stdout`), which are written through rather than replaced."""
    if path.is_symlink() or (path.exists() and not path.is_file()):
        path.write_text(_json_text(payload), encoding="utf-8")
    else:
        write_json(path, payload)


@contextlib.contextmanager
def exclusive(folder: Path, what: str) -> Iterator[None]:
    """Hold `folder/.lock` for the block: a second `parts` process working in the same folder
    is refused instead of interleaving its writes. The lock goes with the process (kill -9 too)."""
    import fcntl

    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(
                f"{folder}: another parts process is {what} there (wait for it, or stop it first)"
            ) from None
        yield


def read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def new_run_name() -> str:
    return dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def check_new_run(root: Path, name: str | None) -> str:
    """The name a new run will get; a bad or taken name is an input error."""
    name = name or new_run_name()
    if "/" in name or name.startswith(".") or name in ("", "latest", "latest.txt"):
        raise InputError(f"--run: {name!r} is not a usable run name")
    if (root / name).exists():
        problem = Problem(
            what="the run folder is already there",
            where="--run",
            hint=f"resume it with `parts train --resume {name}`, or pick another name",
        )
        raise InputError(f"run {root / name} exists", [problem])
    return name


def create_run(root: Path, name: str | None) -> Path:
    """A fresh run folder; `runs/latest` points at it. An existing name is an input error."""
    name = check_new_run(root, name)
    path = root / name
    path.mkdir(parents=True)
    point_latest(root, name)
    return path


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
        path = (
            candidate
            if candidate.is_dir() and (candidate / "config.json").exists()
            else root / name
        )
    elif (root / "latest").exists():
        path = (root / "latest").resolve()
    elif (root / "latest.txt").exists():
        path = root / (root / "latest.txt").read_text().strip()
    else:
        raise InputError(
            f"no run to resume: {root}/latest does not exist (start one with `parts train`)"
        )
    if not (path / "config.json").exists():
        raise InputError(f"{path} is not a run folder (no config.json)")
    return path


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
        state = read_json(path)
        ledger = cls(path, float(state["total_s"]), float(state["spent_s"]))
        ledger.episodes = int(state.get("episodes", 0))
        return ledger

    @property
    def left_s(self) -> float:
        return max(self.total_s - self.spent_s, 0.0)

    @property
    def exhausted(self) -> bool:
        # Charged time is a sum of control periods: allow its rounding (a microsecond of robot time).
        return self.spent_s >= self.total_s - 1e-6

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
    phases: list[dict[str, Any]] = read_json(path) if path.exists() else []
    phases = [p for p in phases if p.get("id") != phase.get("id")] + [phase]
    write_json(path, phases)
