"""The contract's predicate language, parsed against a whitelist and compiled once.

    ee.z - at_entry(ee.z) >= 5 cm and wrist.brick_held and not brick.in_bin

Grammar (a strict subset of Python expression syntax):
  comparisons (`<`, `<=`, `>`, `>=`, `==`, `!=`, chained), `and` / `or` / `not`,
  `+ - * /`, unary minus, `abs(x)`, `min(a, b, ...)`, `max(a, b, ...)`,
  `clip(x, low, high)`, `at_entry(expr)` (the value of `expr` when the attempt
  began), dotted signal names, numbers with an optional unit (`5 cm`, `10 deg`,
  `0.5 s`), `true` / `false`.

Names: a per-arm signal may be written bare (`ee.z` means `<arm>.ee.z`, the
contract's arm) or in full (`right.ee.z`). Units: adding, subtracting or
comparing needs the same dimension; a bare number is dimensionless (compare
metres with `5 cm`, not `0.05`), except `0`, which fits any unit; `*` and `/`
combine units (`ee.z / task.time` is m/s). Truth-valued signals (`bool`) may be
used directly with `and`/`or`/`not` and compared with `==`/`!=`.

Nothing is ever handed to `eval`/`exec`: the text is parsed with `ast` in
"eval" mode, every node is checked against the whitelist and the tree is turned
into nested plain Python closures. Units are checked at compile time; literals
are converted to SI (`5 cm` -> 0.05).
"""

from __future__ import annotations

import ast
import difflib
import io
import keyword
import math
import tokenize
from collections.abc import Callable, Iterable, Mapping

from parts_cli.catalogue import UNITS, TaskSpec
from parts_cli.contract.units import literal_units
from parts_cli.errors import InputError, PartsRuntimeError, Problem

Evaluate = Callable[[Mapping[str, float], Mapping[str, float] | None], float]

_UNIT_CALL = "_q_"  # `5 cm` is rewritten to `_q_cm(5)` before parsing; users cannot write `_` names


class ExpressionError(Exception):
    """Raised inside the compiler; `compile_expression` turns it into an `InputError`."""

    def __init__(self, what: str, hint: str = "") -> None:
        super().__init__(what)
        self.what = what
        self.hint = hint


class CompiledExpression:
    """A checked expression, ready to evaluate on a mapping of full signal names to floats."""

    def __init__(
        self,
        source: str,
        evaluate: Evaluate,
        unit: str,
        signals: frozenset[str],
        snapshot_parts: dict[str, Evaluate],
    ) -> None:
        self.source = source
        self.unit = unit
        self.signals = signals
        self.snapshots = frozenset(snapshot_parts)
        self._evaluate = evaluate
        self._snapshot_parts = snapshot_parts

    def snapshot(self, signals: Mapping[str, float]) -> dict[str, float]:
        """The value of every `at_entry(...)` sub-expression now (call at attempt start)."""
        return {key: float(part(signals, None)) for key, part in self._snapshot_parts.items()}

    def __call__(
        self, signals: Mapping[str, float], snapshot: Mapping[str, float] | None = None
    ) -> float:
        return float(self._evaluate(signals, snapshot))

    def truth(
        self, signals: Mapping[str, float], snapshot: Mapping[str, float] | None = None
    ) -> bool:
        """Whether the predicate holds. One that reads a value that is not finite (a signal, or
        an `at_entry(...)` taken from one) is false: a NaN tells nothing, so it never satisfies
        an entry, a gate, a postcondition or a failure test (`bool(nan)` would be true)."""
        read = [signals.get(name) for name in self.signals]
        if snapshot is not None:
            read += [snapshot.get(key) for key in self.snapshots]
        if any(value is not None and not math.isfinite(value) for value in read):
            return False
        return bool(self._evaluate(signals, snapshot))

    def __repr__(self) -> str:
        return f"CompiledExpression({self.source!r}, unit={self.unit!r})"


def snapshot_keys(expressions: Iterable[CompiledExpression]) -> frozenset[str]:
    """All `at_entry(...)` snapshot keys a set of expressions needs (take them together)."""
    keys: set[str] = set()
    for expression in expressions:
        keys |= expression.snapshots
    return frozenset(keys)


