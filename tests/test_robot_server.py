"""The robot server over loopback with the real MuJoCo sim behind it."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator

import numpy as np
import pytest
import websockets
from websockets.sync.client import connect

from parts_cli.backends.protocol import Backend
from parts_cli.backends.sim import SimBackend
from parts_cli.errors import InputError
from parts_cli.safety import RobotConfig, SafetyConfig
from parts_cli.serve import fetch_catalogue, resolve_backend
from parts_cli.serve import robot_protocol as rp
from parts_cli.serve.errors import RobotLinkError
from parts_cli.serve.hosting import HostedServer
from parts_cli.serve.loopback_bench import bench_spec
from parts_cli.serve.remote_backend import RemoteBackend
from parts_cli.serve.robot_server import RobotService, host_robot
from parts_cli.serve.wire import pack, unpack

TOKEN = "s3cret-token"


@pytest.fixture
def served() -> Iterator[tuple[str, RobotService, SimBackend]]:
    config = RobotConfig(
        safety=SafetyConfig(workspace={"right.z": (0.02, 0.5)}, max_step_change={"right.x": 0.01})
    )
    server, service = host_robot(lambda: SimBackend("lego_sort"), TOKEN, config=config)
    with server:
        yield f"remote://127.0.0.1:{server.port}", service, service.backend.inner  # type: ignore[misc]
    service.close()


def raw_client(url: str):
    return connect(url.replace("remote://", "ws://"), compression=None, proxy=None, max_size=None)


def wait_until(condition, timeout_s: float) -> float:
    started = time.monotonic()
    while not condition():
        if time.monotonic() - started > timeout_s:
            raise AssertionError(f"not within {timeout_s} s")
        time.sleep(0.02)
    return time.monotonic() - started


def test_remote_backend_round_trip_matches_the_sim(served) -> None:
    url, service, sim = served
    robot = resolve_backend(url, "lego_sort", token=TOKEN)
    assert isinstance(robot, Backend)
    assert robot.spec == sim.spec and fetch_catalogue(url, TOKEN) == sim.spec
    obs = robot.reset(3)
    assert obs.proprio.tobytes() == sim.observe().proprio.tobytes()
    assert obs.policy_input is not None and obs.policy_input.shape == (17,)
    command = sim.hold_command()
    command[2] = 0.0  # below the workspace box: clipped to 0.02
    command[0] += 0.2  # a jump: limited to 0.01 per step
    after = robot.step(command)
    reasons = {c.coordinate: c.reason for c in robot.last_corrections}
    assert reasons == {"right.z": "workspace", "right.x": "step_limit"}
    assert sim.hold_command()[2] == pytest.approx(0.02) and after.time == pytest.approx(1 / 30)
    closing = sim.hold_command()
    closing[4] = 0.2
    for _ in range(15):
        robot.step(closing)
    assert robot.observe().signals["right.gripper.opening"] < 0.3
    assert robot.primitive("open", "right", 30).ok
    opened = robot.observe().signals
    assert opened["right.gripper.command"] == 1.0 and opened["right.gripper.opening"] > 0.95
    assert sim.observe().signals["right.gripper.opening"] == opened["right.gripper.opening"]
    assert robot.robot_time() == pytest.approx(sim.robot_time())
    assert robot.task_report().stages == sim.task_report().stages
    assert robot.ground_truth("grasp", "right") == sim.ground_truth("grasp", "right")
    nan = np.full(5, np.nan, dtype=np.float32)
    robot.step(nan)
    assert robot.held is False and {c.reason for c in robot.last_corrections} == {"not_finite"}
    robot.close()


def test_wrong_or_missing_token_is_refused(served) -> None:
    url, service, _ = served
    with pytest.raises(InputError, match="refused the token"):
        RemoteBackend(url, "wrong")
    with raw_client(url) as conn:
        conn.send(pack({"call": "observe", "args": {}}))  # no auth frame first
        assert conn.recv(timeout=2).startswith("auth:")
    assert not service.controlled and sum("refused" in e for e in service.events) == 2


def test_garbage_and_oversize_frames_refused_while_good_client_works(served) -> None:
    url, service, sim = served
    good = RemoteBackend(url, TOKEN)
    good.reset(0)
    with raw_client(url) as stranger:  # unauthenticated garbage
        stranger.send(b"\xc1\xc1\xc1 not msgpack")
        assert stranger.recv(timeout=2).startswith("auth:")
    with raw_client(url) as huge:  # 2 MiB first frame: over the 1 MiB request limit
        huge.send(b"\x00" * (2 << 20))
        with pytest.raises(websockets.ConnectionClosed):
            huge.recv(timeout=2)
        assert huge.close_code == 1009
    with raw_client(url) as second:  # authenticated, but the robot is taken
        second.send(pack({"auth": TOKEN}))
        assert second.recv(timeout=2).startswith("busy:")
    for _ in range(5):
        good.step(sim.hold_command())
    assert good.robot_time() == pytest.approx(5 / 30)
    good.close()
    wait_until(lambda: not service.controlled, 2.0)
    with raw_client(
        url
    ) as controller:  # malformed requests from the controller: error frames, link open
        controller.send(pack({"auth": TOKEN}))
        assert unpack(controller.recv(timeout=2))["task"]["name"] == "lego_sort"
        for bad in (
            b"\x93\x01",
            pack({"call": "fly", "args": {}}),
            pack({"call": "step", "args": {"action": 3}}),
        ):
            controller.send(bad)
            assert controller.recv(timeout=2).startswith("bad_request:")
        controller.send(pack({"call": "robot_time", "args": {}}))
        assert unpack(controller.recv(timeout=2))["value"] == pytest.approx(5 / 30)


CLIENT = textwrap.dedent(
    """
    import sys
    from parts_cli.serve.remote_backend import RemoteBackend
    robot = RemoteBackend(sys.argv[1], sys.argv[2])
    robot.reset(1)
    while True:
        robot.step(robot.observe().proprio[:5])
        print("stepping", flush=True)
    """
)


def client_process(url: str) -> subprocess.Popen:
    process = subprocess.Popen(
        [sys.executable, "-c", CLIENT, url, TOKEN],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
    )
    assert process.stdout is not None and process.stdout.readline().strip() == "stepping"
    return process


@pytest.mark.parametrize("how", ["kill", "freeze"])
def test_client_gone_mid_attempt_leaves_server_serving_and_robot_still(served, how: str) -> None:
    url, service, sim = served
    process = client_process(url)
    assert service.controlled
    process.send_signal(signal.SIGKILL if how == "kill" else signal.SIGSTOP)
    try:
        # A killed client's link closes at once: noticed before any missed heartbeat could be
        # (a pong is overdue only PING_TIMEOUT_S after a ping). A frozen one is dropped by the
        # heartbeat, which takes up to PING_INTERVAL_S + PING_TIMEOUT_S + the 1 s close
        # timeout (about 4 s); that bound only tells it from a hang, with room for a loaded
        # machine.
        noticed = wait_until(lambda: not service.controlled, 60.0)
        assert noticed < (rp.PING_TIMEOUT_S if how == "kill" else 60.0)
        frozen_at = sim.robot_time()
        time.sleep(0.2)
        assert sim.robot_time() == frozen_at  # no command reaches the robot any more
        assert any("holding still" in event for event in service.events)
        robot = RemoteBackend(url, TOKEN)  # the run resumes from a new client
        robot.step(sim.hold_command())
        assert robot.robot_time() == pytest.approx(frozen_at + 1 / 30)
        robot.close()
    finally:
        process.kill()
        process.wait()


def test_frozen_server_noticed_by_the_client_within_seconds() -> None:
    """The robot waits at its terminal for an answer; the server freezes; the client finds out."""
    env = {**os.environ, "MUJOCO_GL": "egl", "PARTS_ROBOT_TOKEN": TOKEN}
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
        assert server.stdout is not None
        url = server.stdout.readline().split(" on ")[1].split(";")[0]
        robot = RemoteBackend(url, TOKEN)
        robot.reset(0)
        server.send_signal(signal.SIGSTOP)
        started = time.monotonic()
        with pytest.raises(RobotLinkError, match="closed the link"):
            robot.human.label("grasp", {})  # no reply timeout for a human: the heartbeat decides
        # the heartbeat gives up after about 3 s; the bound only tells that from a hang,
        # with room for a loaded machine
        assert time.monotonic() - started < 20.0
    finally:
        server.kill()
        server.wait(timeout=10)


def test_resolve_backend_forms() -> None:
    from parts_cli.errors import InputError

    robot = resolve_backend("parts_cli.backends.sim:SimBackend", "lego_sort")
    assert robot.spec.name == "lego_sort"
    robot.close()
    with pytest.raises(InputError, match="no class 'SimBackendd'.*did you mean SimBackend"):
        resolve_backend("parts_cli.backends.sim:SimBackendd", "lego_sort")
    with pytest.raises(InputError) as error:
        resolve_backend("ros", "lego_sort")
    assert "remote://HOST:PORT" in error.value.problems[0].render()
    with pytest.raises(InputError, match="needs the robot server's token"):
        resolve_backend("remote://127.0.0.1:9", "lego_sort", token="")
    # a class that cannot take task=... is the flag's mistake; one whose driver fails, the robot's
    with pytest.raises(InputError, match=r"cannot be built as JSONDecoder\(task=...\)"):
        resolve_backend("json:JSONDecoder", "lego_sort")
    from parts_cli.errors import PartsRuntimeError

    with pytest.raises(PartsRuntimeError, match="building the robot failed: OSError: no tty"):
        resolve_backend(f"{__name__}:BrokenDriver", "lego_sort")


class BrokenDriver:
    """A robot class whose driver fails as it is built."""

    def __init__(self, task: str | None = None) -> None:
        raise OSError("no tty")


def test_a_server_that_cannot_bind_releases_the_robot() -> None:
    """The port is taken: the backend built for the server is closed, not left holding its
    driver."""
    closed = []

    class Robot(SimBackend):
        def close(self) -> None:
            closed.append(True)
            super().close()

    taken, taken_service = host_robot(lambda: SimBackend("lego_sort"), TOKEN)
    from parts_cli.errors import PartsRuntimeError

    with taken, pytest.raises(PartsRuntimeError, match="cannot listen"):
        host_robot(lambda: Robot("lego_sort"), TOKEN, port=taken.port)
    taken_service.close()
    assert closed == [True]


def test_a_host_that_is_not_this_machines_is_bad_input_and_releases_the_robot() -> None:
    """`--host 999.1.1.1` (no such address) or one no interface has: exit 2 with the flag
    named, and the backend built for the server closed."""
    from parts_cli.errors import InputError

    closed = []

    class Robot(SimBackend):
        def close(self) -> None:
            closed.append(True)
            super().close()

    for host, why in (("999.1.1.1", "999.1.1.1: not an address"), ("192.0.2.1", "no interface")):
        with pytest.raises(InputError, match=why) as caught:
            host_robot(lambda: Robot("lego_sort"), TOKEN, host=host, port=0)
        assert caught.value.problems[0].where == "--host"
    assert closed == [True, True]


def test_served_task_must_match(served, monkeypatch) -> None:
    from parts_cli.errors import InputError

    url, _, _ = served
    monkeypatch.setenv("PARTS_ROBOT_TOKEN", TOKEN)
    with pytest.raises(InputError, match="serves task 'lego_sort', not 'cable_insert'"):
        resolve_backend(url, "cable_insert")


def test_a_reconnect_to_a_server_of_another_task_is_refused_every_time() -> None:
    """The link is lost, and the port now serves another task: the reconnect is refused and
    closed, so no later call goes through to the wrong robot."""
    first, first_service = host_robot(lambda: SimBackend("lego_sort"), TOKEN)
    first.start()
    port = first.port
    robot = RemoteBackend(f"remote://127.0.0.1:{port}", TOKEN)
    first.stop()
    first_service.close()
    from parts_cli.backends.sim import make_sim_backend

    other, other_service = host_robot(lambda: make_sim_backend("cable_insert"), TOKEN, port=port)
    with other:
        for _ in range(3):
            with pytest.raises(RobotLinkError):
                robot.observe()
        with pytest.raises(RobotLinkError, match="now serves another task"):
            robot.observe()
    robot.close()
    other_service.close()


def test_the_operators_estop_holds_the_robot_and_only_the_operator_releases_it(served) -> None:
    url, service, sim = served
    robot = RemoteBackend(url, TOKEN)
    robot.reset(0)
    before = sim.hold_command()
    service.estop("operator", True)  # `e` + Enter at the server's terminal
    moved = before.copy()
    moved[2] -= 0.05
    robot.step(moved)
    assert robot.held and sim.hold_command().tolist() == pytest.approx(before.tolist())
    result = robot.primitive("move_ee_to", "right", 60, x=0.05, y=0.0, z=0.1)
    assert not result.ok and "e-stop" in result.message
    with pytest.raises(RobotLinkError, match="e-stop is engaged"):
        robot.reset(1)
    robot.estop(False)  # the client cannot release the operator's e-stop
    assert service.guard.stopped and robot.primitive("open", "right", 30).ok is False
    service.estop("operator", False)
    robot.step(moved)
    assert not robot.held and sim.hold_command()[2] == pytest.approx(moved[2])
    robot.close()


def test_a_scene_restore_is_refused_while_the_estop_is_engaged(served) -> None:
    """The operator's restore moves the robot (the sim teleports the hand and the parts): under
    the e-stop it is refused like a reset, and nothing moves."""
    url, service, sim = served
    robot = RemoteBackend(url, TOKEN)
    robot.reset(0)
    before = sim.hold_command().copy()
    service.estop("operator", True)
    with pytest.raises(RobotLinkError, match="scene restore refused: the e-stop is engaged"):
        robot.human.restore_scene("grasp", "brick off the table")
    assert sim.hold_command().tolist() == pytest.approx(before.tolist())
    service.estop("operator", False)
    robot.close()


def test_a_clients_estop_outlives_the_client_until_the_operator_releases_it(served) -> None:
    """Another client cannot release an e-stop the previous one engaged and left with; the
    operator's release (r + Enter) releases every stop."""
    url, service, _ = served
    first = RemoteBackend(url, TOKEN)
    first.reset(0)
    first.estop(True)
    first.close()
    wait_until(lambda: not service.controlled, 10.0)
    second = RemoteBackend(url, TOKEN)
    with pytest.raises(RobotLinkError, match="engaged by another client"):
        second.estop(False)
    assert service.guard.stopped_by == {"client"}
    with pytest.raises(RobotLinkError, match="e-stop is engaged"):
        second.reset(1)
    service.estop("operator", False)
    assert not service.guard.stopped
    second.reset(1)
    second.estop(True)
    second.estop(False)  # its own: released
    assert not service.guard.stopped
    second.close()


