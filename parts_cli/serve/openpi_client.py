"""A base policy served by openpi, spoken to over its websocket protocol.

The protocol, as openpi's `WebsocketPolicyServer` speaks it:

    client                         server
      | ---- websocket handshake ---> |
      | <--- metadata (binary) ------ |   msgpack map, often {}
      | ---- request (binary) ------> |   observation map (see openpi_mapping)
      | <--- reply (binary) --------- |   {"actions": (C, A), "server_timing": {"infer_ms": ..}, ...}
      |            ...                |
      | <--- text frame ------------- |   the server's error (a traceback), then it closes

Frames are msgpack with numpy arrays encoded as in `parts_cli.serve.wire`. C and A are
read from the replies (or the metadata of `parts base serve`), never assumed; a reply
of another shape is a `PolicyServerError`, as are a refused connection, a dead server
and a timeout. After a failure the link is reopened on the next query.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from websockets.sync.client import ClientConnection

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError, Problem
from parts_cli.policy.protocol import BaseChunk
from parts_cli.serve.errors import PolicyServerError
from parts_cli.serve.link import open_link, receive, send
from parts_cli.serve.openpi_mapping import (
    OpenPIMapping,
    blank_observation,
    build_request,
    fallback_features,
)

WHAT = "the openpi policy server"
# A reply larger than this is refused (a chunk of 50 x 32 float32 actions is 6.4 kB; openpi's
# replies carry a few arrays more): a runaway or hostile server cannot exhaust memory.
MAX_REPLY_BYTES = 64 * 2**20


class OpenPIClient:
    """One link to an openpi-compatible server: metadata, then request/reply pairs."""

    def __init__(
        self,
        url: str,
        *,
        open_timeout_s: float = 10.0,
        ping_timeout_s: float = 60.0,
        token: str | None = None,
    ) -> None:
        self.url = url
        self._headers = {"Authorization": f"Api-Key {token}"} if token else None
        self.open_timeout_s = open_timeout_s
        self.ping_timeout_s = (
            ping_timeout_s  # generous: openpi's server blocks pings while it infers
        )
        self.metadata: dict[str, Any] = {}
        self.last_round_trip_ms = 0.0
        self._conn: ClientConnection | None = None
        self.connect()

    def connect(self) -> None:
        self.close()
        conn = open_link(
            self.url,
            error=PolicyServerError,
            what=WHAT,
            open_timeout_s=self.open_timeout_s,
            ping_interval_s=5.0,
            ping_timeout_s=self.ping_timeout_s,
            max_frame_bytes=MAX_REPLY_BYTES,
            headers=self._headers,
        )
        try:
            self.metadata = receive(
                conn, timeout_s=self.open_timeout_s, error=PolicyServerError, what=WHAT
            )
        except BaseException:  # a bad metadata frame: this link is not kept open
            conn.close()
            raise
        self._conn = conn

    def infer(self, request: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        """Send one request, return the reply map; reconnects first if the link was lost."""
        if self._conn is None:
            self.connect()
        assert self._conn is not None
        started = time.perf_counter()
        try:
            send(self._conn, request, error=PolicyServerError, what=WHAT)
            reply = receive(self._conn, timeout_s=timeout_s, error=PolicyServerError, what=WHAT)
        except PolicyServerError:
            self.close()
            raise
        self.last_round_trip_ms = (time.perf_counter() - started) * 1000.0
        return reply

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def server_infer_ms(reply: dict[str, Any]) -> float:
    """The inference time the server reported (`server_timing.infer_ms`), 0 if absent."""
    timing = reply.get("server_timing")
    if isinstance(timing, dict) and isinstance(timing.get("infer_ms"), int | float):
        return float(timing["infer_ms"])
    return 0.0


class OpenPIBasePolicy:
    """`BasePolicy` over an openpi server; `chunk_size` etc. come from metadata or a probe query."""

    def __init__(self, client: OpenPIClient, spec: TaskSpec, mapping: OpenPIMapping) -> None:
        self.client = client
        self.spec = spec
        self.mapping = mapping
        self.action_dim = len(spec.actions)  # A, in the task's coordinates
        self.last_client_overhead_ms = 0.0
        self._first_query = True
        meta = client.metadata
        announced = meta.get("task")
        if isinstance(announced, str) and announced and announced != spec.name:
            # `parts base serve` says which task its policy is for; a local checkpoint of
            # another task is refused too
            raise InputError(
                f"{WHAT} at {client.url} serves a base policy of task {announced!r}, "
                f"not {spec.name!r}"
            )
        if all(isinstance(meta.get(key), int) for key in ("chunk_size", "feature_dim")):
            self.chunk_size = _announced(
                meta, "chunk_size", client.url
            )  # C, from `parts base serve`
            self.feature_dim = _announced(meta, "feature_dim", client.url)
        else:
            self._probe()
        steps = mapping.execute_steps or (
            _announced(meta, "execute_steps", client.url)
            if "execute_steps" in meta
            else self.chunk_size
        )
        self.execute_steps = min(int(steps), self.chunk_size)  # E <= C

    def _probe(self) -> None:
        """Query once with a neutral observation to read C (and z's size) from the reply."""
        if self.mapping.preset == "parts":
            raise PolicyServerError(
                f"{WHAT} at {self.client.url} is not `parts base serve` (its metadata has no chunk_size)",
                [
                    Problem(
                        what="the `parts` request format needs our own server",
                        where="--base-policy",
                        hint="for an openpi server name its observation mapping after the address: "
                        "ws://HOST:PORT#droid, #aloha, or #path/to/mapping.yaml",
                    )
                ],
            )
        obs = blank_observation(self.mapping, proprio_dim=6 * len(self.spec.arms))
        reply = self.client.infer(build_request(obs, self.mapping), self.mapping.first_timeout_s)
        self._first_query = False
        try:
            raw = np.asarray(reply.get(self.mapping.actions_key))
        except (ValueError, TypeError):  # ragged lists: no array at all
            raw = np.zeros(0)
        if raw.ndim != 2:
            raise PolicyServerError(
                f"{WHAT}: reply key {self.mapping.actions_key!r} is not a (C, A) array"
            )
        self.chunk_size = int(raw.shape[0])
        self.feature_dim = int(self._features(obs, reply, self._task_actions(reply)).size)

    def _task_actions(self, reply: dict[str, Any]) -> np.ndarray:
        """The reply's (C, A_policy) actions as (C, A) in the task's coordinates, checked."""
        raw = reply.get(self.mapping.actions_key)
        if not isinstance(raw, np.ndarray) or raw.ndim != 2:
            raise PolicyServerError(
                f"{WHAT}: the reply has no (C, A) array under {self.mapping.actions_key!r} "
                f"(keys: {sorted(reply)})"
            )
        columns = self.mapping.action_columns
        if columns is not None:
            if max(columns, default=-1) >= raw.shape[1] or len(columns) != self.action_dim:
                raise PolicyServerError(
                    f"{WHAT}: action_columns {columns} do not fit actions of shape {raw.shape} "
                    f"for the {self.action_dim} coordinates of task {self.spec.name}"
                )
            raw = raw[:, columns]
        if raw.shape[1] != self.action_dim:
            raise PolicyServerError(
                f"{WHAT}: wrong action dimension: actions have shape {tuple(raw.shape)}, task "
                f"{self.spec.name} has {self.action_dim} coordinates ({', '.join(self.spec.action_names())})",
            )
        if raw.shape[0] < 1 or raw.dtype.kind not in "fiu":
            raise PolicyServerError(
                f"{WHAT}: actions of shape {tuple(raw.shape)} and dtype {raw.dtype} are not a "
                "chunk of numbers"
            )
        return raw.astype(np.float32)  # NaN stays NaN: the runtime holds it, never sends it

    def _features(self, obs: Observation, reply: dict[str, Any], chunk: np.ndarray) -> np.ndarray:
        key = self.mapping.embedding_key
        if key is not None and isinstance(reply.get(key), np.ndarray):
            try:
                return np.asarray(reply[key], dtype=np.float32).ravel()
            except (ValueError, TypeError):
                raise PolicyServerError(
                    f"{WHAT}: reply key {key!r} of dtype {reply[key].dtype} is not numbers"
                ) from None
        return fallback_features(obs, self.mapping, chunk)

    def reset(self) -> None:
        """openpi's protocol has no reset; the server's policy is stateless per query."""

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        timeout = self.mapping.first_timeout_s if self._first_query else self.mapping.timeout_s
        started = time.perf_counter()
        reply = self.client.infer(build_request(obs, self.mapping, noise), timeout)
        self._first_query = False
        actions = self._task_actions(reply)
        if actions.shape[0] != self.chunk_size:
            raise PolicyServerError(
                f"{WHAT}: chunk length changed from C={self.chunk_size} to {actions.shape[0]}"
            )
        features = self._features(obs, reply, actions)
        if features.size != self.feature_dim:
            raise PolicyServerError(
                f"{WHAT}: feature size changed from {self.feature_dim} to {features.size}"
            )
        infer_ms = server_infer_ms(reply)
        self.last_client_overhead_ms = (time.perf_counter() - started) * 1000.0 - infer_ms
        return BaseChunk(actions=actions, features=features, infer_ms=infer_ms)

    def close(self) -> None:
        self.client.close()


def _announced(meta: dict[str, Any], key: str, url: str) -> int:
    value = meta.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise PolicyServerError(
            f"{WHAT} at {url} announced {key} = {value!r}; expected a positive integer"
        )
    return value


def connect_openpi_policy(
    url: str, spec: TaskSpec, mapping: OpenPIMapping, token: str | None = None
) -> OpenPIBasePolicy:
    """Open the link (metadata first) and size the policy from metadata or a probe query;
    `token` goes in openpi's `Authorization: Api-Key` header."""
    return OpenPIBasePolicy(OpenPIClient(url, token=token), spec, mapping)
