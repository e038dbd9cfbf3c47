"""Unit tests of the predicate compiler: values, units, snapshots, names, errors."""

from __future__ import annotations

import math

import pytest

from parts_cli.contract.predicate import compile_expression, snapshot_keys
from parts_cli.errors import InputError, PartsRuntimeError
from parts_cli.tasks import get_task_spec

LEGO = get_task_spec("lego_sort")
SIGNALS = {
    "right.ee.z": 0.10,
    "right.ee.x": 0.20,
    "right.ee.y": -0.05,
    "right.gripper.opening": 0.9,
    "wrist.brick_held": 1.0,
    "wrist.brick_centered": 0.0,
    "brick.lift_height": 0.04,
    "task.time": 2.0,
}


def compile_lego(text: str):
    return compile_expression(
        text, LEGO, "right", contract="lego_grasp", field="success.postcondition"
    )


def problem_of(text: str):
    with pytest.raises(InputError) as caught:
        compile_lego(text)
    (problem,) = caught.value.problems
    assert problem.field == "success.postcondition"
    return problem


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("ee.z >= 5 cm", True),
        ("ee.z >= 50 cm", False),
        ("ee.z > 99 mm and ee.z < 101 mm", True),
        ("0 m < ee.z < 1 m", True),
        ("0 m < ee.z < 5 cm", False),
        ("wrist.brick_held and not wrist.brick_centered", True),
        ("wrist.brick_held or wrist.brick_centered", True),
        ("wrist.brick_centered == false", True),
        ("wrist.brick_held == true", True),
        ("abs(ee.y) <= 5 cm", True),
        ("min(ee.x, ee.z) == ee.z", True),
        ("max(ee.x, ee.z, 1 cm) == ee.x", True),
        ("clip(ee.z, 0 m, 5 cm) == 5 cm", True),
        ("-ee.y > 0", True),
        ("ee.z / task.time * 2 s == ee.z", True),
        ("right.ee.z >= 10 cm", True),
        ("gripper.opening >= 0.8", True),
        ("true", True),
        ("false or not true", False),
    ],
)
def test_values(text: str, expected: bool) -> None:
    assert compile_lego(text).truth(SIGNALS) is expected


def test_unit_literals_are_converted_to_si() -> None:
    assert compile_lego("5 cm").unit == "m"
    assert compile_lego("5 cm")(SIGNALS) == pytest.approx(0.05)
    assert compile_lego("2 mm")(SIGNALS) == pytest.approx(0.002)
    assert compile_lego("10 deg")(SIGNALS) == pytest.approx(math.radians(10))
    assert compile_lego("500 ms")(SIGNALS) == pytest.approx(0.5)
    assert compile_lego("1e-2 m")(SIGNALS) == pytest.approx(0.01)
    assert compile_lego("ee.z * ee.z").unit == "m^2"
    assert compile_lego("ee.z / task.time").unit == "m/s"
    assert compile_lego("ee.z > 1 cm").unit == "bool"
    assert compile_lego("gripper.opening").unit == "1"


def test_bare_per_arm_names_resolve_with_the_contracts_arm() -> None:
    compiled = compile_lego("ee.z > 1 cm and right.ee.x > 0 m and brick.lift_height > 0")
    assert compiled.signals == frozenset({"right.ee.z", "right.ee.x", "brick.lift_height"})
    assert compiled.source == "ee.z > 1 cm and right.ee.x > 0 m and brick.lift_height > 0"


def test_at_entry_snapshots() -> None:
    compiled = compile_lego("ee.z - at_entry(ee.z) >= 5 cm and wrist.brick_held")
    assert compiled.snapshots == frozenset({"right.ee.z"})
    assert compiled.signals == frozenset(
        {"right.ee.z", "wrist.brick_held"}
    )  # at_entry reads are not here
    snapshot = compiled.snapshot({"right.ee.z": 0.04})
    assert snapshot == {"right.ee.z": pytest.approx(0.04)}
    assert compiled.truth(SIGNALS, snapshot)
    assert not compiled.truth(SIGNALS, compiled.snapshot({"right.ee.z": 0.06}))


def test_snapshot_of_a_compound_expression_and_keys_of_several() -> None:
    first = compile_lego("ee.z > at_entry(ee.z + 1 cm)")
    second = compile_lego("at_entry(ee.x) < ee.x")
    assert snapshot_keys([first, second]) == first.snapshots | second.snapshots
    assert len(snapshot_keys([first, second])) == 2
    assert first.truth({"right.ee.z": 0.10}, first.snapshot({"right.ee.z": 0.08}))
    assert not first.truth({"right.ee.z": 0.10}, first.snapshot({"right.ee.z": 0.095}))


def test_missing_signal_at_run_time_names_signal_and_contract() -> None:
    compiled = compile_lego("ee.z > 1 cm")
    with pytest.raises(PartsRuntimeError) as caught:
        compiled({"right.gripper.opening": 1.0})
    assert "right.ee.z" in caught.value.message and "lego_grasp" in caught.value.message


def test_at_entry_without_snapshot_is_a_runtime_error() -> None:
    compiled = compile_lego("ee.z - at_entry(ee.z) >= 5 cm")
    with pytest.raises(PartsRuntimeError, match="at_entry"):
        compiled(SIGNALS)


