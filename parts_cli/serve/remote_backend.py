"""`--backend remote://HOST:PORT`: the backend protocol spoken to a `parts robot serve`.

Each method is one request and one reply (see `robot_protocol`). A lost link, a silent
server (heartbeat or reply timeout) or a backend failure on the robot is a
`RobotLinkError`, so the runtime marks the attempt in progress failed; the next call
reconnects (the robot server frees the robot as soon as the old link is gone). While the
robot's operator pauses it, a request that moves the robot is answered with a `paused` frame
first: the reply then comes after the resume, waited for without a timeout (the pings still
watch the link). A reply marked `stop` (the operator's `s`) sets `stop_requested`.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from pydantic import ValidationError
from websockets.sync.client import ClientConnection

from parts_cli.backends.protocol import Human, MotionResult, Observation, TaskReport
from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError, Problem
from parts_cli.safety import Correction, SafetyConfig
from parts_cli.serve import robot_protocol as rp
from parts_cli.serve.codec import motion_from_wire, observation_from_wire, plain, report_from_wire
from parts_cli.serve.errors import RobotHumanError, RobotLinkError
from parts_cli.serve.link import exchange, open_link, parse_ws_url, receive
from parts_cli.serve.wire import WireError

WHAT = "the robot server"
log = logging.getLogger("parts.remote_backend")


def _malformed(method: str, field: str, value: Any, expected: str) -> RobotLinkError:
    shown = repr(value)[:80]
    return RobotLinkError(
        f"{WHAT} sent a malformed reply to {method}: {field} is {shown}, not {expected}"
    )


def _flag(method: str, field: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise _malformed(method, field, value, "true or false")
    return bool(value)


def _number(method: str, field: str, value: Any) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.number):
        raise _malformed(method, field, value, "a number")
    return float(value)


def _seconds(method: str, field: str, value: Any) -> float:
    """A duration or a clock reading: a finite number of seconds, never negative (it is
    charged to, or kept out of, the rollout budget)."""
    seconds = _number(method, field, value)
    if not math.isfinite(seconds) or seconds < 0.0:
        raise _malformed(method, field, value, "a finite number of seconds >= 0")
    return seconds


def _map(method: str, field: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _malformed(method, field, value, "a map")
    return value


def _corrections(raw: Any) -> list[Correction]:
    """The guard's corrections of a step reply (`requested` may be NaN: that is one reason)."""
    if not isinstance(raw, list):
        raise _malformed("step", "value.corrections", raw, "a list")
    corrections = []
    for index, item in enumerate(raw):
        where = f"value.corrections[{index}]"
        entry = _map("step", where, item)
        coordinate, reason = entry.get("coordinate"), entry.get("reason")
        for name, text in (("coordinate", coordinate), ("reason", reason)):
            if not isinstance(text, str):
                raise _malformed("step", f"{where}.{name}", text, "a string")
        requested = _number("step", f"{where}.requested", entry.get("requested"))
        sent = _number("step", f"{where}.sent", entry.get("sent"))
        corrections.append(Correction(str(coordinate), str(reason), requested, sent))
    return corrections


def _hello_spec(hello: dict[str, Any], url: str) -> TaskSpec:
    if hello.get("protocol") != rp.PROTOCOL:
        raise RobotLinkError(
            f"{WHAT} at {url} speaks protocol {hello.get('protocol')!r}, we speak {rp.PROTOCOL}"
        )
    try:
        return TaskSpec.model_validate(hello.get("task"))
    except ValueError as error:
        raise RobotLinkError(f"{WHAT} at {url} sent a malformed catalogue: {error}") from None


def _authenticated(url: str, token: str, role: str) -> tuple[ClientConnection, dict[str, Any]]:
    conn = open_link(
        url,
        error=RobotLinkError,
        what=WHAT,
        ping_interval_s=rp.PING_INTERVAL_S,
        ping_timeout_s=rp.PING_TIMEOUT_S,
        max_frame_bytes=rp.MAX_REPLY_BYTES,
    )
    try:
        hello = exchange(
            conn,
            {"auth": token, "role": role, "protocol": rp.PROTOCOL},
            timeout_s=rp.AUTH_TIMEOUT_S + 5,
            error=RobotLinkError,
            what=WHAT,
        )
    except RobotLinkError as error:
        conn.close()
        # The server's text frame names the kind of error first (robot_protocol): `auth: ...`.
        if any(problem.what.startswith("auth:") for problem in error.problems):
            raise InputError(
                f"{WHAT} at {url} refused the token",
                [
                    Problem(
                        what="missing or wrong token",
                        where="--token",
                        hint="the token `parts robot serve` was started with (or $PARTS_ROBOT_TOKEN)",
                    )
                ],
            ) from None
        raise
    return conn, hello


