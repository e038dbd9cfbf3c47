"""Evaluation in worker processes gives exactly the serial results, on the real sim."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from eval_fakes import constant_actor, progress_session, trained_run

from parts_cli.checkpoints import save_checkpoint
from parts_cli.evaluation.evaluate import evaluate_targets
from parts_cli.evaluation.parallel import can_parallelise
from parts_cli.evaluation.targets import base_target, run_target
from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import start_run
from parts_cli.policy.base import SHIPPED_CHECKPOINT
from parts_cli.rollout.session import open_session

ROOT = Path(__file__).resolve().parent.parent
CONTRACT = ROOT / "contracts" / "lego_grasp.yaml"
SEEDS = [1000, 1001]


def _sim_run_with_a_constant_residual(root: Path) -> Path:
    """A real sim run folder whose current checkpoint closes the gripper by u = -0.6."""
    config = TrainConfig(contracts=[str(CONTRACT)], budget_s=5.0, seed=0)
    trainer = start_run(config, root, "closing", session_factory=open_session)
    trainer.run()
    nets = trainer.networks["lego_grasp"]
    constant_actor(nets.actor, -0.6)
    save_checkpoint(root / "closing", "constant", trainer.networks, trainer.dims, {})
    return root / "closing"


def _episodes(evaluation: object, name: str) -> list[dict[str, object]]:
    episodes = [outcome.to_json() for outcome in evaluation.policies[name].episodes]  # type: ignore[attr-defined]
    for episode in episodes:
        episode.pop("wall_s")  # the only field allowed to differ
    return episodes


@pytest.mark.slow
@pytest.mark.skipif(not (SHIPPED_CHECKPOINT / "config.json").exists(), reason="no base policy")
def test_two_workers_give_the_serial_results(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    run_dir = _sim_run_with_a_constant_residual(tmp_path / "runs")
    targets = [base_target(open_session([CONTRACT])), run_target(run_dir)]
    assert can_parallelise(targets, video=False)
    assert not can_parallelise(targets, video=True)  # films are written serially
    serial, _ = evaluate_targets(targets, SEEDS, tmp_path / "serial", workers=1)
    seen: list[tuple[str, int]] = []
    parallel, paths = evaluate_targets(
        targets,
        SEEDS,
        tmp_path / "parallel",
        on_episode=lambda name, seed, outcome: seen.append((name, seed)),
        workers=2,
    )
    for name in ("base", targets[1].name):
        assert _episodes(parallel, name) == _episodes(serial, name)
        assert [o.seed for o in parallel.policies[name].episodes] == SEEDS  # seed order kept
    assert sorted(seen) == sorted((t.name, seed) for t in targets for seed in SEEDS)
    # The residual really is switched in inside the workers: it changes the episodes.
    assert _episodes(parallel, targets[1].name) != _episodes(parallel, "base")
    assert paths["report"].is_file()


@pytest.mark.slow
@pytest.mark.skipif(not (SHIPPED_CHECKPOINT / "config.json").exists(), reason="no base policy")
def test_workers_evaluate_the_checkpoint_the_parent_resolved(tmp_path: Path) -> None:
    """Training moves `current` on while `parts eval` starts its workers: they still load the
    checkpoint the report names (and the journal fingerprints), not the newer one."""
    torch.set_num_threads(1)
    config = TrainConfig(contracts=[str(CONTRACT)], budget_s=5.0, seed=0)
    trainer = start_run(config, tmp_path / "runs", "moving", session_factory=open_session)
    actor = trainer.networks["lego_grasp"].actor
    run_dir = tmp_path / "runs" / "moving"
    constant_actor(actor, -0.6)  # closes the gripper: grasps
    save_checkpoint(run_dir, "closing", trainer.networks, trainer.dims, {})
    resolved = run_target(run_dir)
    assert resolved.checkpoint == "closing"
    constant_actor(actor, 0.6)  # opens it: misses; and it becomes `current`
    save_checkpoint(run_dir, "opening", trainer.networks, trainer.dims, {})
    newer = run_target(run_dir)
    assert newer.checkpoint == "opening"
    short = 6.0  # s: long enough for a grasp attempt
    serial, _ = evaluate_targets([resolved], SEEDS, tmp_path / "serial", max_episode_s=short)
    parallel, _ = evaluate_targets(
        [resolved], SEEDS, tmp_path / "parallel", max_episode_s=short, workers=2
    )
    moved, _ = evaluate_targets([newer], SEEDS, tmp_path / "moved", max_episode_s=short)
    name = resolved.name
    assert _episodes(moved, name) != _episodes(serial, name)  # the two checkpoints differ
    assert _episodes(parallel, name) == _episodes(serial, name)
    assert parallel.sources[name]["checkpoint"] == "closing"


def test_targets_without_a_recipe_run_serially(tmp_path: Path) -> None:
    run_dir = trained_run(tmp_path, budget_s=10.0)
    fake = run_target(run_dir, progress_session)  # a test's session factory: not rebuildable
    assert fake.recipe is None and not can_parallelise([fake], video=False)
    evaluation, _ = evaluate_targets([fake], [1000, 1001], tmp_path / "eval", workers=4)
    assert [o.seed for o in evaluation.policies[fake.name].episodes] == [1000, 1001]


@pytest.mark.slow
@pytest.mark.skipif(not (SHIPPED_CHECKPOINT / "config.json").exists(), reason="no base policy")
def test_bench_training_in_workers_writes_the_serial_runs(tmp_path: Path) -> None:
    from parts_cli.evaluation.bench import BenchConfig
    from parts_cli.evaluation.bench_training import bench_seed, train_in_workers
    from parts_cli.replay import ReplayStore

    torch.set_num_threads(1)
    config = BenchConfig(
        contract=str(CONTRACT), train_seeds=1, budget_s=16.0, eval_seeds=[1000],
        retrain_updates=20, candidates=1, methods=["parts", "parts_no_retrain", "full_task_rl"],
        workers=2,
    )  # fmt: skip
    stages: list[str] = []
    parallel = train_in_workers(tmp_path / "parallel", config, stages.append)[0]
    serial = bench_seed(tmp_path / "serial", config, 0, lambda text: None, open_session)
    assert list(parallel) == list(serial) == ["parts", "parts_no_retrain", "full_task_rl"]
    assert sum("trained" in text for text in stages) == 2  # parts (with its ablation), full_task_rl
    recorded = 0
    for name in serial:
        assert (parallel[name] / "state.json").read_text() == (
            serial[name] / "state.json"
        ).read_text()  # the same budget spent, the same episodes
        for contract in [p.name for p in (serial[name] / "replay").iterdir()]:
            ours = ReplayStore(parallel[name] / "replay" / contract).load()
            theirs = ReplayStore(serial[name] / "replay" / contract).load()
            assert len(ours) == len(theirs), name
            for a, b in zip(ours, theirs, strict=True):
                assert a.success == b.success and (a.residual == b.residual).all(), name
            recorded += len(ours)
    assert recorded > 0  # the PARTS runs' grasp attempts (a 16 s full-task episode is cut short)


WORKER_SCRIPT = """
import os, sys, time
from pathlib import Path

