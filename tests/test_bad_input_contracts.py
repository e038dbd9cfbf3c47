"""Contracts that used to validate and then crash (or never succeed) are located problems."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.contract.load import check_contract_files
from parts_cli.contract.models import MAX_ATTEMPT_S

ROOT = Path(__file__).resolve().parents[1]
LEGO_TEXT = (ROOT / "contracts" / "lego_grasp.yaml").read_text()
SHIPPED = sorted(ROOT.glob("contracts/*.yaml")) + sorted(ROOT.glob("examples/contracts/*.yaml"))
runner = CliRunner()


def variant(tmp_path: Path, old: str, new: str) -> Path:
    """The shipped lego contract with one edit, written to a file of its own."""
    assert old in LEGO_TEXT, old
    path = tmp_path / "edited.yaml"
    path.write_text(LEGO_TEXT.replace(old, new, 1))
    return path


def problems(path: Path) -> list[str]:
    return [problem.render() for problem in check_contract_files([path]).problems]


def position_of(path: Path, needle: str) -> str:
    """`file:line:col` of the first line holding `needle` (the value's column is not checked)."""
    line = next(i for i, text in enumerate(path.read_text().splitlines(), 1) if needle in text)
    return f"{path}:{line}:"


@pytest.mark.parametrize(
    ("failure", "message"),
    [
        ("gripper.opening <= 1j cm", "literal `1j cm` is not allowed"),
        ("gripper.opening <= 1j", "literal 1j is not allowed"),
        ("ee.z <= 1e999 cm", "beyond the float range"),
        ("1e999 <= 0.02", "beyond the float range"),
        ("ee.z <= " + "9" * 400 + " cm", "beyond the float range"),
        ("1 <= 2", "`1 <= 2` reads no signal: it is always true"),
        ("true", "reads no signal: it is always true"),
        ("at_entry(ee.z) > 1 cm", None),  # a snapshot is a signal read: fine
        ("min(" + ", ".join(["ee.z"] * 65) + ") > 0 m", "min(a, b, ...) with 2 to 64 arguments"),
        ("max(" + ", ".join(["ee.z"] * 64) + ") > 0 m", None),
    ],
)
def test_bad_literals_constant_predicates_and_argument_limits(
    tmp_path: Path, failure: str, message: str | None
) -> None:
    path = variant(tmp_path, "failure: gripper.opening <= 0.02", f"failure: '{failure}'")
    found = problems(path)
    if message is None:
        assert found == []
        return
    (problem,) = found
    assert problem.startswith(position_of(path, "failure:")) and "success.failure" in problem
    assert message in problem


def test_a_complex_unit_literal_is_a_located_problem_through_the_cli(tmp_path: Path) -> None:
    path = variant(tmp_path, "failure: gripper.opening <= 0.02", "failure: ee.z <= 1j cm")
    result = runner.invoke(app, ["contract", "validate", str(path)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert f"{position_of(path, 'failure:')}12: success.failure: literal `1j cm`" in result.output


@pytest.mark.parametrize(
    ("old", "new", "field", "message"),
    [
        ("max_s: 8.0", "max_s: 1e308", "budget.max_s", f"less than or equal to {MAX_ATTEMPT_S:g}"),
        ("max_s: 8.0", "max_s: 1e999", "budget.max_s", "finite number"),
        ("max_s: 8.0", "max_steps: 10000000", "budget.max_steps", "less than or equal to 100000"),
        ("lambda_q: 10.0", "hidden: 10000000", "learner.hidden", "less than or equal to 4096"),
        ("lambda_q: 10.0", "batch_size: 100000000000", "learner.batch_size", "65536"),
        ("frames: 3", "frames: 99999999999999999999", "entry.frames", "1000"),
        ("budget_steps: 300", "budget_steps: 1000000000", "reset.budget_steps", "100000"),
        ("max_steps: 90", "max_steps: 1000000000", "reset.after_success[0].max_steps", "100000"),
        ("max_retries: 3", "max_retries: 1e400", "reset.max_retries", "valid integer"),
        ("frames: 3", "frames: true", "entry.frames", "valid integer"),
        ("frames: 3", "frames: 3.5", "entry.frames", "valid integer"),
        ("lambda_q: 10.0", 'lambda_q: "10"', "learner.lambda_q", "valid number"),
        ("lambda_q: 10.0", "lambda_q: true", "learner.lambda_q", "valid number"),
        ("max_s: 8.0", "max_s: '8'", "budget.max_s", "valid number"),
        ("{right.gripper: 0.5}", "{right.gripper: '0.5'}", "action.bounds.right.gripper", "number"),
        ("[0.0, 1.0]", "[false, 1.0]", "action.clip.right.gripper[0]", "valid number"),
        ("recurs: true", "recurs: 1", "compose.recurs", "valid boolean"),
        ("z: 0.4 cm", "z: true", "reset.after_success[0].args.z", "valid"),
    ],
)
def test_sizes_beyond_what_runs_and_values_of_the_wrong_type_are_rejected(
    tmp_path: Path, old: str, new: str, field: str, message: str
) -> None:
    path = variant(tmp_path, old, new)
    (problem,) = problems(path)
    assert f": {field}: " in problem and message in problem, problem
    assert problem.startswith(f"{path}:")


def test_numbers_written_with_an_exponent_are_numbers(tmp_path: Path) -> None:
    # YAML 1.1 reads `3e-4` as text; strict fields would then refuse it
    path = variant(tmp_path, "lambda_q: 10.0", "lambda_q: 1e1\n  learning_rate: 3e-4")
    (check,) = check_contract_files([path]).files
    assert check.ok, check.problems
    assert check.contract is not None and math.isclose(check.contract.learner.learning_rate, 3e-4)
    assert check.contract.learner.lambda_q == 10.0


@pytest.mark.parametrize(
    ("old", "new", "given"),
    [
        ("hold_s: 1.0", "hold_s: 100.0", "longer than the motion budget (8 s)"),
        ("max_s: 8.0", "max_steps: 15", "longer than the motion budget (15 steps = 0.5 s)"),
        ("hold_s: 1.0", "hold_s: 8.0", "as long as the motion budget (8 s)"),  # the hold lags
    ],
)
def test_a_hold_longer_than_the_budget_is_a_problem(
    tmp_path: Path, old: str, new: str, given: str
) -> None:
    path = variant(tmp_path, old, new)
    (problem,) = problems(path)
    assert problem.startswith(position_of(path, "hold_s:")) and "success.hold_s" in problem
    assert (
        f"{given}: the hold starts after the attempt does, so success can never happen" in problem
    )


def test_every_shipped_contract_is_still_valid() -> None:
    report = check_contract_files(SHIPPED)
    assert report.ok, [problem.render() for problem in report.problems]
    result = runner.invoke(app, ["contract", "validate", *map(str, SHIPPED)])
    assert result.exit_code == 0 and f"{len(SHIPPED)} contract(s) valid" in result.output


@pytest.mark.parametrize(
    ("new", "message"),
    [
        ("frames: " + "9" * 5000, "Exceeds the limit (4300 digits) for integer string conversion"),
        ("frames: 2001-13-01", "cannot read `2001-13-01`: month must be in 1..12"),
    ],
)
def test_a_scalar_python_cannot_convert_is_a_located_yaml_error(
    tmp_path: Path, new: str, message: str
) -> None:
    path = variant(tmp_path, "frames: 3", new)
    result = runner.invoke(app, ["contract", "validate", str(path)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert f"{position_of(path, 'frames:')}11: not valid YAML: " in result.output
    assert message in result.output


def test_a_neighbour_that_cannot_be_read_does_not_stop_a_valid_contract(tmp_path: Path) -> None:
    # the loader reads the folder's other contracts for their names; a bad one is skipped
    (tmp_path / "huge_int.yaml").write_text("name: other\nframes: " + "9" * 5000 + "\n")
    (tmp_path / "huge_file.yaml").write_text("name: big\n" + "#" * (2 << 20) + "\n")
    path = tmp_path / "lego_grasp.yaml"
    path.write_text(LEGO_TEXT)
    result = runner.invoke(app, ["contract", "validate", str(path)])
    assert result.exit_code == 0 and "Traceback" not in result.output, result.output
    assert "1 contract(s) valid" in result.output


def test_a_file_over_1_mib_is_refused_naming_the_limit(tmp_path: Path) -> None:
    path = tmp_path / "padded.yaml"
    path.write_text(LEGO_TEXT + "#" * (1 << 20) + "\n")
    result = runner.invoke(app, ["contract", "validate", str(path)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert f"{path}: larger than 1 MiB, the most a YAML file here may hold" in result.output


@pytest.mark.parametrize(
    ("old", "new", "needle", "message"),
    [
        (  # nothing is snapshotted before the entry fires
            "gripper.command <= 0.75",
            "gripper.command <= 0.75 and ee.z >= at_entry(ee.z)",
            "when:",
            "`at_entry(...)` is the value at the attempt's entry",
        ),
        (  # an expression there would leave the evidence's freshness unchecked
            "signals: [wrist.brick_held]",
            'signals: ["wrist.brick_held == true"]',
            "signals:",
            "is not one signal name",
        ),
        (  # `z: 4` would be 4 m
            "args: {z: 0.4 cm}",
            "args: {z: 4}",
            "args: {z: 4}",
            "`4` has no unit; `z` is in m",
        ),
    ],
)
def test_contract_mistakes_that_used_to_pass_are_located(
    tmp_path: Path, old: str, new: str, needle: str, message: str
) -> None:
    path = variant(tmp_path, old, new)
    found = problems(path)
    assert found and message in found[0], found
    assert found[0].startswith(position_of(path, needle)), found
