"""`parts robot serve`: one backend (a robot, or the sim) exposed over the network.

See `robot_protocol` for the frames. One client controls the robot at a time; others
may fetch the catalogue (`role: catalogue`). The backend runs behind a `GuardedBackend`
with the robot configuration's limits: every command passes its `CommandGuard`, primitives
get only finite targets inside the box, and while the e-stop is engaged (by the operator
at the robot, `OperatorKeys`, or by the client) nothing moves; the client releases only
an e-stop it engaged itself. When the controlling client goes
away (closed, killed, or silent past the heartbeat timeout) no further command is sent
and the backend's optional `hold()` is called: the robot holds its last pose. A bad frame
is answered with an error frame and never ends the server. The operator's pause (`p` +
Enter) holds every request that would move the robot until `p` again, the client told so
(a `paused` frame) and the wait kept out of robot time; the operator's stop (`s` + Enter)
marks every later reply to the controlling client `stop`, and its run stops cleanly. A
label or scene restore the operator cannot give (`OperatorStop`: with `--human terminal`,
standard input closed, so no human is at the terminal) is answered with a `human: ...` error
frame naming why; the server goes on serving.
"""

from __future__ import annotations

import hmac
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import numpy as np
import websockets
from websockets.protocol import State
from websockets.sync.server import ServerConnection

from parts_cli.backends.protocol import Backend
from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError
from parts_cli.human import OperatorStop
from parts_cli.safety import GuardedBackend, RobotConfig
from parts_cli.serve import robot_protocol as rp
from parts_cli.serve.codec import motion_to_wire, observation_to_wire, plain, report_to_wire
from parts_cli.serve.hosting import HostedServer
from parts_cli.serve.wire import WireError, pack, unpack_map

log = logging.getLogger("parts.robot_server")


class RobotThread:
    """The one thread every backend call runs on: drivers and GL contexts (the sim's cameras)
    belong to the thread that made them. A daemon, so a prompt left waiting never blocks exit."""

    def __init__(self) -> None:
        self._jobs: queue.Queue[tuple[Callable[..., Any], tuple[Any, ...], Future[Any]] | None] = (
            queue.Queue()
        )
        self._thread = threading.Thread(target=self._loop, daemon=True, name="robot")
        self._thread.start()

    def _loop(self) -> None:
        while (job := self._jobs.get()) is not None:
            function, args, future = job
            try:
                future.set_result(function(*args))
            except BaseException as error:  # handed to the caller, who re-raises it
                future.set_exception(error)

    def run(self, function: Callable[..., Any], *args: Any, timeout_s: float | None = None) -> Any:
        """`function(*args)` on the robot thread (inline when already on it)."""
        if threading.current_thread() is self._thread:
            return function(*args)
        future: Future[Any] = Future()
        self._jobs.put((function, args, future))
        return future.result(timeout=timeout_s)

    def stop(self) -> None:
        self._jobs.put(None)


class BadRequest(Exception):
    """A request the server refuses; answered with `bad_request: ...`."""


MAX_SEED = 2**32 - 1
_HANDLER_CHECKS = {"step": ("action",)}  # arguments the method's handler checks itself
MAX_PRIMITIVE_STEPS = 100_000


