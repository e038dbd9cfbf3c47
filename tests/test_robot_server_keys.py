"""The operator's pause and stop at the robot server (issue 6): over loopback, with the real
MuJoCo sim behind the server, and through `parts robot serve`'s standard input (a pipe)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from test_robot_server import TOKEN, raw_client, wait_until

from parts_cli.backends.sim import SimBackend
from parts_cli.safety import observed_command
from parts_cli.serve.remote_backend import RemoteBackend
from parts_cli.serve.robot_server import RobotService, host_robot
from parts_cli.serve.wire import pack, unpack


class WallClockRobot:
    """The sim with a real robot's clock: robot time runs on while nothing is sent."""

    def __init__(self) -> None:
        self.sim = SimBackend("lego_sort")
        self.spec = self.sim.spec
        self.human = self.sim.human
        self.started = time.monotonic()

    def robot_time(self) -> float:
        return time.monotonic() - self.started

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sim, name)


@pytest.fixture
def served() -> Iterator[tuple[str, RobotService, WallClockRobot]]:
    server, service = host_robot(WallClockRobot, TOKEN)
    with server:
        yield f"remote://127.0.0.1:{server.port}", service, service.backend.inner  # type: ignore[misc]
    service.close()


def in_thread(call: Any) -> tuple[threading.Thread, list[Any]]:
    results: list[Any] = []
    thread = threading.Thread(target=lambda: results.append(call()), daemon=True)
    thread.start()
    return thread, results


def test_a_pause_holds_a_step_past_the_reply_timeout_and_is_not_charged(served) -> None:
    """While paused the client's step waits (longer than its 1 s reply timeout, without a link
    error) and nothing moves; after the resume it runs, and the robot time that passed
    meanwhile is not in the step's charged time."""
    url, service, robot = served
    client = RemoteBackend(url, TOKEN, timeout_s=1.0)
    client.reset(0)
    command = robot.sim.hold_command().copy()
    assert service.toggle_pause()  # `p` + Enter
    steps, before = robot.sim._steps, client.robot_time()
    stepping, stepped = in_thread(lambda: client.step(command))
    time.sleep(1.6)
    assert stepping.is_alive() and robot.sim._steps == steps  # held; the robot still
    assert not service.toggle_pause()  # `p` again
    stepping.join(10.0)
    assert stepped and robot.sim._steps > steps
    charged = client.robot_time() - before
    assert charged < 0.5, charged  # the 1.6 s paused are not charged
    assert client.paused_s >= 1.5
    client.step(command)  # no longer paused: at once
    client.close()


def test_a_pause_holds_a_primitive_and_a_reset_until_the_resume(served) -> None:
    url, service, robot = served
    client = RemoteBackend(url, TOKEN, timeout_s=1.0)
    client.reset(0)
    service.toggle_pause()
    steps = robot.sim._steps
    moving, moved = in_thread(lambda: client.primitive("hold", "right", 30, seconds=0.2))
    time.sleep(1.3)
    assert moving.is_alive() and robot.sim._steps == steps
    service.toggle_pause()
    moving.join(10.0)
    assert moved and moved[0].ok and robot.sim._steps > steps
    service.toggle_pause()
    resetting, reset = in_thread(lambda: client.reset(1))
    time.sleep(1.3)
    assert resetting.is_alive()
    service.toggle_pause()
    resetting.join(30.0)
    assert reset
    client.close()


def test_a_step_held_by_the_pause_of_a_client_gone_never_reaches_the_robot(served) -> None:
    url, service, robot = served
    with raw_client(url) as conn:
        conn.send(pack({"auth": TOKEN}))
        conn.recv(timeout=10)  # hello
        conn.send(pack({"call": "reset", "args": {"seed": 0}}))
        conn.recv(timeout=30)
        command = robot.sim.hold_command().astype(np.float32)
        service.toggle_pause()
        conn.send(pack({"call": "step", "args": {"action": command}}))
        notice = unpack(conn.recv(timeout=10))
        assert notice == {"paused": True, "call": "step"}
        steps = robot.sim._steps
    wait_until(lambda: not service.controlled, 10.0)  # the server let go of the robot
    service.toggle_pause()
    time.sleep(0.3)
    assert robot.sim._steps == steps  # the held step was given up, never sent


def test_the_operators_stop_is_told_to_the_controlling_client_only(served) -> None:
    url, service, _ = served
    assert not service.request_stop()  # no client: nothing to stop
    first = RemoteBackend(url, TOKEN)
    first.reset(0)
    assert not first.stop_requested
    assert service.request_stop()  # `s` + Enter
    first.observe()
    assert first.stop_requested
    first.close()
    wait_until(lambda: not service.controlled, 10.0)
    second = RemoteBackend(url, TOKEN)
    second.reset(0)
    second.observe()
    assert not second.stop_requested  # the stop was for the first client's run
    second.close()


def test_parts_robot_serve_reads_p_and_s_from_its_standard_input() -> None:
    """The keys as the operator types them: lines on the server's standard input (a pipe)."""
    child = subprocess.Popen(
        [sys.executable, "-m", "parts_cli", "robot", "serve", "--token", TOKEN, "--port", "0"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "COLUMNS": "200"},
    )
    lines: list[str] = []
    assert child.stdout is not None
    stdout = child.stdout
    threading.Thread(target=lambda: lines.extend(iter(stdout.readline, "")), daemon=True).start()
    assert child.stdin is not None
    try:
        wait_until(lambda: any("remote://" in line for line in lines), 60.0)
        (url,) = re.findall(r"remote://127\.0\.0\.1:\d+", "".join(lines))
        assert any("p pause/resume" in line for line in lines)
        client = RemoteBackend(url, TOKEN, timeout_s=1.0)
        obs = client.reset(0)
        child.stdin.write("p\n")
        child.stdin.flush()
        wait_until(lambda: any("PAUSED" in line for line in lines), 10.0)
        command = observed_command(client.spec, obs)
        assert command is not None
        before = client.robot_time()
        stepping, stepped = in_thread(lambda: client.step(command))
        time.sleep(1.5)
        assert stepping.is_alive()
        child.stdin.write("p\n")
        child.stdin.flush()
        stepping.join(10.0)
        assert stepped and client.robot_time() - before < 0.5
        child.stdin.write("s\n")
        child.stdin.flush()
        wait_until(lambda: any("stop requested" in line for line in lines), 10.0)
        client.observe()
        assert client.stop_requested
        client.close()
    finally:
        child.send_signal(signal.SIGINT)
        try:
            child.wait(20)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def test_a_pause_taken_again_at_once_is_waited_out_not_given_up() -> None:
    """p, p, p in quick succession: the waiting call goes on waiting; only a client that left
    gives the wait up."""
    from parts_cli.human import OperatorPause

    pause = OperatorPause()
    pause.toggle()

    def operator() -> None:
        time.sleep(0.05)
        pause.toggle()  # resume ...
        pause.toggle()  # ... and pause again at once
        time.sleep(0.3)
        pause.toggle()

    threading.Thread(target=operator).start()
    waited, given_up = pause.hold(lambda: True)
    assert not given_up and not pause.paused and waited >= 0.3
    pause.toggle()
    assert pause.hold(lambda: False)[1] is True  # the client left: given up
