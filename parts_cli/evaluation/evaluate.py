"""`parts eval` as a library call: every target on the same seeds, then the outputs.

targets = [base, run_1, run_2, ...]  ->  run_target(each, seeds)  ->  Evaluation
-> <folder>/evaluation.json, episodes.json, results.png, report.md (+ videos/)
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

from parts_cli.evaluation.episodes import EpisodeCallback, EvalTarget, VideoPlan, run_target
from parts_cli.evaluation.journal import EpisodeJournal
from parts_cli.evaluation.parallel import can_parallelise, run_targets_parallel
from parts_cli.evaluation.report import Evaluation, write_outputs
from parts_cli.evaluation.summary import EpisodeOutcome
from parts_cli.evaluation.targets import is_baseline_target
from parts_cli.runs import RunLock
from parts_cli.writes import write_output


def evaluate_targets(
    targets: Sequence[EvalTarget],
    seeds: Sequence[int],
    folder: Path,
    json_path: Path | None = None,
    video_episodes: int = 0,
    on_episode: EpisodeCallback | None = None,
    max_episode_s: float | None = None,
    workers: int = 1,
    resume: bool = False,
) -> tuple[Evaluation, dict[str, Path]]:
    """Run every target on `seeds` and write the evaluation's files into `folder`.

    Each episode goes to `folder/journal/` as it ends; with `resume`, the episodes a stopped
    evaluation of the same policies finished there are taken from it instead of run again.

    With `workers` > 1 the episodes are shared out among that many processes when every
    target can be rebuilt there (see parts_cli.evaluation.parallel); the results are the same.
    """
    with RunLock(folder, "evaluating", join=True):  # one process at a time in `folder`
        started = time.perf_counter()
        video = VideoPlan(folder / "videos", video_episodes) if video_episodes > 0 else None
        journal = EpisodeJournal(folder / "journal", targets, max_episode_s, resume)

        def finished(name: str, seed: int, outcome: EpisodeOutcome) -> None:
            journal.record(name, seed, outcome)
            if on_episode is not None:
                on_episode(name, seed, outcome)

        todo = [[s for s in seeds if journal.outcome(t.name, s) is None] for t in targets]
        reused = len(targets) * len(seeds) - sum(len(chosen) for chosen in todo)
        if workers > 1 and can_parallelise(targets, video is not None):
            ran = run_targets_parallel(targets, todo, workers, finished, max_episode_s)
        else:
            ran = [
                run_target(t, todo[i], finished, video, max_episode_s)
                for i, t in enumerate(targets)
            ]
        policies = {}
        for target, summary in zip(targets, ran, strict=True):
            # every episode is in the journal now, those run and those taken from it
            summary.episodes = [journal.done[(target.name, seed)] for seed in seeds]
            if is_baseline_target(target):
                summary.contracts = []  # its synthetic whole-episode contract is no bottleneck
            policies[target.name] = summary
        task = targets[0].session.spec.name
        evaluation = Evaluation(task=task, seeds=list(seeds), policies=policies)
        evaluation.sources = {target.name: _source(target) for target in targets}
        evaluation.wall_s = time.perf_counter() - started
        evaluation.reused_episodes = reused
        paths = write_outputs(folder, evaluation, video.written if video is not None else [])
        if json_path is not None:
            write_output(json_path, evaluation.to_json())
            paths["json_copy"] = json_path
        return evaluation, paths


def _source(target: EvalTarget) -> dict[str, object]:
    source: dict[str, object] = {"contracts": [c.name for c in target.session.contracts]}
    source["base_policy"] = target.base_policy
    if target.run_dir is not None:
        source.update(run=str(target.run_dir), checkpoint=target.checkpoint)
    source["notes"] = list(target.notes)
    return source
