"""Full-task evaluation episodes on top of the one runtime loop (`RolloutMode.eval`).

    for each policy (base once, then each run), for each seed:
        backend.reset(seed) -> base chunks; a selector's entry switches the policy's residual
        in; a verified success hands control back to the base (no training reset); the
        episode ends at the task's deadline or when the task is complete
        -> backend.task_report() (ground truth) + the attempts' labels and ground truth

The base runs with the same contracts passively (a zero residual), so its bottleneck
attempts are counted the same way; every policy sees the same seeds, and the runtime
reseeds the base policy's noise per seed, so the comparison is paired.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np

from parts_cli.backends.protocol import Backend, operator_stop_requested
from parts_cli.errors import InputError, Problem
from parts_cli.evaluation.parallel import TargetRecipe
from parts_cli.evaluation.summary import EpisodeOutcome, PolicySummary
from parts_cli.evaluation.video import FrameRecorder
from parts_cli.human import OperatorStop
from parts_cli.policy.residual import ResidualActor
from parts_cli.rollout.loop import RolloutHooks, RolloutMode, Runtime
from parts_cli.rollout.session import Session

# Evaluation seeds are held out from demonstrations and training: the sim publishes the
# ranges (parts_cli.backends.sim.seeds); a task without them uses DEFAULT_EVAL_SEEDS.
DEFAULT_EVAL_SEEDS = range(1000, 2000)

CONSTANT_POLICY = "constant"  # the base with a fixed residual: no learning, no budget


def evaluation_seed_range(task: str) -> range:
    """The seeds evaluation may use: the sim's published evaluation range."""
    try:
        from parts_cli.backends.sim.seeds import SEED_RANGES
    except ImportError:
        return DEFAULT_EVAL_SEEDS
    return SEED_RANGES.get("evaluation", DEFAULT_EVAL_SEEDS)


def parse_seeds(text: str | None, episodes: int, task: str) -> list[int]:
    """`--seeds 1000-1019` or `1000,1003,1007`; without it, `episodes` seeds from the first.

    Every range's ends are checked against the evaluation range before the range is
    listed, so `1000-99999999999999` is an input error, not a list of 10^14 seeds."""
    allowed = evaluation_seed_range(task)
    if text is not None and not text.strip():
        raise InputError(
            "--seeds is empty",
            [Problem(what="no seed given", where="--seeds", hint="e.g. --seeds 1000-1019")],
        )
    if text is None:
        if episodes > len(allowed):
            what = f"{episodes} episodes need more seeds than {allowed.start}..{allowed.stop - 1}"
            raise InputError(
                f"--episodes: more than the task's {len(allowed)} evaluation seeds",
                [Problem(what=what, where="--episodes", hint=f"at most {len(allowed)}")],
            )
        return list(range(allowed.start, allowed.start + episodes))
    seeds: list[int] = []
    spans = [_seed_span(part.strip()) for part in text.split(",")]  # malformed text first
    for first, last in spans:
        outside = [seed for seed in dict.fromkeys((first, last)) if seed not in allowed]
        if outside:
            problem = Problem(
                what=f"{str(outside)[:80]} outside the evaluation range "
                f"{allowed.start}..{allowed.stop - 1}",
                where="--seeds",
                hint="evaluation seeds are held out from demonstration and training seeds",
            )
            raise InputError("--seeds: seeds outside the task's evaluation range", [problem])
        seeds.extend(range(first, last + 1))
        if len(seeds) > len(allowed):  # more seeds than the range holds: some repeat
            break
    seen: set[int] = set()
    for seed in seeds:
        if seed in seen:
            raise InputError(
                f"--seeds: seed {seed} is given twice",
                [Problem(what=f"seed {seed} more than once", where="--seeds")],
            )
        seen.add(seed)
    return seeds


def _seed_span(part: str) -> tuple[int, int]:
    """`1000-1019` -> (1000, 1019); `1003` -> (1003, 1003); else an input error."""
    low, dash, high = part.partition("-")
    try:
        first, last = (int(low), int(high)) if dash else (int(part), int(part))
    except ValueError:  # not a number (also one of more than Python's 4300 digits)
        first, last = 0, -1
    if last < first:
        raise InputError(
            "--seeds: not a list or range of seeds",
            [Problem(what=f"{part[:40]!r} is not a seed or a range LOW-HIGH", where="--seeds")],
        )
    return first, last


@dataclass
class EvalTarget:
    """One policy to evaluate: a session (contracts, programs, backend) and its residual actors."""

    name: str  # base, parts, parts_no_retrain, or a baseline's name (+ suffix)
    session: Session
    actors: dict[str, ResidualActor] | None  # None: zero residuals (the base)
    run_dir: Path | None = None
    checkpoint: str | None = None  # the checkpoint evaluated (its folder name)
    base_policy: str = "shipped"  # the base-policy checkpoint the session runs
    notes: list[str] = field(default_factory=list)
    recipe: TargetRecipe | None = None  # how a worker process rebuilds it (None: serial only)


@dataclass
class VideoPlan:
    """Which episodes get an MP4 (the first `episodes` of every policy) and where."""

    folder: Path
    episodes: int = 1
    written: list[Path] = field(default_factory=list)


EpisodeCallback = Callable[[str, int, EpisodeOutcome], None]


def run_target(
    target: EvalTarget,
    seeds: Sequence[int],
    on_episode: EpisodeCallback | None = None,
    video: VideoPlan | None = None,
    max_episode_s: float | None = None,
) -> PolicySummary:
    """Every seed's full-task episode of one policy, in evaluation mode. A stop asked by the
    robot's operator (`operator_stop_requested`) ends it between episodes: `OperatorStop`,
    each finished episode already handed to `on_episode` (the journal)."""
    session = target.session
    recorder = FrameRecorder(session.backend) if video is not None else None
    backend = cast(Backend, recorder) if recorder is not None else session.backend
    runtime = Runtime(
        backend,
        session.base_policy,
        session.selector,
        session.bottlenecks(target.actors, exploration=False),
        RolloutMode.eval,
        RolloutHooks(),
        np.random.default_rng(0),  # no exploration in evaluation: the rng is never drawn
        max_episode_s=max_episode_s,
    )
    outcomes = []
    for index, seed in enumerate(seeds):
        if operator_stop_requested(session.backend):
            raise OperatorStop(
                f"stopped by the robot's operator before {target.name} seed {seed}: every "
                "finished episode is saved"
            )
        filming = (
            recorder is not None
            and video is not None
            and index < video.episodes
            and recorder.can_render
        )
        if filming:
            assert recorder is not None and video is not None
            recorder.start(video.folder / f"{target.name}_seed{seed}.mp4")
        start = time.perf_counter()
        try:
            result = runtime.run_episode(seed)
        except BaseException:  # Ctrl-C or a failure: no half-written film is left behind
            if recorder is not None:
                recorder.abandon()
            raise
        outcome = EpisodeOutcome.from_result(result, wall_s=time.perf_counter() - start)
        if filming:
            assert recorder is not None and video is not None
            path = recorder.finish()
            if path is not None:
                video.written.append(path)
        outcomes.append(outcome)
        if on_episode is not None:
            on_episode(target.name, seed, outcome)
    return PolicySummary(
        episodes=outcomes, contracts=[contract.name for contract in session.contracts]
    )
