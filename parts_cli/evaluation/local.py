"""Local success of candidate residuals from the task's natural entry states.

Unlike the training loop's local evaluation (which restages after every attempt), these
are full-task episodes in evaluation mode: the base policy reaches each entry the way it
does at evaluation, the residual is switched in, a verified success hands back to the
base. An episode stops once every bottleneck has `attempts` attempts. The robot time is
charged to the run's budget like any rollout, and the episodes stop when it is spent. A stop
asked by the robot's operator (`operator_stop_requested`) ends them at the next safe point,
the attempt in progress run to its verdict: `ScoringStopped`, since the rate is then
incomplete.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from parts_cli.backends.protocol import operator_stop_requested
from parts_cli.learner.retrain import ScoringStopped
from parts_cli.learner.td3bc import Networks
from parts_cli.policy.residual import ResidualActor
from parts_cli.replay import AttemptRecord
from parts_cli.rollout.loop import AttemptSummary, ChargedBudget, RolloutHooks, RolloutMode, Runtime
from parts_cli.rollout.session import Session
from parts_cli.runs import BudgetLedger

LOCAL_SELECTION_SEED_BASE = 950_000  # candidate-selection episodes: held out from evaluation


def natural_entry_success(
    session: Session,
    actors: dict[str, ResidualActor],
    attempts: int,
    budget: ChargedBudget | None = None,
    seed_start: int = LOCAL_SELECTION_SEED_BASE,
    max_episodes: int = 20,
) -> tuple[dict[str, tuple[int, int]], float]:
    """(successes, attempts) per bottleneck by the run's labels, and the robot seconds used;
    `ScoringStopped` where the robot's operator or the run's budget ends it short of `attempts`."""
    counts = {contract.name: [0, 0] for contract in session.contracts}

    def on_attempt(summary: AttemptSummary, record: AttemptRecord | None) -> None:
        counts[summary.contract][0] += int(summary.success)
        counts[summary.contract][1] += 1

    def enough() -> bool:
        return all(count[1] >= attempts for count in counts.values())

    def stopped() -> bool:  # the robot's operator (`s` + Enter)
        return operator_stop_requested(session.backend) and not enough()

    hooks = RolloutHooks(
        on_attempt=on_attempt, should_stop=lambda: enough() or stopped(), budget=budget
    )
    runtime = Runtime(
        session.backend,
        session.base_policy,
        session.selector,
        session.bottlenecks(actors, exploration=False),
        RolloutMode.eval,
        hooks,
        np.random.default_rng(seed_start),
    )
    charged = 0.0
    for episode in range(max_episodes):
        if enough() or stopped() or (budget is not None and budget.exhausted):
            break
        charged += runtime.run_episode(seed_start + episode).charged_s
    done = sum(count[1] for count in counts.values())
    if stopped():
        raise ScoringStopped(
            f"stopped by the robot's operator after {done} local attempts", charged
        )
    if budget is not None and budget.exhausted and not enough():  # partial counts rank nothing
        raise ScoringStopped(
            f"the run's rollout budget ran out after {done} local attempts", charged
        )
    return {name: (count[0], count[1]) for name, count in counts.items()}, charged


@dataclass
class RunScorer:
    """A `LocalScorer` for `retrain`: the run's own session (opened once; the CLI reads an
    in-process robot's operator keys for it), robot time charged to the run's state.json."""

    session: Session
    ledger: BudgetLedger

    def __call__(
        self, networks: dict[str, Networks], attempts: int
    ) -> tuple[dict[str, tuple[int, int]], float]:
        actors = {name: nets.actor.eval() for name, nets in networks.items()}
        try:
            return natural_entry_success(self.session, actors, attempts, self.ledger)
        finally:  # a stop's robot time too
            self.ledger.save()


def run_local_scorer(
    run_dir: Path, session_factory: Callable[..., Session] | None = None
) -> RunScorer:
    """A scorer for `retrain`: the run's own session; robot time charged to its state.json."""
    from parts_cli.evaluation.targets import run_target

    target = run_target(run_dir, session_factory) if session_factory else run_target(run_dir)
    return RunScorer(target.session, BudgetLedger.load(run_dir / "state.json"))
