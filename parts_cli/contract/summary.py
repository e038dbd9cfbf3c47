"""A short, human-readable summary of a valid contract (what `parts contract validate` shows)."""

from __future__ import annotations

from typing import Any

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Budget, Contract, Reset, ResetStep, Success


def summarize(contract: Contract, spec: TaskSpec | None = None) -> dict[str, Any]:
    """Entry, correctable coordinates with bounds, success, budget and reset rule, as plain data."""
    action = contract.action

    def unit(coordinate: str) -> str:
        info = spec.coordinate(coordinate) if spec is not None else None
        return info.unit if info is not None else ""

    return {
        "name": contract.name,
        "task": contract.task,
        "subtask": contract.subtask,
        "arm": contract.arm,
        "entry": f"{_flat(contract.entry.when)}  [{contract.entry.frames} consecutive frames]",
        "action": [
            {
                "coordinate": coordinate,
                "bound": action.bounds.get(coordinate),
                "unit": unit(coordinate),
                "clip": list(action.clip[coordinate]) if coordinate in action.clip else None,
            }
            for coordinate in action.mask
        ],
        "smoothing": action.smoothing,
        "success": _success(contract.success),
        "budget": _budget(contract.budget),
        "reset": _reset(contract.reset),
        "evaluation": _evaluation(contract),
        "labels": contract.labels.value,
        "compose": _compose(contract),
    }


def _flat(text: str) -> str:
    return " ".join(text.split())


def _success(success: Success) -> str:
    parts = []
    if success.gates:
        parts.append("after " + " and ".join(f"[{_flat(gate)}]" for gate in success.gates) + ": ")
    parts.append(_flat(success.postcondition))
    if success.hold_s > 0:
        parts.append(f", held {success.hold_s:g} s")
    if success.evidence.signals:
        fresh = ", ".join(success.evidence.signals)
        parts.append(f" on evidence fresher than {success.evidence.max_age_s:g} s ({fresh})")
    if success.failure:
        parts.append(f"; fails early if {_flat(success.failure)}")
    if success.uncertain:
        parts.append(f"; uncertain (ask a human) if {_flat(success.uncertain)}")
    return "".join(parts)


def _budget(budget: Budget) -> str:
    if budget.max_s is not None and budget.max_steps is not None:
        return f"{budget.max_s:g} s or {budget.max_steps} steps per attempt, whichever comes first"
    if budget.max_s is not None:
        return f"{budget.max_s:g} s per attempt"
    return f"{budget.max_steps} steps per attempt"


def _steps(steps: list[ResetStep]) -> str:
    if not steps:
        return "nothing"

    def call(step: ResetStep) -> str:
        args = ", ".join(f"{name}={value}" for name, value in step.args.items())
        return f"{step.primitive}({args})"

    return " -> ".join(call(step) for step in steps)


def _reset(reset: Reset) -> str:
    retry = (
        f"retry in place up to {reset.max_retries} times while the entry holds, then {reset.fallback.value}"
        if reset.retry_in_place
        else f"then {reset.fallback.value}"
    )
    return (
        f"after success: {_steps(reset.after_success)}; after failure: {_steps(reset.after_failure)}, "
        f"{retry}; reset budget {reset.budget_steps} steps, on reset failure: {reset.fallback.value}"
    )


def _evaluation(contract: Contract) -> str:
    evaluation = contract.evaluation
    after = "hand back to the base policy" if evaluation.handoff == "base" else "end the episode"
    failed = "the base policy continues" if evaluation.on_failure == "base" else "the episode ends"
    return f"after verified success {after} (no training reset); after a failure {failed}"


def _compose(contract: Contract) -> str:
    compose = contract.compose
    parts = []
    if compose.requires:
        parts.append("after " + " -> ".join(compose.requires))
    if compose.alternatives:
        parts.append(f"alternative in group {compose.alternatives} (priority {compose.priority})")
    if compose.recurs:
        parts.append("recurs at every new entry")
    return "; ".join(parts) or "standalone"
