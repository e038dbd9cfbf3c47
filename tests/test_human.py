"""The human at the terminal: prompts driven through input, records with their source."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
from collections.abc import Iterator

import pytest
from rich.console import Console

from parts_cli.human import InputClosed, OperatorKeys, OperatorStop, TerminalHuman


def scripted(*answers: str, tick: float = 2.0) -> TerminalHuman:
    """A TerminalHuman whose operator types `answers`; each answer takes `tick` seconds."""
    lines: Iterator[str] = iter(answers)
    now = [0.0]

    def ask(prompt: str) -> str:
        now[0] += tick
        try:
            return next(lines)
        except StopIteration:
            raise EOFError from None

    return TerminalHuman(
        ask=ask, console=Console(file=io.StringIO(), width=100), clock=lambda: now[0]
    )


def test_label_given_and_recorded_with_its_source() -> None:
    human = scripted("maybe", "y")
    assert human.label("grasp", {"brick.lift_height": 0.051, "wrist.brick_held": True}) is True
    record = human.records[-1]
    assert (record.kind, record.subtask, record.value, record.source) == (
        "label",
        "grasp",
        True,
        "human",
    )
    assert record.waited_s == 4.0 and human.waited_s == 4.0  # two answers, the first re-asked
    output = human.console.file.getvalue()  # type: ignore[attr-defined]
    assert "brick.lift_height" in output and "0.051" in output and "please answer" in output


def test_override_of_the_verifier_recorded() -> None:
    human = scripted("o", "")
    assert human.label("grasp", {"verdict": "success", "ee.z": 0.2}) is False
    assert human.label("grasp", {"verdict": "failure"}) is False
    assert [(r.value, r.source) for r in human.records] == [
        (False, "override"),
        (False, "reviewed"),
    ]


def test_reset_confirmed_or_refused_and_pause_not_charged_as_a_label() -> None:
    human = scripted("", "p", "", "n")
    assert human.restore_scene("grasp", "brick fell off the table") is True
    assert (
        human.restore_scene("grasp", "brick fell off the table") is False
    )  # pause, resume, then n
    kinds = [(r.kind, r.value) for r in human.records]
    assert kinds == [("restore", True), ("pause", None), ("restore", False)]
    assert human.waited_s == 2.0 + 6.0


def test_the_robot_s_words_are_shown_as_they_are_never_as_markup() -> None:
    """A reason or evidence with brackets (a device path, a tag) is printed verbatim: rich
    markup would fail on `[/dev/video0]` and swallow `[timeout]`."""
    human = scripted("", "y")
    assert human.restore_scene("grasp", "camera [/dev/video0] lost [timeout]") is True
    assert human.label("grasp", {"status [bold]": "[red]stale[/]"}) is True
    output = human.console.file.getvalue()  # type: ignore[attr-defined]
    assert "camera [/dev/video0] lost [timeout]" in output
    assert "status [bold]" in output and "[red]stale[/]" in output


def test_stop_key_and_closed_input_stop_the_run() -> None:
    with pytest.raises(OperatorStop, match="stopped by the operator"):
        scripted("s").label("grasp", {})
    with pytest.raises(InputClosed, match="no human at the terminal: standard input closed"):
        scripted().restore_scene("grasp", "why")


def test_terminal_human_reads_the_process_input(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("n\n"))
    human = TerminalHuman(console=Console(file=io.StringIO()))
    assert human.label("grasp", {"gripper.opening": 0.1}) is False
    assert human.records[0].source == "human"


def test_operator_keys_pause_stop_estop() -> None:
    keys = OperatorKeys(io.StringIO("p\nx\ne\np\nr\ns\n")).start()
    keys._thread.join(timeout=60)  # it ends at the input's end: the bound only guards a hang
    assert keys.poll() == ["pause", "estop", "pause", "release", "stop"]
    assert (keys.paused, keys.estop_engaged, keys.stop_requested) == (False, False, True)


def test_label_asked_at_the_robot_terminal_through_the_robot_server() -> None:
    """`parts robot serve --human terminal`: the operator at the robot answers over stdin."""
    env = {**os.environ, "MUJOCO_GL": "egl", "PARTS_ROBOT_TOKEN": "tok"}
    command = [
        sys.executable,
        "-m",
        "parts_cli",
        "robot",
        "serve",
        "--port",
        "0",
        "--human",
        "terminal",
    ]
    server = subprocess.Popen(
        command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert server.stdout is not None and server.stdin is not None
        match = re.search(r"remote://[\d.]+:\d+", server.stdout.readline())
        assert match, "the server prints its address"
        from parts_cli.serve.remote_backend import RemoteBackend

        robot = RemoteBackend(match.group(0), "tok")
        server.stdin.write("o\n\n")
        server.stdin.flush()
        assert robot.human.label("grasp", {"verdict": "failure"}) is True  # overridden at the robot
        assert robot.human.restore_scene("grasp", "brick out of reach") is True
        assert robot.human.waited_s > 0.0  # type: ignore[attr-defined]
        robot.close()
    finally:
        server.terminate()
        server.wait(timeout=10)
