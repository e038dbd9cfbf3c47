"""The robot's operator's stop (`s` + Enter) ends `parts dry-run` and `parts eval --local` at
the next safe point, as it ends `parts train` and `parts eval`: the attempt in progress runs
to its verdict and is counted, what finished is kept, and the command exits 130 (as after
Ctrl-C). On fakes, through a robot driven in-process (keys on standard input), and through
a robot server over the real MuJoCo sim."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from eval_fakes import progress_session, trained_run
from rollout_fakes import fake_session
from test_robot_config_in_process import CONTRACT, driver, needs_checkpoint
from typer.testing import CliRunner

from parts_cli.backends.sim import SimBackend
from parts_cli.cli.app import app
from parts_cli.evaluation.episodes import EvalTarget
from parts_cli.evaluation.local_curve import local_curve, run_checkpoints
from parts_cli.human import OperatorStop
from parts_cli.rollout.dry_run import dry_run
from parts_cli.rollout.local_eval import evaluate_local
from parts_cli.rollout.session import Session
from parts_cli.serve.robot_server import RobotService, host_robot

runner = CliRunner()
TOKEN = "stop-token"
__all__ = ["driver"]  # the fixture, used by name


def stop_at_first_verdict(session: Session) -> list[int]:
    """The operator types `s` during the first attempt (its verdict reads the ground truth)."""
    backend = session.backend
    truth = backend.ground_truth
    verdicts: list[int] = []

    def ground_truth(subtask: str, arm: str) -> bool | None:
        verdicts.append(1)
        backend.stop_requested = True  # type: ignore[attr-defined]
        return truth(subtask, arm)

    backend.ground_truth = ground_truth  # type: ignore[method-assign]
    return verdicts


def test_a_dry_run_stops_after_the_attempt_in_progress_with_the_report_of_what_ran() -> None:
    session = fake_session()
    verdicts = stop_at_first_verdict(session)
    report = dry_run(session, episodes=3, max_episode_s=6.0, exploration=True)
    assert len(report.episodes) == 1 and report.episodes[0].end_reason == "stopped"
    assert len(verdicts) == 1 and report.clean["toy_grasp"].attempts == 1  # counted, then out
    assert report.explored is None  # no further pass
    assert report.stopped is not None and "episode 1 of 3" in report.stopped
    assert report.to_json()["stopped"] == report.stopped
    assert dry_run(fake_session(), episodes=1, max_episode_s=6.0).stopped is None


@needs_checkpoint
@pytest.mark.parametrize("when", ["before the first episode", "at t=0 of the first episode"])
def test_a_dry_run_stopped_before_anything_ran_flags_nothing(when: str) -> None:
    """On the real sim: a stop before any episode, or at the reset of the first (no step run),
    is no evidence that the entry never fires: no flag, and the report says it stopped."""
    from parts_cli.rollout.session import open_session

    session = open_session([CONTRACT], "sim")
    backend = session.backend
    if when == "before the first episode":
        backend.stop_requested = True  # type: ignore[attr-defined]
    else:
        reset = backend.reset

        def stop_at_reset(seed: int):  # type: ignore[no-untyped-def]
            backend.stop_requested = True  # type: ignore[attr-defined]
            return reset(seed)

        backend.reset = stop_at_reset  # type: ignore[method-assign]
    try:
        report = dry_run(session, episodes=3, exploration=True)
    finally:
        backend.close()
    assert report.stopped is not None and "stopped by the robot's operator" in report.stopped
    assert len(report.episodes) == (0 if when.startswith("before") else 1)
    assert all(not episode.attempts for episode in report.episodes)
    assert report.flags == []
    assert report.explored is None  # no further pass either


def test_a_local_evaluation_stops_after_the_attempt_in_progress() -> None:
    session = fake_session()
    verdicts = stop_at_first_verdict(session)
    with pytest.raises(OperatorStop, match="after 1 held-out attempts"):
        evaluate_local(session, None, attempts=20)
    assert len(verdicts) == 1


def test_a_stopped_local_curve_keeps_the_points_finished(tmp_path: Path) -> None:
    run = trained_run(tmp_path, budget_s=10.0)
    points = run_checkpoints(run)[:2]  # the base, then the first checkpoint
    session = progress_session()

    def stop(point: object) -> None:  # `s` as the first point finishes
        session.backend.stop_requested = True  # type: ignore[attr-defined]

    target = EvalTarget("parts", session, None, run)
    with pytest.raises(OperatorStop, match="1 of 2 points finished, written to"):
        local_curve(run, points, 4, session_factory=progress_session, on_point=stop, target=target)
    saved = json.loads((run / "local_curve.json").read_text())
    assert [point["checkpoint"] for point in saved["points"]] == ["base"]


@needs_checkpoint
def test_dry_run_and_eval_local_stop_on_the_keys_of_an_in_process_robot(
    driver, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`s` + Enter on standard input: exit 130, the report of what ran printed and written."""
    args = ["dry-run", "--contract", str(CONTRACT), "--backend", "lab_driver:Robot"]
    report = tmp_path / "dry.json"
    result = runner.invoke(app, [*args, "--episodes", "3", "--json", str(report)], input="s\n")
    assert result.exit_code == 130, result.output
    assert "stopped by the robot's operator" in result.output and "Traceback" not in result.output
    assert "stopped by the robot's operator" in json.loads(report.read_text())["stopped"]
    assert "never fired" not in result.output and "every entry fired" not in result.output

    runs = tmp_path / "runs"
    train = ["train", "--contract", str(CONTRACT), "--backend", "lab_driver:Robot"]
    train += ["--budget", "2s", "--runs-dir", str(runs), "--run", "r", "--quiet"]
    assert runner.invoke(app, train).exit_code == 0
    monkeypatch.chdir(tmp_path)  # `parts eval` finds runs/ here
    local = ["eval", "--local", "--run", "r", "--attempts", "3", "--checkpoints", "current"]
    result = runner.invoke(app, local, input="s\n")
    assert result.exit_code == 130, result.output
    assert "stopped by the robot's operator" in result.output and "Traceback" not in result.output
    assert "0 of 2 points finished" in result.output
    assert not (runs / "r" / "local_curve.json").exists()


