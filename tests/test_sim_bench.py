"""`parts bench sim` and `parts bench scripted` through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from parts_cli.cli.app import app

runner = CliRunner()


def test_bench_sim_prints_the_table_and_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    result = runner.invoke(
        app, ["bench", "sim", "--steps", "60", "--repeats", "1", "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "env control steps/s" in result.output and "wrist evidence per frame" in result.output
    figures = json.loads(out.read_text())
    assert figures["steps"] == 60
    # Figures, not wall-clock verdicts: which of two timings wins depends on the machine's load.
    assert all(figures[key] > 0 for key in ("physics_steps_per_s", "env_steps_per_s",
               "evidence_ms_per_frame", "render_ms_per_frame"))  # fmt: skip
    ratio = figures["env_steps_per_s"] / figures["physics_control_steps_per_s"]
    assert figures["env_to_physics_ratio"] == pytest.approx(ratio)
    # The PARTS runtime timed over one whole episode with the contract active: its own time is
    # what is left of the wall time once the backend's and the base policy's are taken out.
    runtime = figures["runtime"]
    assert runtime["control_steps"] == 150 * 30 and runtime["attempts"] > 0
    own_s = runtime["wall_s"] - runtime["backend_s"] - runtime["base_policy_s"]
    assert runtime["runtime_us_per_step"] == pytest.approx(own_s / 4500 * 1e6)
    assert "PARTS runtime per control step (1 episode," in result.output
    quick = runner.invoke(
        app, ["bench", "sim", "--steps", "60", "--repeats", "1", "--episodes", "0"]
    )
    assert quick.exit_code == 0 and "PARTS runtime" not in quick.output


def test_bench_sim_times_the_cable_scene_and_its_runtime(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    args = ["bench", "sim", "--task", "cable_insert", "--steps", "60", "--repeats", "1"]
    result = runner.invoke(app, [*args, "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "bench sim: cable_insert" in result.output
    figures = json.loads(out.read_text())
    assert figures["task"] == "cable_insert" and figures["steps"] == 60
    assert all(figures[key] > 0 for key in ("physics_steps_per_s", "env_steps_per_s",
               "evidence_ms_per_frame", "render_ms_per_frame"))  # fmt: skip
    # one whole episode with the cable contract: up to its 60 s deadline, the insert attempted
    runtime = figures["runtime"]
    assert 0 < runtime["control_steps"] <= 60 * 30 and runtime["attempts"] >= 1


def test_bench_bad_input_exits_2_without_traceback() -> None:
    for args, fragment in (
        (["bench", "sim", "--steps", "5"], "greater than or equal to 30"),
        (["bench", "scripted", "--offset", "-0.7"], "-0.7 is outside the residual's bound"),
        (["bench", "sim", "--task", "lego"], "unknown task 'lego'"),
        (["bench", "sim", "--task", "earbud_case"], "unknown task 'earbud_case'"),
        (["bench", "scripted", "--first-seed", "5"], "seed 5 is not one of the evaluation seeds"),
        (["bench", "scripted", "--pad-compliance", "0"], "is not in (0, 100]"),
        (["bench", "scripted", "--offset", "-0.2", "--offset", "0.6"],
         "0.6 is outside the residual's bound"),
    ):  # fmt: skip
        result = runner.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert "Traceback" not in result.output
        flat = " ".join(result.output.replace("│", " ").split())  # typer's box unwrapped too
        assert fragment in flat, (args, result.output)


def test_bench_scripted_sweeps_constant_corrections_with_a_row_each() -> None:
    """One episode per row: the shifted and correct closures, then one row per --offset, with
    the grasps split by brick size, on compliant pads."""
    args = "bench scripted --episodes 1 --offset -0.1 --offset -0.3 --pad-compliance 0.2"
    result = runner.invoke(app, args.split(), env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "pads on 0.2 N m/rad hinges" in result.output
    labels = ("shifted ", "correct", "shifted-0.10", "shifted-0.30", "grasp 2.6", "grasp 2.3")
    for label in labels:
        assert label in result.output
    rows = [line for line in result.output.splitlines() if line.startswith("│ ")]
    assert len(rows) == 4
    # the correct closure sorts (nearly) every brick of the episode
    assert float(rows[1].split("│")[-2]) >= 0.9