def test_the_estop_interrupts_a_primitive_under_way(served) -> None:
    """Engaged while a long primitive runs on the robot thread, the e-stop ends it at the next
    control step (the sim's `interrupt()`), not at the primitive's own end."""
    import threading

    url, service, sim = served
    robot = RemoteBackend(url, TOKEN)
    robot.reset(0)
    results = []
    long_hold = threading.Thread(
        target=lambda: results.append(robot.primitive("hold", "right", 100_000, seconds=600.0))
    )
    long_hold.start()
    wait_until(lambda: sim._steps > 10, 30.0)
    service.estop("operator", True)
    long_hold.join(30.0)
    assert not long_hold.is_alive() and results
    (result,) = results
    assert not result.ok and "interrupted" in result.message and result.steps < 600 * 30
    steps = sim._steps
    time.sleep(0.2)
    assert sim._steps == steps  # nothing moves while engaged
    service.estop("operator", False)
    assert robot.primitive("hold", "right", 30, seconds=0.2).ok  # the next one runs whole
    robot.close()


def test_a_clients_estop_sent_during_a_primitive_interrupts_it(served) -> None:
    """The client's frames are read while a primitive runs: its e-stop engages at once and
    interrupts the primitive; both replies then come in the order the requests were sent."""
    url, service, sim = served
    with raw_client(url) as conn:
        conn.send(pack({"auth": TOKEN}))
        conn.recv(timeout=10)  # hello
        conn.send(pack({"call": "reset", "args": {"seed": 0}}))
        conn.recv(timeout=30)
        long_hold = {
            "name": "hold",
            "arm": "right",
            "max_steps": 100_000,
            "params": {"seconds": 600.0},
        }
        conn.send(pack({"call": "primitive", "args": long_hold}))
        wait_until(lambda: sim._steps > 10, 30.0)
        conn.send(pack({"call": "estop", "args": {"engaged": True}}))
        motion = unpack(conn.recv(timeout=30))["value"]
        assert not motion["ok"] and "interrupted" in motion["message"]
        assert motion["steps"] < 600 * 30
        assert unpack(conn.recv(timeout=30)) == {"value": True}  # the e-stop's own reply, next
        assert service.guard.stopped_by == {"client"}
        conn.send(pack({"call": "estop", "args": {"engaged": False}}))
        assert unpack(conn.recv(timeout=30)) == {"value": False}