def fetch_catalogue(url: str, token: str) -> TaskSpec:
    """The task catalogue (signals, action coordinates, primitives) a robot server publishes.

    Another scheme than `remote://` and a token the server refuses are input errors."""
    scheme = url.split("://", 1)[0] if "://" in url else ""
    if scheme != "remote":
        raise InputError(
            f"not a robot server address: {url!r}",
            [Problem(what="expected remote://HOST:PORT", hint="e.g. remote://127.0.0.1:8765")],
        )
    address = parse_ws_url(url, "remote")
    conn, hello = _authenticated(address, token, "catalogue")
    conn.close()
    return _hello_spec(hello, address)


class RemoteHuman:
    """The human at the robot (the server's backend's human: simulated in sim, else the operator).

    An answer the server says no human could give (a `human: ...` error frame: nobody at its
    terminal) is `RobotHumanError`, not a link failure."""

    def __init__(self, backend: RemoteBackend) -> None:
        self._backend = backend
        self.waited_s = 0.0  # time spent waiting for the human: not charged to the rollout budget

    def label(self, subtask: str, evidence: dict[str, Any]) -> bool:
        what = f"the label of a {subtask} attempt"
        left = "the attempt waiting on it is not recorded (its label is unknown); "
        reply = self._ask("human_label", what, left, subtask=subtask, evidence=plain(evidence))
        return self._answer("human_label", reply)

    def restore_scene(self, subtask: str, reason: str) -> bool:
        what = f"a scene restore for {subtask}"
        reply = self._ask("human_restore", what, "", subtask=subtask, reason=reason)
        self._backend.clock_restarts()  # the operator may have reset the robot
        return self._answer("human_restore", reply)

    def _ask(self, method: str, what: str, left: str, **args: Any) -> dict[str, Any]:
        """The server's reply to `method`; `what` names the answer asked for, `left` what is
        not recorded without it."""
        try:
            return self._backend.call(method, None, **args)
        except RobotLinkError as error:
            frames = [p.what for p in error.problems if p.what.startswith("human:")]
            if not frames:
                raise
            why = frames[0].removeprefix("human:").strip()
            raise RobotHumanError(
                f"{WHAT} at {self._backend.url} could not ask for {what}: {why}",
                [
                    Problem(
                        what=f"{left}every attempt recorded before it is kept",
                        where=WHAT,
                        hint="someone answers at the robot server's terminal, its standard "
                        "input; or serve with `--human backend`",
                    )
                ],
            ) from None

    def _answer(self, method: str, reply: dict[str, Any]) -> bool:
        waited = _seconds(method, "waited_s", reply.get("waited_s", 0.0))
        answer = _flag(method, "value", reply.get("value"))
        self.waited_s += waited
        return answer


