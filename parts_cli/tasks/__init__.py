"""Task registry: one module per task, each publishing a `TaskSpec` (the single source of truth)."""

from __future__ import annotations

import difflib
from collections.abc import Callable

from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError


def _lego_sort() -> TaskSpec:
    from parts_cli.tasks.lego_sort import SPEC

    return SPEC


def _cable_insert() -> TaskSpec:
    from parts_cli.tasks.cable_insert import SPEC

    return SPEC


TASKS: dict[str, Callable[[], TaskSpec]] = {
    "lego_sort": _lego_sort,
    "cable_insert": _cable_insert,
}


def get_task_spec(name: str) -> TaskSpec:
    """The catalogue of a registered task; an unknown name is an input error with suggestions."""
    if name not in TASKS:
        close = difflib.get_close_matches(name, list(TASKS), n=3)
        hint = f"did you mean {', '.join(close)}?" if close else f"known tasks: {', '.join(TASKS)}"
        raise InputError(f"unknown task {name!r} ({hint})")
    return TASKS[name]()
