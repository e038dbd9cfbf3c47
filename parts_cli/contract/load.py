"""Loading and checking contract files: YAML with positions -> pydantic -> catalogue checks.

load_contract(path)          one contract, or InputError with every problem of the file
load_contracts(paths)        several; `compose.requires` is checked across them
check_contract_files(paths)  a ValidationReport per file; never raises for a bad contract
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.checks import check_sections
from parts_cli.contract.models import Contract
from parts_cli.contract.source import Loc, Located, read_contract_yaml
from parts_cli.contract.structure import validate_structure
from parts_cli.contract.summary import summarize
from parts_cli.errors import InputError, Problem
from parts_cli.tasks import get_task_spec


@dataclass
class FileCheck:
    """The outcome of checking one contract file."""

    path: str
    problems: list[Problem] = field(default_factory=list)
    contract: Contract | None = None
    summary: dict[str, Any] | None = None
    located: Located | None = field(default=None, repr=False)  # positions, for cross-file checks

    @property
    def ok(self) -> bool:
        return not self.problems and self.contract is not None

    def to_json(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "ok": self.ok,
            "problems": [problem.to_json() for problem in self.problems],
            "summary": self.summary,
        }


@dataclass
class ValidationReport:
    files: list[FileCheck]

    @property
    def ok(self) -> bool:
        return all(check.ok for check in self.files)

    @property
    def problems(self) -> list[Problem]:
        return [problem for check in self.files for problem in check.problems]

    def to_json(self) -> dict[str, Any]:
        return {"ok": self.ok, "files": [check.to_json() for check in self.files]}


def load_contract(path: Path, spec: TaskSpec | None = None) -> Contract:
    """One contract, checked against its task's catalogue (or `spec`); raises `InputError`."""
    return load_contracts([path], spec)[0]


def load_contracts(paths: list[Path], spec_override: TaskSpec | None = None) -> list[Contract]:
    """Several contracts; raises one `InputError` listing every problem of every file."""
    report = check_contract_files(paths, spec_override)
    if not report.ok:
        bad = [check.path for check in report.files if not check.ok]
        raise InputError(f"invalid contract: {', '.join(bad)}", report.problems)
    return [check.contract for check in report.files if check.contract is not None]


def check_contract_files(
    paths: list[Path], spec_override: TaskSpec | None = None
) -> ValidationReport:
    """Check every file; bad contracts become problems in the report, never exceptions."""
    if not paths:
        return ValidationReport(
            [FileCheck(path="", problems=[Problem(what="no contract files given")])]
        )
    known = _contract_names(paths)
    checks = [_check_file(path, spec_override, known) for path in paths]
    _check_across(checks)
    return ValidationReport(checks)


def _check_file(path: Path, spec_override: TaskSpec | None, known: dict[str, str]) -> FileCheck:
    check = FileCheck(path=str(path))
    try:
        located = read_contract_yaml(path)
    except InputError as error:
        check.problems = error.problems
        return check
    check.located = located
    contract, sections, problems = validate_structure(located)
    if contract is not None:
        sections = {name: getattr(contract, name) for name in Contract.model_fields}
    check.problems = (
        located.problems + problems + check_sections(located, sections, spec_override, known)
    )
    check.problems.sort(key=_position)
    if contract is not None and not check.problems:
        check.contract = contract
        check.summary = summarize(contract, spec_override or get_task_spec(contract.task))
    return check


def _position(problem: Problem) -> tuple[int, int]:
    parts = problem.where.rsplit(":", 2)
    if len(parts) == 3 and parts[1].isdigit() and parts[2].isdigit():
        return int(parts[1]), int(parts[2])
    return 0, 0


def _contract_names(paths: list[Path]) -> dict[str, str]:
    """Contract name -> task of the files given and of their folders' other `*.yaml` files."""
    candidates = list(paths)
    for folder in {path.parent for path in paths if not path.is_dir()}:
        candidates += sorted(folder.glob("*.yaml")) + sorted(folder.glob("*.yml"))
    names: dict[str, str] = {}
    for candidate in dict.fromkeys(candidates):
        try:  # read as the files given are: a neighbour that is not a contract is skipped
            data = read_contract_yaml(candidate).data
        except InputError:
            continue
        if isinstance(data, dict) and isinstance(data.get("name"), str):
            names.setdefault(data["name"], str(data.get("task", "")))
    return names


def _check_across(checks: list[FileCheck]) -> None:
    """Problems between the valid contracts given: duplicate names, `requires` cycles,
    alternatives of one group with equal priority."""
    valid = [check for check in checks if check.contract is not None]
    by_name: dict[str, FileCheck] = {}
    requires = {c.contract.name: c.contract.compose.requires for c in valid if c.contract}
    groups: dict[tuple[str, int], str] = {}
    for check in valid:
        contract = check.contract
        assert contract is not None
        if contract.name in by_name and by_name[contract.name].path != check.path:
            _fail(
                check,
                ("name",),
                f"contract name `{contract.name}` is also used by {by_name[contract.name].path}",
                "contract names key replay and checkpoints; make them unique",
            )
            continue
        by_name.setdefault(contract.name, check)
        cycle = _cycle(contract.name, requires)
        if cycle:
            _fail(
                check,
                ("compose", "requires"),
                "`requires` forms a cycle: " + " -> ".join(cycle),
                "a chain must have a first contract that requires nothing",
            )
        group = contract.compose.alternatives
        if group is not None:
            key = (group, contract.compose.priority)
            if key in groups and groups[key] != contract.name:
                _fail(
                    check,
                    ("compose", "priority"),
                    f"`{groups[key]}` has the same priority {key[1]} in group `{group}`",
                    "give alternatives of one group different priorities",
                )
            groups.setdefault(key, contract.name)


def _cycle(start: str, requires: dict[str, list[str]]) -> list[str] | None:
    """The path start -> ... -> start through `requires`, if there is one."""
    stack: list[tuple[str, list[str]]] = [(start, [start])]
    seen: set[str] = set()
    while stack:
        name, path = stack.pop()
        for required in requires.get(name, []):
            if required == start:
                return [*path, start]
            if required not in seen:
                seen.add(required)
                stack.append((required, [*path, required]))
    return None


def _fail(check: FileCheck, loc: Loc, what: str, hint: str) -> None:
    located = check.located
    problem = (
        located.problem(loc, what, hint)
        if located
        else Problem(what=what, where=check.path, hint=hint)
    )
    check.problems.append(problem)
    check.contract, check.summary = None, None
