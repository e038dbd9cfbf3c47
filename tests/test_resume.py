"""Kill -9 and resume: a training run killed at random moments (many inside replay and
checkpoint writes, which PARTS_FAULT_PAUSE slows down) resumes with every completed attempt
present, no duplicate, no corrupt file, and the budget carried over."""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rollout_fakes import fake_session_factory, write_contract

from parts_cli.checkpoints import current_checkpoint, load_actor
from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import resume_run, start_run
from parts_cli.replay import ReplayStore

TESTS = Path(__file__).resolve().parent

CHILD = """
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from rollout_fakes import fake_session_factory
from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import resume_run, start_run

root = Path({root!r})
if sys.argv[1] == "start":
    config = TrainConfig(contracts=[{contract!r}], budget_s={budget}, checkpoint_every=2)
    trainer = start_run(config, root, "run", fake_session_factory)
else:
    trainer = resume_run(root, "run", None, fake_session_factory)
def announce(status):
    print("recorded", status.attempts, flush=True)
trainer.on_progress = announce
trainer.run()
print("finished", flush=True)
"""


def attempt_files(run: Path) -> dict[str, str]:
    """attempt file name -> sha256 of its content (every file must load)."""
    store = ReplayStore(run / "replay" / "toy_grasp")
    files = sorted((run / "replay" / "toy_grasp").glob("attempt_*.npz"))
    store.load()  # raises on a corrupt file
    return {path.name: hashlib.sha256(path.read_bytes()).hexdigest() for path in files}


def temporaries(run: Path) -> int:
    return sum(1 for path in run.rglob(".tmp-*"))


