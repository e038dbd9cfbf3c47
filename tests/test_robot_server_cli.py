"""`parts robot ...` and `parts base serve` through the CLI."""

from __future__ import annotations

import json
import math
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
    for odd in (":Robot", ".relative:Robot"):  # no module name; a relative one
        result = runner.invoke(app, ["robot", "serve", "--token", "t", "--backend", odd])
        assert result.exit_code == 2 and "cannot import module" in result.output, result.output
    monkeypatch.delenv("PARTS_POLICY_TOKEN", raising=False)
    result = runner.invoke(app, ["base", "serve"])
    assert result.exit_code == 2 and "the policy server needs a token" in result.output
    for command in (["robot", "serve"], ["base", "serve"]):  # blank is no token either
        result = runner.invoke(app, [*command, "--token", "  "])
        assert result.exit_code == 2 and "needs a token" in result.output, result.output


def test_catalogue_of_a_running_server_and_of_a_dead_one() -> None:
    server, service = host_robot(lambda: SimBackend("lego_sort"), "tok")
    with server:
        result = runner.invoke(
            app,
            ["robot", "catalogue", f"remote://127.0.0.1:{server.port}", "--token", "tok", "--json"],
        )
        assert result.exit_code == 0, result.output
        spec = json.loads(result.stdout)  # the JSON alone on stdout; the token warning on stderr
        assert spec["name"] == "lego_sort" and spec["actions"][4]["name"] == "right.gripper"
        assert "--token is visible to other users" in result.stderr
        result = runner.invoke(
            app,
            ["robot", "catalogue", f"remote://127.0.0.1:{server.port}", "--json"],
            env={"PARTS_ROBOT_TOKEN": "tok"},
        )
        assert result.exit_code == 0 and "warning" not in result.stderr, result.output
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
    for name, row in rows.items():
        assert math.isfinite(row["p99_ms"]) and row["p99_ms"] > 0, (name, row)
        assert 0 < row["p50_ms"] <= row["p99_ms"], (name, row)
        goal = row["goal_p99_ms"]
        assert row["met"] == (None if goal is None else row["p99_ms"] <= goal), (name, row)
    assert sum(row["goal_p99_ms"] is not None for row in rows.values()) >= 2


def test_a_contract_checked_against_a_robot_servers_catalogue(tmp_path) -> None:
    root = Path(__file__).resolve().parent.parent
    server, service = host_robot(lambda: SimBackend("lego_sort"), "tok")
    with server:
        url = f"remote://127.0.0.1:{server.port}"
        result = runner.invoke(app, ["robot", "catalogue", url, "--token", "tok", "--json"])
    service.close()
    catalogue = tmp_path / "robot.json"
    catalogue.write_text(result.stdout)
    contract = str(root / "contracts" / "lego_grasp.yaml")
    result = runner.invoke(app, ["contract", "validate", contract, "--catalogue", str(catalogue)])
    assert result.exit_code == 0, result.output
    assert "1 contract(s) valid" in result.output


def test_a_contract_checked_against_a_running_robot_server() -> None:
    """`--backend remote://...` reads the catalogue from the server itself: the LEGO contract
    fits the LEGO robot, the cable one does not, and a wrong token is refused (exit 2)."""
    root = Path(__file__).resolve().parent.parent
    lego, cable = (str(root / "contracts" / f"{n}.yaml") for n in ("lego_grasp", "cable_insert"))
    server, service = host_robot(lambda: SimBackend("lego_sort"), "tok")
    with server:
        url = f"remote://127.0.0.1:{server.port}"
        check = ["contract", "validate", "--backend", url, "--token"]
        result = runner.invoke(app, [*check, "tok", lego])
        assert result.exit_code == 0 and "1 contract(s) valid" in result.output, result.output
        result = runner.invoke(app, [*check, "tok", cable])
        assert result.exit_code == 2 and "lego_sort" in result.output, result.output
        result = runner.invoke(app, [*check, "bad", lego])
        assert result.exit_code == 2 and "refused the token" in result.output
    service.close()
    result = runner.invoke(app, ["contract", "validate", "--backend", "sim", lego])
    assert result.exit_code == 2 and "remote://HOST:PORT" in result.output


DRIVER = '''
from parts_cli.backends.sim import SimBackend

CLOSED = []


class NarrowGripper(SimBackend):
    """A robot whose gripper opens half as far as the sim's, and that has a wrist roll."""

    def __init__(self, task):
        super().__init__(task)
        actions = [
            a.model_copy(update={"high": 0.5}) if a.name == "right.gripper" else a
            for a in self.spec.actions
        ]
        roll = actions[0].model_copy(update={"name": "right.wrist_roll", "unit": "rad"})
        self.spec = self.spec.model_copy(update={"actions": [*actions, roll]})

    def close(self):
        CLOSED.append(True)
        super().close()
'''


def test_robot_config_is_checked_against_the_served_drivers_catalogue(tmp_path, monkeypatch):
    """`--robot-config` names the coordinates of the robot served, not of the sim's task: a
    box outside the driver's own range is exit 2 naming the file, with the driver released;
    a limit on a coordinate only the driver has is accepted."""
    (tmp_path / "narrow_driver.py").write_text(DRIVER)
    monkeypatch.syspath_prepend(str(tmp_path))
    import narrow_driver

    from parts_cli.safety import load_robot_config
    from parts_cli.serve import resolve_backend

    config = tmp_path / "robot.yaml"
    config.write_text("safety:\n  workspace: {right.gripper: [0.8, 1.0]}\n")  # fits the sim's
    result = runner.invoke(
        app,
        ["robot", "serve", "--token", "t", "--port", "0", "--backend",
         "narrow_driver:NarrowGripper", "--robot-config", str(config)],
    )  # fmt: skip
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert "outside the coordinate's range [0, 0.5]" in result.output
    assert str(config) in result.output.replace("\n", "")
    assert narrow_driver.CLOSED == [True]

    config.write_text("safety:\n  max_step_change: {right.wrist_roll: 0.05}\n")
    loaded = load_robot_config(config)  # the file alone, before any driver is built
    server, service = host_robot(
        lambda: resolve_backend("narrow_driver:NarrowGripper", "lego_sort", guarded=False),
        "tok",
        config=loaded,
    )
    assert service.guard.max_change[service.guard.names.index("right.wrist_roll")] == 0.05
    service.close()
    assert narrow_driver.CLOSED == [True, True]