def _arguments(method: str, raw: Any, spec: TaskSpec) -> dict[str, Any]:
    """The request's arguments, checked for type and against the task's catalogue."""
    if method not in rp.METHODS:
        raise BadRequest(f"unknown method {method!r} (known: {', '.join(rp.METHODS)})")
    if not isinstance(raw, dict):
        raise BadRequest("'args' must be a map")
    declared = rp.METHODS[method]
    takes = [*declared, *_HANDLER_CHECKS.get(method, ())]
    unknown = sorted(str(name) for name in raw if name not in takes)
    if unknown:  # e.g. a seed to `observe`: refused, never compared or silently dropped
        listed = ", ".join(takes) or "no arguments"
        raise BadRequest(f"{method}: unknown argument {unknown[0]!r} (it takes {listed})")
    for name, kind in declared.items():  # every type first: the range checks below compare
        value = raw.get(name)
        bool_for_number = isinstance(value, bool) and kind is not bool
        if not isinstance(value, kind) or bool_for_number:
            raise BadRequest(f"{method}: argument {name!r} is missing or has the wrong type")
    if "seed" in declared and not 0 <= raw["seed"] <= MAX_SEED:
        raise BadRequest(f"{method}: seed {raw['seed']} is outside [0, {MAX_SEED}]")
    if method in ("primitive", "ground_truth") and raw["arm"] not in spec.arms:
        raise BadRequest(f"{method}: unknown arm {raw['arm']!r} (arms: {', '.join(spec.arms)})")
    if method in ("restage", "ground_truth") and raw["subtask"] not in spec.subtasks:
        known = ", ".join(spec.subtasks) or "none"
        raise BadRequest(f"{method}: unknown subtask {raw['subtask']!r} (subtasks: {known})")
    if method == "primitive":
        _check_primitive(raw, spec)
    return raw


def _check_primitive(args: dict[str, Any], spec: TaskSpec) -> None:
    primitive = spec.primitive(args["name"])
    if primitive is None:
        known = ", ".join(p.name for p in spec.primitives)
        raise BadRequest(f"primitive: unknown primitive {args['name']!r} (known: {known})")
    if not 1 <= args["max_steps"] <= MAX_PRIMITIVE_STEPS:
        raise BadRequest(f"primitive: max_steps must lie in [1, {MAX_PRIMITIVE_STEPS}]")
    declared = {param.name for param in primitive.params}
    unknown = sorted(set(args["params"]) - declared)
    missing = [p.name for p in primitive.params if p.required and p.name not in args["params"]]
    if unknown or missing:
        what = f"unknown {', '.join(unknown)}" if unknown else f"missing {', '.join(missing)}"
        takes = ", ".join(sorted(declared)) or "nothing"
        raise BadRequest(f"primitive {primitive.name}: parameters {what} (it takes {takes})")