def spawn(script: Path, mode: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PARTS_FAULT_PAUSE": "0.03"}
    return subprocess.Popen(
        [sys.executable, str(script), mode],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def run_until_killed(script: Path, mode: str, delay: float) -> int:
    """Start a child, SIGKILL it `delay` s after its first recorded attempt; the last id it announced."""
    child = spawn(script, mode)
    announced = 0
    assert child.stdout is not None
    line = (
        child.stdout.readline()
    )  # blocks until the first attempt is recorded (or the child exits)
    if line.startswith("recorded"):
        announced = int(line.split()[1])
    time.sleep(delay)
    os.kill(child.pid, signal.SIGKILL)
    out, err = child.communicate()
    for line in out.splitlines():
        if line.startswith("recorded"):
            announced = int(line.split()[1])
    assert child.returncode in (-signal.SIGKILL, 0), err
    return announced


def in_flight(run: Path) -> bool:
    """Whether a write is under way in `run` (os.walk, unlike rglob, skips a folder that a
    live writer renames away while it is read)."""
    return any(
        name.startswith(".tmp-") for _, folders, files in os.walk(run) for name in folders + files
    )


def run_until_killed_inside_a_write(script: Path, run: Path) -> int:
    """Resume, SIGKILL the child as soon as one of its writes is seen in flight; the last id it
    announced."""
    child = spawn(script, "resume")
    deadline = time.monotonic() + 120
    while not in_flight(run) and child.poll() is None:
        assert time.monotonic() < deadline, "the resumed child wrote nothing within 120 s"
        time.sleep(0.001)
    if child.poll() is None:  # not reaped yet: its pid is still its own
        os.kill(child.pid, signal.SIGKILL)
    out, err = child.communicate()
    announced = [int(line.split()[1]) for line in out.splitlines() if line.startswith("recorded")]
    assert child.returncode in (-signal.SIGKILL, 0), err
    return max(announced, default=0)


@pytest.mark.slow
def test_sigkill_inside_writes_loses_nothing_and_resumes(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    contract = write_contract(tmp_path)
    script = tmp_path / "child.py"
    script.write_text(
        CHILD.format(tests=str(TESTS), root=str(root), contract=str(contract), budget=40.0)
    )
    run = root / "run"
    rng = random.Random(0)
    seen: dict[str, str] = {}
    spent_before = 0.0
    leftovers = 0
    for round_index in range(12):
        if round_index < 4:  # killed at random moments: inside a write or between two
            announced = run_until_killed(
                script, "start" if round_index == 0 else "resume", rng.uniform(0.2, 1.0)
            )
        elif leftovers == 0:  # none of them landed inside a write (a slow machine): aim at one
            announced = run_until_killed_inside_a_write(script, run)
        else:
            break
        leftovers += temporaries(run)
        files = attempt_files(run)
        # Every attempt announced as recorded is there; nothing seen earlier vanished or changed.
        assert len(files) >= announced
        assert all(files.get(name) == digest for name, digest in seen.items())
        assert len(set(files.values())) == len(files)  # no duplicate attempt
        assert list(files) == [f"attempt_{i:06d}.npz" for i in range(len(files))]
        seen = files
        state = json.loads((run / "state.json").read_text())
        assert state["spent_s"] >= spent_before  # the budget only ever grows
        spent_before = state["spent_s"]
        checkpoint = current_checkpoint(run)
        if checkpoint is not None:
            load_actor(run, "toy_grasp")  # the current checkpoint is always complete
    assert leftovers > 0, "no kill landed inside a write; the test did not test what it says"

    final = spawn(script, "resume")
    out, err = final.communicate(timeout=300)
    assert final.returncode == 0, err
    assert "finished" in out
    files = attempt_files(run)
    assert all(files.get(name) == digest for name, digest in seen.items())
    assert len(set(files.values())) == len(files)
    state = json.loads((run / "state.json").read_text())
    assert state["total_s"] == 40.0 and 40.0 - 1e-6 <= state["spent_s"] < 40.0 + 0.1
    history = json.loads((run / "history.json").read_text())
    assert history[-1]["end_reason"] == "budget"
    spent = [
        ReplayStore(run / "replay" / "toy_grasp").load()[i].meta["budget_spent_s"]
        for i in range(len(files))
    ]
    assert np.all(np.diff(spent) > 0)  # budget carried over across the kills: never restarted


RESUME_WITH_BUDGET = """
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from rollout_fakes import fake_session_factory
from parts_cli.learner.train import resume_run

trainer = resume_run(Path({root!r}), "run", {budget}, fake_session_factory)
trainer.run()
"""


def test_a_new_budget_killed_while_recorded_is_kept_by_the_next_resume(tmp_path: Path) -> None:
    """`--resume --budget` writes the new total into config.json and state.json; a kill -9
    between the two writes must not leave the next plain `--resume` on the old total (it would
    end at once, the extension lost) nor the two files disagreeing."""
    root = tmp_path / "runs"
    contract = write_contract(tmp_path)
    config = TrainConfig(contracts=[str(contract)], budget_s=4.0)
    start_run(config, root, "run", fake_session_factory).run()
    run = root / "run"
    script = tmp_path / "child.py"
    script.write_text(RESUME_WITH_BUDGET.format(tests=str(TESTS), root=str(root), budget=8.0))
    # every write of the child pauses 3 s before its rename: the child is killed within
    # milliseconds of the first file that shows the new budget, held in the write after it
    env = {**os.environ, "PARTS_FAULT_PAUSE": "3"}
    child = subprocess.Popen([sys.executable, str(script)], env=env, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not any(
            json.loads((run / name).read_text()).get(key) == 8.0
            for name, key in (("config.json", "budget_s"), ("state.json", "total_s"))
        ):
            assert child.poll() is None, child.communicate()[1]
            assert time.monotonic() < deadline, "the child recorded no new budget within 120 s"
            time.sleep(0.005)
    finally:
        child.kill()
        child.communicate()

    trainer = resume_run(root, "run", None, fake_session_factory)
    try:
        assert trainer.ledger.total_s == 8.0
        assert json.loads((run / "config.json").read_text())["budget_s"] == 8.0
        assert json.loads((run / "state.json").read_text())["total_s"] == 8.0
    finally:
        trainer.lock.release()


def test_a_run_killed_while_being_set_up_is_started_over_by_a_new_run_of_its_name(
    tmp_path: Path,
) -> None:
    from parts_cli.errors import InputError
    from parts_cli.runs import SETTING_UP, create_run

    contract = write_contract(tmp_path)
    root = tmp_path / "runs"
    run = create_run(root, "run")  # what a kill during the set-up leaves: the marker, ...
    (run / "contracts").mkdir()
    (run / "contracts" / "toy_grasp.yaml").write_text("partial")
    (run / ".tmp-state.json-0000").write_text("{")  # ... and a write cut short
    with pytest.raises(InputError, match="stopped while setting it up"):
        resume_run(root, "run", None, fake_session_factory)
    with pytest.raises(InputError, match="stopped while setting it up"):
        resume_run(root, None, None, fake_session_factory)  # runs/latest names it

    config = TrainConfig(contracts=[str(contract)], budget_s=2.0, checkpoint_every=2)
    trainer = start_run(config, root, "run", fake_session_factory)
    trainer.run()
    assert (run / "config.json").is_file() and not (run / SETTING_UP).exists()
    assert not list(run.glob(".tmp-*"))
    assert (run / "contracts" / "toy_grasp.yaml").read_text() == contract.read_text()
    assert resume_run(root, "run", 4.0, fake_session_factory).run().attempts > 0

    with pytest.raises(InputError, match="exists"):  # a real run is never started over
        start_run(config, root, "run", fake_session_factory)


def test_a_resume_redoes_the_learning_of_attempts_recorded_after_the_last_checkpoint(
    tmp_path: Path,
) -> None:
    """A kill -9 between checkpoints keeps every attempt in the replay; the networks of the
    checkpoint before it had not learned from the later ones. The resumed run runs their
    updates first, so it holds as many updates as a run that was never killed."""
    from parts_cli.checkpoints import read_config

    root = tmp_path / "runs"
    contract = write_contract(tmp_path, learner={"warmup_attempts": 2, "updates_per_attempt": 3})
    config = TrainConfig(contracts=[str(contract)], budget_s=6.0, checkpoint_every=2)
    whole = start_run(config, root, "run", fake_session_factory).run()
    run = root / "run"
    final = current_checkpoint(run)
    assert final is not None
    ids = sorted(int(p.stem.split("_")[1]) for p in (run / "replay" / "toy_grasp").glob("*.npz"))
    assert read_config(final / "toy_grasp")["learned_through"] == {"toy_grasp": ids[-1]}
    earlier = sorted(p for p in (run / "checkpoints").glob("ckpt_*") if p != final)[0]
    behind = read_config(earlier / "toy_grasp")
    assert behind["updates"] < whole.updates  # what a kill after `earlier` would have kept
    (run / "checkpoints" / "current").write_text(earlier.name + "\n")
    history = json.loads((run / "history.json").read_text())
    (run / "history.json").write_text(json.dumps(history[:-1]))  # the phase never ended

    trainer = resume_run(root, "run", None, fake_session_factory)
    try:
        trainer._redo_missed_updates()
        assert trainer.status.updates == whole.updates
        assert trainer.status.attempts == whole.attempts == len(ids)
        caught_up = current_checkpoint(run)
        assert caught_up is not None and caught_up.name != earlier.name
        saved = read_config(caught_up / "toy_grasp")
        assert saved["updates"] == whole.updates
        assert saved["learned_through"] == {"toy_grasp": ids[-1]}
    finally:
        trainer.lock.release()
    again = resume_run(root, "run", None, fake_session_factory)  # nothing left to redo
    try:
        assert again._catch_up == [] and again.status.updates == whole.updates
    finally:
        again.lock.release()
