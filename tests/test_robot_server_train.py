"""The training loop over the network: the sim behind `parts robot serve`, the base policy
behind an openpi-compatible server, both on loopback; a client killed mid-run resumes.

Needs a base-policy checkpoint: the shipped one, or $PARTS_BASE_CHECKPOINT.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from parts_cli.backends.sim import SimBackend
from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import resume_run, start_run
from parts_cli.policy.base import SHIPPED_CHECKPOINT, load_base_policy
from parts_cli.serve.hosting import HostedServer
from parts_cli.serve.policy_server import PolicyService
from parts_cli.serve.robot_server import RobotService, host_robot
from parts_cli.tasks import get_task_spec

ROOT = Path(__file__).resolve().parent.parent
CONTRACT = ROOT / "contracts" / "lego_grasp.yaml"
CHECKPOINT = Path(os.environ.get("PARTS_BASE_CHECKPOINT", SHIPPED_CHECKPOINT))
TOKEN = "train-token"
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not (CHECKPOINT / "config.json").is_file(), reason="no base-policy checkpoint yet"
    ),
]


@pytest.fixture
def servers(
    monkeypatch: pytest.MonkeyPatch,
) -> Iterator[tuple[str, str, RobotService, PolicyService]]:
    # open_session resolves remote:// with this token (child processes inherit it too)
    monkeypatch.setenv("PARTS_ROBOT_TOKEN", TOKEN)
    robot_server, robot = host_robot(lambda: SimBackend("lego_sort"), TOKEN)
    policy = PolicyService(
        load_base_policy(CHECKPOINT, spec=get_task_spec("lego_sort")), "lego_sort"
    )
    policy_server = HostedServer(policy.handle, "127.0.0.1", 0, max_frame_bytes=None)
    with robot_server, policy_server:
        yield f"remote://127.0.0.1:{robot_server.port}", policy_server.url, robot, policy
    robot.close()


def attempts_on_disk(run: Path) -> list[str]:
    return sorted(path.name for path in (run / "replay").rglob("attempt_*.npz"))


def test_train_over_robot_server_and_openpi_policy(servers, tmp_path: Path) -> None:
    robot_url, policy_url, robot, policy = servers
    config = TrainConfig(
        contracts=[str(CONTRACT)], backend=robot_url, base_policy=policy_url, budget_s=40.0
    )
    trainer = start_run(config, tmp_path, "remote")
    deadline = time.monotonic() + 240.0
    trainer.stop_requested = lambda: time.monotonic() > deadline
    status = trainer.run()
    assert policy.queries > 0 and robot.backend.robot_time() > 0.0
    assert status.end_reason == "budget", status
    assert status.attempts > 0 and len(attempts_on_disk(tmp_path / "remote")) == status.attempts


CHILD = textwrap.dedent(
    """
    from pathlib import Path
    from parts_cli.learner.online import TrainConfig
    from parts_cli.learner.train import start_run
    config = TrainConfig(contracts=[{contract!r}], backend={robot!r}, base_policy={policy!r}, budget_s=600.0)
    start_run(config, Path({root!r}), "killed").run()
    """
)


def wait_for(condition, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_client_killed_mid_run_resumes_with_nothing_lost(servers, tmp_path: Path) -> None:
    robot_url, policy_url, robot, policy = servers
    script = CHILD.format(
        contract=str(CONTRACT),
        robot=robot_url,
        policy=policy_url,
        root=str(tmp_path),
    )
    child = subprocess.Popen([sys.executable, "-c", script])
    try:
        wait_for(lambda: robot.backend.robot_time() > 12.0, 120.0)  # deep inside the first episode
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    run = tmp_path / "killed"
    before = attempts_on_disk(run)
    wait_for(lambda: not robot.controlled, 2.0)  # the server lets go at once; the robot holds
    held_at, queries = robot.backend.robot_time(), policy.queries
    time.sleep(0.2)
    assert robot.backend.robot_time() == held_at
    trainer = resume_run(tmp_path, "killed", None)
    stop_at = time.monotonic() + 240.0
    trainer.stop_requested = lambda: (
        len(attempts_on_disk(run)) > len(before) or time.monotonic() > stop_at
    )
    trainer.run()
    after = attempts_on_disk(run)
    assert set(before) <= set(after) and policy.queries > queries  # nothing lost, and it went on
    assert not list(run.rglob(".tmp-*"))
    assert len(after) > len(before)


def test_parts_train_cli_over_the_network(
    servers, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    robot_url, policy_url, robot, policy = servers
    monkeypatch.setenv("PARTS_ROBOT_TOKEN", TOKEN)
    args = [
        "train",
        "--contract",
        str(CONTRACT),
        "--backend",
        robot_url,
        "--base-policy",
        policy_url,
    ]
    args += ["--budget", "40s", "--runs-dir", str(tmp_path), "--run", "cli", "--quiet"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert policy.queries > 0 and robot.backend.robot_time() > 0.0
    assert (tmp_path / "cli" / "config.json").is_file()
    from parts_cli.runs import read_history

    last = read_history(tmp_path / "cli")[-1]
    assert last["end_reason"] == "budget", last  # ran to its budget, not cut short by the link
    assert last["budget_end_s"] - last["budget_start_s"] == pytest.approx(40.0, abs=0.1)
    attempts = sorted((tmp_path / "cli" / "replay" / "lego_grasp").glob("attempt_*.npz"))
    assert attempts and len(attempts) == last["attempts"]


def test_the_operators_stop_ends_the_run_cleanly_with_everything_saved(
    servers, tmp_path: Path
) -> None:
    """`s` at the robot server (its `request_stop`) ends the client's run as a first Ctrl-C
    does: the attempt in progress runs to its verdict and is recorded, then the run stops
    (`stopped`), the budget left unspent, the checkpoint and history written."""
    from parts_cli.checkpoints import current_checkpoint
    from parts_cli.runs import read_history

    robot_url, policy_url, robot, _ = servers
    config = TrainConfig(
        contracts=[str(CONTRACT)], backend=robot_url, base_policy=policy_url, budget_s=600.0
    )
    trainer = start_run(config, tmp_path, "stopped")
    deadline = time.monotonic() + 240.0
    trainer.stop_requested = lambda: time.monotonic() > deadline  # a guard against a hang only
    trainer.on_progress = lambda status: robot.request_stop() if status.attempts == 1 else None
    status = trainer.run()
    run = tmp_path / "stopped"
    assert status.end_reason == "stopped" and time.monotonic() < deadline
    assert status.attempts == 1 == len(attempts_on_disk(run))
    assert status.budget_spent_s < 600.0
    checkpoint = current_checkpoint(run)
    assert checkpoint is not None and checkpoint.name == "ckpt_000001"
    assert read_history(run)[-1]["end_reason"] == "stopped"
