"""`--catalogue FILE` (a robot's TaskSpec as JSON): impossible rates and shadowed names are refused."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from parts_cli.catalogue import load_task_spec
from parts_cli.cli.app import app
from parts_cli.errors import InputError
from parts_cli.tasks import TASKS, get_task_spec

ROOT = Path(__file__).resolve().parents[1]
LEGO = ROOT / "contracts" / "lego_grasp.yaml"
runner = CliRunner()


def lego_catalogue() -> dict[str, Any]:
    return json.loads(get_task_spec("lego_sort").model_dump_json())


def edited(tmp_path: Path, edit: Any) -> Path:
    data = lego_catalogue()
    edit(data)
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(data))
    return path


def duplicate_first(key: str) -> Any:
    return lambda data: data[key].append(dict(data[key][0]))


@pytest.mark.parametrize(
    ("edit", "field", "message"),
    [
        (lambda d: d.update(control_hz=0), "control_hz", "greater than 0"),
        (lambda d: d.update(control_hz=-30), "control_hz", "greater than 0"),
        (lambda d: d.update(control_hz=float("nan")), "control_hz", "finite number"),
        (lambda d: d.update(deadline_s=-5), "deadline_s", "greater than 0"),
        (lambda d: d.update(deadline_s=1e9), "deadline_s", "less than or equal to 600"),
        (lambda d: d["signals"][0].update(rate_hz=-1), "signals.0.rate_hz", "greater than 0"),
        (lambda d: d["actions"][0].update(high=float("inf")), "actions.0.high", "finite"),
        (duplicate_first("signals"), "signals", "is given twice"),
        (duplicate_first("actions"), "actions", "is given twice"),
        (duplicate_first("primitives"), "primitives", "is given twice"),
        (lambda d: d.update(arms=["right", "right"]), "arms", "`right` is given twice"),
    ],
)
def test_bad_catalogues_name_the_field(tmp_path: Path, edit: Any, field: str, message: str) -> None:
    path = edited(tmp_path, edit)
    with pytest.raises(InputError) as caught:
        load_task_spec(path)
    (problem,) = caught.value.problems
    assert problem.where == str(path) and problem.field == field and message in problem.what
    assert "Value error" not in problem.what


def test_a_primitive_parameter_of_unknown_unit_is_refused(tmp_path: Path) -> None:
    path = edited(tmp_path, lambda d: d["primitives"][0]["params"][0].update(unit="zz"))
    with pytest.raises(InputError, match="not a valid task catalogue") as caught:
        load_task_spec(path)
    assert "move_ee_to(x)" in caught.value.problems[0].what


def test_a_signal_published_in_a_non_si_unit_is_refused(tmp_path: Path) -> None:
    """Predicates convert their literals to SI, never a signal's values: a signal in cm would
    compare a hundred times wrong, so the catalogue must publish metres."""
    path = edited(tmp_path, lambda d: d["signals"][0].update(unit="cm"))
    with pytest.raises(InputError, match="not a valid task catalogue") as caught:
        load_task_spec(path)
    assert "not SI" in caught.value.problems[0].what


def test_through_the_cli_exit_2_and_one_line_per_problem(tmp_path: Path) -> None:
    path = edited(tmp_path, lambda d: d.update(control_hz=0))
    result = runner.invoke(app, ["contract", "validate", str(LEGO), "--catalogue", str(path)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert f"{path}: control_hz: Input should be greater than 0" in result.output


def test_the_shipped_catalogues_are_valid_and_round_trip(tmp_path: Path) -> None:
    for name in TASKS:
        path = tmp_path / f"{name}.json"
        path.write_text(get_task_spec(name).model_dump_json())
        assert load_task_spec(path) == get_task_spec(name)
