"""The client side of one websocket link: connect, one binary frame out, one back.

Every failure becomes a `LinkError` subclass naming the server and what went wrong:
connection refused, no answer in time, the server closed the link, a text frame (the
server's error message), or a frame that does not decode.
"""

from __future__ import annotations

import inspect
import logging
import socket
import sys
from typing import Any
from urllib.parse import urlsplit

import websockets
from websockets.sync.client import ClientConnection, connect

from parts_cli.errors import InputError, Problem
from parts_cli.serve.errors import LinkError
from parts_cli.serve.wire import WireError, pack, unpack_map

# The client connection's own log (a keepalive that timed out, with its traceback): the
# `LinkError` the caller raises already says what happened, once and without one.
_QUIET = logging.getLogger("parts_cli.serve.link.websockets")
_QUIET.addHandler(logging.NullHandler())
_QUIET.propagate = False

# websockets >= 16 warns unless a direct (non-`with`) connection is asked for explicitly.
_DIRECT = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


LOW_LATENCY_SWITCH_S = 0.0005


def low_latency_threads() -> None:
    """Let a thread woken by the socket take the GIL within 0.5 ms, not CPython's default 5 ms.

    A request/reply crosses several threads (websockets' reader, the handler, the robot
    thread); with the default switch interval each hop may wait up to 5 ms for the GIL,
    which is the whole p99 budget of a control step.
    """
    if sys.getswitchinterval() > LOW_LATENCY_SWITCH_S:
        sys.setswitchinterval(LOW_LATENCY_SWITCH_S)


def parse_ws_url(url: str, scheme_alias: str = "ws") -> str:
    """`ws://host:port[/path]` (or `<alias>://host:port`) -> a ws:// URL; bad text is an input error."""
    rest = url.split("://", 1)[1] if "://" in url else url
    try:  # urlsplit checks an IPv6 host's brackets, and that the port is a number in range
        parts = urlsplit(f"ws://{rest}")
        valid = bool(parts.hostname) and bool(parts.port)
    except ValueError:
        valid = False
    if not valid:
        raise InputError(
            f"not a server address: {url!r}",
            [Problem(what="expected HOST:PORT", hint=f"e.g. {scheme_alias}://127.0.0.1:8000")],
        )
    return f"ws://{rest}"


def open_link(
    url: str,
    *,
    error: type[LinkError],
    what: str,
    open_timeout_s: float = 10.0,
    ping_interval_s: float | None = 1.0,
    ping_timeout_s: float | None = 3.0,
    max_frame_bytes: int | None = None,
    headers: dict[str, str] | None = None,
) -> ClientConnection:
    """Connect to `url`; `what` names the server in messages ("the openpi policy server")."""
    low_latency_threads()
    try:
        return connect(  # type: ignore[call-overload]
            url,
            additional_headers=headers,
            compression=None,
            max_size=max_frame_bytes,
            open_timeout=open_timeout_s,
            ping_interval=ping_interval_s,
            ping_timeout=ping_timeout_s,
            close_timeout=1.0,
            proxy=None,
            logger=_QUIET,
            **_DIRECT,
        )
    except ConnectionRefusedError:
        raise error(f"cannot reach {what} at {url}: connection refused (is it running?)") from None
    except TimeoutError:
        raise error(
            f"cannot reach {what} at {url}: no answer within {open_timeout_s:g} s"
        ) from None
    except (OSError, socket.gaierror) as failure:
        raise error(f"cannot reach {what} at {url}: {failure}") from None
    except (websockets.InvalidURI, ValueError) as failure:  # ValueError: a bad port or host
        raise InputError(f"not a websocket address: {url!r} ({failure})") from None
    except websockets.InvalidStatus as failure:
        status = failure.response.status_code
        if status in (401, 403):
            raise error(f"{what} at {url} refused the connection: missing or wrong token") from None
        raise error(f"{what} at {url} refused the websocket handshake: {failure}") from None
    except websockets.InvalidHandshake as failure:
        raise error(f"{what} at {url} refused the websocket handshake: {failure}") from None


def receive(
    conn: ClientConnection, *, timeout_s: float | None, error: type[LinkError], what: str
) -> dict[str, Any]:
    """The next frame as a map; a text frame is the server's error."""
    try:
        frame = conn.recv(timeout=timeout_s)
    except TimeoutError:
        conn.close()
        raise error(f"{what} did not answer within {timeout_s:g} s (link closed)") from None
    except websockets.ConnectionClosed as closed:
        raise error(f"{what} closed the link: {closed}") from None
    if isinstance(frame, str):
        last = frame.strip().splitlines()[-1] if frame.strip() else "(empty)"
        raise error(f"{what} reported an error: {last}", [Problem(what=frame.strip(), where=what)])
    try:
        return unpack_map(frame)
    except WireError as failure:
        raise error(f"{what} sent a malformed frame: {failure}") from None


def send(conn: ClientConnection, message: Any, *, error: type[LinkError], what: str) -> None:
    try:
        conn.send(pack(message))
    except websockets.ConnectionClosed as closed:
        raise error(f"{what} closed the link: {closed}") from None
    except WireError as failure:
        raise error(f"cannot encode a request for {what}: {failure}") from None


def exchange(
    conn: ClientConnection,
    message: Any,
    *,
    timeout_s: float | None,
    error: type[LinkError],
    what: str,
) -> dict[str, Any]:
    """One request, one reply."""
    send(conn, message, error=error, what=what)
    return receive(conn, timeout_s=timeout_s, error=error, what=what)
