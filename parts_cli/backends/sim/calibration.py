"""Scripted full-task runs that calibrate the sim against the paper's failure.

`closure="demo"` emulates the SFT base policy on the test bricks: the demonstrator's
logic with its closing command computed for the large demonstration brick. With the
correct closure (`"true"`) the grasp should nearly always hold; with `closing_offset`
(openness added while closing, within a residual's bound of 0.5) the shifted run
should recover. `parts bench scripted` prints these figures.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from parts_cli.backends.sim.backend import SimBackend
from parts_cli.backends.sim.config import GripperConfig, SimConfig
from parts_cli.backends.sim.demonstrator import DemoConfig, Demonstrator

STAGES = ("approach", "grasp", "transport", "place")


@dataclass
class ScriptedRates:
    """Pooled stage rates and mean progress of scripted full-task episodes."""

    closure: str
    brick_size: str
    closing_offset: float
    seeds: list[int]
    stage_counts: dict[str, list[int]] = field(default_factory=dict)  # stage -> [successes, trials]
    grasp_groups: dict[str, list[int]] = field(default_factory=dict)  # brick size -> [s, trials]
    progress: list[float] = field(default_factory=list)
    completion_s: list[float] = field(default_factory=list)

    def rate(self, stage: str) -> float:
        successes, trials = self.stage_counts.get(stage, [0, 0])
        return successes / trials if trials else float("nan")

    def mean_progress(self) -> float:
        return float(np.mean(self.progress)) if self.progress else float("nan")


def scripted_rates(
    seeds: Sequence[int],
    closure: str = "demo",
    brick_size: str = "test",
    closing_offset: float = 0.0,
    descent_offset: float = 0.0,
    gripper: GripperConfig | None = None,
    on_episode: Callable[[int, dict[str, tuple[int, int]], float], None] | None = None,
) -> ScriptedRates:
    """Run one scripted full-task episode per seed and pool the ground-truth stage counts
    (and the grasps per brick size); `gripper` replaces the sim's default gripper."""
    sim = SimConfig(brick_size=brick_size, evidence=False, gripper=gripper or GripperConfig())  # type: ignore[arg-type]
    backend = SimBackend("lego_sort", sim)
    config = DemoConfig.model_validate(
        {"closure": closure, "closing_offset": closing_offset, "descent_offset": descent_offset}
    )
    result = ScriptedRates(
        closure, brick_size, closing_offset, list(seeds), {s: [0, 0] for s in STAGES}
    )
    try:
        for seed in seeds:
            backend.reset(seed)
            demonstrator = Demonstrator(backend, config, seed=seed)
            while (
                backend.data.time < backend.config.deadline_s - 1e-9
                and backend.tracker.completion_s is None
            ):
                backend.step(demonstrator.act())
            report = backend.task_report()
            for stage in STAGES:
                successes, trials = report.stages[stage]
                result.stage_counts[stage][0] += successes
                result.stage_counts[stage][1] += trials
            for group, (successes, trials) in report.stage_groups.get("grasp", {}).items():
                pair = result.grasp_groups.setdefault(group, [0, 0])
                pair[0] += successes
                pair[1] += trials
            result.progress.append(report.progress)
            if report.completion_s is not None:
                result.completion_s.append(report.completion_s)
            if on_episode is not None:
                on_episode(seed, report.stages, report.progress)
    finally:
        backend.close()
    return result
