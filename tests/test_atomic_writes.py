"""Atomic writes: file modes follow the umask, and a folder replaced by a folder is the old or
the new one whatever point a kill -9 (or a failure) comes at."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from parts_cli import writes
from parts_cli.demos import FORMAT as DEMOS_FORMAT
from parts_cli.demos import read_meta
from parts_cli.errors import PartsRuntimeError
from parts_cli.policy.base import load_base_policy, save_checkpoint
from parts_cli.writes import aside_path, replace_folder, settle_folder, write_atomic


def folder_with(path: Path, text: str) -> Path:
    path.mkdir(parents=True)
    (path / "data.txt").write_text(text)
    return path


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_write_atomic_mode_follows_the_umask(tmp_path: Path, umask: int, mode: int) -> None:
    previous = os.umask(umask)
    try:
        write_atomic(tmp_path / "state.json", "{}\n")
        write_atomic(tmp_path / "state.json", "{}\n")  # replacing, too
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "state.json").stat().st_mode) == mode
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_kill_between_the_renames_leaves_the_old_folder(tmp_path: Path) -> None:
    out = folder_with(tmp_path / "out", "old")
    staging = folder_with(tmp_path / ".tmp-out-1", "new")
    code = "import sys, pathlib; from parts_cli.writes import replace_folder; replace_folder(*map(pathlib.Path, sys.argv[1:]))"
    env = {**os.environ, "PARTS_FAULT_PAUSE": "30"}  # pauses between the two renames
    child = subprocess.Popen([sys.executable, "-c", code, str(staging), str(out)], env=env)
    try:
        deadline = time.monotonic() + 20
        while not aside_path(out).exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert aside_path(out).exists() and not out.exists()
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert not aside_path(out).name.startswith(".tmp-")  # run-folder cleanup must not drop it
    assert settle_folder(out) == out and (out / "data.txt").read_text() == "old"
    replace_folder(staging, out)  # the next write goes through and leaves nothing aside
    assert (out / "data.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_leftover_aside_copy_is_restored_by_the_next_replace(tmp_path: Path) -> None:
    out = tmp_path / "out"
    folder_with(aside_path(out), "old")  # a kill came between the renames
    replace_folder(folder_with(tmp_path / ".tmp-out-2", "new"), out)
    assert (out / "data.txt").read_text() == "new" and not aside_path(out).exists()


@pytest.fixture(scope="module")
def shipped():  # type: ignore[no-untyped-def]
    return load_base_policy()


def save_tagged(policy, out: Path, tag: str) -> None:  # type: ignore[no-untyped-def]
    config = policy.config.model_copy(update={"training": {"tag": tag}})
    save_checkpoint(config, policy.net, out)


def test_base_checkpoint_survives_a_failure_between_the_renames(
    shipped, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "base"
    save_tagged(shipped, out, "old")
    real_replace = os.replace

    def fail_second_rename(source, target) -> None:  # type: ignore[no-untyped-def]
        if Path(source).name.startswith(".tmp-base-") and Path(target) == out:
            raise OSError("disk gone")
        real_replace(source, target)

    monkeypatch.setattr(writes.os, "replace", fail_second_rename)
    with pytest.raises(OSError, match="disk gone"):
        save_tagged(shipped, out, "new")
    monkeypatch.undo()
    assert load_base_policy(out).config.training == {"tag": "old"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["base"]


def test_base_checkpoint_left_aside_by_a_kill_is_loaded(shipped, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "base"
    save_tagged(shipped, out, "old")
    os.replace(out, aside_path(out))  # what a kill between the renames leaves
    assert load_base_policy(out).config.training == {"tag": "old"}
    save_tagged(shipped, out, "new")
    assert load_base_policy(out).config.training == {"tag": "new"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["base"]


def test_demos_left_aside_by_a_kill_are_read(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    aside = aside_path(out)
    aside.mkdir()
    (aside / "meta.json").write_text(json.dumps({"format": DEMOS_FORMAT, "episodes": []}))
    assert read_meta(out)["format"] == DEMOS_FORMAT
    assert (out / "meta.json").is_file() and not aside.exists()


def test_only_staging_of_the_same_folder_with_a_dead_owner_is_stale(tmp_path: Path) -> None:
    import tempfile

    live = writes.staging_folder(tmp_path / "d1")  # this process's
    code = "import sys, pathlib; from parts_cli.writes import staging_folder; print(staging_folder(pathlib.Path(sys.argv[1])))"
    made = {
        name: Path(subprocess.check_output([sys.executable, "-c", code, str(tmp_path / name)], text=True).strip())
        for name in ("d1", "d1-2")
    }  # fmt: skip  # each by a process that has ended since
    unnamed = Path(tempfile.mkdtemp(prefix=".tmp-d1-", dir=tmp_path))  # no owner recorded
    assert all(path.is_dir() for path in made.values())
    assert writes.remove_stale_staging(tmp_path / "d1") == [made["d1"]]
    assert not made["d1"].exists()
    assert made["d1-2"].is_dir() and live.is_dir() and unnamed.is_dir()  # not d1's, or not stale
    assert writes.remove_stale_staging(tmp_path / "d1-2") == [made["d1-2"]]


def test_a_persons_old_folder_beside_the_output_is_left_alone(tmp_path: Path) -> None:
    """`.old-results` is a name a person may use: neither settling `results` nor replacing it
    renames that folder in or removes it; only the writer's own aside copy is taken."""
    out = tmp_path / "results"
    mine = folder_with(tmp_path / ".old-results", "notes")
    assert settle_folder(out) == out and not out.exists()
    replace_folder(folder_with(tmp_path / "staging", "new"), out)
    replace_folder(folder_with(tmp_path / "staging2", "newer"), out)
    assert (out / "data.txt").read_text() == "newer"
    assert (mine / "data.txt").read_text() == "notes"


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_a_record_with_a_non_finite_number_is_refused_and_nothing_is_written(
    tmp_path: Path, value: float
) -> None:
    """Strict JSON has no NaN or Infinity: the write is refused by name before any byte goes
    to disk, a new file is not made, an old one is kept, and no `.tmp-*` is left beside it."""
    record = {"policies": {"base": {"episodes": [{"progress": 0.5}, {"progress": value}]}}}
    new, old = tmp_path / "new.json", tmp_path / "old.json"
    writes.write_json(old, {"progress": 0.5})
    for path in (new, old):
        for write in (writes.write_json, writes.write_output):
            with pytest.raises(PartsRuntimeError) as refused:
                write(path, record)
            assert refused.value.message == (
                f"{path}: policies.base.episodes[1].progress is {value}, which strict JSON "
                "cannot hold; nothing was written"
            )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.json"]
    assert json.loads(old.read_text()) == {"progress": 0.5}


def test_strict_json_keeps_null_and_writes_finite_numbers() -> None:
    """A rate of no trials is null, as before; the text is what `json.dumps` writes."""
    record = {"success_rate": None, "attempts": 0, "ci95": [0.1, 0.9]}
    assert writes.strict_json(record, indent=2) == json.dumps(record, indent=2)
    assert "NaN" not in writes.strict_json({"rate": None})
