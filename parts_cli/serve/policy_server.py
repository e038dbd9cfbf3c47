"""An openpi-compatible policy server for any `BasePolicy` (`parts base serve`, tests, benchmark).

It speaks the protocol of `openpi_client` (see that module's diagram): metadata first,
then one binary request and one binary reply per query; a bad request or an exception
inside the policy goes back as a one-line text frame (the traceback stays in the server's
log) and that connection closes with 1011, while other connections keep being served.
With a token (`parts base serve` demands one), a client must send the header
`Authorization: Api-Key <token>`, as openpi's `WebsocketClientPolicy(api_key=...)` does.

Requests are in the `parts` format (`{"observation": <Observation map>, "prompt": ...,
"noise": optional (C, A)}`), so the served policy sees exactly the local observation.
Replies: `{"actions": (C, A) float32, "embedding": (Z,) float32,
"server_timing": {"infer_ms": ..., "prev_total_ms": ...}}`.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
import websockets
from websockets.sync.server import ServerConnection

from parts_cli.errors import InputError
from parts_cli.policy.protocol import BasePolicy
from parts_cli.serve.codec import observation_from_wire
from parts_cli.serve.hosting import HostedServer
from parts_cli.serve.wire import WireError, pack, unpack_map

MAX_REQUEST_BYTES = 64 * 1024 * 1024
log = logging.getLogger("parts.policy_server")


def policy_metadata(policy: BasePolicy, task: str | None) -> dict[str, Any]:
    """What `parts base serve` announces; our client reads C, E and Z from here."""
    return {
        "server": "parts",
        "task": task,
        "chunk_size": int(policy.chunk_size),
        "execute_steps": int(policy.execute_steps),
        "action_dim": int(policy.action_dim),
        "feature_dim": int(policy.feature_dim),
    }


class PolicyService:
    """Serves one policy; queries from all connections are answered one at a time."""

    def __init__(self, policy: BasePolicy, task: str | None = None) -> None:
        self.policy = policy
        self.metadata = policy_metadata(policy, task)
        self.queries = 0
        self._lock = threading.Lock()

    def answer(self, request: dict[str, Any]) -> dict[str, Any]:
        if not isinstance(request.get("observation"), dict):
            raise WireError("this server expects the parts request format: an 'observation' map")
        obs = observation_from_wire(request["observation"])
        noise = request.get("noise")
        if noise is not None and (not isinstance(noise, np.ndarray) or noise.dtype.kind != "f"):
            raise WireError("'noise' must be an array of floats")
        for name, values in (("noise", noise), ("policy_input", obs.policy_input)):
            if values is not None and not np.isfinite(values).all():
                raise WireError(f"{name!r} holds NaN or infinite values")
        if not np.isfinite(obs.proprio).all():
            raise WireError("'proprio' holds NaN or infinite values")
        with self._lock:
            started = time.perf_counter()
            chunk = self.policy.infer(obs, noise)
            infer_ms = (time.perf_counter() - started) * 1000.0
            self.queries += 1
        return {
            "actions": np.asarray(chunk.actions, dtype=np.float32),
            "embedding": np.asarray(chunk.features, dtype=np.float32),
            "server_timing": {"infer_ms": infer_ms},
        }

    def handle(self, conn: ServerConnection) -> None:
        """One client: metadata, then request/reply until it leaves or a query fails."""
        try:
            peer = conn.remote_address  # read now: a socket the client has closed has no peer
        except OSError:
            return
        conn.send(pack(self.metadata))
        previous_total_ms: float | None = None
        while True:
            try:
                frame = conn.recv()
            except websockets.ConnectionClosed:
                return
            started = time.perf_counter()
            try:
                if isinstance(frame, str):
                    raise WireError("expected a binary frame")
                reply = self.answer(unpack_map(frame))
            except Exception as error:  # the policy's failure goes back to its client as text
                bad_request = isinstance(error, WireError | InputError)
                kind = "bad request" if bad_request else "policy error"
                if bad_request:  # the client's to fix: one line in the log, no traceback
                    log.warning("%s from %s: %s", kind, peer, error)
                else:
                    log.exception("policy query failed")
                try:
                    conn.send(f"{kind}: {type(error).__name__}: {error}")
                    conn.close(code=1011, reason=f"{kind}; message in the previous frame")
                except (websockets.ConnectionClosed, OSError):  # the client left meanwhile
                    log.info("client %s left before the error reached it", peer)
                return
            if previous_total_ms is not None:
                reply["server_timing"]["prev_total_ms"] = previous_total_ms
            try:
                conn.send(pack(reply))
            except websockets.ConnectionClosed:
                return
            previous_total_ms = (time.perf_counter() - started) * 1000.0


def host_policy(
    policy: BasePolicy,
    *,
    host: str = "127.0.0.1",
    port: int = 0,
    task: str | None = None,
    token: str | None = None,
) -> HostedServer:
    """A bound (not yet started) openpi-compatible server for `policy` (`token`: the API key
    every client must send; None serves anyone who can reach it, as openpi's server does)."""
    service = PolicyService(policy, task)
    return HostedServer(
        service.handle,
        host,
        port,
        max_frame_bytes=MAX_REQUEST_BYTES,
        ping_interval_s=5.0,
        ping_timeout_s=30.0,
        api_key=token,
    )
