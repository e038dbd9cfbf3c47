"""Loading contracts: the example contracts, every semantic check, positions and the public API."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from parts_cli.catalogue import load_task_spec
from parts_cli.contract.load import check_contract_files, load_contract, load_contracts
from parts_cli.contract.models import Contract
from parts_cli.errors import InputError
from parts_cli.tasks import get_task_spec

CONTRACTS = Path(__file__).resolve().parents[1] / "contracts"
EXAMPLES = sorted(CONTRACTS.glob("*.yaml"))
# contract variants kept beside the defaults (the paper's, the open entry): they validate too
VARIANTS = sorted((CONTRACTS.parent / "examples" / "contracts").glob("*.yaml"))


def write(tmp_path: Path, data: dict, name: str = "c.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def lego() -> dict:
    return yaml.safe_load((CONTRACTS / "lego_grasp.yaml").read_text())


def problems(tmp_path: Path, data: dict) -> dict[str, str]:
    """field path -> what, for a contract given as data."""
    report = check_contract_files([write(tmp_path, data)])
    assert not report.ok
    return {problem.field: problem.what for problem in report.problems}


def test_there_are_examples_and_each_starts_with_the_schema_comment() -> None:
    assert {path.name for path in EXAMPLES} >= {"lego_grasp.yaml", "cable_insert.yaml"}
    for path in EXAMPLES:
        first = path.read_text().splitlines()[0]
        assert first == "# yaml-language-server: $schema=../schema/contract.schema.json"
    assert {path.name for path in VARIANTS} >= {"lego_grasp_paper.yaml"}
    for path in VARIANTS:
        first = path.read_text().splitlines()[0]
        assert first == "# yaml-language-server: $schema=../../schema/contract.schema.json"


@pytest.mark.parametrize("path", EXAMPLES + VARIANTS, ids=lambda p: p.name)
def test_every_example_contract_validates(path: Path) -> None:
    contract = load_contract(path)
    assert isinstance(contract, Contract)


def test_lego_grasp_is_the_papers_contract() -> None:
    contract = load_contract(CONTRACTS / "lego_grasp.yaml")
    assert (contract.task, contract.subtask, contract.arm) == ("lego_sort", "grasp", "right")
    assert contract.action.mask == ["right.gripper"]
    assert contract.action.bounds == {"right.gripper": 0.5}
    assert contract.action.clip == {"right.gripper": (0.0, 1.0)}
    assert "ee.z - at_entry(ee.z) >= 5 cm" in contract.success.postcondition
    assert "wrist.brick_held" in contract.success.postcondition
    assert contract.success.hold_s == 1.0
    assert contract.success.evidence.signals == ["wrist.brick_held"]
    assert [step.primitive for step in contract.reset.after_success][:2] == [
        "lower_until_contact",
        "open",
    ]
    assert [step.primitive for step in contract.reset.after_failure] == ["open"]
    assert contract.reset.retry_in_place
    assert contract.evaluation.handoff == "base"
    assert contract.compose.recurs


def test_lego_grasp_signals_are_in_the_lego_sort_catalogue() -> None:
    from parts_cli.contract.predicate import compile_expression

    contract = load_contract(CONTRACTS / "lego_grasp.yaml")
    spec = get_task_spec("lego_sort")
    published = {f"right.{s.name}" if s.per_arm else s.name for s in spec.signals}
    texts = [contract.entry.when, contract.success.postcondition, *contract.success.gates]
    for text in texts:
        assert compile_expression(text, spec, "right").signals <= published


def test_cable_insert_uses_a_translation_mask() -> None:
    contract = load_contract(CONTRACTS / "cable_insert.yaml")
    assert contract.action.mask == ["right.x", "right.y"]
    assert all(bound == pytest.approx(0.01) for bound in contract.action.bounds.values())
    assert contract.success.gates and "gripper.opening" in contract.success.gates[0]


@pytest.mark.parametrize(
    ("change", "field", "fragment"),
    [
        (lambda d: d.update(task="lego_sorting"), "task", "unknown task"),
        (lambda d: d.update(arm="left"), "arm", "no arm `left`"),
        (lambda d: d.update(subtask="place"), "subtask", "no subtask"),
        (lambda d: d["entry"].update(when="ee.zz > 1 cm"), "entry.when", "unknown signal `ee.zz`"),
        (lambda d: d["entry"].update(when="ee.z > 1 s"), "entry.when", "unit mismatch"),
        (lambda d: d["entry"].update(when="ee.z"), "entry.when", "not a condition"),
        (lambda d: d["entry"].update(frames=0), "entry.frames", "greater than or equal to 1"),
        (lambda d: d["entry"].update(extra=1), "entry.extra", "unknown field"),
        (
            lambda d: d["action"].update(mask=["right.grip"]),
            "action.mask[0]",
            "not an action coordinate",
        ),
        (lambda d: d["action"].update(mask=[]), "action.mask", "empty"),
        (
            lambda d: d["action"]["bounds"].update({"right.gripper": 0.0}),
            "action.bounds.right.gripper",
            "not positive",
        ),
        (
            lambda d: d["action"]["bounds"].update({"right.gripper": 1.5}),
            "action.bounds.right.gripper",
            "exceeds",
        ),
        (
            lambda d: d["action"]["bounds"].update({"right.x": 0.01}),
            "action.bounds.right.x",
            "not in the mask",
        ),
        (lambda d: d["action"].update(bounds={}), "action.bounds.right.gripper", "has no bound"),
        (
            lambda d: d["action"]["clip"].update({"right.gripper": [1.0, 0.0]}),
            "action.clip.right.gripper",
            "out of order",
        ),
        (
            lambda d: d["action"]["clip"].update({"right.gripper": [-0.5, 1.0]}),
            "action.clip.right.gripper",
            "leaves",
        ),
        (lambda d: d["action"].update(smoothing=1.0), "action.smoothing", "less than 1"),
        (lambda d: d["success"].update(hold_s=0), "success.hold_s", "not positive"),
        (lambda d: d["success"].update(hold_s=-1), "success.hold_s", "greater than or equal to 0"),
        (
            lambda d: d["success"].update(gates=["gripper.opening <"]),
            "success.gates[0]",
            "does not parse",
        ),
        (
            lambda d: d["success"]["evidence"].update(max_age_s=0),
            "success.evidence.max_age_s",
            "greater than 0",
        ),
        (
            lambda d: d["success"]["evidence"].update(signals=["wrist.brick_hold"]),
            "success.evidence.signals[0]",
            "unknown signal",
        ),
        (lambda d: d.update(budget={}), "budget", "no motion budget"),
        (lambda d: d.update(budget={"max_s": -1}), "budget.max_s", "greater than 0"),
        (lambda d: d.update(budget={"max_steps": 0}), "budget.max_steps", "greater than 0"),
        (
            lambda d: d["reset"]["after_failure"][0].update(primitive="opne"),
            "reset.after_failure[0].primitive",
            "unknown primitive",
        ),
        (
            lambda d: d["reset"]["after_success"][0].update(args={}),
            "reset.after_success[0].args.z",
            "needs argument `z`",
        ),
        (
            lambda d: d["reset"]["after_success"][0]["args"].update(w=1),
            "reset.after_success[0].args.w",
            "no argument `w`",
        ),
        (
            lambda d: d["reset"]["after_success"][0]["args"].update(z="1 s"),
            "reset.after_success[0].args.z",
            "unit mismatch",
        ),
        (
            lambda d: d["reset"]["after_success"][0]["args"].update(z="at_entry(ee.zz)"),
            "reset.after_success[0].args.z",
            "unknown signal",
        ),
        (
            lambda d: d["reset"].update(max_retries=-1),
            "reset.max_retries",
            "greater than or equal to 0",
        ),
        (lambda d: d["reset"].update(budget_steps=0), "reset.budget_steps", "greater than 0"),
        (
            lambda d: d["reset"].update(fallback="pray"),
            "reset.fallback",
            "'human', 'restage' or 'stop'",
        ),
        (
            lambda d: d["evaluation"].update(handoff="residual"),
            "evaluation.handoff",
            "'base' or 'stop'",
        ),
        (lambda d: d.update(labels="maybe"), "labels", "'auto' or 'review'"),
        (
            lambda d: d.update(learner={"reference_dropout": 1.5}),
            "learner.reference_dropout",
            "less than or equal to 1",
        ),
        (lambda d: d.update(learner={"gamma": 0}), "learner.gamma", "greater than 0"),
        (
            lambda d: d.update(learner={"policy_delay": 0}),
            "learner.policy_delay",
            "greater than or equal to 1",
        ),
        (
            lambda d: d["compose"].update(requires=["lego_place"]),
            "compose.requires[0]",
            "not among the contracts",
        ),
        (
            lambda d: d["compose"].update(requires=["lego_grasp"]),
            "compose.requires[0]",
            "cannot require itself",
        ),
        (lambda d: d.pop("budget"), "budget", "required field is missing"),
        (lambda d: d.update(name="Lego Grasp"), "name", "pattern"),
    ],
)
def test_each_check_names_its_field(tmp_path: Path, change, field: str, fragment: str) -> None:
    data = lego()
    change(data)
    found = problems(tmp_path, data)
    assert field in found, found
    assert fragment in found[field]


def test_all_problems_of_a_file_are_collected(tmp_path: Path) -> None:
    data = lego()
    data["entry"]["frames"] = 0  # structural error in `entry` ...
    data["entry"]["when"] = "ee.zz > 1 cm"  # ... does not hide the semantic one beside it
    data["action"]["bounds"]["right.gripper"] = 2.0
    data["reset"]["max_retries"] = -1
    data["reset"]["after_failure"][0]["primitive"] = "opne"
    found = problems(tmp_path, data)
    assert {
        "entry.frames",
        "entry.when",
        "action.bounds.right.gripper",
        "reset.max_retries",
        "reset.after_failure[0].primitive",
    } <= set(found)


def test_positions_are_line_and_column_of_the_value(tmp_path: Path) -> None:
    text = (
        (CONTRACTS / "lego_grasp.yaml")
        .read_text()
        .replace("{right.gripper: 0.5}", "{right.gripper: 5.0}")
    )
    path = tmp_path / "lego.yaml"
    path.write_text(text)
    (problem,) = check_contract_files([path]).problems
    line = next(i for i, row in enumerate(text.splitlines(), 1) if "{right.gripper: 5.0}" in row)
    column = text.splitlines()[line - 1].index("5.0") + 1
    assert problem.where == f"{path}:{line}:{column}"
    assert problem.field == "action.bounds.right.gripper"


def test_load_contract_raises_with_every_problem(tmp_path: Path) -> None:
    data = lego()
    data["arm"] = "rigth"
    data["budget"] = {}
    with pytest.raises(InputError) as caught:
        load_contract(write(tmp_path, data))
    assert {problem.field for problem in caught.value.problems} == {"arm", "budget"}
    assert "did you mean `right`?" in caught.value.problems[0].hint


def test_requires_is_checked_across_the_contracts_given(tmp_path: Path) -> None:
    first, second = lego(), lego()
    second["name"], second["compose"] = "lego_lift", {"requires": ["lego_grasp"]}
    folder_a, folder_b = tmp_path / "a", tmp_path / "b"
    folder_a.mkdir(), folder_b.mkdir()
    path_first, path_second = write(folder_a, first), write(folder_b, second)
    with pytest.raises(InputError) as caught:
        load_contract(path_second)  # alone, in a folder without lego_grasp
    assert [p.field for p in caught.value.problems] == ["compose.requires[0]"]
    contracts = load_contracts([path_first, path_second])
    assert [c.name for c in contracts] == ["lego_grasp", "lego_lift"]
    write(folder_b, first, "grasp.yaml")  # a contract in the same folder counts too
    assert load_contract(path_second).compose.requires == ["lego_grasp"]


def test_duplicate_contract_names_are_an_error(tmp_path: Path) -> None:
    path_a, path_b = write(tmp_path, lego(), "a.yaml"), write(tmp_path, lego(), "b.yaml")
    report = check_contract_files([path_a, path_b])
    assert not report.ok
    assert [p.field for p in report.problems] == ["name"]


def test_duplicate_yaml_keys_are_reported(tmp_path: Path) -> None:
    path = tmp_path / "dup.yaml"
    path.write_text((CONTRACTS / "lego_grasp.yaml").read_text() + "labels: review\n")
    (problem,) = check_contract_files([path]).problems
    assert problem.field == "labels" and "duplicate key" in problem.what


def test_keys_are_names_as_written_and_merge_keys_are_refused(tmp_path: Path) -> None:
    shipped = (CONTRACTS / "lego_grasp.yaml").read_text()
    lines = len(shipped.splitlines())
    cases = (
        # a number as a key is the name "1", reported at its own line, not the document's start
        (shipped + "1: x\n", f":{lines + 1}:1: 1: unknown field"),
        (shipped.replace("  max_s: 8.0", "  max_s: 8.0\n  yes: 3"), "budget.yes: unknown field"),
        (shipped + "? [a, b]\n: 3\n", "a key must be a name, not a list"),
        (
            shipped.replace("budget:\n", "budget: &b\n").replace(
                "evaluation:\n", "evaluation:\n  <<: *b\n"
            ),
            "merge keys (`<<`) are not supported",
        ),
    )
    for index, (text, expected) in enumerate(cases):
        path = tmp_path / f"k{index}.yaml"
        path.write_text(text)
        report = check_contract_files([path])
        rendered = [problem.render() for problem in report.problems]
        assert len(rendered) == 1 and expected in rendered[0], rendered


def test_a_catalogue_file_replaces_the_registry(tmp_path: Path) -> None:
    spec = get_task_spec("lego_sort")
    data = json.loads(spec.model_dump_json())
    data["signals"] = [s for s in data["signals"] if s["name"] != "wrist.brick_held"]
    catalogue = tmp_path / "robot.json"
    catalogue.write_text(json.dumps(data))
    robot = load_task_spec(catalogue)
    report = check_contract_files([CONTRACTS / "lego_grasp.yaml"], robot)
    fields = {p.field for p in report.problems}
    assert {"success.postcondition", "success.evidence.signals[0]"} <= fields
    other = check_contract_files([CONTRACTS / "lego_grasp.yaml"], get_task_spec("cable_insert"))
    assert "task" in {p.field for p in other.problems}


def test_a_bad_catalogue_file_is_an_input_error(tmp_path: Path) -> None:
    catalogue = tmp_path / "robot.json"
    catalogue.write_text('{"name": "x"}')
    with pytest.raises(InputError) as caught:
        load_task_spec(catalogue)
    assert "arms" in {p.field for p in caught.value.problems}
    with pytest.raises(InputError):
        load_task_spec(tmp_path / "missing.json")


def test_requires_cycles_and_equal_priorities_are_errors(tmp_path: Path) -> None:
    first, second = lego(), lego()
    first["compose"] = {"requires": ["lego_lift"], "alternatives": "grasps", "priority": 1}
    second["name"] = "lego_lift"
    second["compose"] = {"requires": ["lego_grasp"], "alternatives": "grasps", "priority": 1}
    report = check_contract_files(
        [write(tmp_path, first, "a.yaml"), write(tmp_path, second, "b.yaml")]
    )
    fields = [(Path(p.where).name.split(":")[0], p.field) for p in report.problems]
    assert ("a.yaml", "compose.requires") in fields and ("b.yaml", "compose.requires") in fields
    assert ("b.yaml", "compose.priority") in fields
    cycle = next(p for p in report.problems if p.field == "compose.requires")
    assert "lego_grasp -> lego_lift -> lego_grasp" in cycle.what
    assert cycle.where.split(":")[-2].isdigit()  # file:line:col


def test_a_comment_folded_into_an_expression_is_refused_at_its_line(tmp_path: Path) -> None:
    """`# ...` on a line of a `>` block is part of the folded text, and would silently drop
    every clause after it: exit 2 at the expression, not an entry that fires everywhere."""
    text = (CONTRACTS / "lego_grasp.yaml").read_text()
    old = "    gripper.command <= 0.75 and ee.height <= 6 cm"
    assert old in text
    path = tmp_path / "commented.yaml"
    path.write_text(
        text.replace(old, "    gripper.command <= 0.75  # closing\n    and ee.height <= 6 cm")
    )
    with pytest.raises(InputError) as caught:
        load_contract(path)
    rendered = caught.value.problems[0].render()
    assert rendered.startswith(f"{path}:") and "comment inside the expression" in rendered
