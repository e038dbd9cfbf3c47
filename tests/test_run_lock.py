"""One process at a time in a run folder, and a retraining's choice as one decision.

`parts train` (new or resumed) and `parts retrain` hold the run's lock from before they read
or clean anything to their end: a second process is refused (exit 2) having touched nothing,
and the live one goes on. A retraining's choice is recorded first and applied after; a kill -9
at any moment between leaves the run as it was or a choice the next resume completes.
Real processes, slowed inside their writes by PARTS_FAULT_PAUSE, killed at chosen moments.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from eval_fakes import progress_session
from typer.testing import CliRunner

from parts_cli.checkpoints import current_checkpoint, load_actor
from parts_cli.cli.app import app
from parts_cli.errors import PartsRuntimeError
from parts_cli.learner.curation import read_online_replay
from parts_cli.learner.retrain import RetrainConfig, retrain
from parts_cli.learner.train import resume_run
from parts_cli.runs import read_history

TESTS = Path(__file__).resolve().parent
runner = CliRunner()

TRAIN_CHILD = """
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from eval_fakes import progress_session
from parts_cli.learner.train import resume_run

trainer = resume_run(Path({root!r}), "run1", {budget}, progress_session)
trainer.on_progress = lambda status: print("recorded", status.attempts, flush=True)
trainer.run()
print("finished", flush=True)
"""


@pytest.fixture
def run(trained: Path, tmp_path: Path) -> Path:
    """A fresh copy of the trained run, as tmp_path/runs/run1."""
    copy = tmp_path / "runs" / trained.name
    shutil.copytree(trained, copy, symlinks=True)
    return copy


def _spawn(args: list[str], cwd: Path, pause: float) -> subprocess.Popen[str]:
    env = {**os.environ, "PARTS_FAULT_PAUSE": str(pause)}
    return subprocess.Popen(
        args, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _wait_for(condition: Callable[[], bool], child: subprocess.Popen[str], what: str) -> None:
    deadline = time.monotonic() + 120
    while not condition():
        if child.poll() is not None:
            out, err = child.communicate()
            raise AssertionError(f"the child ended before {what}: {out}\n{err}")
        assert time.monotonic() < deadline, f"no {what} within 120 s"
        time.sleep(0.005)


def _retrain_child(run: Path, pause: float, updates: int = 20) -> subprocess.Popen[str]:
    args = ["--rho", "0.2", "--run", str(run), "--select", "best", "--candidates", "2"]
    command = [sys.executable, "-m", "parts_cli", "retrain", *args, "--updates", str(updates)]
    return _spawn(command, run.parent.parent, pause)


@pytest.mark.slow
def test_a_refused_resume_or_retrain_leaves_the_live_run_untouched(run: Path) -> None:
    script = run.parent.parent / "child.py"
    script.write_text(TRAIN_CHILD.format(tests=str(TESTS), root=str(run.parent), budget=60.0))
    child = _spawn([sys.executable, str(script)], run.parent.parent, 0.5)
    replay = run / "replay" / "toy_grasp"
    seen: list[Path] = []  # kept from the look that found it: by a second one it may have landed

    def attempt_being_written() -> bool:
        seen.extend(replay.glob(".tmp-*"))
        return bool(seen)

    _wait_for(attempt_being_written, child, "an attempt being written")
    in_flight = seen[0].name  # .tmp-<id>-<pid>.npz, the child's next attempt
    config = (run / "config.json").read_bytes()
    try:
        train = ["train", "--resume", "run1", "--runs-dir", str(run.parent), "--budget", "40m"]
        refused = runner.invoke(app, [*train, "--quiet"])
        assert refused.exit_code == 2, refused.output
        assert "another parts process" in refused.output and "is training" in refused.output
        other = runner.invoke(
            app, ["retrain", "--rho", "0.2", "--run", str(run), "--select", "best"]
        )
        assert other.exit_code == 2 and "is training" in other.output, other.output
        assert (run / "config.json").read_bytes() == config  # not set to 40 min
        assert json.loads((run / "state.json").read_text())["total_s"] == 60.0
        assert not (run / "retrain").exists()
        # The live process goes on: the attempt it was writing lands, and more after it.
        landed = replay / f"attempt_{in_flight.split('-')[1]}.npz"
        _wait_for(landed.exists, child, f"{landed.name}")
        assert child.poll() is None
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.communicate()
    # Killed with -9, its lock went with it: the run resumes, every attempt there and readable.
    resume_run(run.parent, "run1", None, session_factory=progress_session)
    assert read_online_replay(replay)[-1].attempt_id >= int(in_flight.split("-")[1])


@pytest.mark.slow
def test_a_resume_beside_a_retraining_is_refused_and_the_retraining_completes(
    run: Path,
) -> None:
    child = _retrain_child(run, pause=0.15, updates=40)
    staged = run / "retrain"
    _wait_for(
        lambda: any(staged.glob(".tmp-r1-*/curated/toy_grasp/attempt_*.npz")),
        child,
        "the curated replay being written",
    )
    refused = runner.invoke(app, ["train", "--resume", str(run), "--runs-dir", str(run.parent)])
    assert refused.exit_code == 2 and "is retraining" in refused.output, refused.output
    out, err = child.communicate(timeout=300)
    assert child.returncode == 0, out + err
    record = json.loads((staged / "r1" / "retrain.json").read_text())
    curated = list((staged / "r1" / "curated" / "toy_grasp").glob("attempt_*.npz"))
    assert len(curated) == record["composition"]["toy_grasp"]["attempts"] > 0
    assert all((staged / "r1" / "checkpoints" / f"c{j}" / "toy_grasp").is_dir() for j in (1, 2))
    assert read_history(run)[-1]["kind"] == "retrain"


def test_a_retraining_emptied_under_it_commits_nothing(run: Path) -> None:
    def empty_staging(text: str) -> None:  # what the refused resume used to do to it
        for folder in (run / "retrain").glob(".tmp-r1-*/curated"):
            shutil.rmtree(folder)

    with pytest.raises(PartsRuntimeError, match="went missing"):
        retrain(run, RetrainConfig(rho=0.2, updates=4, candidates=2), on_stage=empty_staging)
    assert not any((run / "retrain").iterdir())  # no retrain/r1 that looks complete
    assert [phase["kind"] for phase in read_history(run)] == ["online"]


def _selection(run: Path) -> int | None:
    path = run / "retrain" / "r1" / "retrain.json"
    try:
        return json.loads(path.read_text())["selected"] if path.exists() else None
    except ValueError:  # read as it is replaced: taken again on the next poll
        return None


def _current_name(run: Path) -> str:
    return (run / "checkpoints" / "current").read_text().strip()


MOMENTS: dict[str, Callable[[Path], bool]] = {
    # the choice being written (r1 committed, its retrain.json being replaced)
    "before-the-choice": lambda run: any((run / "retrain" / "r1").glob(".tmp-retrain.json-*")),
    "choice-recorded": lambda run: _selection(run) is not None,
    "checkpoint-saved": lambda run: any((run / "checkpoints").glob("retrain1_c*")),
    "current-switched": lambda run: _current_name(run).startswith("retrain1_"),
}


@pytest.mark.slow
@pytest.mark.parametrize("moment", list(MOMENTS))
def test_a_kill_during_the_choice_leaves_the_old_run_or_a_choice_resume_completes(
    run: Path, moment: str
) -> None:
    online = read_online_replay(run / "replay" / "toy_grasp")
    before = _current_name(run)
    child = _retrain_child(run, pause=0.3)
    _wait_for(lambda: MOMENTS[moment](run), child, moment)
    os.kill(child.pid, signal.SIGKILL)
    child.communicate()
    record = json.loads((run / "retrain" / "r1" / "retrain.json").read_text())
    trainer = resume_run(run.parent, run.name, None, session_factory=progress_session)
    history = read_history(run)
    buffer = trainer.buffers["toy_grasp"].attempts
    if moment == "before-the-choice":  # not chosen: the run as it was, the online replay
        assert record["selected"] is None and "selection" not in record
        assert [phase["kind"] for phase in history] == ["online"]
        assert _current_name(run) == before and len(buffer) == len(online)
        return
    # Chosen: the resume applied all of it first, and learns from the curated replay D~.
    chosen = record["selected"]
    assert [phase["kind"] for phase in history] == ["online", "retrain"]
    assert history[-1]["selected"] == chosen
    assert _current_name(run) == history[-1]["checkpoint"] == f"retrain1_c{chosen}"
    assert len(buffer) == record["composition"]["toy_grasp"]["attempts"] < len(online)
    candidate = run / "retrain" / "r1" / "checkpoints" / f"c{chosen}"
    deployed, offline = load_actor(run, "toy_grasp"), load_actor(run, "toy_grasp", candidate)
    assert all(
        torch.equal(a, b)
        for a, b in zip(deployed.state_dict().values(), offline.state_dict().values(), strict=True)
    )
    assert current_checkpoint(run) == run / "checkpoints" / f"retrain1_c{chosen}"
    resume_run(run.parent, run.name, None, session_factory=progress_session)
    assert len(read_history(run)) == 2  # applied once


HOLD_CHILD = """
import sys, time
from pathlib import Path
from parts_cli.runs import RunLock

