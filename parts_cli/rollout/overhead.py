"""The PARTS runtime's own cost per control step, apart from the robot and the base policy.

`measure_runtime_overhead` runs full-task episodes of the base policy on the sim with the
task's contracts active: the selector watches every observation, each attempt's chunks get a
residual from a real actor network (one holding zero, so the episodes are the base's), the
verifier judges every step of an attempt, the safety checks and the clip run on every
command. It times what the backend takes (physics, signals, the wrist camera, ground truth)
and what the base policy takes (chunk inference) apart; the rest of the wall time, per
control step, is the runtime's own.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from parts_cli.rollout.loop import RolloutHooks, RolloutMode, Runtime


class _Timed:
    """Delegates everything to `inner`, adding the time of every method call to `spent_s`."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.spent_s = 0.0
        self.calls: dict[str, int] = {}

    def __getattr__(self, name: str) -> Any:
        value = getattr(self._inner, name)
        if not callable(value):
            return value

        def timed(*args: Any, **kwargs: Any) -> Any:
            self.calls[name] = self.calls.get(name, 0) + 1
            start = time.perf_counter()
            try:
                return value(*args, **kwargs)
            finally:
                self.spent_s += time.perf_counter() - start

        return timed


@dataclass
class RuntimeOverhead:
    episodes: int
    control_steps: int
    attempts: int
    wall_s: float
    backend_s: float  # physics, signals, wrist camera, ground truth
    base_policy_s: float  # chunk inference
    runtime_us_per_step: float  # the rest, per control step
    base_ms_per_chunk: float

    def to_json(self) -> dict[str, float]:
        return asdict(self)


def measure_runtime_overhead(seeds: list[int], task: str = "lego_sort") -> RuntimeOverhead:
    """Full-task sim episodes of `task` on `seeds`, its shipped base policy and its contracts."""
    from parts_cli.evaluation.targets import task_contract_paths
    from parts_cli.policy.residual import ResidualActor
    from parts_cli.rollout.session import open_session

    session = open_session(task_contract_paths(task), "sim", None, 0)
    backend, base = _Timed(session.backend), _Timed(session.base_policy)
    actors = {
        contract.name: ResidualActor(session.residual_dims(contract)).eval()
        for contract in session.contracts
    }
    runtime = Runtime(
        backend,  # type: ignore[arg-type]
        base,  # type: ignore[arg-type]
        session.selector,
        session.bottlenecks(actors, exploration=False),
        RolloutMode.eval,
        RolloutHooks(),
        np.random.default_rng(0),
    )
    steps = attempts = 0
    start = time.perf_counter()
    try:
        for seed in seeds:
            result = runtime.run_episode(seed)
            steps += result.steps
            attempts += len(result.attempts)
    finally:  # the sim's GL context (its wrist camera) goes with it
        close = getattr(session.backend, "close", None)
        if close is not None:
            close()
    wall_s = time.perf_counter() - start
    chunks = max(base.calls.get("infer", 0), 1)
    own_s = wall_s - backend.spent_s - base.spent_s
    return RuntimeOverhead(
        episodes=len(seeds),
        control_steps=steps,
        attempts=attempts,
        wall_s=wall_s,
        backend_s=backend.spent_s,
        base_policy_s=base.spent_s,
        runtime_us_per_step=own_s / max(steps, 1) * 1e6,
        base_ms_per_chunk=base.spent_s / chunks * 1e3,
    )
