"""Local success of a residual on held-out seeds: the training loop without noise or learning.

Episodes start from the task's initial state on the given seeds; after every attempt the
reset program retries in place or restages, as in training. Nothing is learned, nothing
explores, nothing is charged. The same seeds with `actors=None` give the base's rate. A stop
asked by the robot's operator (`operator_stop_requested`) ends it at the next safe point, the
attempt in progress run to its verdict: `OperatorStop`, since the rate is then incomplete.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from parts_cli.backends.protocol import operator_stop_requested
from parts_cli.human import OperatorStop
from parts_cli.policy.residual import ResidualActor
from parts_cli.replay import AttemptRecord
from parts_cli.rollout.loop import AttemptSummary, RolloutHooks, RolloutMode, Runtime
from parts_cli.rollout.session import Session

HELD_OUT_SEED_BASE = 900_000  # local evaluation episodes: 900000 + i (training uses 100000 + ...)


@dataclass
class GroupCounts:
    """The attempts on one ground-truth group (the sim: one brick size)."""

    attempts: int = 0
    successes: int = 0
    true_successes: int = 0

    def add(self, success: bool, truth: bool | None) -> None:
        self.attempts += 1
        self.successes += int(success)
        self.true_successes += int(bool(truth))


@dataclass
class LocalResult:
    attempts: int = 0
    successes: int = 0  # by the run's labels (verifier / human)
    true_successes: int = 0  # by the backend's ground truth at the verdict
    seeds: list[int] = field(default_factory=list)
    # split by what each attempt acted on, where the backend labels it (the sim: brick size)
    groups: dict[str, GroupCounts] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else 0.0

    @property
    def true_success_rate(self) -> float:
        return self.true_successes / self.attempts if self.attempts else 0.0

    def to_json(self) -> dict[str, object]:
        return {
            "attempts": self.attempts,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "true_successes": self.true_successes,
            "true_success_rate": self.true_success_rate,
            "seeds": self.seeds,
            "groups": {name: vars(counts).copy() for name, counts in self.groups.items()},
        }

    @classmethod
    def from_json(cls, row: dict[str, Any]) -> LocalResult:
        return cls(
            attempts=int(row["attempts"]),
            successes=int(row["successes"]),
            true_successes=int(row["true_successes"]),
            seeds=[int(seed) for seed in row["seeds"]],
            groups={
                str(name): GroupCounts(
                    int(counts["attempts"]), int(counts["successes"]), int(counts["true_successes"])
                )
                for name, counts in row.get("groups", {}).items()
            },
        )


def evaluate_local(
    session: Session,
    actors: dict[str, ResidualActor] | None,
    attempts: int,
    seed_start: int = HELD_OUT_SEED_BASE,
    max_episodes: int = 1000,
    approach_timeout_s: float | None = 15.0,
) -> dict[str, LocalResult]:
    """At least `attempts` attempts of every bottleneck (or `max_episodes` episodes)."""
    results = {contract.name: LocalResult() for contract in session.contracts}

    def on_attempt(summary: AttemptSummary, record: AttemptRecord | None) -> None:
        result = results[summary.contract]
        result.attempts += 1
        result.successes += int(summary.success)
        result.true_successes += int(bool(summary.ground_truth))
        if summary.group is not None:
            result.groups.setdefault(summary.group, GroupCounts()).add(
                summary.success, summary.ground_truth
            )

    def enough() -> bool:
        return all(result.attempts >= attempts for result in results.values())

    def stopped() -> bool:  # the robot's operator (`s` + Enter)
        return operator_stop_requested(session.backend)

    hooks = RolloutHooks(
        on_attempt=on_attempt,
        should_stop=lambda: enough() or stopped(),
        approach_timeout_s=approach_timeout_s,
    )
    runtime = Runtime(
        session.backend,
        session.base_policy,
        session.selector,
        session.bottlenecks(actors, exploration=False),
        RolloutMode.train,
        hooks,
        np.random.default_rng(seed_start),
    )
    for episode in range(max_episodes):
        if enough():
            break
        if stopped():
            done = sum(result.attempts for result in results.values())
            raise OperatorStop(f"stopped by the robot's operator after {done} held-out attempts")
        seed = seed_start + episode
        for result in results.values():
            result.seeds.append(seed)
        runtime.run_episode(seed)
    return results