class RobotService:
    """The server's state: the backend, its guard, who controls it, what happened."""

    def __init__(
        self, make_backend: Callable[[], Backend], token: str, config: RobotConfig | None = None
    ) -> None:
        if not token or not token.strip():
            raise InputError("the robot server needs a token (--token or PARTS_ROBOT_TOKEN)")
        # Every backend call runs on one thread, the one that built it: drivers and GL
        # contexts (the sim's cameras) belong to the thread that made them.
        self._worker = RobotThread()
        self.config = config or RobotConfig()
        try:
            built = self._on_robot_thread(make_backend)
        except BaseException:
            self._worker.stop()
            raise
        try:
            self.backend = GuardedBackend(built, self.config.safety, self.config.source)
        except BaseException:  # limits that do not fit its catalogue: release the driver
            self._worker.run(built.close)
            self._worker.stop()
            raise
        self.guard = self.backend.guard
        self.events: deque[str] = deque(maxlen=1000)  # connections, refusals, holds: the recent log
        self._token = token.encode()
        self._control_lock = threading.Lock()  # who controls the robot
        self._controller: ServerConnection | None = None
        self._client_stop_by: ServerConnection | None = None  # who engaged the client's e-stop
        self._stop_for: ServerConnection | None = None  # whose run the operator asked to stop
        self._handlers: dict[str, Callable[[dict[str, Any]], Any]] = {
            "reset": lambda a: observation_to_wire(self.backend.reset(a["seed"])),
            "observe": lambda a: observation_to_wire(self.backend.observe()),
            "step": self._step,
            "primitive": self._primitive,
            "restage": lambda a: observation_to_wire(self.backend.restage(a["subtask"], a["seed"])),
            "robot_time": lambda a: float(self.backend.robot_time()),
            "ground_truth": lambda a: self.backend.ground_truth(a["subtask"], a["arm"]),
            "task_report": lambda a: report_to_wire(self.backend.task_report()),
            "human_label": lambda a: bool(self.backend.human.label(a["subtask"], a["evidence"])),
            "human_restore": lambda a: bool(
                self.backend.human.restore_scene(a["subtask"], a["reason"])
            ),
            "estop": self._estop,
        }

    def _on_robot_thread(self, function: Callable[..., Any], *args: Any) -> Any:
        return self._worker.run(function, *args)

    @property
    def controlled(self) -> bool:
        return self._controller is not None

    def hello(self) -> dict[str, Any]:
        return {
            "protocol": rp.PROTOCOL,
            "task": self.backend.spec.model_dump(mode="json"),
            "robot": self.config.name,
            "safety": self.config.safety.model_dump(mode="json"),
        }

    def _note(self, event: str) -> None:
        log.info(event)
        self.events.append(event)

    def _primitive(self, args: dict[str, Any]) -> dict[str, Any]:
        params = _floats(args["params"])
        return motion_to_wire(
            self.backend.primitive(args["name"], args["arm"], args["max_steps"], **params)
        )

    def _step(self, args: dict[str, Any]) -> dict[str, Any]:
        action = args.get("action")
        size = len(self.backend.spec.actions)
        if not isinstance(action, np.ndarray) or action.shape != (size,):
            raise BadRequest(f"step: 'action' must be an array of shape ({size},)")
        if action.dtype.kind != "f":
            raise BadRequest(f"step: 'action' must hold floats, not {action.dtype}")
        obs = self.backend.step(action)
        guarded = self.backend.last
        assert guarded is not None
        corrections = [plain(vars(c)) for c in guarded.corrections]
        return {"obs": observation_to_wire(obs), "corrections": corrections, "held": guarded.held}

    def _estop(self, args: dict[str, Any]) -> bool:
        """The client's e-stop: it engages it, and releases only its own: one a client that has
        since left engaged stays until the operator releases it."""
        engaged = bool(args["engaged"])
        if engaged:
            self._client_stop_by = self._controller
        elif "client" in self.guard.stopped_by and self._client_stop_by is not self._controller:
            raise BadRequest(
                "estop: engaged by another client, which has left; the operator releases it "
                "(r + Enter at the robot)"
            )
        self.estop("client", engaged)
        return self.guard.stopped

    def estop(self, source: str, engaged: bool) -> None:
        """Engage or release the e-stop for `source` ("operator" at the robot, or "client").
        The operator's release is the robot's: it releases every stop, a client's too."""
        if engaged:
            self.backend.estop(source)
            self._note(f"e-stop engaged by the {source}")
            return
        sources = sorted(self.guard.stopped_by) if source == "operator" else [source]
        sources = [name for name in sources if name in self.guard.stopped_by]
        if not sources:
            return
        for name in sources:
            self.backend.release(name)
        others = ", ".join(sorted(self.guard.stopped_by))
        still = f"; still engaged by the {others}" if others else ": the robot may move again"
        self._note(f"e-stop released by the {source}{still}")

    def toggle_pause(self) -> bool:
        """The operator's `p`: pause (requests that move the robot wait), or resume; whether
        the robot is paused now."""
        paused = self.backend.pause.toggle()
        self._note("paused by the operator" if paused else "resumed by the operator")
        return paused

    def request_stop(self) -> bool:
        """The operator's `s`: ask the controlling client's run to stop at its next safe point
        (every later reply to it says so); False when no client controls the robot."""
        with self._control_lock:
            self._stop_for = self._controller
        if self._stop_for is None:
            return False
        self._note(f"stop requested by the operator for client {_peer(self._stop_for)}")
        return True

    def _pause_notice(self, conn: ServerConnection, method: str) -> Callable[[], bool]:
        """What a request of `conn`'s asks while it waits on the pause: the first time, tell the
        client (a `paused` frame: it then waits without a reply timeout); whether `conn` is
        still there (a request of a client gone is given up, never sent to the robot)."""
        told = False

        def still_wanted() -> bool:
            nonlocal told
            if conn.state is not State.OPEN:
                return False
            if not told:
                told = True
                try:
                    conn.send(pack({"paused": True, "call": method}))
                except websockets.ConnectionClosed:
                    return False
            return True

        return still_wanted

    def call(self, request: dict[str, Any], conn: ServerConnection | None = None) -> dict[str, Any]:
        """Run one request (of `conn`, told when the pause holds it); the reply map. Raises
        BadRequest, or what the backend raised."""
        method = request.get("call")
        if not isinstance(method, str):
            raise BadRequest("a request is a map with 'call' (the method) and 'args'")
        args = _arguments(method, request.get("args", {}), self.backend.spec)
        self.backend.on_pause = None if conn is None else self._pause_notice(conn, method)
        started = time.perf_counter()
        try:
            value = self._on_robot_thread(self._handlers[method], args)
        finally:
            self.backend.on_pause = None
        elapsed = time.perf_counter() - started
        reply: dict[str, Any] = {"value": value}
        if method.startswith("human_"):
            reply["waited_s"] = elapsed  # time with the operator, not robot rollout time
        if method in rp.MOVES and self.backend.last_paused_s > 0.0:
            reply["paused_s"] = self.backend.last_paused_s  # held by the operator's pause
        if self._stop_for is not None and self._stop_for is self._controller:
            reply["stop"] = True  # the operator asked this client's run to stop
        return reply

    def authenticate(self, conn: ServerConnection) -> str | None:
        """The client's role after a valid auth frame; None (and the link closed) otherwise."""
        try:
            frame = conn.recv(timeout=rp.AUTH_TIMEOUT_S)
            request = unpack_map(frame) if isinstance(frame, bytes) else {}
        except (TimeoutError, WireError):
            request = {}
        token = request.get("auth")
        role = request.get("role", "control")
        if not isinstance(token, str) or not hmac.compare_digest(token.encode(), self._token):
            self._note(f"refused {conn.remote_address}: missing or wrong token")
            _refuse(conn, "auth: missing or wrong token", 1008)
            return None
        if role not in ("control", "catalogue"):
            _refuse(conn, f"bad_request: unknown role {role!r}", 1008)
            return None
        previous = self._controller
        if role == "control" and previous is not None and previous.state is not State.OPEN:
            # Its link is closing, though its handler has not seen it yet: it is gone.
            self._let_go(previous, _peer(previous))
        with self._control_lock:
            if role == "control" and self._controller is not None:
                _refuse(conn, "busy: another client controls this robot", 1013)
                return None
            if role == "control":
                self._controller = conn
        try:
            conn.send(pack(self.hello()))
        except websockets.ConnectionClosed:
            self._let_go(conn, _peer(conn))  # gone before its hello: free the robot
            raise
        return str(role)

    def handle(self, conn: ServerConnection) -> None:
        """One client, from auth to goodbye; nothing it sends can end the server."""
        try:
            role = self.authenticate(conn)
        except websockets.ConnectionClosed:
            return
        if role is None:
            return
        if role == "catalogue":
            conn.close()
            return
        address = conn.remote_address
        self._note(f"client {address} controls the robot")
        try:
            # The controller's requests are read and answered on the robot thread itself:
            # one thread hop fewer per control step than handing each call over.
            self._on_robot_thread(self._serve, conn)
        except websockets.ConnectionClosed:
            pass  # killed, or silent past the heartbeat timeout
        finally:
            self._let_go(conn, address)

    def _serve(self, conn: ServerConnection) -> None:
        pending: deque[str | bytes] = deque()  # frames read while a primitive ran
        while True:  # conn.recv raises ConnectionClosed when the link ends
            frame = pending.popleft() if pending else conn.recv()
            try:
                if isinstance(frame, str):
                    raise BadRequest("expected a binary frame")
                request = unpack_map(frame)
                if request.get("call") == "primitive":  # long: the link is watched meanwhile
                    reply = self._watched(conn, pending, request)
                else:
                    reply = self.call(request, conn)
                conn.send(pack(reply))
            except (BadRequest, WireError, InputError) as error:  # the client's to fix
                problems = [p.render() for p in getattr(error, "problems", [])]
                conn.send(f"bad_request: {'; '.join([str(error), *problems])}")
            except OperatorStop as error:  # no answer from the operator: said, not a failure
                method = request.get("call")
                self.events.append(f"{method} not answered: {error.message}")
                log.warning("%s not answered: %s (the client is told)", method, error.message)
                conn.send(f"human: {error.message}")
            except websockets.ConnectionClosed:
                raise
            except Exception as error:  # a backend failure is the client's to handle
                log.exception("backend call failed")
                conn.send(f"backend: {type(error).__name__}: {error}")

    def _watched(
        self, conn: ServerConnection, pending: deque[str | bytes], request: dict[str, Any]
    ) -> dict[str, Any]:
        """`request` (a primitive, on this robot thread) while another thread reads the link: a
        client's e-stop engages at once (and interrupts the primitive), a client gone
        interrupts it; every frame read is answered afterwards, in order."""
        done = threading.Event()

        def watch() -> None:
            while not done.is_set():
                try:
                    frame = conn.recv(timeout=rp.WATCH_POLL_S)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    self.backend.interrupt()
                    return
                pending.append(frame)
                if _engages_estop(frame):
                    self._client_stop_by = self._controller
                    self.estop("client", True)

        watcher = threading.Thread(target=watch, name="parts-link-watch", daemon=True)
        watcher.start()
        try:
            return self.call(request, conn)
        finally:
            done.set()
            watcher.join()

    def _let_go(self, conn: ServerConnection, address: Any) -> None:
        with self._control_lock:
            if self._controller is not conn:
                return
            self._controller = None
            if self._stop_for is conn:  # the operator's stop was for its run, not the next's
                self._stop_for = None
        self.backend.interrupt()  # a primitive it had started stops (the robot thread is in it)
        hold = getattr(self.backend, "hold", None)
        if callable(hold):
            try:
                self._on_robot_thread(hold)
            except Exception:
                log.exception("the backend's hold() failed")
        self._note(f"client {address} left: holding still, no further commands")

    def close(self, timeout_s: float = 5.0) -> None:
        """Close the backend on its own thread (given up after `timeout_s`: the thread is a daemon)."""
        try:
            self._worker.run(self.backend.close, timeout_s=timeout_s)
        except TimeoutError:
            log.warning("the backend did not close within %.0f s", timeout_s)
        self._worker.stop()


