"""`--robot-config FILE` is read like a contract: no last-wins duplicate keys, no silent empty file."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.errors import InputError
from parts_cli.safety import load_robot_config
from parts_cli.tasks import get_task_spec

SPEC = get_task_spec("lego_sort")
runner = CliRunner()


def written(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "robot.yaml"
    path.write_text(text)
    return path


def rendered(path: Path) -> list[str]:
    with pytest.raises(InputError) as caught:
        load_robot_config(path, SPEC)
    return [caught.value.message] + [problem.render() for problem in caught.value.problems]


def test_a_duplicate_key_that_would_drop_a_safety_box_is_refused(tmp_path: Path) -> None:
    path = written(
        tmp_path, "name: franka\nsafety:\n  workspace: {right.x: [-0.3, 0.3]}\n  workspace: {}\n"
    )
    message, problem = rendered(path)
    assert message == f"invalid robot configuration {path}"
    assert problem.startswith(f"{path}:4:3: safety.workspace: duplicate key `workspace`")


@pytest.mark.parametrize("text", ["", "# only a comment\n"])
def test_an_empty_file_is_not_a_configuration_without_limits(tmp_path: Path, text: str) -> None:
    path = written(tmp_path, text)
    message, problem = rendered(path)
    assert message == f"{path}: empty robot configuration: no safety limits"
    assert "write `safety: {}` to run without limits" in problem
    assert load_robot_config(written(tmp_path, "safety: {}\n"), SPEC).safety.workspace == {}


def test_bad_yaml_is_one_located_line(tmp_path: Path) -> None:
    message, problem = rendered(written(tmp_path, "name: [\n"))
    assert message.endswith("not valid YAML") and "\n" not in problem
    assert problem.startswith(f"{tmp_path / 'robot.yaml'}:2:1: not valid YAML:")


def test_a_bad_field_is_located(tmp_path: Path) -> None:
    path = written(tmp_path, "name: franka\nsafety:\n  max_consecutive_reset_failures: 0\n")
    _, problem = rendered(path)
    assert problem == (
        f"{path}:3:35: safety.max_consecutive_reset_failures: "
        "input should be greater than or equal to 1"
    )


def test_robot_serve_refuses_it_with_exit_2(tmp_path: Path) -> None:
    path = written(tmp_path, "")
    result = runner.invoke(
        app, ["robot", "serve", "--token", "t", "--port", "0", "--robot-config", str(path)]
    )
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "empty robot configuration: no safety limits" in result.output


def test_an_integer_over_4300_digits_is_a_located_yaml_error(tmp_path: Path) -> None:
    digits = "9" * 5000
    path = written(tmp_path, f"name: r\nsafety:\n  max_consecutive_reset_failures: {digits}\n")
    message, problem = rendered(path)
    assert message == f"{path}: not valid YAML"
    assert problem.startswith(f"{path}:3:35: not valid YAML: cannot read `9999")
    assert "Exceeds the limit (4300 digits)" in problem
    result = runner.invoke(
        app, ["robot", "serve", "--token", "t", "--port", "0", "--robot-config", str(path)]
    )
    assert result.exit_code == 2 and "Traceback" not in result.output
