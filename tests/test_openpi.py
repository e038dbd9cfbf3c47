"""The openpi protocol over loopback: wire format, our server, our client, failures."""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from typer.testing import CliRunner
from websockets.sync.client import connect
from websockets.sync.server import ServerConnection

from parts_cli.backends.protocol import Observation
from parts_cli.cli.app import app
from parts_cli.errors import InputError
from parts_cli.policy.protocol import BaseChunk
from parts_cli.serve.codec import observation_to_wire
from parts_cli.serve.errors import PolicyServerError
from parts_cli.serve.hosting import HostedServer
from parts_cli.serve.openpi_client import OpenPIClient, connect_openpi_policy
from parts_cli.serve.openpi_mapping import (
    OpenPIMapping,
    StateField,
    build_request,
    load_mapping,
    resize_with_pad,
)
from parts_cli.serve.policy_server import host_policy
from parts_cli.serve.wire import WireError, pack, unpack
from parts_cli.tasks import get_task_spec

SPEC = get_task_spec("lego_sort")


class EchoPolicy:
    """A tiny deterministic BasePolicy: the chunk repeats the proprio's first 5 entries."""

    chunk_size = 4
    execute_steps = 2
    feature_dim = 3
    action_dim = 5

    def reset(self) -> None:
        pass

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        if obs.info.get("explode"):
            raise RuntimeError("policy exploded on purpose")
        actions = np.tile(obs.proprio[:5], (self.chunk_size, 1)).astype(np.float32)
        if noise is not None:
            actions = actions + noise
        features = np.array(
            [obs.time, obs.signals.get("ee.z", 0.0), len(obs.images)], dtype=np.float32
        )
        return BaseChunk(actions=actions, features=features, infer_ms=0.1)


def observation(images: int = 0, **info: object) -> Observation:
    rng = np.random.default_rng(0)
    return Observation(
        time=1.25,
        proprio=rng.standard_normal(6).astype(np.float32),
        signals={"ee.z": 0.125, "wrist.brick_held": 1.0},
        signal_times={"ee.z": 1.25, "wrist.brick_held": 1.2},
        images={
            f"cam{i}": rng.integers(0, 255, (96, 128, 3), dtype=np.uint8) for i in range(images)
        },
        policy_input=rng.standard_normal(9).astype(np.float32),
        info=dict(info),
    )


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_wire_matches_openpi_encoding_and_is_bit_exact() -> None:
    array = np.arange(12, dtype="<f4").reshape(3, 4) / 7
    frame = pack({"a": array, "s": np.int64(-3)})
    raw = msgpack.unpackb(frame, raw=False, strict_map_key=False)  # no object hook: the bare layout
    assert raw["a"] == {
        b"__ndarray__": True,
        b"data": array.tobytes(),
        b"dtype": "<f4",
        b"shape": [3, 4],
    }
    assert raw["s"] == {b"__npgeneric__": True, b"data": -3, b"dtype": "<i8"}
    back = unpack(frame)
    assert back["a"].dtype == array.dtype and back["a"].tobytes() == array.tobytes()
    assert back["s"] == np.int64(-3) and isinstance(back["s"], np.int64)


@pytest.mark.parametrize(
    "forged",
    [
        {b"__ndarray__": True, b"data": b"\x00" * 7, b"dtype": "<f4", b"shape": [2]},
        {b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]},
        {b"__ndarray__": True, b"data": b"", b"dtype": "nonsense", b"shape": [0]},
        {b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]},
    ],
)
def test_wire_refuses_forged_arrays(forged: dict) -> None:
    with pytest.raises(WireError):
        unpack(msgpack.packb({"x": forged}, use_bin_type=True))
    with pytest.raises(WireError, match="not a msgpack frame: FormatError"):  # never an empty why
        unpack(b"\xc1\xff garbage")


def test_round_trip_through_loopback_server_is_bit_exact() -> None:
    policy = EchoPolicy()
    obs = observation(images=2)
    with host_policy(policy, task="lego_sort") as server:
        remote = connect_openpi_policy(server.url, SPEC, load_mapping(None))
        assert (remote.chunk_size, remote.execute_steps, remote.feature_dim) == (4, 2, 3)
        noise = np.random.default_rng(1).standard_normal((4, 5)).astype(np.float32)
        got = remote.infer(obs, noise)
        want = policy.infer(obs, noise)
        assert got.actions.tobytes() == want.actions.tobytes()
        assert got.features.tobytes() == want.features.tobytes()
        assert got.infer_ms > 0.0  # the server's reported inference time
        remote.close()


