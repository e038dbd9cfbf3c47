"""Turns a whitelisted `ast` expression into nested closures, checking names and units.

Every node type that is not handled here is rejected: no attribute access other
than dotted signal names, no subscripts, no lambdas or comprehensions, no calls
other than `abs`, `min`, `max`, `clip`, `at_entry` (and the rewritten unit literals).
"""

from __future__ import annotations

import ast
import difflib
import math
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from parts_cli.catalogue import UNITS, TaskSpec
from parts_cli.contract.predicate import Evaluate, ExpressionError, is_unit_call, missing_signal
from parts_cli.contract.units import ANY, BOOL, DIMENSIONLESS, Kind, kind_of_unit

FUNCTIONS = ("abs", "min", "max", "clip", "at_entry")
MAX_ARGUMENTS = 64  # of min(...) and max(...)
_TRUTH = {"true": True, "false": False, "True": True, "False": False}
_COMPARE: dict[type, tuple[str, Callable[[float, float], bool]]] = {
    ast.Lt: ("<", operator.lt),
    ast.LtE: ("<=", operator.le),
    ast.Gt: (">", operator.gt),
    ast.GtE: (">=", operator.ge),
    ast.Eq: ("==", operator.eq),
    ast.NotEq: ("!=", operator.ne),
}
_FRIENDLY = {
    "Lambda": "a lambda",
    "ListComp": "a comprehension",
    "SetComp": "a comprehension",
    "DictComp": "a comprehension",
    "GeneratorExp": "a comprehension",
    "Subscript": "indexing",
    "IfExp": "a conditional expression",
    "NamedExpr": "`:=`",
    "List": "a list",
    "Tuple": "a tuple",
    "Dict": "a dict",
    "Set": "a set",
    "JoinedStr": "a string",
    "Starred": "`*` unpacking",
    "Await": "await",
}


def _divide(a: float, b: float) -> float:
    if b == 0:
        return math.nan if a == 0 else math.copysign(math.inf, a)
    return a / b


_ARITHMETIC: dict[type, tuple[str, Callable[[float, float], float]]] = {
    ast.Add: ("+", operator.add),
    ast.Sub: ("-", operator.sub),
    ast.Mult: ("*", operator.mul),
    ast.Div: ("/", _divide),
}


@dataclass
class Compiled:
    evaluate: Evaluate
    kind: Kind
    text: str  # canonical text with arm-resolved names (snapshot keys are made of it)


