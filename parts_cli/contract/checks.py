"""Semantic checks of a contract against its task's catalogue (`TaskSpec`).

Structure (types, unknown fields, simple ranges) is pydantic's job; this module
checks what needs the catalogue: signals and units in expressions, the action
coordinates of the mask, bounds and clip ranges, reset primitives and their
arguments, and `compose.requires` against the other contracts.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from parts_cli.catalogue import ActionCoordinate, TaskSpec
from parts_cli.contract.models import Action, Budget, Compose, Reset, Success
from parts_cli.contract.predicate import CompiledExpression, compile_expression
from parts_cli.contract.source import Loc, Located, format_path
from parts_cli.errors import InputError, Problem
from parts_cli.tasks import TASKS, get_task_spec


@dataclass
class Checker:
    """Collects the problems of one contract file."""

    located: Located
    spec: TaskSpec | None = None
    arm: str | None = None
    name: str = "?"
    problems: list[Problem] = field(default_factory=list)

    def add(self, loc: Loc, what: str, hint: str = "", *, key: bool = False) -> None:
        self.problems.append(self.located.problem(loc, what, hint, key=key))

    def expression(self, loc: Loc, text: str, want: str | None) -> CompiledExpression | None:
        """Compile one expression; `want` is `bool`, an SI unit, or None for any number."""
        if self.spec is None or self.arm is None:
            return None
        try:
            compiled = compile_expression(
                text, self.spec, self.arm, contract=self.name, field=format_path(loc)
            )
        except InputError as error:
            for problem in error.problems:
                self.add(loc, problem.what, problem.hint)
            return None
        if want == "bool" and compiled.unit != "bool":
            self.add(
                loc,
                f"`{compiled.source}` is a number ({compiled.unit}), not a condition",
                "compare it, e.g. `... > 0`",
            )
        elif want == "bool" and not compiled.signals and not compiled.snapshots:
            always = "true" if compiled.truth({}) else "false"
            self.add(
                loc,
                f"`{compiled.source}` reads no signal: it is always {always}",
                "a condition compares the task's signals, e.g. `gripper.opening > 0.8`",
            )
        elif want is not None and want != "bool" and compiled.unit == "bool":
            self.add(loc, f"`{compiled.source}` is a condition, a number is needed here")
        elif want not in (None, "bool") and compiled.unit not in (want, "any"):
            self.add(
                loc, f"unit mismatch: `{compiled.source}` is {compiled.unit}, {want} is needed"
            )
        return compiled


def nearest(name: str, names: list[str], what: str) -> str:
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
    if close:
        return "did you mean " + ", ".join(f"`{c}`" for c in close) + "?"
    return f"{what}: {', '.join(names)}"


def check_sections(
    located: Located,
    sections: Mapping[str, Any],
    spec_override: TaskSpec | None,
    known_contracts: Mapping[str, str],
) -> list[Problem]:
    """All semantic problems of the well-formed sections of one contract."""
    checker = Checker(located, name=str(sections.get("name", "?")))
    checker.spec = _task_spec(checker, sections.get("task"), spec_override)
    checker.arm = _arm(checker, sections.get("arm"))
    if checker.spec is not None and "subtask" in sections:
        _check_subtask(checker, checker.spec, sections["subtask"])
    if "entry" in sections and hasattr(sections["entry"], "when"):
        entry = checker.expression(("entry", "when"), sections["entry"].when, "bool")
        if entry is not None and entry.snapshots:  # nothing is snapshotted before the entry
            checker.add(
                ("entry", "when"),
                "`at_entry(...)` is the value at the attempt's entry, which the entry itself "
                "decides: it has no value yet",
                "compare the signal itself, e.g. `ee.z <= 6 cm`",
            )
    if "action" in sections and checker.spec is not None:
        check_action(checker, checker.spec, sections["action"])
    if "success" in sections:
        check_success(checker, sections["success"])
    if "budget" in sections:
        check_budget(checker, sections["budget"])
        if "success" in sections and checker.spec is not None:
            check_hold_within_budget(checker, checker.spec, sections["success"], sections["budget"])
    if "reset" in sections and checker.spec is not None:
        check_reset(checker, checker.spec, sections["reset"])
    if "compose" in sections:
        check_compose(checker, sections["compose"], sections.get("task"), known_contracts)
    return checker.problems


def _task_spec(checker: Checker, task: str | None, override: TaskSpec | None) -> TaskSpec | None:
    if task is None:
        return None
    if override is not None:
        if task != override.name:
            checker.add(
                ("task",),
                f"the contract is for task `{task}` but the catalogue describes `{override.name}`",
                "use the catalogue of the contract's task",
            )
        return override
    if task not in TASKS:
        checker.add(("task",), f"unknown task `{task}`", nearest(task, list(TASKS), "known tasks"))
        return None
    return get_task_spec(task)


def _arm(checker: Checker, arm: str | None) -> str | None:
    if arm is None or checker.spec is None:
        return None
    if arm not in checker.spec.arms:
        checker.add(
            ("arm",),
            f"task {checker.spec.name} has no arm `{arm}`",
            nearest(arm, list(checker.spec.arms), "arms"),
        )
        return None
    return arm


def _check_subtask(checker: Checker, spec: TaskSpec, subtask: str) -> None:
    if spec.subtasks and subtask not in spec.subtasks:
        checker.add(
            ("subtask",),
            f"task {spec.name} has no subtask `{subtask}`",
            nearest(subtask, list(spec.subtasks), "subtasks"),
        )


def check_action(checker: Checker, spec: TaskSpec, action: Action) -> None:
    """Mask, bounds and clip ranges against the action space (`action` may be partial)."""
    names = spec.action_names()
    mask: list[str] | None = getattr(action, "mask", None)
    bounds: dict[str, float] = getattr(action, "bounds", {})
    if mask == []:
        checker.add(
            ("action", "mask"),
            "the mask is empty",
            "name at least one coordinate, e.g. `right.gripper`",
        )
    for index, coordinate in enumerate(mask or []):
        if coordinate not in names:
            checker.add(
                ("action", "mask", index),
                f"`{coordinate}` is not an action coordinate of {spec.name}",
                nearest(coordinate, names, "coordinates"),
            )
        elif mask.index(coordinate) != index:  # type: ignore[union-attr]
            checker.add(("action", "mask", index), f"`{coordinate}` is listed twice")
    for coordinate, bound in bounds.items():
        _check_bound(checker, spec, mask, coordinate, bound)
    for coordinate in mask or []:
        info = spec.coordinate(coordinate)
        if info is not None and hasattr(action, "bounds") and coordinate not in bounds:
            checker.add(
                ("action", "bounds", coordinate),
                f"masked coordinate `{coordinate}` has no bound",
                f"add `{coordinate}: <bound in {_unit_word(info.unit)}>`",
            )
    for coordinate, (low, high) in getattr(action, "clip", {}).items():
        _check_clip(checker, spec, mask, coordinate, low, high)


def _check_bound(
    checker: Checker, spec: TaskSpec, mask: list[str] | None, coordinate: str, bound: float
) -> None:
    loc: Loc = ("action", "bounds", coordinate)
    info = _masked_coordinate(
        checker, spec, mask, loc, "bound", "add it to `action.mask` or remove the bound"
    )
    if info is None:
        return
    span, unit = info.high - info.low, _unit_word(info.unit)
    if not bound > 0:
        checker.add(
            loc,
            f"bound {bound:g} is not positive",
            f"a positive amount in {unit}, at most {span:g}",
        )
    elif bound > span:
        checker.add(
            loc,
            f"bound {bound:g} exceeds the coordinate's range [{info.low:g}, {info.high:g}] {unit}",
            f"at most high - low = {span:g}",
        )


def _masked_coordinate(
    checker: Checker, spec: TaskSpec, mask: list[str] | None, loc: Loc, what: str, hint: str
) -> ActionCoordinate | None:
    """The coordinate a bound or clip entry names; reports an unknown or unmasked one."""
    coordinate = str(loc[-1])
    info = spec.coordinate(coordinate)
    if info is None:
        checker.add(
            loc,
            f"`{coordinate}` is not an action coordinate of {spec.name}",
            nearest(coordinate, spec.action_names(), "coordinates"),
            key=True,
        )
    elif mask is not None and coordinate not in mask:
        checker.add(loc, f"{what} on `{coordinate}`, which is not in the mask", hint, key=True)
    return info


def _unit_word(unit: str) -> str:
    return "normalised units" if unit == "1" else unit


def _check_clip(
    checker: Checker,
    spec: TaskSpec,
    mask: list[str] | None,
    coordinate: str,
    low: float,
    high: float,
) -> None:
    loc: Loc = ("action", "clip", coordinate)
    info = _masked_coordinate(
        checker,
        spec,
        mask,
        loc,
        "clip range",
        "only masked coordinates are changed by the residual",
    )
    if info is None:
        return
    if not low < high:
        checker.add(
            loc,
            f"clip range [{low:g}, {high:g}] is out of order or empty",
            "write [low, high], low < high",
        )
    if low < info.low or high > info.high:
        checker.add(
            loc,
            f"clip range [{low:g}, {high:g}] leaves the coordinate's range",
            f"stay within [{info.low:g}, {info.high:g}] {_unit_word(info.unit)}",
        )


def check_success(checker: Checker, success: Success) -> None:
    """Every expression of the success section (`success` may be partial)."""
    if hasattr(success, "postcondition"):
        checker.expression(("success", "postcondition"), success.postcondition, "bool")
    for index, gate in enumerate(getattr(success, "gates", [])):
        checker.expression(("success", "gates", index), gate, "bool")
    for name in ("failure", "uncertain"):
        text = getattr(success, name, None)
        if text is not None:
            checker.expression(("success", name), text, "bool")
    evidence = getattr(success, "evidence", None)
    for index, signal in enumerate(getattr(evidence, "signals", [])):
        compiled = checker.expression(("success", "evidence", "signals", index), signal, None)
        bare = isinstance(signal, str) and re.fullmatch(r"[A-Za-z_][\w.]*", signal.strip())
        if compiled is not None and (len(compiled.signals) != 1 or not bare):
            checker.add(
                ("success", "evidence", "signals", index),
                f"`{signal}` is not one signal name",
                "name the slow signals, e.g. `wrist.brick_held`",
            )
    hold = checker.located.data.get("success", {}).get("hold_s")
    if isinstance(hold, (int, float)) and hold == 0:
        checker.add(
            ("success", "hold_s"), "hold_s is not positive", "omit it to judge a single observation"
        )


def check_budget(checker: Checker, budget: Budget) -> None:
    written = checker.located.data.get("budget")  # raw: a broken value still counts as given
    if (
        isinstance(written, dict)
        and written.get("max_s") is None
        and written.get("max_steps") is None
    ):
        checker.add(
            ("budget",), "no motion budget", "give `max_s` (seconds) or `max_steps` (control steps)"
        )


def check_hold_within_budget(
    checker: Checker, spec: TaskSpec, success: Success, budget: Budget
) -> None:
    """The postcondition must be able to persist `hold_s` within one attempt's budget."""
    hold = getattr(success, "hold_s", None)
    max_s, max_steps = getattr(budget, "max_s", None), getattr(budget, "max_steps", None)
    seconds = max_s
    if seconds is None and max_steps is not None:
        seconds = max_steps / spec.control_hz
    if hold is None or seconds is None or hold < seconds:
        return
    given = f"{max_s:g} s" if max_s is not None else f"{max_steps} steps = {seconds:g} s"
    longer = "as long as" if hold == seconds else "longer than"
    checker.add(
        ("success", "hold_s"),
        f"hold_s {hold:g} s is {longer} the motion budget ({given}): the hold starts after the "
        "attempt does, so success can never happen",
        f"shorten hold_s or raise budget.{'max_s' if max_s is not None else 'max_steps'}",
    )


