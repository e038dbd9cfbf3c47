"""A run keeps its own copy of the --robot-config file (`robot_config.yaml`, made as the run
starts): `--resume` and `parts eval --run` apply the copy, whatever becomes of the file."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import logging
from pathlib import Path

import pytest
from test_robot_config_in_process import CONTRACT, box_config, driver, needs_checkpoint
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.evaluation.targets import run_target
from parts_cli.learner.train import resume_run

runner = CliRunner()
RUN_ROBOT_CONFIG = "robot_config.yaml"  # the copy in the run folder
NARROWER = "name: lab\nsafety:\n  workspace: {right.z: [0.3, 0.5]}\n"
__all__ = ["driver"]  # the fixture, used by name


def trained_run(tmp_path: Path, config: Path) -> Path:
    runs = tmp_path / "runs"
    args = ["train", "--contract", str(CONTRACT), "--backend", "lab_driver:Robot"]
    args += ["--robot-config", str(config), "--budget", "2s", "--runs-dir", str(runs)]
    result = runner.invoke(app, [*args, "--run", "r", "--quiet"])
    assert result.exit_code == 0, result.output
    return runs / "r"


def resumed_box(run: Path) -> tuple[float, float]:
    """The workspace box on right.z that `parts train --resume` would run the robot inside."""
    trainer = resume_run(run.parent, run.name, None)
    try:
        return trainer.session.backend.guard.box("right.z")  # type: ignore[attr-defined]
    finally:
        trainer.lock.release()
        trainer.session.backend.close()


def changed_warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if "has changed since" in r.getMessage()]


@needs_checkpoint
def test_resume_and_eval_apply_the_runs_copy_of_an_edited_robot_config(
    driver, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The file edited after the run started: resume and evaluation keep the limits the run
    started with (the copy wins), and say once that the file has changed."""
    config = box_config(tmp_path)  # right.z in [0.12, 0.5]
    started_with = config.read_bytes()
    run = trained_run(tmp_path, config)
    assert (run / RUN_ROBOT_CONFIG).read_bytes() == started_with
    assert not list(run.glob(".tmp-*"))
    config.write_text(NARROWER)
    with caplog.at_level(logging.WARNING, logger="parts.runs"):
        assert resumed_box(run) == (0.12, 0.5)
        target = run_target(run)
        assert target.session.backend.guard.box("right.z") == (0.12, 0.5)  # type: ignore[attr-defined]
        target.session.backend.close()
    (warning,) = changed_warnings(caplog)
    assert str(config.resolve()) in warning and str(run / RUN_ROBOT_CONFIG) in warning
    assert "\n" not in warning


@needs_checkpoint
def test_a_run_resumes_with_its_copy_when_the_file_is_gone(
    driver, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    config = box_config(tmp_path)
    run = trained_run(tmp_path, config)
    config.rename(tmp_path / "moved.yaml")
    with caplog.at_level(logging.WARNING, logger="parts.runs"):
        assert resumed_box(run) == (0.12, 0.5)
    assert changed_warnings(caplog) == []


@needs_checkpoint
def test_a_run_folder_from_before_the_copy_still_resumes_from_the_file_it_names(
    driver, tmp_path: Path
) -> None:
    """A run folder with the path only (made before runs kept a copy) reads that file."""
    config = box_config(tmp_path)
    run = trained_run(tmp_path, config)
    (run / RUN_ROBOT_CONFIG).unlink()
    config.write_text(NARROWER)
    assert resumed_box(run) == (0.3, 0.5)