def test_policy_exception_arrives_as_text_frame_error() -> None:
    with host_policy(EchoPolicy()) as server:
        remote = connect_openpi_policy(server.url, SPEC, load_mapping(None))
        with pytest.raises(PolicyServerError, match="policy exploded on purpose"):
            remote.infer(observation(explode=True))
        # the link reopens on the next query, and the server still serves
        assert remote.infer(observation()).actions.shape == (4, 5)


def test_refused_connection_is_a_clear_error() -> None:
    port = free_port()
    with pytest.raises(PolicyServerError, match=rf"127.0.0.1:{port}: connection refused"):
        OpenPIClient(f"ws://127.0.0.1:{port}")


def openpi_style_server(reply_actions: np.ndarray, *, silent: bool = False) -> HostedServer:
    """A server that answers like openpi's (empty metadata, no embedding) with fixed actions."""
    requests: list[dict] = []
    release = threading.Event()

    def handler(conn: ServerConnection) -> None:
        conn.send(pack({}))
        for frame in conn:
            requests.append(unpack(frame))
            if silent and len(requests) > 1:
                release.wait(5.0)
            conn.send(pack({"actions": reply_actions, "server_timing": {"infer_ms": 12.5}}))

    server = HostedServer(handler, "127.0.0.1", 0, max_frame_bytes=None)
    server.requests = requests  # type: ignore[attr-defined]
    server.release = release  # type: ignore[attr-defined]
    return server


def droid_like_mapping(**changes: object) -> OpenPIMapping:
    base = OpenPIMapping(
        preset="custom",
        state=[StateField(key="observation/state", size=8)],
        images={"observation/image": "cam0", "nested.wrist": "cam1"},
        prompt="sort the bricks",
    )
    return base.model_copy(update=changes)


def test_openpi_style_server_chunk_read_not_assumed_and_fallback_features() -> None:
    actions = np.linspace(0, 1, 7 * 5, dtype=np.float32).reshape(7, 5)
    with openpi_style_server(actions) as server:
        remote = connect_openpi_policy(server.url, SPEC, droid_like_mapping())
        assert remote.chunk_size == 7 and remote.execute_steps == 7  # read from the probe reply
        chunk = remote.infer(observation(images=2))
        assert chunk.actions.tobytes() == actions.tobytes() and chunk.infer_ms == 12.5
        assert chunk.features.shape == (remote.feature_dim,) == (8 + 2 * 5 + 2 * 48,)
        request = server.requests[-1]  # type: ignore[attr-defined]
        assert request["observation/image"].shape == (224, 224, 3)
        assert request["observation/image"].dtype == np.uint8
        assert request["nested"]["wrist"].shape == (224, 224, 3)
        assert request["prompt"] == "sort the bricks"
        assert request["observation/state"].shape == (8,)


def test_wrong_action_dimension_and_timeout_are_clear_errors() -> None:
    with (
        openpi_style_server(np.zeros((5, 8), dtype=np.float32)) as server,
        pytest.raises(
            PolicyServerError, match=r"wrong action dimension: actions have shape \(5, 8\)"
        ),
    ):
        connect_openpi_policy(server.url, SPEC, droid_like_mapping())
    with openpi_style_server(np.zeros((5, 8), dtype=np.float32)) as server:
        remote = connect_openpi_policy(
            server.url, SPEC, droid_like_mapping(action_columns=[0, 1, 2, 3, 7])
        )
        assert remote.infer(observation(images=2)).actions.shape == (5, 5)
    with openpi_style_server(np.zeros((5, 5), dtype=np.float32), silent=True) as server:
        remote = connect_openpi_policy(server.url, SPEC, droid_like_mapping(timeout_s=0.3))
        with pytest.raises(PolicyServerError, match="did not answer within 0.3 s"):
            remote.infer(observation(images=2))
        server.release.set()  # type: ignore[attr-defined]


