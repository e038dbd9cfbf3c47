"""Full-task episodes of a base policy alone, measured from ground truth (calibration).

    reset(seed) -> [infer chunk -> execute E actions] x ... until the deadline or success
    -> backend.task_report()   (stages from the simulator, never from a verifier)

The runtime's `parts eval --base-only` is the general version (with contracts running
passively); this is the small loop used to calibrate the base policy's failure.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from parts_cli.backends.protocol import Backend, Observation, TaskReport
from parts_cli.policy.base import FlowBasePolicy
from parts_cli.policy.protocol import BasePolicy


@dataclass
class BaseEvalSummary:
    """TaskReports of several episodes, aggregated."""

    seeds: list[int]
    reports: list[TaskReport]
    stages: dict[str, tuple[int, int]] = field(
        default_factory=dict
    )  # stage -> (successes, trials) summed
    infer_ms: list[float] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def progress(self) -> float:
        return float(np.mean([report.progress for report in self.reports])) if self.reports else 0.0

    @property
    def success_rate(self) -> float:
        return float(np.mean([report.success for report in self.reports])) if self.reports else 0.0

    def stage_rate(self, stage: str) -> float | None:
        successes, trials = self.stages.get(stage, (0, 0))
        return successes / trials if trials else None

    def to_json(self) -> dict[str, object]:
        return {
            "seeds": self.seeds,
            "progress": self.progress,
            "full_task_success": self.success_rate,
            "per_stage": {stage: self.stage_rate(stage) for stage in self.stages},
            "stage_counts": {stage: list(counts) for stage, counts in self.stages.items()},
            "per_episode_progress": [report.progress for report in self.reports],
            "infer_ms_median": float(np.median(self.infer_ms)) if self.infer_ms else None,
            "wall_s": round(self.wall_s, 1),
        }


def run_base_episode(
    backend: Backend, policy: BasePolicy, seed: int, infer_ms: list[float] | None = None
) -> TaskReport:
    """One full-task episode of the base policy alone; returns the ground-truth report."""
    deadline = backend.spec.deadline_s or 150.0
    observation = backend.reset(seed)
    policy.reset()
    if isinstance(policy, FlowBasePolicy):
        policy.reseed(seed)
    while backend.robot_time() < deadline - 1e-9:
        chunk = policy.infer(observation)
        if infer_ms is not None:
            infer_ms.append(chunk.infer_ms)
        for action in chunk.actions[: policy.execute_steps]:
            observation = backend.step(action)
            if backend.robot_time() >= deadline - 1e-9:
                break
        if bool(observation.info.get("done", False)):
            break
    return backend.task_report()


def evaluate_base(
    make_backend: Callable[[], Backend],
    policy: BasePolicy,
    seeds: Iterable[int],
    on_episode: Callable[[int, TaskReport], None] | None = None,
) -> BaseEvalSummary:
    """Run one episode per seed on a fresh backend each and sum the stage counts."""
    seed_list = list(seeds)
    summary = BaseEvalSummary(seeds=seed_list, reports=[])
    start = time.perf_counter()
    for seed in seed_list:
        backend = make_backend()
        try:
            report = run_base_episode(backend, policy, seed, summary.infer_ms)
        finally:
            backend.close()
        summary.reports.append(report)
        for stage, (successes, trials) in report.stages.items():
            old = summary.stages.get(stage, (0, 0))
            summary.stages[stage] = (old[0] + successes, old[1] + trials)
        if on_episode is not None:
            on_episode(seed, report)
    summary.wall_s = time.perf_counter() - start
    return summary


def time_inference(policy: FlowBasePolicy, queries: int = 200) -> float:
    """Median ms per chunk at batch 1 (the cost does not depend on the values)."""
    config = policy.config
    policy_input = np.zeros(config.policy_input_dim, dtype=np.float32)
    proprio = np.zeros(config.proprio_dim, dtype=np.float32)
    observation = Observation(
        time=0.0, proprio=proprio, signals={}, signal_times={}, policy_input=policy_input
    )
    for _ in range(10):
        policy.infer(observation)
    return float(np.median([policy.infer(observation).infer_ms for _ in range(queries)]))
