"""Writing files so that nothing recorded is ever lost, and checking output paths first.

Every file is written atomically: a temporary name beside it, fsync, `os.replace`, fsync of
the folder (`write_atomic`, `write_json`, `save_figure`); a folder that replaces a folder is
built in a `staging_folder` (which also removes those a killed writer left) and goes through
`replace_folder`, and its readers through `settle_folder`. A path the user names for
output is checked before any work starts (`check_output`) and written through where it is a
symlink, a device or a pipe (`write_output`). JSON is strict (`strict_json`): a NaN or an
infinity is an error naming where it is, never a bare `NaN` in a file.
"""

from __future__ import annotations

import glob
import io
import json
import math
import os
import re
import secrets
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from parts_cli.errors import InputError, PartsRuntimeError


def fault_pause(point: str) -> None:
    """Test hook: PARTS_FAULT_PAUSE=seconds pauses inside atomic writes (kill -9 tests aim there)."""
    pause = os.environ.get("PARTS_FAULT_PAUSE")
    if pause:
        time.sleep(float(pause))


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write `data` to `path` so that a reader sees the old file or the new one, never a part,
    also after a kill -9 or a power cut: the data is fsynced before the rename, and the folder
    after it. The file's mode follows the umask, as for a file `open()` creates."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temp, handle = _new_temp_file(path)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data.encode() if isinstance(data, str) else data)
            stream.flush()
            fault_pause("write")
            os.fsync(stream.fileno())
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)


def _new_temp_file(path: Path) -> tuple[Path, int]:
    """A new `.tmp-<name>-<random>` beside `path`, open for writing; created with mode 0o666
    so that the umask applies (`tempfile.mkstemp` would make it 0o600 whatever the umask)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    while True:
        temp = path.parent / f".tmp-{path.name}-{secrets.token_hex(4)}"
        try:
            return temp, os.open(temp, flags, 0o666)
        except FileExistsError:
            continue


def fsync_folder(folder: Path) -> None:
    """Make the entries of `folder` (a rename into it) durable."""
    try:
        handle = os.open(folder, os.O_RDONLY)
    except OSError:  # a platform where folders cannot be opened: nothing more can be done
        return
    try:
        os.fsync(handle)
    except OSError:  # a file system that does not sync folders (some network mounts)
        pass
    finally:
        os.close(handle)


def fsync_tree(folder: Path) -> None:
    """fsync every file under `folder`, then every folder, deepest first."""
    folders = [folder]
    for path in sorted(folder.rglob("*")):
        if path.is_dir() and not path.is_symlink():
            folders.append(path)
        elif path.is_file() and not path.is_symlink():
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())
    for path in reversed(folders):
        fsync_folder(path)


def aside_path(out: Path) -> Path:
    """Where `replace_folder` keeps the old `out` while the new one is renamed in. Not a
    `.tmp-*` name: after a kill between the two renames it is the only complete copy. A name
    of its own (`.old-<name>.parts-aside`), so that nothing a person called `.old-<name>` is
    ever taken for it, renamed into `out` or removed."""
    return out.parent / f".old-{out.name}.parts-aside"


def replace_folder(staging: Path, out: Path) -> None:
    """Put the complete folder `staging` at `out` so that a kill -9 at any point leaves the old
    `out` or the new one: `staging` is fsynced, the old `out` renamed aside, the new one renamed
    in, the aside copy deleted. A kill between the renames leaves only the aside copy; readers
    call `settle_folder`, which renames it back, and so does the next `replace_folder`."""
    fsync_tree(staging)
    aside = aside_path(out)
    if aside.exists() and out.exists():  # killed after the second rename: `out` is complete
        _remove(aside)
    elif aside.exists():  # killed between the renames: the aside copy is the complete one
        os.replace(aside, out)
    if out.exists() or out.is_symlink():
        os.replace(out, aside)
        fsync_folder(out.parent)
        fault_pause("replace-folder")
    try:
        os.replace(staging, out)
    except BaseException:
        if aside.exists() and not out.exists():
            os.replace(aside, out)
        raise
    fsync_folder(out.parent)
    if aside.exists() or aside.is_symlink():
        _remove(aside)


def staging_folder(out: Path) -> Path:
    """A new private folder beside `out` to build it in, for `replace_folder` to put in place:
    `.tmp-<name>-<random>.pid<this process>`. The stale ones a kill -9 of an earlier writer of
    `out` left (their owner is gone) are removed first."""
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(out)
    suffix = f".pid{os.getpid()}"  # the owner, for `remove_stale_staging`
    return Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}-", suffix=suffix, dir=out.parent))


def remove_stale_staging(out: Path) -> list[Path]:
    """Remove the staging folders of `out` (from `staging_folder`) whose owner process is gone;
    those of a live process, of another folder's name or of another form are left alone."""
    # mkdtemp's random part has no `-` or `.`: `.tmp-d1-x-<random>.pid7` is not one of `d1`'s
    pattern = re.compile(re.escape(f".tmp-{out.name}-") + r"[a-z0-9_]+\.pid(\d+)")
    removed = []
    for path in out.parent.glob(f".tmp-{glob.escape(out.name)}-*"):
        found = pattern.fullmatch(path.name)
        if found and path.is_dir() and not path.is_symlink() and not pid_alive(int(found[1])):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists here (this process counts as alive)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)  # signal 0: only asks whether it exists
    except PermissionError:  # it exists, as another user's process
        return True
    except (ProcessLookupError, OverflowError):  # none such; a number no process can have
        return False
    return True