class RemoteBackend:
    """A `Backend` whose robot is behind `parts robot serve`."""

    def __init__(
        self, url: str, token: str, *, timeout_s: float = 10.0, human: Human | None = None
    ) -> None:
        self.url = parse_ws_url(url, "remote")
        self.timeout_s = timeout_s  # per reply, besides primitives (their budget) and humans (none)
        self._token = token
        self._conn: ClientConnection | None = None
        self.hello: dict[str, Any] = {}
        self.spec: TaskSpec = self._connect()
        self.human: Human = human or RemoteHuman(self)
        self.last_corrections: list[Correction] = []  # what the robot's guard changed last step
        self.held = False
        self.paused_s = 0.0  # seconds requests waited on the operator's pause at the robot
        self.stop_requested = False  # the robot's operator asked this run to stop
        self._last_robot_time: float | None = None  # robot time is monotonic between resets

    def _connect(self, expected: TaskSpec | None = None) -> TaskSpec:
        """Link up and read the robot's hello; a link whose hello is refused is closed again
        (never left for the next call to use), as is one to a robot serving another task than
        `expected`."""
        self._conn, hello = _authenticated(self.url, self._token, "control")
        try:
            try:  # the robot's limits, as its configuration states them (the runtime reads them)
                safety = SafetyConfig.model_validate(hello.get("safety") or {})
            except ValidationError as error:
                raise RobotLinkError(
                    f"{WHAT} at {self.url} sent bad safety limits: {error}"
                ) from None
            spec = _hello_spec(hello, self.url)
            if expected is not None and spec != expected:
                raise RobotLinkError(f"{WHAT} at {self.url} now serves another task ({spec.name})")
        except BaseException:
            self.close()
            raise
        self.hello, self.safety = hello, safety
        self.clock_restarts()
        return spec

    def call(self, method: str, timeout_s: float | None, **args: Any) -> dict[str, Any]:
        """One request; reconnects first when the previous link was lost."""
        if self._conn is None:
            self._connect(expected=self.spec)
        assert self._conn is not None
        try:
            reply = exchange(
                self._conn,
                {"call": method, "args": args},
                timeout_s=timeout_s,
                error=RobotLinkError,
                what=WHAT,
            )
            if "value" not in reply and reply.get("paused") is True:
                reply = self._after_pause(method)
        except RobotLinkError as error:
            if "closed the link" in error.message or "did not answer" in error.message:
                self.close()
            raise
        if "value" not in reply:
            raise RobotLinkError(f"{WHAT} sent a reply without a value to {method}")
        if "paused_s" in reply:
            self.paused_s += _seconds(method, "paused_s", reply["paused_s"])
        if "stop" in reply and _flag(method, "stop", reply["stop"]) and not self.stop_requested:
            self.stop_requested = True
            log.warning(
                "the robot's operator asked this run to stop: it stops at the next safe point"
            )
        return reply

    def _after_pause(self, method: str) -> dict[str, Any]:
        """The reply to `method` that the operator's pause holds: waited for without a timeout."""
        assert self._conn is not None
        log.warning("the robot's operator paused it: %s waits for the resume", method)
        return receive(self._conn, timeout_s=None, error=RobotLinkError, what=WHAT)

    def _value(self, method: str, timeout_s: float | None = None, **args: Any) -> Any:
        return self.call(method, self.timeout_s if timeout_s is None else timeout_s, **args)[
            "value"
        ]

    def _observation(self, method: str, raw: Any) -> Observation:
        field = "value.obs" if method == "step" else "value"
        try:
            return observation_from_wire(_map(method, field, raw))
        except WireError as error:
            raise RobotLinkError(
                f"{WHAT} sent a malformed observation in reply to {method}: {field}: {error}"
            ) from None

    def clock_restarts(self) -> None:
        """Robot time may start again from here (a reset, a restaging, a new link)."""
        self._last_robot_time = None

    def reset(self, seed: int) -> Observation:
        self.clock_restarts()
        return self._observation("reset", self._value("reset", 60.0, seed=int(seed)))

    def observe(self) -> Observation:
        return self._observation("observe", self._value("observe"))

    def step(self, action: np.ndarray) -> Observation:
        value = _map("step", "value", self._value("step", action=np.asarray(action, np.float32)))
        for name in ("held", "corrections", "obs"):
            if name not in value:
                raise RobotLinkError(f"{WHAT} sent a malformed reply to step: no value.{name}")
        held = _flag("step", "value.held", value["held"])
        corrections = _corrections(value["corrections"])
        obs = self._observation("step", value["obs"])
        self.held, self.last_corrections = held, corrections
        return obs

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        budget_s = max_steps / self.spec.control_hz * 3.0 + self.timeout_s
        raw = self._value(
            "primitive", budget_s, name=name, arm=arm, max_steps=int(max_steps), params=params
        )
        try:
            return motion_from_wire(_map("primitive", "value", raw))
        except WireError as error:
            raise RobotLinkError(f"{WHAT} sent a malformed motion result: {error}") from None

    def restage(self, subtask: str, seed: int) -> Observation:
        self.clock_restarts()
        raw = self._value("restage", 60.0, subtask=subtask, seed=int(seed))
        return self._observation("restage", raw)

    def robot_time(self) -> float:
        now = _seconds("robot_time", "value", self._value("robot_time"))
        last = self._last_robot_time
        if last is not None and now < last:
            raise RobotLinkError(
                f"{WHAT} sent a malformed reply to robot_time: value {now:g} s is before the "
                f"{last:g} s it sent last (robot time must not go back between resets)"
            )
        self._last_robot_time = now
        return now

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        value = self._value("ground_truth", subtask=subtask, arm=arm)
        return None if value is None else _flag("ground_truth", "value", value)

    def task_report(self) -> TaskReport:
        try:
            return report_from_wire(_map("task_report", "value", self._value("task_report")))
        except WireError as error:
            raise RobotLinkError(f"{WHAT} sent a malformed task report: {error}") from None

    def estop(self, engaged: bool = True) -> None:
        """Engage (or release) the robot server's e-stop: every command becomes a hold."""
        self._value("estop", engaged=engaged)

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def connect_remote(url: str, token: str | None, **kw: Any) -> RemoteBackend:
    parse_ws_url(url, "remote")  # a malformed address first, whatever the token
    if not token:
        raise InputError(
            f"connecting to {url} needs the robot server's token: set $PARTS_ROBOT_TOKEN"
        )
    return RemoteBackend(url, token, **kw)