def test_dead_server_mid_run_is_a_clear_error() -> None:
    server = host_policy(EchoPolicy()).start()
    remote = connect_openpi_policy(server.url, SPEC, load_mapping(None))
    server.stop()
    dead = "the openpi policy server closed the link|cannot reach the openpi policy server at "
    with pytest.raises(PolicyServerError, match=dead):
        for _ in range(3):  # the listening socket closes at once; the open link on the next query
            remote.infer(observation())
            remote.client.close()


def test_resize_with_pad_keeps_aspect_and_mapping_file_errors(tmp_path) -> None:
    image = np.full((100, 200, 3), 255, dtype=np.uint8)
    padded = resize_with_pad(image, 224)
    assert padded.shape == (224, 224, 3)
    assert padded[0, 0].tolist() == [0, 0, 0] and padded[112, 112].tolist() == [255, 255, 255]
    assert padded[56:168, :].min() == 255 and padded[:55].max() == 0
    config = tmp_path / "map.yaml"
    config.write_text("preset: droid\nimage_size: -3\n")
    with pytest.raises(InputError) as error:
        load_mapping(config)
    assert error.value.problems[0].field == "image_size"
    config.write_text("preset: aloha\nprompt: fold\n")
    mapping = load_mapping(config)
    assert mapping.channels_first and mapping.prompt == "fold"
    obs = observation()
    obs.images = {
        name: np.zeros((48, 64, 3), np.uint8)
        for name in ("cam_high", "cam_left_wrist", "cam_right_wrist")
    }
    request = build_request(obs, mapping)
    assert request["images"]["cam_high"].shape == (3, 224, 224) and request["state"].shape == (14,)


def test_health_check_answers_plain_http() -> None:
    import http.client  # no proxies, unlike urllib

    with host_policy(EchoPolicy()) as server:
        connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=2)
        connection.request("GET", "/healthz")
        response = connection.getresponse()
        assert response.status == 200 and response.read() == b"OK\n"
        connection.close()


