"""`parts robot serve --human terminal` whose standard input closes: no human is at the robot's
terminal, which the server says (to its own console and to the client, `human: ...`), and goes
on serving; the client's command ends with exit 1, nothing it recorded lost. A real server
process over loopback, the real MuJoCo sim behind it."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import json
import re
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_robot_config_in_process import CONTRACT, needs_checkpoint
from test_robot_server import wait_until
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.errors import PartsRuntimeError, RobotFault
from parts_cli.learner.curation import read_online_replay
from parts_cli.serve import fetch_catalogue
from parts_cli.serve.remote_backend import RemoteBackend

TOKEN = "human-token"
NO_HUMAN = "no human at the terminal: standard input closed"


class Served:
    """A `parts robot serve --human terminal` process: its address, its standard input, and
    what it printed on its standard error (read as it comes)."""

    def __init__(self) -> None:
        command = [sys.executable, "-m", "parts_cli", "robot", "serve", "--port", "0"]
        self.process = subprocess.Popen(
            [*command, "--human", "terminal"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PARTS_ROBOT_TOKEN": TOKEN, "COLUMNS": "200"},
        )
        assert self.process.stdout is not None and self.process.stderr is not None
        match = re.search(r"remote://[\d.]+:\d+", self.process.stdout.readline())
        assert match, "the server prints its address"
        self.url = match.group(0)
        self.errors: list[str] = []
        stderr = self.process.stderr
        threading.Thread(
            target=lambda: self.errors.extend(iter(stderr.readline, "")), daemon=True
        ).start()

    def answer_then_leave(self, *answers: str) -> None:
        """The operator types `answers`, then the terminal goes (standard input closed)."""
        assert self.process.stdin is not None
        self.process.stdin.write("".join(f"{answer}\n" for answer in answers))
        self.process.stdin.close()

    @property
    def log(self) -> str:
        return "".join(self.errors)


@pytest.fixture
def served(monkeypatch: pytest.MonkeyPatch) -> Iterator[Served]:
    monkeypatch.setenv("PARTS_ROBOT_TOKEN", TOKEN)  # open_session links up with it
    server = Served()
    try:
        yield server
    finally:
        server.process.terminate()
        server.process.wait(timeout=20)


def test_a_closed_standard_input_is_said_to_the_client_and_the_server_goes_on(served) -> None:
    robot = RemoteBackend(served.url, TOKEN)
    robot.reset(0)
    served.answer_then_leave("")  # keeps the first verdict, then no one is there
    assert robot.human.label("grasp", {"verdict": "failure"}) is False  # answered
    for ask in (
        lambda: robot.human.label("grasp", {"verdict": "success"}),
        lambda: robot.human.restore_scene("grasp", "brick out of reach"),
    ):
        with pytest.raises(PartsRuntimeError, match=NO_HUMAN) as raised:
            ask()
        assert not isinstance(raised.value, RobotFault)  # the link is fine: no link failure
    robot.observe()  # the same link still serves
    robot.close()
    assert fetch_catalogue(served.url, TOKEN).name == "lego_sort"  # and so does the server
    wait_until(lambda: served.log.count("not answered") == 2, 10.0)  # said as it happened
    assert "standard input closed: the e, r, p and s keys are no longer read" in served.log
    assert f"human_label not answered: {NO_HUMAN}" in served.log
    assert "no human here answers labels or scene restores" in served.log
    assert "Traceback" not in served.log
    assert served.process.poll() is None


@needs_checkpoint
def test_train_ends_with_exit_1_and_keeps_every_attempt_recorded(served, tmp_path: Path) -> None:
    """Every verdict labelled at the robot: the first is answered, then the terminal goes; the
    run ends with exit 1 naming why, the answered attempt kept, none recorded as a link
    failure, and the robot time spent since stays charged."""
    contract = tmp_path / "lego_grasp.yaml"
    contract.write_text(CONTRACT.read_text().replace("labels: auto", "labels: review"))
    served.answer_then_leave("n", "")  # answers an uncertain verdict, or keeps one reviewed
    args = ["train", "--contract", str(contract), "--backend", served.url, "--budget", "10m"]
    result = CliRunner().invoke(app, [*args, "--runs-dir", str(tmp_path), "--run", "r", "--quiet"])
    output = " ".join(result.output.split())
    assert result.exit_code == 1, result.output
    assert "could not ask for" in output and NO_HUMAN in output
    assert "every attempt recorded before it is kept" in output
    assert "Traceback" not in output and "reported an error" not in output
    recorded = read_online_replay(tmp_path / "r" / "replay" / "lego_grasp")
    assert recorded  # the answered attempt, labelled at the robot, not a link's failure
    assert {record.source for record in recorded} <= {"human", "reviewed", "override"}
    state = json.loads((tmp_path / "r" / "state.json").read_text())
    assert state["spent_s"] > max(record.meta["budget_spent_s"] for record in recorded)
    assert served.process.poll() is None and "Traceback" not in served.log