def settle_folder(out: Path) -> Path:
    """The folder to read for `out`, a folder `replace_folder` writes: `out`, after renaming
    back the old copy a kill between its renames left aside (or that copy itself, where it
    cannot be renamed back)."""
    aside = aside_path(out)
    if out.exists() or not aside.is_dir():
        return out
    try:
        os.rename(aside, out)
    except OSError:  # a read-only place, or another reader renamed it first
        return out if out.exists() else aside
    fsync_folder(out.parent)
    return out


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def check_output(path: Path, flag: str, *, folder: bool = False, replaced: bool = False) -> Path:
    """Refuse an output path that cannot be written before any work starts (exit 2): a file
    where a folder is wanted or the other way round, or a place that cannot be created. A
    folder `replaced` whole (`replace_folder`: built beside it, renamed in) needs its parent
    writable, not itself."""
    if not folder and path.exists() and not path.is_dir() and not path.is_file():
        if not os.access(path, os.W_OK):  # a device or a pipe (/dev/stdout): written through
            raise InputError(f"{flag}: {path} is not writable")
        return path
    if folder and path.exists() and not path.is_dir():
        raise InputError(f"{flag}: {path} is a file, not a folder")
    if not folder and path.is_dir():
        raise InputError(f"{flag}: {path} is a folder; give a file name")
    existing = path if folder and not replaced and path.exists() else path.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"{flag}: {existing} is a file, so {path} cannot be created")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"{flag}: {existing} is not writable, so {path} cannot be written")
    _probe_writable(existing, path, flag)
    return path


def _probe_writable(folder: Path, path: Path, flag: str) -> None:
    """Create and remove a file in `folder`: `os.access` says yes to root everywhere, also where
    nothing can be created (/proc, a read-only mount)."""
    try:
        probe, handle = _new_temp_file(folder / ".parts-probe")
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise InputError(
            f"{flag}: {folder} is not writable ({reason}), so {path} cannot be written"
        ) from None
    os.close(handle)
    probe.unlink(missing_ok=True)


def save_figure(figure: Any, path: Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    plt.close(figure)
    write_atomic(path, buffer.getvalue())
    return path


def strict_json(payload: Any, where: str = "", **options: Any) -> str:
    """`json.dumps(payload, **options)` as strict JSON. Python's `json` writes a NaN or an
    infinity as a bare `NaN` or `Infinity`, which strict readers (jq, browsers, other languages)
    refuse: here it is a `PartsRuntimeError` naming its place in `payload` (and `where`, the
    file it was for), raised before anything is written."""
    try:
        return json.dumps(payload, allow_nan=False, **options)
    except ValueError:
        found = _non_finite(payload)
        if found is None:  # another ValueError (a circular reference): not this check's
            raise
        place, value = found
        head = f"{where}: " if where else ""
        raise PartsRuntimeError(
            f"{head}{place} is {value}, which strict JSON cannot hold; nothing was written"
        ) from None


def _non_finite(value: Any, place: str = "") -> tuple[str, float] | None:
    """The first NaN or infinity in `value` (nested dicts, lists and tuples) and its place
    (`candidates[0].scores.bc_success`), or None."""
    if isinstance(value, float) and not math.isfinite(value):
        return place or "the value", value
    if isinstance(value, dict):
        items = [(f"{place}.{key}" if place else str(key), item) for key, item in value.items()]
    elif isinstance(value, list | tuple):
        items = [(f"{place}[{index}]", item) for index, item in enumerate(value)]
    else:
        return None
    for item_place, item in items:
        found = _non_finite(item, item_place)
        if found is not None:
            return found
    return None


def _json_text(payload: Any, path: Path) -> str:
    return strict_json(payload, str(path), indent=2, default=str) + "\n"


def write_json(path: Path, payload: Any) -> None:
    """`payload` as strict JSON (`strict_json`), atomically: a NaN leaves no file behind."""
    write_atomic(path, _json_text(payload, path))


def write_output(path: Path, payload: Any) -> None:
    """A JSON file the user named (`--json`): atomically, except through a symlink, a device or
    a pipe (`/dev/stdout`), which are written through rather than replaced."""
    if path.is_symlink() or (path.exists() and not path.is_file()):
        path.write_text(_json_text(payload, path), encoding="utf-8")
    else:
        write_json(path, payload)