lock = RunLock(Path({run!r}), "retraining")
print("held", flush=True)
time.sleep(120)
"""


@pytest.mark.slow
def test_eval_deploys_a_choice_a_killed_retraining_recorded_once_the_run_is_free(
    run: Path,
) -> None:
    from parts_cli.evaluation.targets import run_target

    before = _current_name(run)
    child = _retrain_child(run, pause=0.3)
    _wait_for(lambda: _selection(run) is not None, child, "the choice recorded")
    os.kill(child.pid, signal.SIGKILL)
    child.communicate()
    chosen = json.loads((run / "retrain" / "r1" / "retrain.json").read_text())["selected"]
    # Another process holds the run: eval reads what is deployed and touches nothing.
    holder = _spawn([sys.executable, "-c", HOLD_CHILD.format(run=str(run))], run.parent, 0)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        history = read_history(run)
        busy = run_target(run, progress_session)
        assert busy.checkpoint == _current_name(run) and read_history(run) == history
    finally:
        holder.kill()
        holder.communicate()
    # Free: eval first applies the recorded choice, once, and evaluates it.
    target = run_target(run, progress_session)
    assert _current_name(run) == target.checkpoint == f"retrain1_c{chosen}" != before
    assert [phase["kind"] for phase in read_history(run)] == ["online", "retrain"]
    run_target(run, progress_session)
    assert len(read_history(run)) == 2
