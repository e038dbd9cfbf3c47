"""Training every method of a bench, and picking a stopped or killed bench up where it was.

    parts_s<seed>              online to half the budget -> (fork) -> retrain -> online to the full
    parts_no_retrain_s<seed>   the fork at the retraining point, online to the full budget
    full_task_rl[_masked]_s<seed>   the whole budget on full-task episodes

Each step is skipped when a killed bench had finished it, judged from the run folders alone: a
run with its budget spent is left as it is; one short of it resumes like `parts train --resume`;
a folder killed while being set up (no config.json, which is written last, or no baseline.json
in a baseline's) is started again; the fork is copied under a temporary name and renamed whole;
the retraining is over once the run's history has a `retrain` phase (or `retrain_skipped.json`).
Killed between steps, a resumed bench trains exactly what an uninterrupted one does.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from parts_cli.evaluation.bench import POLICIES, BenchConfig, SessionFactory, Stage
from parts_cli.runs import read_history
from parts_cli.writes import write_json

if TYPE_CHECKING:
    from parts_cli.learner.online import OnlineTrainer


def _set_up(folder: Path, *markers: str) -> bool:
    """Whether `folder` holds a run set up completely. One killed while being set up (without
    config.json, written last, or another of `markers`, so no attempt recorded in it) is
    removed, to be started again."""
    whole = all((folder / marker).is_file() for marker in ("config.json", *markers))
    if folder.exists() and not whole:
        shutil.rmtree(folder)
    return folder.exists()


def _train_to(folder: Path, budget_s: float, resume: Callable[[], OnlineTrainer]) -> None:
    """Continue the run in `folder` until `budget_s` is spent. A run already there is left as it
    is (no empty phase added), so a resumed bench trains exactly what an uninterrupted one does."""
    from parts_cli.learner.train import budget_spent

    if budget_spent(folder) < budget_s - 1e-6:
        resume().run()


def _retrained(run_dir: Path) -> bool:
    """Whether the run's retraining is over: a `retrain` phase in its history, a choice a kill
    left recorded and not yet applied (the next resume applies it), or skipped."""
    from parts_cli.learner.retrain import pending_selections

    done = any(phase.get("kind") == "retrain" for phase in read_history(run_dir))
    return done or bool(pending_selections(run_dir)) or (run_dir / "retrain_skipped.json").exists()


def _fork(source: Path, target: Path) -> None:
    """Copy a run folder whole or not at all (a copy killed half-way is started again)."""
    staging = target.with_name(f".fork-{target.name}")
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(source, staging, symlinks=True)
    staging.rename(target)


def train_parts(
    root: Path, config: BenchConfig, seed: int, stage: Stage, factory: SessionFactory
) -> tuple[Path, Path | None]:
    """PARTS (half online, retrain, redeploy) and, forked at the retrain point, the no-retrain
    ablation. Each step that a killed bench finished is kept; the one it was in continues."""
    from parts_cli.learner.online import TrainConfig
    from parts_cli.learner.retrain import (
        NoSuccessError,
        RetrainConfig,
        retrain,
        select_candidate,
    )
    from parts_cli.learner.train import resume_run, start_run

    half = config.budget_s / 2
    parts = root / f"parts_s{seed}"
    with_ablation = "parts_no_retrain" in config.methods
    ablation = root / f"parts_no_retrain_s{seed}" if with_ablation else None
    if not _retrained(parts):
        stage(f"seed {seed}: parts, online phase 1 ({half / 60:.1f} min of budget)")
        if _set_up(parts):
            _train_to(parts, half, lambda: resume_run(root, parts.name, half, factory))
        else:
            train_config = TrainConfig(
                contracts=[config.contract],
                seed=seed,
                budget_s=half,
                base_policy=config.base_policy,
            )
            start_run(train_config, root, parts.name, session_factory=factory).run()
        if ablation is not None and not ablation.exists():
            _fork(parts, ablation)
        stage(f"seed {seed}: parts, retraining (rho {config.rho})")
        # The seed of a run's first retraining, stated: one killed after writing its result
        # (before selecting) runs again as r2 with the same curated set and networks.
        settings = RetrainConfig(
            rho=config.rho,
            updates=config.retrain_updates,
            candidates=config.candidates,
            seed=1000 * seed + 1,
        )
        try:
            result = retrain(parts, settings)
            select_candidate(result, result.best())
        except NoSuccessError as error:  # recorded; PARTS then goes on online only
            stage(f"seed {seed}: retraining skipped: {error.message}")
            write_json(parts / "retrain_skipped.json", {"reason": error.message})
    stage(f"seed {seed}: parts, online phase 2 (redeployed)")
    _train_to(
        parts, config.budget_s, lambda: resume_run(root, parts.name, config.budget_s, factory)
    )
    if ablation is not None:
        stage(f"seed {seed}: parts_no_retrain, online to the full budget")
        _train_to(
            ablation,
            config.budget_s,
            lambda: resume_run(root, ablation.name, config.budget_s, factory),
        )
    return parts, ablation


def baseline_factory(factory: SessionFactory) -> SessionFactory:
    """Sessions of a baseline's synthetic contract with the baseline's programs."""
    from parts_cli.baselines import with_baseline_programs

    def build(*args: Any, **kwargs: Any) -> Any:
        kwargs.pop("program_paths", None)
        return with_baseline_programs(factory(*args, **kwargs))

    return build


def train_baseline(
    root: Path, config: BenchConfig, seed: int, kind: str, stage: Stage, factory: SessionFactory
) -> Path:
    from parts_cli.baselines import (
        BASELINE_FILE,
        BASELINES,
        resume_baseline_run,
        start_baseline_run,
    )
    from parts_cli.learner.online import TrainConfig

    folder = root / f"{BASELINES[kind]}_s{seed}"
    stage(f"seed {seed}: {BASELINES[kind]} ({config.budget_s / 60:.1f} min of full-task episodes)")
    sessions = baseline_factory(factory)
    if _set_up(folder, BASELINE_FILE):
        _train_to(
            folder,
            config.budget_s,
            lambda: resume_baseline_run(root, folder.name, config.budget_s, sessions),
        )
        return folder
    train_config = TrainConfig(
        contracts=[config.contract],
        seed=seed,
        budget_s=config.budget_s,
        base_policy=config.base_policy,
    )
    contract = Path(config.contract)
    start_baseline_run(kind, contract, train_config, root, folder.name, sessions).run()
    return folder


# One training job per entry: PARTS (with its forked no-retrain ablation) or a full-task baseline.
TRAINING_JOBS = {
    "parts": None,
    "full_task_rl": "full-task",
    "full_task_rl_masked": "full-task-masked",
    "dsrl": "dsrl",
    "rlt": "rlt",
    "expo_ft": "expo-ft",
}


def train_job(
    root: Path, config: BenchConfig, seed: int, job: str, stage: Stage, factory: SessionFactory
) -> dict[str, Path]:
    """One job's run folders, by policy name."""
    kind = TRAINING_JOBS[job]
    if kind is None:
        parts, ablation = train_parts(root, config, seed, stage, factory)
        return (
            {"parts": parts} if ablation is None else {"parts": parts, "parts_no_retrain": ablation}
        )
    return {job: train_baseline(root, config, seed, kind, stage, factory)}