def test_a_client_gone_during_a_primitive_interrupts_it(served) -> None:
    url, service, sim = served
    with raw_client(url) as conn:
        conn.send(pack({"auth": TOKEN}))
        conn.recv(timeout=10)
        conn.send(pack({"call": "reset", "args": {"seed": 0}}))
        conn.recv(timeout=30)
        hold = {"name": "hold", "arm": "right", "max_steps": 100_000, "params": {"seconds": 600.0}}
        conn.send(pack({"call": "primitive", "args": hold}))
        wait_until(lambda: sim._steps > 10, 30.0)
    wait_until(lambda: not service.controlled, 30.0)
    steps = sim._steps
    assert steps < 600 * 30  # stopped when the client left, not at the primitive's end
    time.sleep(0.2)
    assert sim._steps == steps


def test_a_client_gone_before_its_hello_does_not_keep_the_robot_busy(served) -> None:
    url, service, _ = served

    class GoneAfterAuth:  # its auth frame arrives, then the link is gone before the hello
        remote_address = ("127.0.0.1", 1)

        def recv(self, timeout: float | None = None) -> bytes:
            return pack({"auth": TOKEN})

        def send(self, message: object) -> None:
            raise websockets.ConnectionClosed(None, None)

    service.handle(GoneAfterAuth())  # type: ignore[arg-type]
    assert not service.controlled
    robot = RemoteBackend(url, TOKEN)  # not "busy"
    robot.close()


