"""`parts dry-run`: the paper's program review before any learning.

The base policy runs whole episodes with the contract's programs and a zero residual
(training resets included). For every attempt the verifier's label is compared with the
backend's ground truth at the verdict (the simulator's; a human's on a real robot):

                    truth: success   truth: failure
    label success        TP               FP
    label failure        FN               TN

Flags: a contract whose entry never fired, and a verifier that disagreed with the truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from parts_cli.rollout.loop import EpisodeResult, RolloutHooks, RolloutMode, Runtime
from parts_cli.rollout.session import Session

DRY_RUN_SEED_BASE = 800_000


@dataclass
class Confusion:
    true_positive: int = 0
    false_positive: int = 0
    false_negative: int = 0
    true_negative: int = 0
    unknown: int = 0  # ground truth not available

    def add(self, label: bool, truth: bool | None) -> None:
        if truth is None:
            self.unknown += 1
        elif label and truth:
            self.true_positive += 1
        elif label:
            self.false_positive += 1
        elif truth:
            self.false_negative += 1
        else:
            self.true_negative += 1

    @property
    def disagreements(self) -> int:
        return self.false_positive + self.false_negative

    @property
    def agreement(self) -> float | None:
        known = self.true_positive + self.false_positive + self.false_negative + self.true_negative
        return (known - self.disagreements) / known if known else None


@dataclass
class DryRunReport:
    episodes: list[EpisodeResult] = field(default_factory=list)
    confusion: dict[str, Confusion] = field(default_factory=dict)
    flags: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, object]:
        return {
            "episodes": [
                {
                    "seed": episode.seed,
                    "end_reason": episode.end_reason,
                    "progress": episode.report.progress,
                    "timeline": [vars(event) for event in episode.events],
                }
                for episode in self.episodes
            ],
            "confusion": {name: vars(matrix) for name, matrix in self.confusion.items()},
            "flags": self.flags,
        }


def dry_run(
    session: Session,
    episodes: int = 5,
    seed_start: int = DRY_RUN_SEED_BASE,
    max_episode_s: float | None = None,
) -> DryRunReport:
    """Run `episodes` base-policy episodes with the programs and a zero residual."""
    report = DryRunReport(confusion={contract.name: Confusion() for contract in session.contracts})
    runtime = Runtime(
        session.backend,
        session.base_policy,
        session.selector,
        session.bottlenecks(None, exploration=False),
        RolloutMode.train,
        RolloutHooks(),
        np.random.default_rng(seed_start),
        max_episode_s=max_episode_s,
    )
    for index in range(episodes):
        episode = runtime.run_episode(seed_start + index)
        report.episodes.append(episode)
        for attempt in episode.attempts:
            report.confusion[attempt.contract].add(attempt.success, attempt.ground_truth)
    for name, matrix in report.confusion.items():
        fired = sum(1 for e in report.episodes for a in e.attempts if a.contract == name)
        if fired == 0:
            report.flags.append(f"{name}: the entry never fired in {episodes} episodes")
        if matrix.disagreements:
            report.flags.append(
                f"{name}: the verifier disagreed with ground truth on {matrix.disagreements} attempts "
                f"({matrix.false_positive} false successes, {matrix.false_negative} missed successes)"
            )
    return report
