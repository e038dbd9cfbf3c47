"""From full-task episodes to the evaluation figures of one policy, with 95% intervals.

    episodes (one per seed) -> full-task success  k/n        Wilson
                               progress           mean       bootstrap of the mean
                               per stage          sum s/t    Wilson (stages are per brick)
                               mean completion s  successful episodes only (None if none)
                               per bottleneck     attempts, success rate  Wilson
                               per stage group    sum s/t    Wilson (the sim: grasp per brick size)
                               failures by cause  counts     (the sim: grasps missed, slipped, released)

Stage counts come from the backend's ground truth (`TaskReport.stages`), never from a
verifier. A bottleneck attempt counts as a success by ground truth where the backend
knows it, else by the run's label (verifier or human).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from parts_cli.evaluation.stats import bootstrap_mean_interval, wilson_interval
from parts_cli.rollout.loop import EpisodeResult


@dataclass
class EpisodeOutcome:
    """What evaluation keeps of one full-task episode (JSON-friendly)."""

    seed: int
    progress: float
    success: bool
    completion_s: float | None
    stages: dict[str, tuple[int, int]]  # stage -> (successes, trials)
    attempts: list[tuple[str, bool, bool | None]]  # (contract, label, ground truth) per attempt
    end_reason: str = ""
    wall_s: float = 0.0
    stage_groups: dict[str, dict[str, tuple[int, int]]] = field(default_factory=dict)
    failures: dict[str, dict[str, int]] = field(default_factory=dict)  # stage -> cause -> count

    @classmethod
    def from_result(cls, result: EpisodeResult, wall_s: float = 0.0) -> EpisodeOutcome:
        report = result.report
        return cls(
            seed=result.seed,
            progress=float(report.progress),
            success=bool(report.success),
            completion_s=None if report.completion_s is None else float(report.completion_s),
            stages={name: (int(s), int(t)) for name, (s, t) in report.stages.items()},
            attempts=[
                (
                    a.contract,
                    bool(a.success),
                    None if a.ground_truth is None else bool(a.ground_truth),
                )
                for a in result.attempts
            ],
            end_reason=result.end_reason,
            wall_s=wall_s,
            stage_groups={
                stage: {group: (int(s), int(t)) for group, (s, t) in groups.items()}
                for stage, groups in report.stage_groups.items()
            },
            failures={
                stage: {cause: int(n) for cause, n in causes.items()}
                for stage, causes in report.failures.items()
            },
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "progress": self.progress,
            "success": self.success,
            "completion_s": self.completion_s,
            "stages": {name: list(counts) for name, counts in self.stages.items()},
            "attempts": [list(attempt) for attempt in self.attempts],
            "end_reason": self.end_reason,
            "wall_s": round(self.wall_s, 2),
            "stage_groups": {
                stage: {group: list(counts) for group, counts in groups.items()}
                for stage, groups in self.stage_groups.items()
            },
            "failures": {stage: dict(causes) for stage, causes in self.failures.items()},
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EpisodeOutcome:
        """What `to_json` wrote; ValueError for anything else (a wrong type is never coerced:
        "false" is not a success)."""
        completion = data["completion_s"]
        if completion is not None:
            completion = _number(completion, "completion_s")
        progress = _number(data["progress"], "progress")
        if not 0.0 <= progress <= 1.0:
            raise ValueError(f"progress {progress} outside [0, 1]")
        return cls(
            seed=_count(data["seed"], "seed"),
            progress=progress,
            success=_flag(data["success"], "success"),
            completion_s=completion,
            stages=_counts(data["stages"], "stages"),
            attempts=[_attempt(a) for a in _typed(data["attempts"], list, "attempts")],
            end_reason=_typed(data.get("end_reason", ""), str, "end_reason"),
            wall_s=_number(data.get("wall_s", 0.0), "wall_s"),
            stage_groups={
                str(stage): _counts(groups, f"stage_groups.{stage}")
                for stage, groups in _typed(
                    data.get("stage_groups", {}), dict, "stage_groups"
                ).items()
            },
            failures={
                str(stage): {
                    str(cause): _count(n, f"failures.{stage}.{cause}")
                    for cause, n in _typed(causes, dict, f"failures.{stage}").items()
                }
                for stage, causes in _typed(data.get("failures", {}), dict, "failures").items()
            },
        )


def _typed(value: Any, kind: type, name: str) -> Any:
    if not isinstance(value, kind):
        raise ValueError(f"{name} is {type(value).__name__}, not {kind.__name__}")
    return value


def _flag(value: Any, name: str) -> bool:
    return bool(_typed(value, bool, name))


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} is {value!r}, not a finite number")
    return float(value)


def _count(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} is {value!r}, not a count")
    return value


def _counts(value: Any, name: str) -> dict[str, tuple[int, int]]:
    """{stage: (successes, trials)} with 0 <= successes <= trials."""
    out = {}
    for stage, pair in _typed(value, dict, name).items():
        successes, trials = (_count(v, f"{name}.{stage}") for v in _typed(pair, list, name))
        if successes > trials:
            raise ValueError(f"{name}.{stage}: {successes} successes of {trials} trials")
        out[str(stage)] = (successes, trials)
    return out


def _attempt(value: Any) -> tuple[str, bool, bool | None]:
    contract, label, truth = _typed(value, list, "attempts")
    if truth is not None:
        truth = _flag(truth, "attempts.ground_truth")
    return _typed(contract, str, "attempts.contract"), _flag(label, "attempts.label"), truth


@dataclass
class Rate:
    """successes / trials with its Wilson interval; `value` is None when there were no trials."""

    successes: int
    trials: int

    @property
    def value(self) -> float | None:
        return self.successes / self.trials if self.trials else None

    @property
    def ci95(self) -> list[float]:
        return list(wilson_interval(self.successes, self.trials))


@dataclass
class PolicySummary:
    """The evaluation figures of one policy over the same seeds as the others."""

    episodes: list[EpisodeOutcome]
    contracts: list[str]
    stage_order: list[str] = field(default_factory=list)

    @property
    def full_task_success(self) -> Rate:
        return Rate(sum(e.success for e in self.episodes), len(self.episodes))

    @property
    def progress(self) -> float:
        return float(np.mean([e.progress for e in self.episodes])) if self.episodes else 0.0

    @property
    def progress_ci95(self) -> list[float]:
        if not self.episodes:
            return [0.0, 1.0]
        return list(bootstrap_mean_interval([e.progress for e in self.episodes]))

    def stages(self) -> dict[str, Rate]:
        names = list(self.stage_order)
        for episode in self.episodes:  # the backend's own order (approach, grasp, ...)
            names += [name for name in episode.stages if name not in names]
        return {
            name: Rate(
                sum(e.stages.get(name, (0, 0))[0] for e in self.episodes),
                sum(e.stages.get(name, (0, 0))[1] for e in self.episodes),
            )
            for name in names
        }

    def stage_groups(self) -> dict[str, dict[str, Rate]]:
        """stage -> group -> pooled rate, groups in the order the episodes first report them."""
        pooled: dict[str, dict[str, list[int]]] = {}
        for episode in self.episodes:
            for stage, groups in episode.stage_groups.items():
                for group, (successes, trials) in groups.items():
                    pair = pooled.setdefault(stage, {}).setdefault(group, [0, 0])
                    pair[0] += successes
                    pair[1] += trials
        return {
            stage: {group: Rate(ok, n) for group, (ok, n) in groups.items()}
            for stage, groups in pooled.items()
        }

    def failures(self) -> dict[str, dict[str, int]]:
        """stage -> cause -> failed trials, pooled, causes in the order the episodes report them."""
        pooled: dict[str, dict[str, int]] = {}
        for episode in self.episodes:
            for stage, causes in episode.failures.items():
                counts = pooled.setdefault(stage, {})
                for cause, n in causes.items():
                    counts[cause] = counts.get(cause, 0) + n
        return pooled

    def bottlenecks(self) -> dict[str, Rate]:
        result = {}
        for name in self.contracts:
            outcomes = [
                truth if truth is not None else label
                for e in self.episodes
                for contract, label, truth in e.attempts
                if contract == name
            ]
            result[name] = Rate(sum(bool(o) for o in outcomes), len(outcomes))
        return result

    def verifier_agreement(self) -> dict[str, Rate]:
        """Per bottleneck: attempts whose label matched ground truth / attempts with ground truth."""
        result = {}
        for name in self.contracts:
            known = [
                (label, truth)
                for e in self.episodes
                for c, label, truth in e.attempts
                if c == name and truth is not None
            ]
            result[name] = Rate(sum(label == truth for label, truth in known), len(known))
        return result

    @property
    def completion_times(self) -> list[float]:
        """When each successful episode completed the task (s)."""
        return [e.completion_s for e in self.episodes if e.success and e.completion_s is not None]

    @property
    def mean_completion_s(self) -> float | None:
        times = self.completion_times
        return float(np.mean(times)) if times else None

    @property
    def mean_completion_s_ci95(self) -> list[float] | None:
        """Bootstrap interval of the mean completion time; None without a successful episode."""
        times = self.completion_times
        return list(bootstrap_mean_interval(times)) if times else None

    def to_json(self) -> dict[str, Any]:
        """The policy's entry in the evaluation JSON (field names fixed by the sim issue)."""
        success = self.full_task_success
        return {
            "full_task_success": success.value,
            "full_task_success_ci95": success.ci95,
            "progress": self.progress,
            "progress_ci95": self.progress_ci95,
            "per_stage": _rates_json(self.stages()),
            "mean_completion_s": self.mean_completion_s,
            "mean_completion_s_ci95": self.mean_completion_s_ci95,
            "bottlenecks": {
                name: {
                    "attempts": rate.trials,
                    "success_rate": rate.value,
                    "success_rate_ci95": rate.ci95,
                }
                for name, rate in self.bottlenecks().items()
            },
        }


def _rates_json(rates: dict[str, Rate]) -> dict[str, float | None | list[float]]:
    out: dict[str, float | None | list[float]] = {}
    for name, rate in rates.items():
        out[name] = rate.value
        out[f"{name}_ci95"] = rate.ci95
    return out