def test_division_by_zero_signal_is_not_a_crash() -> None:
    compiled = compile_lego("ee.z / task.time > 1 cm / 1 s")
    assert compiled.truth({"right.ee.z": 0.1, "task.time": 0.0})  # +inf
    assert not compiled.truth({"right.ee.z": 0.0, "task.time": 0.0})  # nan compares false


def test_newlines_in_folded_yaml_are_fine() -> None:
    assert compile_lego("wrist.brick_held\n and ee.z > 1 cm\n").truth(SIGNALS)


def test_unknown_signal_suggests_the_nearest_names() -> None:
    problem = problem_of("gripper.openin > 0.5")
    assert "unknown signal `gripper.openin`" in problem.what
    assert "`gripper.opening`" in problem.hint


def test_unknown_arm_prefix_is_an_unknown_signal() -> None:
    problem = problem_of("left.ee.z > 1 cm")
    assert "unknown signal `left.ee.z`" in problem.what
    assert "right.ee.z" in problem.hint


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("ee.z >= 5 s", "unit mismatch"),
        ("ee.z >= 0.05", "unit mismatch"),  # a bare number is dimensionless; write 5 cm
        ("ee.z + task.time > 0", "unit mismatch"),
        ("gripper.opening > 5 cm", "unit mismatch"),
        ("min(ee.z, task.time) > 0", "unit mismatch"),
        ("ee.z * ee.z > 1 m", "unit mismatch"),
        ("ee.z >= 5 inch", "unknown unit `inch`"),
        ("gripper.opening and wrist.brick_held", "used as a truth value"),
        ("not ee.z", "used as a truth value"),
        ("wrist.brick_held + 1 > 0", "used as a number"),
        ("wrist.brick_held < true", "between truth values"),
        ("ee.z >", "does not parse"),
        ("(ee.z > 1 cm", "does not parse"),
        ("", "empty expression"),
        ("at_entry(1) > 0", "must read a signal"),
        ("at_entry(at_entry(ee.z)) > 0 m", "cannot be nested"),
        ("at_entry(ee.z, ee.x) > 0 m", "takes one expression"),
        ("clip(ee.z, 1 cm) > 0", "clip(x, low, high)"),
        ("abs() > 0", "abs(x)"),
        ("ee.z / 0 > 1 m", "division by the literal 0"),
        ("ee.z ** 2 > 0", "`**`"),
        ("ee.z % 2 > 0", "`%`"),
        ("ee.z in ee", "`in`"),
        # a YAML `>` block folds a comment's line into the text: what follows it would vanish
        ("ee.z > 1 cm  # lifted and wrist.brick_held", "comment inside the expression"),
    ],
)
def test_errors(text: str, fragment: str) -> None:
    assert fragment in problem_of(text).what


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os').system('true')",
        "__builtins__",
        "ee.__class__",
        "ee.z.__class__.__bases__",
        "().__class__.__base__.__subclasses__()",
        "(1).real",
        "'abc'.upper()",
        "lambda: 1",
        "[x for x in ee]",
        "{x for x in ee}",
        "(x for x in ee)",
        "{'a': 1}",
        "ee[0]",
        "open('/etc/passwd')",
        "eval('1')",
        "exec('1')",
        "getattr(ee, 'z')",
        "ee.z.real > 0",
        "abs.__call__(1)",
        "min(*ee)",
        "max(ee.z, key=ee.x)",
        "1 if ee.z else 0",
        "(y := 1)",
        "f'{ee.z}'",
        "'a' == 'a'",
        "None",
        "...",
        "ee.z; import os",
        "import os",
        "ee.z = 1",
    ],
)
def test_whitelist_rejects_everything_else(text: str) -> None:
    with pytest.raises(InputError):
        compile_lego(text)


def test_deep_nesting_is_an_input_error() -> None:
    with pytest.raises(InputError):
        compile_lego("(" * 500 + "ee.z" + ")" * 500 + " > 0")
    with pytest.raises(InputError):
        compile_lego("-" * 5000 + "ee.z > 0")


@pytest.mark.parametrize(
    "text",
    [
        "wrist.brick_held",
        "not wrist.brick_centered",
        "wrist.brick_held or gripper.opening >= 0.5",
        "ee.z - at_entry(ee.z) >= 0 cm",
    ],
)
def test_a_predicate_that_reads_a_nan_is_false(text: str) -> None:
    """A NaN (a dropped classifier frame) tells nothing: `bool(nan)` is true, so without the
    check `wrist.brick_held` would hold on it and count a false success."""
    predicate = compile_lego(text)
    snapshot = predicate.snapshot(SIGNALS)
    assert predicate.truth(SIGNALS, snapshot)
    for name in predicate.signals:
        assert not predicate.truth({**SIGNALS, name: math.nan}, snapshot), name
    if predicate.snapshots:
        stale = {key: math.nan for key in snapshot}
        assert not predicate.truth(SIGNALS, stale)


def test_a_chain_of_nots_deeper_than_the_parser_is_nested_too_deeply() -> None:
    problem = problem_of("not " * 10_000 + "wrist.brick_held")
    assert "nested too deeply" in problem.what