def check_reset(checker: Checker, spec: TaskSpec, reset: Reset) -> None:
    names = [primitive.name for primitive in spec.primitives]
    for phase in ("after_success", "after_failure"):
        for index, step in enumerate(getattr(reset, phase, [])):
            loc: Loc = ("reset", phase, index)
            primitive = spec.primitive(step.primitive)
            if primitive is None:
                checker.add(
                    (*loc, "primitive"),
                    f"unknown primitive `{step.primitive}`",
                    nearest(step.primitive, names, "primitives"),
                )
                continue
            params = {param.name: param for param in primitive.params}
            for arg, value in step.args.items():
                if arg not in params:
                    hint = (
                        nearest(arg, list(params), "arguments")
                        if params
                        else "it takes no arguments"
                    )
                    checker.add(
                        (*loc, "args", arg),
                        f"`{step.primitive}` has no argument `{arg}`",
                        hint,
                        key=True,
                    )
                elif isinstance(value, str):
                    checker.expression((*loc, "args", arg), value, params[arg].unit)
                elif (
                    isinstance(value, int | float)
                    and not isinstance(value, bool)
                    and value != 0
                    and params[arg].unit not in ("1", "bool")
                ):  # `z: 4` would be 4 m: a plain number is read as SI, so say which unit
                    checker.add(
                        (*loc, "args", arg),
                        f"`{value:g}` has no unit; `{arg}` is in {params[arg].unit}",
                        f"write it with its unit, e.g. `{arg}: {value:g} cm`"
                        if params[arg].unit == "m"
                        else f"write it with its unit ({params[arg].unit})",
                    )
            for param in primitive.params:
                if param.required and param.name not in step.args:
                    checker.add(
                        (*loc, "args", param.name),
                        f"`{step.primitive}` needs argument `{param.name}`",
                        f"{param.name}: a value in {param.unit}",
                    )


def check_compose(
    checker: Checker, compose: Compose, task: str | None, known: Mapping[str, str]
) -> None:
    for index, required in enumerate(getattr(compose, "requires", [])):
        loc: Loc = ("compose", "requires", index)
        if required == checker.name:
            checker.add(loc, "a contract cannot require itself")
        elif required not in known:
            hint = (
                nearest(required, sorted(known), "contracts given")
                if known
                else "no other contract was given"
            )
            checker.add(loc, f"requires `{required}`, which is not among the contracts", hint)
        elif task is not None and known[required] != task:
            checker.add(loc, f"`{required}` belongs to task `{known[required]}`, not `{task}`")
