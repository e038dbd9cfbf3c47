"""An edited program (by hand or by an agent) behind a guard while the runtime calls it.

Its checks ran it once, on a smoke test; in a run it meets states that test never made. An
exception it raises, or a value of the wrong kind it returns, is a `ProgramError` naming the
file and the method (exit 1, no traceback): every attempt recorded before it stays recorded,
so the run resumes once the file is fixed. The generated programs are the library's own
classes and run unguarded.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from parts_cli.errors import PartsRuntimeError
from parts_cli.programs.interfaces import Judgement, ResetResult, Verdict

RESET_ACTIONS = ("retry", "restage", "human", "none")
# select() and verify() read one observation on the control loop's path (30 Hz): a call this
# long is a program stuck in a loop its smoke test never entered. reset() drives the robot
# through primitives and has their step budgets instead.
CALL_LIMIT_S = {"select": 2.0, "verify": 2.0}


class ProgramError(PartsRuntimeError):
    """An edited program failed while the runtime called it."""


class _TooLong(BaseException):  # not an Exception: the program's own `except Exception` misses it
    pass


@contextlib.contextmanager
def _time_limit(seconds: float | None) -> Iterator[None]:
    """Interrupt the block after `seconds` of wall-clock (SIGALRM: the main thread only;
    elsewhere, or without a limit, the block runs unbounded)."""
    usable = (
        hasattr(signal, "setitimer")
        and threading.current_thread() is threading.main_thread()
        and signal.getitimer(signal.ITIMER_REAL)[0] == 0.0  # no other timer of ours to clobber
    )
    if seconds is None or not usable:
        yield
        return

    def expired(signum: int, frame: Any) -> None:
        raise _TooLong

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _quoted(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _judgement_problem(result: Any) -> str | None:
    if not isinstance(result, Judgement):
        return f"{_quoted(result)}, not a Judgement"
    if not isinstance(result.verdict, Verdict):
        try:
            result.verdict = Verdict(result.verdict)
        except ValueError:
            verdicts = ", ".join(v.value for v in Verdict)
            return f"the verdict {_quoted(result.verdict)}, not one of {verdicts}"
    if not isinstance(result.reason, str):
        return f"the reason {_quoted(result.reason)}, not text"
    if not isinstance(result.evidence, dict) or not all(
        isinstance(key, str) for key in result.evidence
    ):
        return f"the evidence {_quoted(result.evidence)}, not a mapping of names"
    if result.verdict == Verdict.PENDING:  # only a verdict's evidence is recorded (every step
        return None  # of an attempt is pending: no JSON round on the control loop's path)
    try:
        json.dumps(result.evidence)
    except (TypeError, ValueError):
        return "evidence that is not numbers, truth values or text (it is recorded as JSON)"
    return None


def _reset_problem(result: Any) -> str | None:
    if not isinstance(result, ResetResult):
        return f"{_quoted(result)}, not a ResetResult"
    if not isinstance(result.ok, bool):
        return f"ok={_quoted(result.ok)}, not True or False"
    if result.action not in RESET_ACTIONS:
        return f"the action {_quoted(result.action)}, not one of {', '.join(RESET_ACTIONS)}"
    if isinstance(result.steps, bool) or not isinstance(result.steps, int) or result.steps < 0:
        return f"steps={_quoted(result.steps)}, not a count"
    if not isinstance(result.message, str):
        return f"the message {_quoted(result.message)}, not text"
    return None


def _selection_problem(name: str) -> Callable[[Any], str | None]:
    def problem(result: Any) -> str | None:
        if result is None or result == name:
            return None
        return f"{_quoted(result)}: a contract's selector returns its own name ({name!r}) or None"

    return problem


def _no_value(result: Any) -> str | None:
    return None


class GuardedProgram:
    """`program` (from `file`), each call checked; attributes that are not methods pass."""

    def __init__(self, program: Any, file: Path, contract_name: str) -> None:
        self.inner = program
        self._file = file
        self._returns: dict[str, Callable[[Any], str | None]] = {
            "select": _selection_problem(contract_name),
            "verify": _judgement_problem,
            "reset": _reset_problem if file.name == "reset.py" else _no_value,
        }

    def __getattr__(self, name: str) -> Any:  # once per method: the wrapper is kept
        attribute = getattr(self.inner, name)
        if not callable(attribute) or name.startswith("__"):
            return attribute
        check = self._returns.get(name, _no_value)
        limit = CALL_LIMIT_S.get(name)

        def call(*args: Any, **kwargs: Any) -> Any:
            try:
                with _time_limit(limit):
                    result = attribute(*args, **kwargs)
            except _TooLong:
                raise ProgramError(
                    f"{self._file}: {name}() ran for more than {limit:g} s (a loop that does "
                    "not end?); the robot was sent nothing meanwhile"
                ) from None
            except Exception as error:  # noqa: BLE001 - any failure of the program is its own
                raise ProgramError(
                    f"{self._file}: {name}() raised {type(error).__name__}: {error}"
                ) from None
            problem = check(result)
            if problem is not None:
                raise ProgramError(f"{self._file}: {name}() returned {problem}")
            return result

        self.__dict__[name] = call  # found as an attribute from now on, __getattr__ not asked
        return call


def build_guarded(cls: type, file: Path, contract: Any, spec: Any) -> GuardedProgram:
    """`cls(contract, spec)` behind a guard; a constructor that raises is a `ProgramError`."""
    try:
        program = cls(contract, spec)
    except Exception as error:  # noqa: BLE001
        raise ProgramError(
            f"{file}: {cls.__name__}(contract, spec) raised {type(error).__name__}: {error}"
        ) from None
    return GuardedProgram(program, file, contract.name)