class Compiler:
    """Walks one parsed expression; collects the signals and snapshots it reads."""

    def __init__(self, spec: TaskSpec, arm: str, contract: str) -> None:
        self.spec = spec
        self.arm = arm
        self.contract = contract
        self.signals: set[str] = set()
        self.snapshots: dict[str, Evaluate] = {}
        self._in_snapshot = False

    def visit(self, node: ast.AST) -> Compiled:
        handler = getattr(self, f"visit_{type(node).__name__}", None)
        if handler is None:
            name = type(node).__name__
            described = _FRIENDLY.get(name, f"`{name}`")
            raise ExpressionError(
                f"{described} is not allowed",
                "use comparisons, and/or/not, + - * /, abs/min/max/clip, at_entry(...)",
            )
        result: Compiled = handler(node)
        return result

    # leaves ---------------------------------------------------------------------------

    def visit_Constant(self, node: ast.Constant) -> Compiled:
        value = node.value
        if isinstance(value, bool):
            return Compiled(_constant(float(value)), BOOL, "true" if value else "false")
        if isinstance(value, (int, float)):
            number = _finite(value)
            kind = ANY if number == 0 else DIMENSIONLESS
            return Compiled(_constant(number), kind, repr(number))
        raise ExpressionError(f"literal {value!r} is not allowed", "only numbers and true/false")

    def visit_Name(self, node: ast.Name) -> Compiled:
        if node.id in _TRUTH:
            return self.visit_Constant(ast.Constant(_TRUTH[node.id]))
        return self._signal(node.id)

    def visit_Attribute(self, node: ast.Attribute) -> Compiled:
        return self._signal(_dotted(node))

    def _signal(self, written: str) -> Compiled:
        name, unit = self._resolve(written)
        self.signals.add(name)  # inside at_entry(...) this is the snapshot's own set
        contract = self.contract

        def read(signals: Mapping[str, float], snapshot: Mapping[str, float] | None) -> float:
            try:
                return signals[name]
            except KeyError:
                raise missing_signal(name, contract) from None

        return Compiled(read, kind_of_unit(unit), name)

    def _resolve(self, written: str) -> tuple[str, str]:
        """The full signal name and its unit; bare per-arm names take the contract's arm."""
        by_name = {signal.name: signal for signal in self.spec.signals}
        signal = by_name.get(written)
        if signal is not None:
            return (f"{self.arm}.{written}" if signal.per_arm else written), signal.unit
        head, _, rest = written.partition(".")
        signal = by_name.get(rest)
        if head in self.spec.arms and signal is not None and signal.per_arm:
            return written, signal.unit
        raise ExpressionError(f"unknown signal `{written}`", self._suggest(written))

    def _suggest(self, written: str) -> str:
        spellings = [s.name for s in self.spec.signals]
        spellings += [
            f"{arm}.{s.name}" for s in self.spec.signals if s.per_arm for arm in self.spec.arms
        ]
        close = difflib.get_close_matches(written, spellings, n=3, cutoff=0.5)
        if close:
            return "did you mean " + ", ".join(f"`{c}`" for c in close) + "?"
        known = ", ".join(s.name for s in self.spec.signals[:8])
        return f"task {self.spec.name} publishes {known}, ..."

    # operators ------------------------------------------------------------------------

    def visit_BoolOp(self, node: ast.BoolOp) -> Compiled:
        parts = [self._truth_value(value, "and/or") for value in node.values]
        fns = tuple(part.evaluate for part in parts)
        word = " and " if isinstance(node.op, ast.And) else " or "
        text = "(" + word.join(part.text for part in parts) + ")"
        if isinstance(node.op, ast.And):
            return Compiled(lambda s, p: all(f(s, p) for f in fns), BOOL, text)
        return Compiled(lambda s, p: any(f(s, p) for f in fns), BOOL, text)

    def visit_UnaryOp(self, node: ast.UnaryOp) -> Compiled:
        if isinstance(node.op, ast.Not):
            inner = self._truth_value(node.operand, "not")
            f = inner.evaluate
            return Compiled(lambda s, p: not f(s, p), BOOL, f"(not {inner.text})")
        if isinstance(node.op, (ast.USub, ast.UAdd)):
            inner = self._number(node.operand, "unary minus")
            f = inner.evaluate
            if isinstance(node.op, ast.UAdd):
                return inner
            return Compiled(lambda s, p: -f(s, p), inner.kind, f"(-{inner.text})")
        raise ExpressionError("operator `~` is not allowed")

    def visit_BinOp(self, node: ast.BinOp) -> Compiled:
        if type(node.op) not in _ARITHMETIC:
            symbol = {ast.Pow: "**", ast.Mod: "%", ast.FloorDiv: "//"}.get(type(node.op), "bitwise")
            raise ExpressionError(f"operator `{symbol}` is not allowed", "use + - * /")
        symbol, fn = _ARITHMETIC[type(node.op)]
        left = self._number(node.left, symbol)
        right = self._number(node.right, symbol)
        kind = self._arithmetic_kind(symbol, left, right)
        a, b = left.evaluate, right.evaluate
        return Compiled(
            lambda s, p: fn(a(s, p), b(s, p)), kind, f"({left.text} {symbol} {right.text})"
        )

    def _arithmetic_kind(self, symbol: str, left: Compiled, right: Compiled) -> Kind:
        if symbol in "+-":
            if not left.kind.same_quantity(right.kind):
                raise _unit_mismatch(symbol, left, right)
            return right.kind if left.kind.any_dimension else left.kind
        if left.kind.any_dimension or (symbol == "*" and right.kind.any_dimension):
            return ANY
        if symbol == "/" and right.kind.any_dimension:
            raise ExpressionError("division by the literal 0")
        sign = 1 if symbol == "*" else -1
        return Kind(dimension=left.kind.dimension.times(right.kind.dimension, sign))

    def visit_Compare(self, node: ast.Compare) -> Compiled:
        if any(type(op) not in _COMPARE for op in node.ops):
            raise ExpressionError("`in` / `is` comparisons are not allowed", "use < <= > >= == !=")
        operands = [self.visit(node.left)] + [self.visit(c) for c in node.comparators]
        steps: list[tuple[Callable[[float, float], bool], Evaluate]] = []
        text = operands[0].text
        for op, left, right in zip(node.ops, operands, operands[1:], strict=False):
            symbol, fn = _COMPARE[type(op)]
            self._check_comparable(symbol, left, right)
            steps.append((fn, right.evaluate))
            text += f" {symbol} {right.text}"
        first = operands[0].evaluate
        if len(steps) == 1:
            (fn, b), a = steps[0], first
            return Compiled(lambda s, p: fn(a(s, p), b(s, p)), BOOL, f"({text})")

        def chained(s: Mapping[str, float], p: Mapping[str, float] | None) -> bool:
            left_value = first(s, p)
            for fn, right_fn in steps:
                right_value = right_fn(s, p)
                if not fn(left_value, right_value):
                    return False
                left_value = right_value
            return True

        return Compiled(chained, BOOL, f"({text})")

    def _check_comparable(self, symbol: str, left: Compiled, right: Compiled) -> None:
        if left.kind.boolean and right.kind.boolean:
            if symbol not in ("==", "!="):
                raise ExpressionError(
                    f"`{symbol}` between truth values", "use == or !=, or and/or/not"
                )
            return
        if not left.kind.same_quantity(right.kind):
            raise _unit_mismatch(symbol, left, right)

    # calls ----------------------------------------------------------------------------

    def visit_Call(self, node: ast.Call) -> Compiled:
        name = node.func.id if isinstance(node.func, ast.Name) else None
        unit = is_unit_call(name) if name else None
        if unit is not None and unit in UNITS:
            return self._unit_literal(node, unit)
        if name not in FUNCTIONS:
            called = name or _describe(node.func)
            raise ExpressionError(
                f"call of `{called}` is not allowed", f"functions: {', '.join(FUNCTIONS)}"
            )
        if node.keywords:
            raise ExpressionError(f"`{name}` takes no keyword arguments")
        if name == "at_entry":
            return self._at_entry(node)
        args = [self._number(arg, name) for arg in node.args]
        return self._function(name, args)

    def _unit_literal(self, node: ast.Call, unit: str) -> Compiled:
        (arg,) = node.args  # the rewriter made `_q_<unit>(<number token>)`
        number = arg.value if isinstance(arg, ast.Constant) else None
        if isinstance(number, bool) or not isinstance(number, (int, float)):
            raise ExpressionError(
                f"literal `{ast.unparse(arg)} {unit}` is not allowed", "a real number, e.g. `5 cm`"
            )
        value = _finite(number) * UNITS[unit][1]
        kind = kind_of_unit(unit)
        return Compiled(_constant(value), kind, f"{value!r} {kind.render()}")

    def _function(self, name: str, args: list[Compiled]) -> Compiled:
        low, high = {"abs": (1, 1), "clip": (3, 3)}.get(name, (2, MAX_ARGUMENTS))
        if not low <= len(args) <= high:
            usage = {"abs": "abs(x)", "clip": "clip(x, low, high)"}.get(
                name, f"{name}(a, b, ...) with 2 to {MAX_ARGUMENTS} arguments"
            )
            raise ExpressionError(f"`{name}` takes {usage}, not {len(args)}")
        for other in args[1:]:
            if not args[0].kind.same_quantity(other.kind):
                raise _unit_mismatch(f"{name}(...)", args[0], other)
        kinds = [arg.kind for arg in args if not arg.kind.any_dimension]
        kind = kinds[0] if kinds else ANY
        fns = tuple(arg.evaluate for arg in args)
        text = f"{name}({', '.join(arg.text for arg in args)})"
        if name == "abs":
            (f,) = fns
            return Compiled(lambda s, p: abs(f(s, p)), kind, text)
        if name == "clip":
            x, lo, hi = fns
            return Compiled(lambda s, p: min(max(x(s, p), lo(s, p)), hi(s, p)), kind, text)
        pick = min if name == "min" else max
        return Compiled(lambda s, p: pick(f(s, p) for f in fns), kind, text)

    def _at_entry(self, node: ast.Call) -> Compiled:
        if len(node.args) != 1:
            raise ExpressionError("`at_entry` takes one expression, e.g. at_entry(ee.z)")
        if self._in_snapshot:
            raise ExpressionError("`at_entry` cannot be nested")
        outer, self.signals, self._in_snapshot = self.signals, set(), True
        try:
            inner = self.visit(node.args[0])
            read_inside = self.signals
        finally:
            self.signals, self._in_snapshot = outer, False
        if not read_inside:
            raise ExpressionError("`at_entry(...)` must read a signal, e.g. at_entry(ee.z)")
        key, contract = inner.text, self.contract
        self.snapshots[key] = inner.evaluate

        def recall(signals: Mapping[str, float], snapshot: Mapping[str, float] | None) -> float:
            if snapshot is None or key not in snapshot:
                raise _missing_snapshot(key, contract)
            return snapshot[key]

        return Compiled(recall, inner.kind, f"at_entry({key})")

    # helpers --------------------------------------------------------------------------

    def _number(self, node: ast.AST, where: str) -> Compiled:
        result = self.visit(node)
        if result.kind.boolean:
            raise ExpressionError(
                f"truth value `{result.text}` used as a number in {where}",
                "compare numbers instead",
            )
        return result

    def _truth_value(self, node: ast.AST, where: str) -> Compiled:
        result = self.visit(node)
        if not result.kind.boolean:
            raise ExpressionError(
                f"number `{result.text}` ({result.kind.render()}) used as a truth value in {where}",
                f"compare it, e.g. `{result.text} > 0`",
            )
        return result