def test_requests_outside_the_catalogue_are_bad_requests(served) -> None:
    url, service, sim = served
    with raw_client(url) as controller:
        controller.send(pack({"auth": TOKEN}))
        controller.recv(timeout=2)
        primitive = {"name": "open", "arm": "right", "max_steps": 30, "params": {}}
        for call, args, why in (
            ("reset", {"seed": -1}, "seed -1 is outside"),
            ("reset", {"seed": 2**40}, "is outside"),
            ("restage", {"subtask": "fly", "seed": 0}, "unknown subtask 'fly'"),
            ("ground_truth", {"subtask": "grasp", "arm": "left"}, "unknown arm 'left'"),
            ("primitive", {**primitive, "name": "dance"}, "unknown primitive 'dance'"),
            ("primitive", {**primitive, "params": {"evil": 1.0}}, "parameters unknown evil"),
            ("primitive", {**primitive, "name": "move_ee_to"}, "parameters missing x, y, z"),
            ("primitive", {**primitive, "max_steps": 0}, "max_steps"),
            (
                "primitive",
                {**primitive, "name": "move_ee_to", "params": {"x": np.nan, "y": 0.0, "z": 0.1}},
                "'x' is nan, not a finite number",
            ),
            ("step", {"action": np.array(["a"] * 5)}, "must hold floats"),
            ("step", {"action": np.zeros(5, dtype=bool)}, "must hold floats"),
        ):
            controller.send(pack({"call": call, "args": args}))
            reply = controller.recv(timeout=5)
            assert isinstance(reply, str) and reply.startswith("bad_request:") and why in reply
        controller.send(pack({"call": "robot_time", "args": {}}))
        assert unpack(controller.recv(timeout=2))["value"] == 0.0  # nothing ran, link open


