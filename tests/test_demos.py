"""Demonstration recording: the documented folder format, atomic writes, seed ranges."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from parts_cli.backends.sim.seeds import SEED_RANGES, check_disjoint
from parts_cli.demos import demos, read_demos, read_meta
from parts_cli.errors import InputError


def test_records_episodes_in_the_documented_format(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    meta = demos(out, seeds=[3, 4], deadline_s=20.0)
    assert sorted(p.name for p in out.iterdir()) == [
        "episode_0000.npz",
        "episode_0001.npz",
        "meta.json",
    ]
    meta_read, episodes = read_demos(out)
    assert meta_read == meta and meta["seeds"] == [3, 4] and meta["brick_size"] == "demo"
    assert meta["action_names"] == ["right.x", "right.y", "right.z", "right.yaw", "right.gripper"]
    for episode in episodes:
        steps = len(episode.time)
        assert steps == 600  # 20 s at 30 Hz
        assert episode.policy_input.shape == (steps, len(meta["policy_input_layout"]))
        assert episode.actions.shape == (steps, 5) and episode.proprio.shape == (steps, 6)
        assert np.all(np.diff(episode.time) > 0)
    # the demonstrator really picks bricks: the gripper closes and at least one is placed
    assert min(episodes[0].actions[:, 4]) < 0.5
    assert sum(r["stages"]["place"][0] for r in meta["episodes"]) >= 1


def test_bad_input_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    with pytest.raises(InputError, match="not one of the demonstrations seeds"):
        demos(out, seeds=[1500])  # an evaluation seed
    with pytest.raises(InputError, match="brick-size"):
        demos(out, episodes=1, brick_size="huge")
    with pytest.raises(InputError, match="notice-distance"):
        demos(out, episodes=1, notice_distance=-0.05)
    assert not out.exists() and list(tmp_path.iterdir()) == []
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="not empty"):
        demos(out, episodes=1)
    with pytest.raises(InputError, match="is not a demonstration folder"):  # never deleted
        demos(out, episodes=1, overwrite=True)
    assert (out / "keep.txt").read_text() == "x"
    with pytest.raises(InputError, match="no such demonstration folder"):
        read_meta(tmp_path / "missing")
    with pytest.raises(InputError, match="no meta.json"):
        read_meta(out)


def test_seed_ranges_are_disjoint() -> None:
    check_disjoint()
    with pytest.raises(ValueError, match="overlap"):
        check_disjoint({"a": range(0, 10), "b": range(5, 20)})
    assert 1000 in SEED_RANGES["evaluation"] and 100_000 in SEED_RANGES["training"]


def test_the_recorded_ranges_are_the_seeds_the_commands_use() -> None:
    """meta.json records SEED_RANGES: the training episodes of every allowed --seed, and the
    review's, held-out and selection episodes, lie in the ranges it names."""
    from parts_cli.cli.train import MAX_TRAIN_SEED
    from parts_cli.evaluation.local import LOCAL_SELECTION_SEED_BASE
    from parts_cli.learner.online import EPISODE_SEED_BASE
    from parts_cli.rollout.dry_run import DRY_RUN_SEED_BASE
    from parts_cli.rollout.local_eval import HELD_OUT_SEED_BASE

    training = SEED_RANGES["training"]
    assert EPISODE_SEED_BASE in training
    assert EPISODE_SEED_BASE + 10_000 * MAX_TRAIN_SEED + 9_999 in training
    for base in (DRY_RUN_SEED_BASE, HELD_OUT_SEED_BASE, LOCAL_SELECTION_SEED_BASE):
        assert base in SEED_RANGES["held_out"]


def test_staging_left_by_a_killed_recording_is_removed_by_the_next(tmp_path: Path) -> None:
    """kill -9 of `parts base demos` leaves its staging folder; the next recording to the same
    --out removes it, and leaves a live process's staging and another folder's alone."""
    import signal
    import subprocess
    import sys
    import time

    from parts_cli.writes import staging_folder

    out = tmp_path / "demos"
    ours = staging_folder(out)  # a live writer's (this process's)
    other = staging_folder(tmp_path / "demos-2")  # another folder's
    command = [sys.executable, "-m", "parts_cli", "base", "demos", "--out", str(out)]
    child = subprocess.Popen([*command, "--episodes", "2"], stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and child.poll() is None:
            killed = set(tmp_path.glob(".tmp-demos-*")) - {ours, other}
            if killed:
                break
            time.sleep(0.02)
        assert killed, "the recording never made its staging folder"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert all(path.is_dir() for path in killed)
    demos(out, seeds=[3], deadline_s=1.0)
    assert not any(path.exists() for path in killed)  # the dead writer's: removed
    assert ours.is_dir() and other.is_dir()  # a live writer's, another folder's: left
    assert sorted(p.name for p in out.iterdir()) == ["episode_0000.npz", "meta.json"]


def test_a_full_disk_while_recording_names_the_folder_and_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from parts_cli import demos as recording
    from parts_cli.cli.app import app

    def full(path: Path, episode: object) -> None:
        raise OSError(28, "No space left on device")  # as numpy raises it: no file named

    monkeypatch.setattr(recording, "_write_npz", full)
    out = tmp_path / "d1"
    result = CliRunner().invoke(app, ["base", "demos", "--out", str(out), "--episodes", "1"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert f"No space left on device: {out}" in "".join(result.output.split("\n"))
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no staging folder left
    result = CliRunner().invoke(app, ["base", "train", "--demos", __file__, "--out", str(out)])
    assert result.exit_code == 2 and "is a file, not a demonstration folder" in result.output