def test_shipped_base_policy_served_over_openpi_matches_local() -> None:
    """The bundled checkpoint behind `parts base serve`'s server gives the local chunk, bit for bit."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from parts_cli.backends.sim import SimBackend
    from parts_cli.policy.base import SHIPPED_CHECKPOINT, load_base_policy
    from parts_cli.serve import resolve_base_policy

    if not (SHIPPED_CHECKPOINT / "config.json").is_file():
        pytest.skip("the shipped base-policy checkpoint is not in parts_cli/assets yet")
    sim = SimBackend("lego_sort")
    obs = sim.reset(4)
    local = load_base_policy(spec=sim.spec)
    noise = (
        np.random.default_rng(2)
        .standard_normal((local.chunk_size, local.action_dim))
        .astype(np.float32)
    )
    with host_policy(local, task="lego_sort") as server:
        remote = resolve_base_policy(server.url, sim.spec)
        assert (remote.chunk_size, remote.execute_steps, remote.feature_dim) == (
            local.chunk_size,
            local.execute_steps,
            local.feature_dim,
        )
        got, want = remote.infer(obs, noise), local.infer(obs, noise)
        assert got.actions.tobytes() == want.actions.tobytes()
        assert got.features.tobytes() == want.features.tobytes()
    sim.close()


def test_parts_mapping_against_a_plain_openpi_server_says_what_to_do() -> None:
    with openpi_style_server(np.zeros((5, 5), dtype=np.float32)) as server:
        with pytest.raises(PolicyServerError) as error:
            connect_openpi_policy(server.url, SPEC, load_mapping(None))
        assert "ws://HOST:PORT#droid" in error.value.problems[0].render()


def test_a_served_policy_with_a_token_refuses_clients_without_it() -> None:
    with host_policy(EchoPolicy(), token="k3y") as server:
        for wrong in (None, "guess"):
            with pytest.raises(PolicyServerError, match="missing or wrong token"):
                OpenPIClient(server.url, token=wrong)
        remote = connect_openpi_policy(server.url, SPEC, load_mapping(None), token="k3y")
        assert remote.infer(observation()).actions.shape == (4, 5)
        remote.close()
        # openpi's own client sends the same header: `Authorization: Api-Key <key>`
        headers = {"Authorization": "Api-Key k3y"}
        with connect(server.url, additional_headers=headers, compression=None) as conn:
            assert unpack(conn.recv(timeout=2))["server"] == "parts"


def test_a_bad_request_is_answered_in_one_line_without_a_traceback() -> None:
    with host_policy(EchoPolicy()) as server:
        with connect(server.url, compression=None) as conn:
            conn.recv(timeout=2)
            conn.send(pack({"not": "an observation"}))
            reply = conn.recv(timeout=2)
        assert isinstance(reply, str) and reply.startswith("bad request: WireError:")
        assert "Traceback" not in reply and "\n" not in reply


def test_the_observation_mapping_is_named_after_the_address() -> None:
    from parts_cli.serve import resolve_base_policy

    with host_policy(EchoPolicy(), task="lego_sort") as server:
        remote = resolve_base_policy(f"{server.url}#parts", SPEC)  # the fragment stays here
        assert remote.infer(observation()).actions.shape == (4, 5)
        remote.close()  # type: ignore[attr-defined]
    with pytest.raises(InputError, match="cannot read the observation mapping"):
        resolve_base_policy("ws://127.0.0.1:9#/no/such/mapping.yaml", SPEC)


def test_bad_numbers_in_a_query_are_bad_requests() -> None:
    with host_policy(EchoPolicy()) as server:
        for noise in (np.full((4, 5), np.nan, dtype=np.float32), np.array(["x"] * 4)):
            with connect(server.url, compression=None) as conn:
                conn.recv(timeout=2)
                conn.send(pack({"observation": observation_to_wire(observation()), "noise": noise}))
                reply = conn.recv(timeout=2)
            assert isinstance(reply, str) and reply.startswith("bad request:")


@pytest.mark.parametrize(
    ("metadata", "error", "message"),
    [
        ({"chunk_size": 0, "feature_dim": 3}, PolicyServerError, "expected a positive integer"),
        (
            {"chunk_size": 4, "feature_dim": 3, "execute_steps": -3},
            PolicyServerError,
            "expected a positive integer",
        ),
        (  # `parts base serve` announces its policy's task, and another task's is not driven
            {"task": "cable_insert", "chunk_size": 16, "feature_dim": 8},
            InputError,
            "serves a base policy of task 'cable_insert'",
        ),
    ],
)
def test_a_server_announcing_impossible_sizes_or_another_task_is_refused(
    metadata: dict, error: type[Exception], message: str
) -> None:
    def handler(conn: ServerConnection) -> None:
        conn.send(pack(metadata))
        for _ in conn:
            pass

    with (
        HostedServer(handler, "127.0.0.1", 0, max_frame_bytes=None) as server,
        pytest.raises(error, match=message),
    ):
        connect_openpi_policy(server.url, SPEC, load_mapping(None))


def test_ragged_actions_in_the_probe_reply_are_refused() -> None:
    with (
        openpi_style_server([[1.0, 2.0], [3.0]]) as server,  # type: ignore[arg-type]
        pytest.raises(PolicyServerError, match="is not a \\(C, A\\) array"),
    ):
        connect_openpi_policy(server.url, SPEC, droid_like_mapping())


def test_a_repeated_token_header_is_refused_like_a_wrong_one() -> None:
    from websockets.exceptions import InvalidStatus

    with host_policy(EchoPolicy(), token="k3y") as server:
        twice = [("Authorization", "Api-Key k3y"), ("Authorization", "Api-Key k3y")]
        with pytest.raises(InvalidStatus, match="401"):
            connect(server.url, additional_headers=twice, compression=None)


def test_actions_that_are_not_numbers_are_refused() -> None:
    with (
        openpi_style_server(np.array([["a"] * 5] * 5)) as server,
        pytest.raises(PolicyServerError, match="not a chunk of numbers"),
    ):
        connect_openpi_policy(server.url, SPEC, droid_like_mapping())  # its probe query


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"\xff\xfepreset: droid\n", "{path}: not UTF-8 text (byte 0)"),
        (b"preset: droid\nimage_size: " + b"9" * 5000 + b"\n", "{path}:2:13: not valid YAML:"),
        (b"preset: droid\nprompt: a\nprompt: b\n", "{path}:3:1: prompt: duplicate key `prompt`"),
    ],
)
def test_a_mapping_file_that_cannot_be_read_is_exit_2_naming_it(
    tmp_path: Path, content: bytes, problem: str
) -> None:
    path = tmp_path / "badmap.yaml"
    path.write_bytes(content)
    contract = str(Path(__file__).resolve().parents[1] / "contracts" / "lego_grasp.yaml")
    result = CliRunner().invoke(
        app, ["dry-run", "--contract", contract, "--base-policy", f"ws://127.0.0.1:9#{path}"]
    )
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert problem.format(path=path) in result.output
    assert "observation mapping" in result.output


@pytest.mark.parametrize(
    ("field", "value"),
    [("proprio", np.array(["a"] * 6)), ("policy_input", np.array(["x"] * 9)), ("info", 5),
     ("proprio", np.zeros(6, dtype=bool)), ("time", float("nan"))],
)  # fmt: skip
def test_a_malformed_observation_field_is_a_bad_request_not_a_policy_error(
    caplog: pytest.LogCaptureFixture, field: str, value: object
) -> None:
    frame = {**observation_to_wire(observation()), field: value}
    with host_policy(EchoPolicy()) as server:
        with connect(server.url, compression=None) as conn:
            conn.recv(timeout=2)
            conn.send(pack({"observation": frame}))
            reply = conn.recv(timeout=2)
        assert isinstance(reply, str) and reply.startswith("bad request: WireError:")
        assert f"'{field}'" in reply
        remote = connect_openpi_policy(server.url, SPEC, load_mapping(None))
        assert remote.infer(observation()).actions.shape == (4, 5)  # still serving
        remote.close()
    assert not [record for record in caplog.records if record.exc_info]  # no traceback logged


class _VanishingConnection:
    """A client that sends a bad frame and is gone before the reply: its socket has no peer
    any more, and sending to it fails."""

    def __init__(self) -> None:
        self.frames = [b"\xc1\xff garbage"]
        self.peer_reads = 0

    @property
    def remote_address(self) -> tuple[str, int]:
        self.peer_reads += 1
        if self.peer_reads > 1:
            raise OSError(9, "Bad file descriptor")
        return ("127.0.0.1", 50000)

    def recv(self) -> bytes:
        return self.frames.pop()

    def send(self, message: object) -> None:
        if not isinstance(message, bytes):  # the metadata goes out; the error finds it gone
            raise OSError(9, "Bad file descriptor")

    def close(self, code: int = 1000, reason: str = "") -> None:
        raise AssertionError("not reached: the send failed first")


def test_a_client_gone_mid_request_costs_one_log_line(caplog: pytest.LogCaptureFixture) -> None:
    from parts_cli.serve.policy_server import PolicyService

    service = PolicyService(EchoPolicy())
    with caplog.at_level("INFO", logger="parts.policy_server"):
        service.handle(_VanishingConnection())  # type: ignore[arg-type]
    assert all(record.exc_info is None for record in caplog.records)
    assert any("bad request from ('127.0.0.1', 50000)" in r.getMessage() for r in caplog.records)


def test_an_oversize_reply_or_a_bad_metadata_frame_closes_the_link(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Replies are capped (a runaway server cannot exhaust memory), and a link whose metadata
    frame is not a map is closed, not left open for the next query to leak another."""
    from parts_cli.serve import openpi_client

    monkeypatch.setattr(openpi_client, "MAX_REPLY_BYTES", 4096)
    links: list[ServerConnection] = []

    def handler(conn: ServerConnection) -> None:
        links.append(conn)
        if len(links) == 1:
            conn.send("not a metadata frame")  # a text frame: openpi's error form
        else:
            conn.send(pack({}))
        for _ in conn:
            conn.send(pack({"actions": np.zeros((64, 64), np.float32)}))  # 16 kB

    with HostedServer(handler, "127.0.0.1", 0, max_frame_bytes=None) as server:
        with pytest.raises(PolicyServerError, match="reported an error: not a metadata frame"):
            OpenPIClient(server.url)
        client = OpenPIClient(server.url)
        with pytest.raises(PolicyServerError, match=r"closed the link: .*message too big"):
            client.infer({"prompt": "x"}, timeout_s=5.0)
        client.close()
        deadline = time.monotonic() + 5.0  # the refused first link was closed by the client
        while links[0].state.name != "CLOSED" and time.monotonic() < deadline:
            time.sleep(0.02)
        assert links[0].state.name == "CLOSED"
