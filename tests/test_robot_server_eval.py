"""`parts eval` of several policies against one served robot (`remote://`): the robot server
lets one client control its robot, so the base and every run trained on that robot share one
link (a second would be refused as busy). Over loopback, the real MuJoCo sim behind it."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

from collections.abc import Iterator
from pathlib import Path

import pytest
from test_robot_config_in_process import CONTRACT, needs_checkpoint

from parts_cli.backends.sim import SimBackend
from parts_cli.evaluation.evaluate import evaluate_targets
from parts_cli.evaluation.plan import plan_evaluation
from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import start_run
from parts_cli.rollout.session import served_address
from parts_cli.serve.robot_server import RobotService, host_robot

TOKEN = "eval-token"
pytestmark = needs_checkpoint


@pytest.fixture
def served(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[str, RobotService]]:
    monkeypatch.setenv("PARTS_ROBOT_TOKEN", TOKEN)  # open_session links up with it
    server, service = host_robot(lambda: SimBackend("lego_sort"), TOKEN)
    with server:
        yield f"remote://127.0.0.1:{server.port}", service
    service.close()


def trained_on(url: str, root: Path, name: str) -> Path:
    """A short run trained on the served robot; its link closed after, as a process's is."""
    config = TrainConfig(contracts=[str(CONTRACT)], backend=url, budget_s=2.0)
    trainer = start_run(config, root, name)
    trainer.run()
    trainer.session.backend.close()
    return root / name


def test_the_base_and_two_runs_are_evaluated_against_one_served_robot(
    served, tmp_path: Path
) -> None:
    url, service = served
    runs = [trained_on(url, tmp_path, name) for name in ("a", "b")]
    plan = plan_evaluation(
        tmp_path, [str(run) for run in runs], 1, None, False, None, [], "sim", None,
        tmp_path / "eval",
    )  # fmt: skip
    assert [target.name for target in plan.targets] == [
        "base", "parts_no_retrain_a", "parts_no_retrain_b",
    ]  # fmt: skip
    assert len({id(target.session.backend) for target in plan.targets}) == 1  # one link
    evaluation, _ = evaluate_targets(plan.targets, plan.seeds, plan.folder, max_episode_s=2.0)
    for summary in evaluation.policies.values():
        assert [episode.seed for episode in summary.episodes] == plan.seeds
    assert service.controlled


def test_runs_naming_one_served_robot_by_two_host_spellings_share_one_link(
    served, tmp_path: Path
) -> None:
    """`remote://localhost:PORT` and `remote://127.0.0.1:PORT` are one robot server: the runs
    trained through each share one link (a second would be refused as busy)."""
    url, service = served
    port = url.rsplit(":", 1)[1]
    spellings = [f"remote://127.0.0.1:{port}", f"remote://localhost:{port}"]
    runs = [
        trained_on(spelling, tmp_path, name) for spelling, name in zip(spellings, "ab", strict=True)
    ]
    plan = plan_evaluation(
        tmp_path, [str(run) for run in runs], 1, None, False, None, [], "sim", None,
        tmp_path / "eval",
    )  # fmt: skip
    assert len({id(target.session.backend) for target in plan.targets}) == 1  # one link
    evaluation, _ = evaluate_targets(plan.targets, plan.seeds, plan.folder, max_episode_s=2.0)
    assert sorted(evaluation.policies) == ["base", "parts_no_retrain_a", "parts_no_retrain_b"]
    assert service.controlled
    other_port = f"remote://localhost:{int(port) % 65535 + 1}"
    assert (
        served_address(spellings[0]) == served_address(spellings[1]) != served_address(other_port)
    )