def test_arguments_of_a_wrong_type_or_not_taken_are_bad_requests(
    served, caplog: pytest.LogCaptureFixture
) -> None:
    url, _, _ = served
    with raw_client(url) as controller:
        controller.send(pack({"auth": TOKEN}))
        controller.recv(timeout=2)
        for call, args, why in (
            ("observe", {"seed": "abc"}, "unknown argument 'seed'"),
            ("robot_time", {"seed": None}, "unknown argument 'seed'"),
            ("reset", {"seed": "abc"}, "argument 'seed' is missing or has the wrong type"),
            ("reset", {"seed": None}, "argument 'seed' is missing or has the wrong type"),
            ("restage", {"subtask": "grasp", "seed": [1]}, "argument 'seed'"),
            ("primitive", {"name": "open", "arm": "right", "max_steps": "30", "params": {}},
             "argument 'max_steps'"),
        ):  # fmt: skip
            controller.send(pack({"call": call, "args": args}))
            reply = controller.recv(timeout=5)
            assert isinstance(reply, str) and reply.startswith("bad_request:") and why in reply
        controller.send(pack({"call": "robot_time", "args": {}}))
        assert unpack(controller.recv(timeout=2))["value"] == 0.0  # link open, server serving
    assert not [record for record in caplog.records if record.exc_info]  # no traceback logged