def _engages_estop(frame: str | bytes) -> bool:
    """Whether `frame` is a well-formed request to engage the e-stop."""
    if not isinstance(frame, bytes):
        return False
    try:
        request = unpack_map(frame)
    except WireError:
        return False
    args = request.get("args")
    return request.get("call") == "estop" and isinstance(args, dict) and args.get("engaged") is True


def _floats(params: dict[str, Any]) -> dict[str, float]:
    try:
        values = {str(name): float(value) for name, value in params.items()}
    except (TypeError, ValueError) as error:
        raise BadRequest("primitive: 'params' must map names to numbers") from error
    for name, value in values.items():
        if not math.isfinite(value):
            raise BadRequest(f"primitive: parameter {name!r} is {value}, not a finite number")
    return values


def _peer(conn: ServerConnection) -> Any:
    """The client's address, also once its socket is closed (`remote_address` then raises)."""
    try:
        return conn.remote_address
    except OSError:
        return "(a client whose link has closed)"


def _refuse(conn: ServerConnection, message: str, code: int) -> None:
    try:
        conn.send(message)
        conn.close(code=code, reason=message.split(":")[0])
    except websockets.ConnectionClosed:
        pass


def host_robot(
    make_backend: Callable[[], Backend],
    token: str,
    *,
    host: str = "127.0.0.1",
    port: int = 0,
    config: RobotConfig | None = None,
    max_frame_bytes: int = rp.MAX_REQUEST_BYTES,
) -> tuple[HostedServer, RobotService]:
    """A bound (not yet started) robot server and its service state."""
    service = RobotService(make_backend, token, config)
    try:
        server = HostedServer(
            service.handle,
            host,
            port,
            max_frame_bytes=max_frame_bytes,
            ping_interval_s=rp.PING_INTERVAL_S,
            ping_timeout_s=rp.PING_TIMEOUT_S,
        )
    except BaseException:  # the port is taken: the robot's driver is released all the same
        service.close()
        raise
    return server, service