def bench_seed(
    root: Path, config: BenchConfig, seed: int, stage: Stage, factory: SessionFactory
) -> dict[str, Path]:
    """Train every method of one training seed: policy name -> run folder, in POLICIES order."""
    runs: dict[str, Path] = {}
    for job in TRAINING_JOBS:
        if job in config.methods:
            runs.update(train_job(root, config, seed, job, stage, factory))
    return runs


def train_in_workers(folder: Path, config: BenchConfig, stage: Stage) -> dict[int, dict[str, Path]]:
    """Every seed's training jobs (`TRAINING_JOBS`) in `config.workers` spawned processes.

    Each job is seeded and single-threaded, so its run folders are the ones a serial bench writes.
    """
    from parts_cli.evaluation.parallel import map_in_processes

    jobs = [(seed, job) for seed in range(config.train_seeds) for job in TRAINING_JOBS if job in config.methods]  # fmt: skip
    found: dict[int, dict[str, Path]] = {seed: {} for seed in range(config.train_seeds)}
    workers = min(config.workers, len(jobs))
    done = 0

    def finished(index: int, runs: dict[str, Path]) -> None:
        nonlocal done
        done += 1
        seed, job = jobs[index]
        found[seed].update(runs)
        stage(f"seed {seed}: {job} trained ({done}/{len(jobs)} runs)")

    stage(f"training {len(jobs)} runs in {workers} processes")
    calls = [(str(folder), config.model_dump(), seed, job) for seed, job in jobs]
    map_in_processes(_training_job, calls, workers, finished, "a bench training")
    return {seed: {n: runs[n] for n in POLICIES[1:] if n in runs} for seed, runs in found.items()}


def _training_job(folder: str, config_data: dict[str, Any], seed: int, job: str) -> dict[str, Path]:
    from parts_cli.rollout.session import open_session

    def quiet(text: str) -> None:  # the parent reports each finished job
        pass

    config = BenchConfig.model_validate(config_data)
    return train_job(Path(folder), config, seed, job, quiet, open_session)