@pytest.fixture
def scripted() -> Iterator[tuple[RemoteBackend, list[dict]]]:
    """A RemoteBackend talking to a fake robot server that sends the replies it is given."""
    replies: list[dict] = []

    def handler(conn) -> None:
        conn.recv()
        hello = {
            "protocol": rp.PROTOCOL,
            "task": bench_spec().model_dump(mode="json"),
            "safety": {},
        }
        conn.send(pack(hello))
        for _ in conn:
            conn.send(pack(replies.pop(0)))

    with HostedServer(handler, "127.0.0.1", 0, max_frame_bytes=None) as server:
        robot = RemoteBackend(f"remote://127.0.0.1:{server.port}", TOKEN)
        yield robot, replies
        robot.close()


def _observation_frame() -> dict:
    return {"time": 0.5, "proprio": np.zeros(3, np.float32), "signals": {}, "signal_times": {},
            "images": {}, "policy_input": None, "info": {}}  # fmt: skip


_STEP = {"held": False, "corrections": [], "obs": _observation_frame()}
_TEXT_PROPRIO = {**_observation_frame(), "proprio": np.array(["p"] * 3)}
_CORRECTION = {"coordinate": "x", "reason": "workspace", "requested": 1.0, "sent": 0.5}


@pytest.mark.parametrize(
    ("call", "value", "extra", "named"),
    [
        ("step", 5, {}, "step: value is 5"),
        ("step", {**_STEP, "held": "no"}, {}, "step: value.held"),
        ("step", {k: v for k, v in _STEP.items() if k != "held"}, {}, "step: no value.held"),
        ("step", {**_STEP, "corrections": [{"x": 1}]}, {}, "value.corrections[0].coordinate"),
        ("step", {**_STEP, "corrections": [{**_CORRECTION, "sent": "a"}]}, {}, "[0].sent"),
        ("step", {**_STEP, "corrections": 3}, {}, "value.corrections is 3"),
        ("step", {**_STEP, "obs": 5}, {}, "step: value.obs is 5"),
        ("step", {**_STEP, "obs": _TEXT_PROPRIO}, {}, "step: value.obs: field 'proprio'"),
        ("robot_time", "soon", {}, "robot_time: value is 'soon'"),
        ("robot_time", float("nan"), {}, "robot_time: value is nan"),
        ("robot_time", -1.0, {}, "robot_time: value is -1.0"),
        ("robot_time", True, {}, "robot_time: value is True"),
        ("human_label", True, {"waited_s": "x"}, "human_label: waited_s is 'x'"),
        ("human_label", True, {"waited_s": float("inf")}, "human_label: waited_s is inf"),
        ("human_label", 5, {}, "human_label: value is 5"),
        ("human_restore", "yes", {}, "human_restore: value is 'yes'"),
        ("ground_truth", [1], {}, "ground_truth: value is [1]"),
        ("primitive", [1], {}, "primitive: value is [1]"),
        ("task_report", 5, {}, "task_report: value is 5"),
        ("task_report", {"progress": 0.0, "success": False, "stages": {}, "completion_s": "x"},
         {}, "'completion_s'"),
        ("observe", [], {}, "observe: value is []"),
        ("observe", {**_observation_frame(), "images": {"wrist": np.zeros((0, 0, 3), np.uint8)}},
         {}, "image 'wrist' is (0, 0, 3)"),
        ("task_report", {"progress": 0.0, "success": False, "stages": {"grasp": [np.inf, 1]},
                         "completion_s": None}, {}, "field 'stages'"),
    ],
)  # fmt: skip
def test_a_malformed_reply_from_the_robot_server_is_a_link_error_naming_call_and_field(
    scripted, call: str, value: object, extra: dict, named: str
) -> None:
    robot, replies = scripted
    replies.append({"value": value, **extra})
    calls = {
        "step": lambda: robot.step(np.zeros(3, np.float32)),
        "robot_time": robot.robot_time,
        "human_label": lambda: robot.human.label("grasp", {}),
        "human_restore": lambda: robot.human.restore_scene("grasp", "dropped"),
        "ground_truth": lambda: robot.ground_truth("grasp", "right"),
        "primitive": lambda: robot.primitive("open", "right", 10),
        "task_report": robot.task_report,
        "observe": robot.observe,
    }
    with pytest.raises(RobotLinkError, match="malformed") as caught:
        calls[call]()
    assert named in caught.value.message and caught.value.exit_code == 1
    assert robot.human.waited_s == 0.0  # nothing bad charged or kept


def test_robot_time_that_goes_back_between_resets_is_a_link_error(scripted) -> None:
    robot, replies = scripted
    replies.extend([{"value": 2.0}, {"value": 1.5}])
    assert robot.robot_time() == 2.0
    with pytest.raises(RobotLinkError, match="robot_time: value 1.5 s is before the 2 s"):
        robot.robot_time()
    replies.extend([{"value": _observation_frame()}, {"value": 0.1}])
    robot.reset(0)  # a reset starts robot time again
    assert robot.robot_time() == 0.1


def test_a_closed_links_address_is_named_without_raising() -> None:
    """A controller whose socket is already closed (the busy check lets it go): its
    `remote_address` raises, which had failed the next client's handshake (1011)."""
    from parts_cli.serve.robot_server import _peer

    class Closed:
        @property
        def remote_address(self) -> object:
            raise OSError(107, "Transport endpoint is not connected")

    assert "closed" in str(_peer(Closed()))  # type: ignore[arg-type]
