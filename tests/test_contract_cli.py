"""`parts contract ...` through typer's CliRunner: exit codes, exact field paths and positions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from parts_cli.cli.app import app

ROOT = Path(__file__).resolve().parents[1]
LEGO = ROOT / "contracts" / "lego_grasp.yaml"
CABLE = ROOT / "contracts" / "cable_insert.yaml"

runner = CliRunner()

# Line numbers below refer to this text.
BROKEN = """\
name: broken_grasp
task: lego_sort
subtask: grasp
arm: right
entry:
  when: gripper.openning >= 0.8
action:
  mask: [right.gripper]
  bounds: {right.gripper: 1.5}
  clip: {right.gripper: [1.0, 0.0]}
success:
  postcondition: ee.z - at_entry(ee.z) >= 5 s
  hold_s: 1.0
budget:
  max_s: 6.0
  max_stpes: 10
reset:
  after_failure:
    - primitive: opne
"""


def invoke(*args: str):
    return runner.invoke(app, ["contract", *args])


def test_validate_valid_contracts_prints_a_summary_and_exits_0() -> None:
    result = invoke("validate", str(LEGO), str(CABLE))
    assert result.exit_code == 0, result.output
    text = " ".join(result.stdout.split())
    assert "lego_grasp" in text and "cable_insert" in text
    assert "right.gripper +/- 0.5 (normalised), clip [0, 1]" in text
    assert "right.x +/- 0.01 m" in text
    assert "held 1 s" in text and "8 s per attempt" in text and "240 steps per attempt" in text
    assert "retry in place up to 3 times" in text
    assert "2 contract(s) valid" in text
    assert "Traceback" not in result.output


def test_validate_reports_every_problem_with_position_and_field(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text(BROKEN)
    result = invoke("validate", str(path))
    assert result.exit_code == 2
    lines = result.stderr.splitlines()
    expected = [
        f"{path}:6:9: entry.when: unknown signal `gripper.openning`",
        f"{path}:9:27: action.bounds.right.gripper: bound 1.5 exceeds the coordinate's range [0, 1]",
        f"{path}:10:25: action.clip.right.gripper: clip range [1, 0] is out of order or empty",
        f"{path}:12:18: success.postcondition: unit mismatch",
        f"{path}:16:3: budget.max_stpes: unknown field (did you mean `max_steps`?)",
        f"{path}:19:18: reset.after_failure[0].primitive: unknown primitive `opne` (did you mean `open`?)",
    ]
    for line, start in zip(lines, expected, strict=False):
        assert line.startswith(start), (line, start)
    assert len(lines) == len(expected) + 1
    assert lines[-1] == "1 of 1 contract file(s) invalid, 6 problem(s)"
    assert "Traceback" not in result.output


def test_validate_json(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text(BROKEN)
    result = invoke("validate", "--json", str(LEGO), str(path))
    assert result.exit_code == 2
    payload = json.loads(result.stdout)
    assert payload["ok"] is False
    good, bad = payload["files"]
    assert good["ok"] and good["summary"]["action"][0] == {
        "coordinate": "right.gripper",
        "bound": 0.5,
        "unit": "1",
        "clip": [0.0, 1.0],
    }
    assert [p["field"] for p in bad["problems"]][:2] == [
        "entry.when",
        "action.bounds.right.gripper",
    ]
    assert bad["problems"][1]["where"] == f"{path}:9:27"
    ok = json.loads(invoke("validate", "--json", str(LEGO)).stdout)
    assert ok["ok"] is True


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ("", "the file is empty"),
        ("- name: x\n- task: y\n", "the document is a list, not a mapping"),
        ("just text\n", "the document is a str, not a mapping"),
        ("name: [unclosed\n", "not valid YAML"),
        ("a: 1\n---\nb: 2\n", "not valid YAML"),
        ("a: !!python/object:os.system x\n", "not valid YAML"),
        ("\tname: x\n", "not valid YAML"),
        ("x: &a [*a, *a]\n", "a YAML alias refers to a node that contains it"),
        (
            "a: &a [1, 2, 3, 4, 5, 6, 7, 8, 9]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
            "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
            "e: [*d, *d, *d, *d, *d, *d, *d, *d, *d]\n",
            "too large",
        ),
    ],
)
def test_bad_files_exit_2_without_traceback(tmp_path: Path, content: str, fragment: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(content)
    result = invoke("validate", str(path))
    assert result.exit_code == 2
    assert result.stderr.startswith(f"{path}")
    assert fragment in result.stderr
    assert "Traceback" not in result.output


def test_unreadable_inputs_exit_2(tmp_path: Path) -> None:
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00name")
    for target, fragment in [
        (tmp_path, "is a directory"),
        (tmp_path / "missing.yaml", "no such file"),
        (binary, "not UTF-8"),
    ]:
        result = invoke("validate", str(target))
        assert result.exit_code == 2, result.output
        assert fragment in result.stderr
        assert "Traceback" not in result.output


def test_validate_with_a_catalogue_file(tmp_path: Path) -> None:
    from parts_cli.tasks import get_task_spec

    catalogue = tmp_path / "robot.json"
    catalogue.write_text(get_task_spec("lego_sort").model_dump_json())
    assert invoke("validate", "--catalogue", str(catalogue), str(LEGO)).exit_code == 0
    catalogue.write_text("{not json")
    result = invoke("validate", "--catalogue", str(catalogue), str(LEGO))
    assert result.exit_code == 2 and "not a valid task catalogue" in result.output


def test_schema_and_docs_are_written_and_checked(tmp_path: Path) -> None:
    schema, docs = tmp_path / "s" / "contract.schema.json", tmp_path / "d" / "reference.md"
    assert invoke("schema", "--out", str(schema)).exit_code == 0
    assert json.loads(schema.read_text())["title"] == "Contract"
    assert json.loads(schema.read_text())["properties"]["task"]["enum"] == [
        "cable_insert",
        "lego_sort",
    ]
    assert invoke("schema", "--out", str(schema), "--check").exit_code == 0
    assert invoke("docs", "--out", str(docs)).exit_code == 0
    assert "`hold_s`" in docs.read_text()
    docs.write_text("stale")
    stale = invoke("docs", "--out", str(docs), "--check")
    assert stale.exit_code == 1 and f"parts contract docs --out {docs}" in stale.output
    missing = invoke("schema", "--out", str(tmp_path / "none.json"), "--check")
    assert missing.exit_code == 2 and "does not exist" in missing.output
