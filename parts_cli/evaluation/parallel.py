"""Evaluation episodes in worker processes: the same episodes, the same outcomes, sooner.

    parent: targets (each with a recipe) x seeds -> jobs, interleaved across policies
    worker (spawned, one core each): rebuild each target once from its recipe, then per job
        run_target(target, [seed]) -> EpisodeOutcome as JSON
    parent: outcomes back in seed order -> one PolicySummary per target, as a serial run gives

Every full-task episode is a function of its seed alone (the backend resets from the seed and
the runtime reseeds the base policy's noise), so splitting seeds across processes changes
nothing but the wall-clock; tests/test_eval_parallel.py checks that against a serial run.

Workers are spawned, not forked: the parent already holds torch thread pools and an EGL
context, which a forked child inherits half-initialised (it hangs). A target can only be
rebuilt when it is described by a `TargetRecipe` (sim sessions opened from files, run
folders); anything else (a real robot, a test's fake session) runs serially.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

from parts_cli.errors import PartsRuntimeError
from parts_cli.rollout.session import SessionArgs

if TYPE_CHECKING:
    from parts_cli.evaluation.episodes import EpisodeCallback, EvalTarget
    from parts_cli.evaluation.summary import PolicySummary


@dataclass(frozen=True)
class TargetRecipe:
    """How a worker process rebuilds one evaluation target (plain data, picklable)."""

    run_dir: str | None = None  # a run folder: its contracts, programs and residuals
    checkpoint: str | None = None  # with `run_dir`: the checkpoint folder the parent resolved
    session: SessionArgs | None = None  # otherwise the base, on this sim session (passive)
    base_policy: str | None = None  # as the base target records it
    # with `session`: a fixed residual instead of the zero one, (contract, coordinate, value)
    constants: tuple[tuple[str, str, float], ...] = ()
    # with `session`: the base with these offsets on its actions everywhere, (coordinate, value)
    offsets: tuple[tuple[str, float], ...] = ()


def default_workers() -> int:
    """One worker per core, at most 8 (each holds a MuJoCo scene and the base policy)."""
    return max(1, min(os.cpu_count() or 1, 8))


def can_parallelise(targets: Sequence[EvalTarget], video: bool) -> bool:
    """Every target has a recipe, and no episode is filmed (videos are written serially)."""
    return not video and all(target.recipe is not None for target in targets)


def run_targets_parallel(
    targets: Sequence[EvalTarget],
    seeds: Sequence[Sequence[int]],
    workers: int,
    on_episode: EpisodeCallback | None = None,
    max_episode_s: float | None = None,
) -> list[PolicySummary]:
    """Each target's summary over its own seeds (`seeds[i]` for `targets[i]`), the episodes
    shared out among `workers` processes."""
    from parts_cli.evaluation.summary import EpisodeOutcome, PolicySummary

    recipes = [target.recipe for target in targets if target.recipe is not None]
    assert len(recipes) == len(targets), "every target needs a recipe (see can_parallelise)"
    # Interleave policies so that every worker gets a mix and all finish together.
    order = sorted({seed for chosen in seeds for seed in chosen})
    jobs = [(index, seed) for seed in order for index in range(len(targets)) if seed in seeds[index]]  # fmt: skip

    outcomes: dict[tuple[int, int], EpisodeOutcome] = {}

    def finished(job: int, result: dict[str, Any]) -> None:
        index, seed = jobs[job]
        outcomes[(index, seed)] = EpisodeOutcome.from_json(result)
        if on_episode is not None:
            on_episode(targets[index].name, seed, outcomes[(index, seed)])

    calls = [(recipes[index], seed, max_episode_s) for index, seed in jobs]
    if calls:
        map_in_processes(_episode, calls, workers, finished, "an evaluation")
    return [
        PolicySummary(
            episodes=[outcomes[(index, seed)] for seed in seeds[index]],
            contracts=[contract.name for contract in target.session.contracts],
        )
        for index, target in enumerate(targets)
    ]


def map_in_processes(
    function: Callable[..., Any],
    jobs: Sequence[tuple[Any, ...]],
    workers: int,
    on_result: Callable[[int, Any], None] | None = None,
    what: str = "a",
) -> list[Any]:
    """`function(*job)` for every job in spawned worker processes; the results in job order.

    `on_result(job_index, result)` runs in the parent as each job finishes. A worker that
    dies is a runtime error naming `what` ran in it.
    """
    results: dict[int, Any] = {}
    pool = ProcessPoolExecutor(
        max_workers=max(1, min(workers, len(jobs))),
        mp_context=get_context("spawn"),
        initializer=init_worker,
        initargs=(os.getpid(),),
    )
    try:
        pending: dict[Future[Any], int] = {
            pool.submit(function, *job): index for index, job in enumerate(jobs)
        }
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                index = pending.pop(future)
                results[index] = future.result()
                if on_result is not None:
                    on_result(index, results[index])
    except BrokenProcessPool as error:
        raise PartsRuntimeError(
            f"{what} worker process died ({error}); rerun with --workers 1 to see why"
        ) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return [results[index] for index in range(len(jobs))]


_BUILT: dict[TargetRecipe, EvalTarget] = {}  # per worker process: each target built once


def init_worker(parent: int) -> None:
    import torch

    torch.set_num_threads(1)  # one core per worker; the pool is the parallelism
    _exit_with_parent(parent)  # the parent's pid from the parent: it may be gone already


def _exit_with_parent(parent: int, every_s: float = 1.0) -> None:
    """End this worker when its parent is gone (a kill -9 of `parts eval` or of a bench), instead
    of leaving it to finish an episode nobody will read on cores that the rerun needs."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _episode(recipe: TargetRecipe, seed: int, max_episode_s: float | None) -> dict[str, Any]:
    from parts_cli.evaluation.episodes import run_target

    if recipe not in _BUILT:
        _BUILT[recipe] = build_target(recipe)
    summary = run_target(_BUILT[recipe], [seed], max_episode_s=max_episode_s)
    return summary.episodes[0].to_json()


def build_target(recipe: TargetRecipe) -> EvalTarget:
    """The target a recipe describes, built the way the parent built it."""
    from parts_cli.evaluation import targets
    from parts_cli.rollout.session import open_session

    if recipe.run_dir is not None:  # the parent's checkpoint, not whatever `current` is now
        assert recipe.checkpoint is not None, "a run's recipe names its checkpoint folder"
        return targets.run_target(Path(recipe.run_dir), checkpoint=Path(recipe.checkpoint))
    assert recipe.session is not None
    args = recipe.session
    programs = [Path(p) for p in args.program_paths] if args.program_paths is not None else None
    session = open_session(
        [Path(p) for p in args.contract_paths], "sim", args.base_policy, args.seed, programs
    )
    if recipe.offsets:
        return targets.offset_target(session, dict(recipe.offsets), recipe.base_policy)
    if recipe.constants:
        residual: dict[str, dict[str, float]] = {}
        for contract, coordinate, value in recipe.constants:
            residual.setdefault(contract, {})[coordinate] = value
        return targets.constant_target(session, residual, recipe.base_policy)
    return targets.base_target(session, base_policy=recipe.base_policy)
