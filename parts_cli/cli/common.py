"""Shared CLI pieces: the error boundary, consoles and option aliases."""

from __future__ import annotations

import contextlib
import functools
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import Annotated, Any, TextIO, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from parts_cli.errors import PartsError, PartsRuntimeError
from parts_cli.human import OperatorKeys, OperatorStop, TerminalHuman
from parts_cli.writes import strict_json

# No emoji codes: a message quoting `mod:x:` or a path with `:warning:` prints as written.
console = Console(emoji=False)
err_console = Console(stderr=True, soft_wrap=True, emoji=False)

F = TypeVar("F", bound=Callable[..., Any])


def on_command_line(ctx: typer.Context, name: str) -> bool:
    """Whether the option `name` was given on the command line (not left at its default)."""
    return getattr(ctx.get_parameter_source(name), "name", "") == "COMMANDLINE"


def render_error(error: PartsError, *, as_json: bool = False) -> None:
    """Print an error: one line per problem, where first, then what and the hint."""
    if as_json:
        payload = {
            "ok": False,
            "error": error.message,
            "problems": [problem.to_json() for problem in error.problems],
        }
        sys.stdout.write(strict_json(payload, indent=2) + "\n")
        return
    err_console.print(f"[bold red]error:[/] {escape(error.message)}", highlight=False)
    for problem in error.problems:
        err_console.print(f"  {problem.render()}", highlight=False, markup=False)


def _describe_os_error(error: OSError) -> str:
    """'No space left on device: runs/x/state.json', without the errno noise."""
    what = error.strerror or str(error)
    names = [str(name) for name in (error.filename, error.filename2) if name is not None]
    return f"{what}: {' -> '.join(names)}" if names else what


def handle_errors(func: F) -> F:
    """Turn `PartsError` into a clean message and its exit code (2 bad input, 1 runtime)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except PartsError as error:
            render_error(error, as_json=bool(kwargs.get("json_output")))
            raise typer.Exit(error.exit_code) from None
        except OSError as error:  # a full disk, a vanished folder: a runtime failure, exit 1
            render_error(
                PartsRuntimeError(_describe_os_error(error)),
                as_json=bool(kwargs.get("json_output")),
            )
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            err_console.print("[yellow]interrupted[/]")
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


@contextlib.contextmanager
def resume_hint(text: str) -> Iterator[None]:
    """On Ctrl-C inside the block, say how the work done so far is picked up again."""
    try:
        yield
    except KeyboardInterrupt:
        err_console.print(f"[yellow]{escape(text)}[/]", highlight=False)
        raise


class StopFlag:
    """A SIGINT handler for long work: the first Ctrl-C asks it to stop after the current
    `unit` (an attempt, a training step) with everything saved; the second stops it now."""

    def __init__(self, unit: str) -> None:
        self.unit = unit
        self.requested = False

    def __call__(self) -> bool:
        return self.requested

    def handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        console.print(
            f"[yellow]stopping after the current {self.unit} (Ctrl-C again to stop now)[/]"
        )


PAUSED_NOTE = "[bold yellow]PAUSED[/]: the robot holds still (p + Enter resumes)"


def watch_operator_keys(
    backends: Sequence[object], stream: TextIO | None = None
) -> OperatorKeys | None:
    """For robots driven in-process (`--backend module:Class`, each behind its
    `GuardedBackend`), read the operator's keys from `stream` (standard input), each + Enter,
    as `parts robot serve` does: `e` e-stop, `r` release, `p` pause/resume, `s` stop the run
    at its next safe point. None (nothing read) where there is none: the sim, or a served
    robot (its server reads them)."""
    from parts_cli.safety import GuardedBackend

    # Each robot once: targets sharing one (a run's and the base's session) would toggle its
    # pause twice per `p`, which is no pause at all.
    robots = list({id(b): b for b in backends if isinstance(b, GuardedBackend)}.values())
    if not robots:
        return None

    def on_key(command: str) -> None:
        for robot in robots:
            if command == "pause":
                robot.pause.toggle()
            elif command == "stop":
                robot.stop_requested = True
            elif command == "estop":
                robot.estop("operator")
            else:
                robot.release("operator")
        err_console.print(
            {
                "pause": PAUSED_NOTE if robots[0].pause.paused else "resumed",
                "stop": "stop requested: the run stops at its next safe point, everything saved",
                "estop": "e-stop [bold red]ENGAGED[/]: nothing moves until r + Enter",
                "release": "e-stop released",
            }[command]
        )

    keys = OperatorKeys(stream, on_command=on_key, console=err_console)
    for robot in robots:  # a driver's own terminal operator answers through the key reader
        human = getattr(robot.inner, "human", None)
        if isinstance(human, TerminalHuman) and human.ask is input:
            human.ask = keys.ask  # one reader of standard input, not two
    return keys.start()


@contextlib.contextmanager
def operator_stop_ends_like_ctrl_c() -> Iterator[None]:
    """The robot operator's stop (`s`), raised at a safe point, ends the command as a Ctrl-C
    does (the resume hint where there is one, exit 130), its message printed first."""
    try:
        yield
    except OperatorStop as stop:
        err_console.print(f"[yellow]{escape(stop.message)}[/]", highlight=False)
        raise KeyboardInterrupt from None


RobotConfigOption = Annotated[
    Path | None,
    typer.Option(
        "--robot-config",
        help="YAML robot configuration (safety limits) for a `module:Class` robot run in-process.",
    ),
]


MAX_SIDEWAYS_ITEMS = 4  # more items than this stay rows (a column each would not fit either)


def counted(number: int, noun: str) -> str:
    """'1 seed', '20 seeds': a count with its noun in the right number."""
    return f"{number} {noun}" + ("" if number == 1 else "s")


def fitted_table(title: str, header: list[str], rows: list[list[str]]) -> Table:
    """One row per item where that fits the terminal; else, for a few items, turned on its side
    (one column per item, one row per figure), so that a narrow terminal does not break a
    number in two; many items stay rows, their cells wrapped at spaces."""
    from rich.cells import cell_len

    widths = [max(cell_len(text) for text in column) for column in zip(header, *rows, strict=True)]
    fits = sum(widths) + 3 * len(widths) + 1 <= console.width  # cells, their padding and rules
    if fits or len(rows) > MAX_SIDEWAYS_ITEMS:
        wide = Table(title=title)
        for column in header:
            wide.add_column(column, no_wrap=fits)
        for row in rows:
            wide.add_row(*row)
        return wide
    tall = Table(title=title)
    tall.add_column(header[0], no_wrap=True)
    for row in rows:
        tall.add_column(row[0], justify="right")  # wraps at the spaces between figures
    for index, figure in enumerate(header[1:], start=1):
        tall.add_row(figure, *(row[index] for row in rows))
    return tall
