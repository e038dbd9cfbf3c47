"""Small helpers the programs share: signal names, top-level conjuncts, snapshots."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.predicate import CompiledExpression

_TOKEN = re.compile(r"\(|\)|[A-Za-z_][A-Za-z0-9_.]*|[^\s()A-Za-z_]+")


def resolve_signal(name: str, spec: TaskSpec, arm: str) -> str:
    """The published name of a contract's signal: bare per-arm names get `<arm>.`."""
    signal = spec.signal(name)
    if signal is not None and signal.per_arm:
        return f"{arm}.{name}"
    return name


def split_conjuncts(text: str) -> list[str]:
    """Split `a and b and (c or d)` into ["a", "b", "(c or d)"] at the top level.

    An expression with a top-level `or` is returned whole (splitting it would
    change its meaning)."""
    cuts: list[tuple[int, int]] = []
    depth = 0
    for match in _TOKEN.finditer(text):
        token = match.group()
        depth += token == "("
        depth -= token == ")"
        if depth == 0 and token == "or":
            return [text.strip()]
        if depth == 0 and token == "and":
            cuts.append(match.span())
    bounds = [0] + [edge for span in cuts for edge in span] + [len(text)]
    conjuncts = [text[bounds[i] : bounds[i + 1]].strip() for i in range(0, len(bounds), 2)]
    return conjuncts if all(conjuncts) else [text.strip()]


def take_snapshot(
    expressions: Iterable[CompiledExpression], signals: Mapping[str, float]
) -> dict[str, float]:
    """The `at_entry(...)` values of all `expressions`, read from `signals` now."""
    snapshot: dict[str, float] = {}
    for expression in expressions:
        snapshot.update(expression.snapshot(signals))
    return snapshot