def compile_expression(
    text: str, spec: TaskSpec, arm: str, *, contract: str = "", field: str = ""
) -> CompiledExpression:
    """Parse, check and compile one expression; bad text raises `InputError` with one `Problem`."""
    from parts_cli.contract.compiler import Compiler  # the tree walker; kept in its own module

    source = " ".join(str(text).split())
    try:
        tree = parse(source)
        compiler = Compiler(spec, arm, contract or "?")
        node = compiler.visit(tree.body)
    except (RecursionError, MemoryError):  # MemoryError: Python's parser on a deep chain
        error = ExpressionError("is nested too deeply", "split it into simpler parts")
        problem = Problem(what=f"expression {error.what}", field=field, hint=error.hint)
        raise InputError(f"invalid expression in contract {contract or '?'}", [problem]) from None
    except ExpressionError as error:
        what = f"{error.what} in `{source}`" if source else error.what
        problem = Problem(what=what, field=field, hint=error.hint)
        raise InputError(f"invalid expression in contract {contract or '?'}", [problem]) from None
    return CompiledExpression(
        source, node.evaluate, node.kind.render(), frozenset(compiler.signals), compiler.snapshots
    )


def parse(source: str) -> ast.Expression:
    """Rewrite unit literals, then parse in eval mode (whitelisting happens in the compiler)."""
    if not source:
        raise ExpressionError(
            "empty expression", "write a predicate such as `gripper.opening > 0.8`"
        )
    rewritten = _rewrite_unit_literals(source)
    try:
        return ast.parse(rewritten, mode="eval")
    except SyntaxError as error:
        detail = f" near column {error.offset}" if error.offset and rewritten == source else ""
        raise ExpressionError(
            f"does not parse ({error.msg}{detail})",
            "expressions use comparisons, and/or/not, + - * /, abs/min/max/clip, at_entry(...)",
        ) from None


def _rewrite_unit_literals(source: str) -> str:
    """`5 cm` -> `_q_cm(5)`; rejects names starting with `_` and unknown units."""
    try:
        tokens = list(tokenize.generate_tokens(io.StringIO(source).readline))
    except (tokenize.TokenError, SyntaxError, IndentationError) as error:
        raise ExpressionError(f"does not parse ({error.args[0]})") from None
    edits: list[tuple[int, int, str]] = []  # (start column, end column, replacement)
    for index, token in enumerate(tokens):
        if token.type == tokenize.COMMENT:  # a `# ...` inside a folded (`>`) block joins the text
            raise ExpressionError(
                "a `#` comment inside the expression (everything after it would be ignored)",
                "in a `>` block a `#` is part of the text: comment on the lines above it",
            )
        if token.type == tokenize.NAME and token.string.startswith("_"):
            raise ExpressionError(
                f"name `{token.string}` is not allowed", "names starting with `_` are reserved"
            )
        if token.type != tokenize.NUMBER or index + 1 >= len(tokens):
            continue
        unit = tokens[index + 1]
        if unit.type != tokenize.NAME or keyword.iskeyword(unit.string):
            continue
        if unit.string not in UNITS or unit.string == "bool":
            close = difflib.get_close_matches(unit.string, literal_units(), n=3)
            hint = f"did you mean {', '.join(close)}?" if close else ""
            raise ExpressionError(
                f"unknown unit `{unit.string}` after {token.string}",
                hint or f"units: {', '.join(literal_units())}",
            )
        edits.append((token.start[1], unit.end[1], f"{_UNIT_CALL}{unit.string}({token.string})"))
    for start, end, replacement in reversed(edits):
        source = source[:start] + replacement + source[end:]
    return source


def unit_call_name(unit: str) -> str:
    return f"{_UNIT_CALL}{unit}"


def is_unit_call(name: str) -> str | None:
    """The unit of a rewritten literal call name, or None."""
    return name[len(_UNIT_CALL) :] if name.startswith(_UNIT_CALL) else None


def missing_signal(name: str, contract: str) -> PartsRuntimeError:
    """The run-time error for a signal the observation does not carry."""
    return PartsRuntimeError(
        f"contract {contract}: signal {name!r} is missing from the observation",
        [
            Problem(
                what=f"signal {name!r} missing at run time",
                field=contract,
                hint="the backend must publish every signal its task catalogue declares",
            )
        ],
    )
