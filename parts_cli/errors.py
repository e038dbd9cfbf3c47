"""Error types that the CLI turns into clean messages and exit codes.

`InputError` is bad input (a contract, a flag, a file, a frame): exit 2.
`PartsRuntimeError` is a failure while doing the work (a dead server, a reset
that cannot finish): exit 1. Both carry *where* (file:line:col, a field path,
a flag) and *what* (and, where we know it, what would be right).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Problem:
    """One thing wrong with an input, located as precisely as we can."""

    what: str
    where: str = ""  # "contracts/x.yaml:12:5" or "--budget"
    field: str = ""  # dotted field path, e.g. "action.bounds.right.gripper"
    hint: str = ""  # what would be right

    def render(self) -> str:
        head = ": ".join(part for part in (self.where, self.field) if part)
        text = f"{head}: {self.what}" if head else self.what
        return f"{text} ({self.hint})" if self.hint else text

    def to_json(self) -> dict[str, str]:
        return {"where": self.where, "field": self.field, "what": self.what, "hint": self.hint}


class PartsError(Exception):
    """Base class of the errors the CLI renders without a traceback."""

    exit_code = 1

    def __init__(self, message: str, problems: list[Problem] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.problems: list[Problem] = problems or []


class InputError(PartsError):
    """Bad input from the user: exit code 2."""

    exit_code = 2


class PartsRuntimeError(PartsError):
    """A failure while running: exit code 1."""

    exit_code = 1


class RobotFault(PartsRuntimeError):
    """The robot failed under the runtime: its driver raised, or the link to it (or to the
    base policy's server) was lost. The runtime records the attempt in progress as a failure
    (never a success), and the command ends here: exit 1, the run resumable."""


def damaged_file(path: object, error: BaseException, what: str, hint: str) -> InputError:
    """`path` could not be read back (truncated, torn, not what it should hold): an input error
    naming the file and the reader's first line of complaint."""
    detail = str(error).splitlines()[0][:200] if str(error) else type(error).__name__
    return InputError(f"{path}: {what}", [Problem(what=detail, where=str(path), hint=hint)])


@dataclass
class ProblemList:
    """Collects problems while checking, then raises them together."""

    problems: list[Problem] = field(default_factory=list)

    def add(self, what: str, *, where: str = "", field: str = "", hint: str = "") -> None:
        self.problems.append(Problem(what=what, where=where, field=field, hint=hint))

    def raise_if_any(self, message: str) -> None:
        if self.problems:
            raise InputError(message, list(self.problems))