def job(folder):
    Path(folder, f"{os.getpid()}.pid").write_text("")
    time.sleep(120)

if __name__ == "__main__":
    from parts_cli.evaluation.parallel import map_in_processes
    import stuck
    map_in_processes(stuck.job, [(sys.argv[1],), (sys.argv[1],)], 2)
"""


def test_workers_end_when_their_parent_is_killed(tmp_path: Path) -> None:
    import contextlib
    import os
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "stuck.py").write_text(WORKER_SCRIPT)
    pids = tmp_path / "pids"
    pids.mkdir()
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}
    parent = subprocess.Popen([sys.executable, str(tmp_path / "stuck.py"), str(pids)], env=env)
    try:
        deadline = time.monotonic() + 60
        while len(list(pids.iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        workers = [int(path.stem) for path in pids.iterdir()]
        assert len(workers) == 2
        parent.send_signal(signal.SIGKILL)
        parent.wait()

        def alive(pid: int) -> bool:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return False
            status = Path(f"/proc/{pid}/stat")
            return not (status.exists() and status.read_text().split()[2] == "Z")

        # each worker checks its parent every 1 s; the bound only tells that from a worker
        # left running, with room for a loaded machine
        deadline = time.monotonic() + 60
        while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(alive(pid) for pid in workers)  # no worker left running a dead job
    finally:
        parent.kill()
        for path in pids.iterdir():
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(path.stem), signal.SIGKILL)
