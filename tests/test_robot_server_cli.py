"""`parts robot ...` and `parts base serve` through the CLI."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import socket
from pathlib import Path

from typer.testing import CliRunner

from parts_cli.backends.sim import SimBackend
from parts_cli.cli.app import app
from parts_cli.serve.robot_server import host_robot

runner = CliRunner()


def test_serve_refuses_without_a_token_or_with_a_remote_backend(monkeypatch) -> None:
    monkeypatch.delenv("PARTS_ROBOT_TOKEN", raising=False)
    result = runner.invoke(app, ["robot", "serve"])
    assert result.exit_code == 2 and "needs a token" in result.output
    result = runner.invoke(
        app, ["robot", "serve", "--token", "t", "--backend", "remote://127.0.0.1:1"]
    )
    assert result.exit_code == 2 and "not remote://" in result.output
    result = runner.invoke(
        app, ["robot", "serve", "--token", "t", "--backend", "nosuchmodule:Robot"]
    )
    assert result.exit_code == 2 and "cannot import module 'nosuchmodule'" in result.output
    monkeypatch.delenv("PARTS_POLICY_TOKEN", raising=False)
    result = runner.invoke(app, ["base", "serve"])
    assert result.exit_code == 2 and "the policy server needs a token" in result.output


def test_catalogue_of_a_running_server_and_of_a_dead_one() -> None:
    server, service = host_robot(lambda: SimBackend("lego_sort"), "tok")
    with server:
        result = runner.invoke(
            app,
            ["robot", "catalogue", f"remote://127.0.0.1:{server.port}", "--token", "tok", "--json"],
        )
        assert result.exit_code == 0, result.output
        spec = json.loads(result.output)
        assert spec["name"] == "lego_sort" and spec["actions"][4]["name"] == "right.gripper"
        result = runner.invoke(
            app, ["robot", "catalogue", f"remote://127.0.0.1:{server.port}", "--token", "bad"]
        )
        assert result.exit_code == 2 and "refused the token" in result.output
    service.close()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    result = runner.invoke(
        app, ["robot", "catalogue", f"remote://127.0.0.1:{port}", "--token", "tok"]
    )
    assert result.exit_code == 1 and "connection refused" in result.output
    result = runner.invoke(app, ["robot", "catalogue", "remote://nowhere", "--token", "tok"])
    assert result.exit_code == 2 and "expected HOST:PORT" in result.output


def test_bench_reports_every_row() -> None:
    result = runner.invoke(app, ["robot", "bench", "--steps", "20", "--queries", "25", "--json"])
    assert result.exit_code == 0, result.output
    rows = {row["name"]: row for row in json.loads(result.output)}
    assert rows["robot step: 14-D action, no images"]["goal_p99_ms"] == 2.0
    assert rows["robot step: 14-D action, 3 x 224x224 RGB"]["samples"] == 20
    assert any(name.startswith("openpi query: client overhead") for name in rows)


def test_a_contract_checked_against_a_robot_servers_catalogue(tmp_path) -> None:
    root = Path(__file__).resolve().parent.parent
    server, service = host_robot(lambda: SimBackend("lego_sort"), "tok")
    with server:
        url = f"remote://127.0.0.1:{server.port}"
        result = runner.invoke(app, ["robot", "catalogue", url, "--token", "tok", "--json"])
    service.close()
    catalogue = tmp_path / "robot.json"
    catalogue.write_text(result.output)
    contract = str(root / "contracts" / "lego_grasp.yaml")
    result = runner.invoke(app, ["contract", "validate", contract, "--catalogue", str(catalogue)])
    assert result.exit_code == 0, result.output
    assert "1 contract(s) valid" in result.output