@pytest.fixture
def served(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[str, RobotService]]:
    monkeypatch.setenv("PARTS_ROBOT_TOKEN", TOKEN)
    server, service = host_robot(lambda: SimBackend("lego_sort"), TOKEN)
    with server:
        yield f"remote://127.0.0.1:{server.port}", service
    service.close()


def stop_once_controlled(service: RobotService) -> threading.Thread:
    """The operator at the server types `s` as soon as a client controls the robot."""

    def stop() -> None:
        deadline = time.monotonic() + 60.0
        while not service.request_stop():
            assert time.monotonic() < deadline
            time.sleep(0.01)

    thread = threading.Thread(target=stop, daemon=True)
    thread.start()
    return thread


@needs_checkpoint
def test_dry_run_stops_on_the_robot_servers_stop(served) -> None:
    url, service = served
    stopping = stop_once_controlled(service)
    args = ["dry-run", "--contract", str(CONTRACT), "--backend", url, "--episodes", "3"]
    result = runner.invoke(app, args)
    stopping.join(5.0)
    assert result.exit_code == 130, result.output
    assert "stopped by the robot's operator in episode 1 of 3" in " ".join(result.output.split())
    assert "Traceback" not in result.output


@needs_checkpoint
def test_a_stop_during_trains_held_out_attempts_ends_it_as_a_stopped_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`parts train --eval-attempts`: a stop during the held-out attempts (which now honour
    it) ends the command as a stopped run ends, exit 0, the run saved, no local_eval.json."""
    from parts_cli.cli import train as train_cli

    def stopped(trainer: object, attempts: int) -> None:
        raise OperatorStop("stopped by the robot's operator after 1 held-out attempts")

    monkeypatch.setattr(train_cli, "held_out_report", stopped)
    args = ["train", "--contract", str(CONTRACT), "--budget", "2s", "--eval-attempts", "2"]
    result = runner.invoke(app, [*args, "--runs-dir", str(tmp_path), "--run", "r", "--quiet"])
    assert result.exit_code == 0, result.output
    assert "held-out attempts: stopped by the robot's operator" in result.output
    assert (tmp_path / "r" / "history.json").is_file()
    assert not (tmp_path / "r" / "local_eval.json").exists()


def trained_on_the_driver(root: Path) -> Path:
    """A run of the in-process driver with a success and budget left (retrain needs both)."""
    from parts_cli.learner.online import TrainConfig
    from parts_cli.learner.train import start_run

    config = TrainConfig(contracts=[str(CONTRACT)], backend="lab_driver:Robot", budget_s=600.0)
    trainer = start_run(config, root, "r")
    trainer.stop_requested = lambda: trainer.status.successes > 0 or trainer.status.attempts >= 40
    status = trainer.run()
    trainer.session.backend.close()  # as the end of its process would
    assert status.successes > 0 and status.end_reason == "stopped", status
    return root / "r"


@needs_checkpoint
def test_retrains_local_evaluation_stops_on_the_keys_of_an_in_process_robot(
    driver, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`parts retrain --local-eval` with `s` + Enter on standard input: exit 130 as after
    Ctrl-C, the retraining kept without local scores, nothing selected, the run unchanged;
    `--from r1` then selects a candidate by number (`best` over no local score refused)."""
    from parts_cli.checkpoints import current_checkpoint
    from parts_cli.runs import read_history

    run = trained_on_the_driver(tmp_path / "runs")
    history, current = read_history(run), current_checkpoint(run)
    monkeypatch.chdir(tmp_path)  # `parts retrain` finds runs/ here
    args = ["retrain", "--rho", "0.5", "--run", "r", "--local-eval", "2", "--select", "best"]
    result = runner.invoke(app, [*args, "--candidates", "2", "--updates", "10"], input="s\n")
    output = " ".join(result.output.split())
    assert result.exit_code == 130, result.output
    assert "stopped by the robot's operator after 0 local attempts of candidate 1 of 2" in output
    assert "nothing selected, checkpoints/current unchanged" in output
    assert "Traceback" not in output and "selected candidate" not in output
    assert read_history(run) == history and current_checkpoint(run) == current
    record = json.loads((run / "retrain" / "r1" / "retrain.json").read_text())
    assert "candidate 1 of 2" in record["stopped"] and record["best"] is None
    assert [candidate["local"] for candidate in record["candidates"]] == [{}, {}]
    assert "`parts retrain --run r --from r1 --select N` selects candidate N later" in output
    best = runner.invoke(app, ["retrain", "--run", "r", "--from", "r1", "--select", "best"])
    assert best.exit_code == 2 and "none of its 2 candidates was scored locally" in best.output
    later = runner.invoke(app, ["retrain", "--run", "r", "--from", "r1", "--select", "1"])
    assert later.exit_code == 0, later.output  # the operator's choice, made later
    assert current_checkpoint(run) == run / "checkpoints" / "retrain1_c1"
    kinds = [phase["kind"] for phase in history]
    assert [phase["kind"] for phase in read_history(run)] == [*kinds, "retrain"]


