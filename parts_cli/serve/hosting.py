"""Running a websocket server in a background thread (tests, benchmarks) or in the foreground.

Each connection gets its own thread (websockets' sync server); a handler that fails
only ends its own connection. `GET /healthz` answers 200 without a websocket. With an
`api_key`, a handshake without the header `Authorization: Api-Key <key>` (what openpi's
client sends) is answered 401 before any frame.
"""

from __future__ import annotations

import errno
import hmac
import http
import socket
import threading
from collections.abc import Callable

from websockets.http11 import Request, Response
from websockets.sync.server import Server, ServerConnection, serve

from parts_cli.errors import InputError, PartsRuntimeError, Problem
from parts_cli.serve.link import low_latency_threads

Handler = Callable[[ServerConnection], None]


def _gate(api_key: str | None) -> Callable[[ServerConnection, Request], Response | None]:
    expected = None if api_key is None else f"Api-Key {api_key}".encode()

    def process_request(connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if expected is not None:
            given = request.headers.get_all("Authorization")  # exactly one, and the right one
            if len(given) != 1 or not hmac.compare_digest(given[0].encode(), expected):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")
        return None

    return process_request


def _not_here(host: str, why: str) -> InputError:
    return InputError(
        f"--host {host}: not an address this machine can listen on ({why})",
        [
            Problem(
                what=why,
                where="--host",
                hint="127.0.0.1 (the default), or one of this machine's addresses",
            )
        ],
    )


class HostedServer:
    """A bound websocket server; `start()` serves in a daemon thread, `serve_forever()` here."""

    def __init__(
        self,
        handler: Handler,
        host: str,
        port: int,
        *,
        max_frame_bytes: int | None,
        ping_interval_s: float | None = 1.0,
        ping_timeout_s: float | None = 3.0,
        api_key: str | None = None,
    ) -> None:
        low_latency_threads()
        try:
            socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except (socket.gaierror, UnicodeError) as error:  # 999.1.1.1, a mistyped name
            why = error.strerror if isinstance(error, OSError) else error
            raise _not_here(host, str(why)) from None
        try:
            self._server: Server = serve(
                handler,
                host,
                port,
                compression=None,
                max_size=max_frame_bytes,
                ping_interval=ping_interval_s,
                ping_timeout=ping_timeout_s,
                close_timeout=1.0,
                process_request=_gate(api_key),
                server_header=None,
            )
        except OSError as error:
            if error.errno == errno.EADDRNOTAVAIL:
                raise _not_here(host, "no interface of this machine has it") from None
            raise PartsRuntimeError(
                f"cannot listen on {host}:{port}: {error.strerror or error}"
            ) from None
        self.host = host
        self.port = int(self._server.socket.getsockname()[1])
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self) -> HostedServer:
        self._thread = threading.Thread(
            target=self._server.serve_forever, daemon=True, name="parts-server"
        )
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Close every connection and stop; False if a handler was still busy after `timeout_s`."""
        closing = threading.Thread(
            target=self._server.shutdown, daemon=True, name="parts-server-stop"
        )
        closing.start()
        closing.join(timeout_s)
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
        return not closing.is_alive()

    def __enter__(self) -> HostedServer:
        return self.start()

    def __exit__(self, *_: object) -> None:
        self.stop()
