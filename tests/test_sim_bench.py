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


def test_bench_bad_input_exits_2_without_traceback() -> None:
    for args in (["bench", "sim", "--steps", "5"], ["bench", "scripted", "--offset", "-0.7"],
                 ["bench", "scripted", "--first-seed", "5"]):  # fmt: skip
        result = runner.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert "Traceback" not in result.output