@needs_checkpoint
def test_a_stop_during_a_candidates_local_evaluation_keeps_the_scores_finished(
    driver, tmp_path: Path
) -> None:
    """The stop comes during candidate 2's first attempt: that attempt runs to its verdict,
    candidate 1 keeps its local score, candidate 2 has none, and every robot second of both
    is charged to the run's state.json."""
    from parts_cli.evaluation.local import run_local_scorer
    from parts_cli.learner.retrain import RetrainConfig, retrain
    from parts_cli.runs import BudgetLedger

    run = trained_on_the_driver(tmp_path)
    spent = BudgetLedger.load(run / "state.json").spent_s
    scorer = run_local_scorer(run)
    verdicts: list[list[int]] = []  # candidate 2's, once its evaluation begins

    def on_stage(text: str) -> None:
        if text == "local evaluation of candidate 2":
            verdicts.append(stop_at_first_verdict(scorer.session))

    config = RetrainConfig(rho=0.5, candidates=2, updates=10, local_eval=2)
    result = retrain(run, config, scorer, on_stage=on_stage)
    scorer.session.backend.close()
    first, second = result.candidates
    assert result.stopped is not None and "after 1 local attempts of candidate 2" in result.stopped
    assert sum(attempts for _, attempts in first.local.values()) >= 2 and second.local == {}
    assert verdicts == [[1]] and result.selected is None  # one verdict, then out
    record = json.loads((result.folder / "retrain.json").read_text())
    assert record["stopped"] == result.stopped and record["candidates"][0]["local"]
    charged = BudgetLedger.load(run / "state.json").spent_s - spent
    assert result.local_charged_s > 0 and charged == pytest.approx(result.local_charged_s)


def test_a_stopped_exploration_pass_is_compared_with_the_same_seeds_of_the_clean_pass() -> None:
    """Cut short by the operator after two of four episodes, the pass with exploration noise is
    compared with the clean pass's first two episodes, not with all four: here both failed
    every attempt on those seeds, so the noise is not what cost them, and nothing is flagged."""
    from types import SimpleNamespace

    from parts_cli.rollout.dry_run import DryRunReport, LocalRate, _exploration_flag

    def episode(*outcomes: bool) -> SimpleNamespace:
        attempts = [SimpleNamespace(contract="g", success=ok) for ok in outcomes]
        return SimpleNamespace(attempts=attempts)

    clean = LocalRate(successes=4, attempts=8)
    report = DryRunReport(
        episodes=[
            episode(False, False),
            episode(False, False),
            episode(True, True),
            episode(True, True),
        ],  # type: ignore[list-item]
        clean={"g": clean},
        explored={"g": LocalRate(successes=0, attempts=4)},
        explored_episodes=2,
        noise={"g": 0.3},
    )
    assert _exploration_flag("g", report) is None
    report.explored_episodes = 4  # the whole pass: 0 of 4 against 4 of 8 is the noise's doing
    assert "cuts local success from 50%" in str(_exploration_flag("g", report))
