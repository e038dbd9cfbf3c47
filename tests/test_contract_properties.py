"""Property test: a mutated example contract is either valid or a clean exit-2 error that
names the mutated field; never a traceback. The unmutated examples must all validate (so a
validator that rejects everything fails here too)."""

from __future__ import annotations

import copy
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.contract.models import Contract
from parts_cli.contract.source import Loc, format_path

CONTRACTS = Path(__file__).resolve().parents[1] / "contracts"
EXAMPLES = {
    path.name: yaml.safe_load(path.read_text()) for path in sorted(CONTRACTS.glob("*.yaml"))
}
EXAMPLES_TO_TRY = int(
    os.environ.get("PARTS_HYPOTHESIS_EXAMPLES", "100")
)  # raise it to explore more
RETYPED: list[Any] = [None, [], {}, "text", 3, -1.5, True, {"x": 1}, ["a", 2]]
REQUIRED = {name for name, field in Contract.model_fields.items() if field.is_required()}
runner = CliRunner()


def paths(node: Any, loc: Loc = ()) -> list[Loc]:
    """Every place in the document (not the root)."""
    found: list[Loc] = [loc] if loc else []
    if isinstance(node, dict):
        for key, value in node.items():
            found += paths(value, (*loc, key))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            found += paths(value, (*loc, index))
    return found


def parent_of(data: Any, loc: Loc) -> Any:
    for part in loc[:-1]:
        data = data[part]
    return data


def mutate(data: dict[str, Any], loc: Loc, how: str, draw: Any) -> list[str]:
    """Apply one mutation in place; returns the field paths it touched."""
    parent, last = parent_of(data, loc), loc[-1]
    touched = [format_path(loc)]
    if how == "delete":
        del parent[last]
    elif how == "rename" and isinstance(last, str):
        new = last + draw(st.sampled_from(["x", "_", "s", "2"]))
        parent[new] = parent.pop(last)
        touched.append(format_path((*loc[:-1], new)))
    elif how == "break" and isinstance(parent[last], str):
        text = parent[last]
        parent[last] = draw(
            st.sampled_from(
                [
                    f"{text} and",
                    f"({text}",
                    f"{text} >",
                    "ee.nothing > 1 cm",
                    f"{text} + 5 s",
                    f"__import__('os') or {text}",
                    "",
                ]
            )
        )
    elif (
        how == "number"
        and isinstance(parent[last], (int, float))
        and not isinstance(parent[last], bool)
    ):
        value = parent[last]
        parent[last] = draw(st.sampled_from([-value, 0, -1, value * 1000, 1e9, -1e-9]))
    else:  # retype
        parent[last] = draw(st.sampled_from(RETYPED))
    return touched


def related(problem_field: str, touched: list[str]) -> bool:
    for field in touched:
        if (
            problem_field == field
            or field.startswith("action.")
            and problem_field.startswith("action")
        ):
            return True
        for a, b in ((problem_field, field), (field, problem_field)):
            if a.startswith(b + ".") or a.startswith(b + "["):
                return True
    return False


@settings(
    max_examples=EXAMPLES_TO_TRY,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(st.data())
def test_mutated_contracts_are_valid_or_clean_errors_naming_the_field(data: st.DataObject) -> None:
    name = data.draw(st.sampled_from(sorted(EXAMPLES)), label="contract")
    contract = copy.deepcopy(EXAMPLES[name])
    loc = data.draw(st.sampled_from(paths(contract)), label="path")
    how = data.draw(
        st.sampled_from(["delete", "rename", "retype", "break", "number"]), label="mutation"
    )
    touched = mutate(contract, loc, how, data.draw)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / name
        path.write_text(yaml.safe_dump(contract, sort_keys=False))
        result = runner.invoke(app, ["contract", "validate", "--json", str(path)])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code in (0, 2), result.output
    assert "Traceback" not in result.output
    report = json.loads(result.stdout)
    assert report["ok"] == (result.exit_code == 0)
    if len(loc) == 1 and how in ("delete", "rename"):
        # a required field gone is an error; so is any top-level key renamed (an unknown field)
        assert result.exit_code == 2 or (how == "delete" and loc[0] not in REQUIRED), (
            loc,
            how,
            result.output,
        )
    if result.exit_code == 2:
        problems = report["files"][0]["problems"]
        fields = [problem["field"] for problem in problems]
        # A check across two fields (hold_s against the budget) names one and points at the other.
        pointed = [f for p in problems for f in touched if f in f"{p['what']} {p.get('hint', '')}"]
        assert any(related(field, touched) for field in fields) or pointed, (touched, problems)
        for problem in report["files"][0]["problems"]:
            assert problem["where"].startswith(f"{path}:"), problem


def test_unmutated_examples_validate() -> None:
    assert len(EXAMPLES) >= 2
    result = runner.invoke(
        app, ["contract", "validate", *[str(CONTRACTS / name) for name in EXAMPLES]]
    )
    assert result.exit_code == 0, result.output


def test_a_required_top_level_key_deleted_or_renamed_is_exit_2_naming_it() -> None:
    """The property test above draws these only now and then; every one, once."""
    assert {"name", "task", "entry", "action", "success", "budget"} <= REQUIRED
    for name, example in EXAMPLES.items():
        for key in sorted(REQUIRED):
            for how in ("delete", "rename"):
                contract = copy.deepcopy(example)
                value = contract.pop(key)
                if how == "rename":
                    contract[f"{key}x"] = value
                with tempfile.TemporaryDirectory() as folder:
                    path = Path(folder) / name
                    path.write_text(yaml.safe_dump(contract, sort_keys=False))
                    result = runner.invoke(app, ["contract", "validate", "--json", str(path)])
                assert result.exit_code == 2, (name, key, how, result.output)
                fields = [p["field"] for p in json.loads(result.stdout)["files"][0]["problems"]]
                assert key in fields, (name, key, how, fields)