def _finite(value: int | float) -> float:
    """A number literal as a float; one beyond the float range (`1e999`) is an error."""
    try:
        number = float(value)
    except OverflowError:  # an integer literal of more than 308 digits
        number = math.inf
    if not math.isfinite(number):
        raise ExpressionError(
            "a number literal is beyond the float range (about 1.8e308)",
            "write a number of ordinary size",
        )
    return number


def _constant(value: float) -> Evaluate:
    def constant(signals: Mapping[str, float], snapshot: Mapping[str, float] | None) -> float:
        return value

    return constant


def _dotted(node: ast.AST) -> str:
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        raise ExpressionError(
            "attribute access is not allowed", "signal names are dotted names such as `ee.z`"
        )
    parts.append(node.id)
    return ".".join(reversed(parts))


def _describe(node: ast.AST) -> str:
    try:
        return _dotted(node)
    except ExpressionError:
        return ast.unparse(node)


def _unit_mismatch(symbol: str, left: Compiled, right: Compiled) -> ExpressionError:
    return ExpressionError(
        f"unit mismatch: `{left.text}` is {left.kind.render()} but `{right.text}` is "
        f"{right.kind.render()} (in `{symbol}`)",
        "give literals the signal's unit, e.g. `5 cm` for metres, `0.5 s` for seconds",
    )


def _missing_snapshot(key: str, contract: str) -> Exception:
    from parts_cli.errors import PartsRuntimeError, Problem

    return PartsRuntimeError(
        f"contract {contract}: at_entry({key}) has no snapshot",
        [
            Problem(
                what=f"at_entry({key}) evaluated without a snapshot",
                field=contract,
                hint="take `snapshot(signals)` when the attempt begins and pass it",
            )
        ],
    )
