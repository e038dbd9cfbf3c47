"""The human at the terminal: labels, scene restores, and operator keys.

`TerminalHuman` implements the `Human` protocol for a real robot. Where a contract asks
for a label it prints the verifier's evidence and asks; where the evidence carries the
verifier's own `verdict` (review mode) Enter keeps it and `o` overrides it. Where a reset
needs a person it asks the operator to restore the scene and confirm. At any prompt `p`
pauses (until Enter) and `s` stops the run (`OperatorStop`, a clean exit; everything
recorded so far is saved by the caller); an input that has ended (standard input closed)
is `InputClosed`: no human is there to answer. Every answer is recorded with its source,
and the seconds spent waiting (`waited_s`) are not robot rollout time.

`OperatorKeys` reads keys typed while the robot runs (`p` pause/resume, `s` stop,
`e` e-stop, `r` release the e-stop), one per line, from a background thread; `parts robot
serve` (and an in-process robot run with `--robot-config`) reads them that way and passes
every other line to the operator's prompts. `OperatorPause` is what `p` toggles: while it is
on, a call that would move the robot waits (`GuardedBackend`).
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TextIO

from rich.console import Console
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from parts_cli.errors import PartsRuntimeError


class OperatorStop(PartsRuntimeError):
    """The operator stopped the run from the terminal."""


class InputClosed(OperatorStop):
    """The operator's input ended (standard input closed) while an answer was awaited: no
    human is at the terminal to give a label or confirm a scene restore."""

    def __init__(self) -> None:
        super().__init__("no human at the terminal: standard input closed")


@dataclass
class HumanRecord:
    """One thing the operator decided."""

    kind: str  # "label", "restore", "pause"
    subtask: str
    value: bool | None  # the label, or whether the scene was restored
    source: str  # "human" (asked), "reviewed" (kept the verifier's verdict), "override"
    waited_s: float  # seconds spent waiting for the answer
    at: float  # wall-clock time of the answer (time.time())


def _evidence_table(subtask: str, evidence: dict[str, Any]) -> Table:
    table = Table(title=f"attempt at {escape(subtask)}: evidence", show_header=True)
    table.add_column("signal")
    table.add_column("value", justify="right")
    for name, value in evidence.items():
        shown = f"{value:.4g}" if isinstance(value, float) else str(value)
        table.add_row(Text(str(name)), Text(shown))  # the robot's words, never markup
    return table


class TerminalHuman:
    """A person at the terminal answering for the robot (see the module docstring)."""

    def __init__(
        self,
        *,
        ask: Callable[[str], str] = input,
        console: Console | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.ask = ask  # one line of the operator's input (tests pass a scripted reader)
        self.console = console or Console(stderr=True, emoji=False)
        self.clock = clock
        self.records: list[HumanRecord] = []
        self.waited_s = 0.0  # total time with the operator: not charged to the rollout budget

    def _answer(self, prompt: str, allowed: set[str]) -> str:
        """Ask until the answer is one of `allowed`; `p` pauses, `s` stops, EOF stops."""
        while True:
            try:
                answer = self.ask(prompt).strip().lower()
            except EOFError:
                raise InputClosed from None
            if answer == "s":
                raise OperatorStop("stopped by the operator")
            if answer == "p":
                self._pause()
                continue
            if answer in allowed:
                return answer
            self.console.print(
                f"please answer one of: {', '.join(sorted(a or 'Enter' for a in allowed))}, p, s"
            )

    def _pause(self) -> None:
        started = self.clock()
        self.console.print("[yellow]paused[/]: press Enter to resume, s to stop")
        try:
            if self.ask("paused> ").strip().lower() == "s":
                raise OperatorStop("stopped by the operator")
        except EOFError:
            raise InputClosed from None
        self.records.append(
            HumanRecord("pause", "", None, "human", self.clock() - started, time.time())
        )

    def _record(self, kind: str, subtask: str, value: bool, source: str, started: float) -> None:
        waited = self.clock() - started
        self.waited_s += waited
        self.records.append(HumanRecord(kind, subtask, value, source, waited, time.time()))

    def label(self, subtask: str, evidence: dict[str, Any]) -> bool:
        """Show the evidence; the operator's label (or the verifier's, kept or overridden)."""
        started = self.clock()
        self.console.print(_evidence_table(subtask, evidence))
        verdict = evidence.get("verdict")
        if verdict in ("success", "failure"):
            answer = self._answer(
                f"verifier says {verdict}. Enter keeps it, o overrides: ", {"", "o"}
            )
            kept = verdict == "success"
            success = kept if answer == "" else not kept
            self._record(
                "label", subtask, success, "reviewed" if answer == "" else "override", started
            )
            return success
        answer = self._answer(f"did the {subtask} attempt succeed? [y/n] ", {"y", "n", "yes", "no"})
        success = answer.startswith("y")
        self._record("label", subtask, success, "human", started)
        return success

    def restore_scene(self, subtask: str, reason: str) -> bool:
        """Ask the operator to restore the scene for `subtask`; False if they cannot."""
        started = self.clock()
        self.console.print(f"[bold]reset needed[/] for {escape(subtask)}: {escape(reason)}")
        answer = self._answer(
            "restore the scene, then Enter (n if it cannot be done): ", {"", "y", "n"}
        )
        restored = answer != "n"
        self._record("restore", subtask, restored, "human", started)
        return restored


class OperatorPause:
    """The operator's pause (`p` + Enter, and again to resume): while it is on, nothing moves;
    a call that would move the robot waits in `hold` until the resume."""

    POLL_S = 0.1  # how often a waiting call asks whether it is still wanted

    def __init__(self) -> None:
        self._resumed = threading.Event()
        self._resumed.set()

    @property
    def paused(self) -> bool:
        return not self._resumed.is_set()

    def toggle(self) -> bool:
        """Pause, or resume a pause; whether it is paused now."""
        if self._resumed.is_set():
            self._resumed.clear()
        else:
            self._resumed.set()
        return self.paused

    def hold(self, still_wanted: Callable[[], bool] | None = None) -> tuple[float, bool]:
        """Wait while paused: (the seconds waited, whether the wait was given up).
        `still_wanted()` is asked as the wait begins and every POLL_S: False gives the wait up
        (the robot server's client has left); a pause taken again at once is waited out too."""
        started = time.monotonic()
        while self.paused:
            if still_wanted is not None and not still_wanted():
                return time.monotonic() - started, True
            self._resumed.wait(self.POLL_S)
        return time.monotonic() - started, False


class OperatorKeys:
    """Keys typed while the robot runs, read line by line from a background thread.

    A line whose first letter is one of `keys` is a command: it is queued for `poll()` and
    handed to `on_command` at once (the robot server's e-stop must not wait for a poll).
    Any other line answers the prompt `ask()` is waiting on, so a `TerminalHuman` built with
    `ask=keys.ask` shares the terminal with the keys. When the input ends, `on_end` is called
    once, and every prompt then raises EOFError.
    """

    KEYS = {"p": "pause", "s": "stop", "e": "estop", "r": "release"}

    def __init__(
        self,
        stream: TextIO | None = None,
        *,
        keys: dict[str, str] | None = None,
        on_command: Callable[[str], None] | None = None,
        console: Console | None = None,
        on_end: Callable[[], None] | None = None,
    ) -> None:
        self.stream = stream or sys.stdin
        self.keys = dict(self.KEYS if keys is None else keys)
        self.on_command = on_command
        self.on_end = on_end  # the input ended: no more keys, no more answers
        self.console = console or Console(stderr=True, emoji=False)
        self.paused = False
        self.stop_requested = False
        self.estop_engaged = False
        self._commands: queue.Queue[str] = queue.Queue()
        self._answers: queue.Queue[str | None] = queue.Queue()  # None: the input ended
        self._thread = threading.Thread(target=self._read, daemon=True, name="operator-keys")

    def start(self) -> OperatorKeys:
        self._thread.start()
        return self

    def _read(self) -> None:
        for line in self.stream:
            command = self.keys.get(line.strip().lower()[:1])
            if command is None:
                self._answers.put(line.rstrip("\n"))
                continue
            self._commands.put(command)
            if self.on_command is not None:
                try:
                    self.on_command(command)
                except Exception as error:  # the keys must keep being read (the e-stop's)
                    self.console.print(
                        f"{command} failed: {type(error).__name__}: {error}", markup=False
                    )
        self._answers.put(None)
        if self.on_end is not None:
            self.on_end()

    def ask(self, prompt: str) -> str:
        """The next line that is not a key (`input()` for a `TerminalHuman`); EOFError at the end."""
        self.console.print(prompt, end="", markup=False)
        answer = self._answers.get()
        if answer is None:
            self._answers.put(None)  # every later prompt ends too
            raise EOFError
        return answer

    def poll(self) -> list[str]:
        """Commands typed since the last poll, applied to `paused`/`stop_requested`/`estop_engaged`."""
        commands = []
        while not self._commands.empty():
            command = self._commands.get_nowait()
            commands.append(command)
            if command == "pause":
                self.paused = not self.paused
            elif command == "stop":
                self.stop_requested = True
            elif command in ("estop", "release"):
                self.estop_engaged = command == "estop"
        return commands

    def wait(self, timeout_s: float) -> list[str]:
        """Block up to `timeout_s` for the next command (e.g. while paused)."""
        try:
            self._commands.put(self._commands.get(timeout=timeout_s))
        except queue.Empty:
            return []
        return self.poll()
