"""`parts dry-run`: the paper's program review before any learning.

The base policy runs whole episodes with the contract's programs and a zero residual
(training resets included). For every attempt the verifier's label is compared with the
backend's ground truth at the verdict (the simulator's; a human's on a real robot):

                    truth: success   truth: failure
    label success        TP               FP
    label failure        FN               TN

Flags: a contract whose entry never fired (in the episodes that ran to their end), and a
verifier that disagreed with the truth.
A missed success (FN) that the motion budget ended is counted apart: the ground truth held
but the postcondition had not yet persisted for `success.hold_s` (the budget, not the
verifier's evidence, is then the thing to look at).

With `exploration=True` the same seeds run once more with the contract's exploration noise
on the zero residual (`learner.exploration_noise`, as training draws it). Local success
with and without the noise is what the learner's first attempts will look like: a noise
that alone cuts it below half (on the LEGO sim sigma 0.3 takes the base's local grasp
success from 42% to 5% of 80 attempts: a positive draw while the brick is held opens the
gripper) means the learner starts from failures its own exploration caused, and is flagged.

With `constant` (`--constant right.gripper=-0.25`) the same seeds run once more with a fixed
residual on the named masked coordinates (action units, within the contract's bounds): the
correction that needs no learning. A constant that already reaches what training is after
says the bottleneck needs a fixed offset, not RL; on a task built to need RL it should fall
short of the trained residual.

A stop asked by the robot's operator (`s` + Enter: `operator_stop_requested`) ends it at the
next safe point, as in training: the attempt in progress runs to its verdict and is counted,
no further episode or pass runs, and the report covers what ran (`stopped` says how much).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from parts_cli.backends.protocol import operator_stop_requested
from parts_cli.catalogue import coordinate_value
from parts_cli.errors import InputError
from parts_cli.policy.residual import ResidualActor
from parts_cli.rollout.composition import action_layout
from parts_cli.rollout.loop import EpisodeResult, RolloutHooks, RolloutMode, Runtime
from parts_cli.rollout.session import Session

DRY_RUN_SEED_BASE = 800_000
EXPLORATION_FLAG_RATIO = 0.5  # flag exploration noise that alone halves local success


@dataclass
class LocalRate:
    """Attempts and verifier successes of one bottleneck in one pass."""

    successes: int = 0
    attempts: int = 0

    def add(self, success: bool) -> None:
        self.attempts += 1
        self.successes += int(success)

    @property
    def rate(self) -> float | None:
        return self.successes / self.attempts if self.attempts else None


@dataclass
class Confusion:
    true_positive: int = 0
    false_positive: int = 0
    false_negative: int = 0
    true_negative: int = 0
    unknown: int = 0  # ground truth not available
    missed_at_budget: int = 0  # of the false negatives: ended by the motion budget

    def add(self, label: bool, truth: bool | None, at_budget: bool = False) -> None:
        if truth is None:
            self.unknown += 1
        elif label and truth:
            self.true_positive += 1
        elif label:
            self.false_positive += 1
        elif truth:
            self.false_negative += 1
            self.missed_at_budget += int(at_budget)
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
    clean: dict[str, LocalRate] = field(default_factory=dict)  # zero residual
    explored: dict[str, LocalRate] | None = None  # zero residual + exploration noise
    explored_episodes: int = 0  # episodes of the exploration pass that ran (a stop cuts it)
    noise: dict[str, float] = field(default_factory=dict)  # contract -> sigma
    constant: dict[str, LocalRate] | None = None  # a fixed residual (`constants`)
    # contract -> coordinate -> value of that fixed residual (action units)
    constants: dict[str, dict[str, float]] = field(default_factory=dict)
    stopped: str | None = None  # how far it got when the robot's operator stopped it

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
            "local_success": {name: vars(rate) for name, rate in self.clean.items()},
            "local_success_with_exploration": (
                None
                if self.explored is None
                else {name: vars(rate) for name, rate in self.explored.items()}
            ),
            "exploration_noise": self.noise,
            "local_success_with_constant": (
                None
                if self.constant is None
                else {name: vars(rate) for name, rate in self.constant.items()}
            ),
            "constant_residual": self.constants,
            "flags": self.flags,
            "stopped": self.stopped,
        }


def dry_run(
    session: Session,
    episodes: int = 5,
    seed_start: int = DRY_RUN_SEED_BASE,
    max_episode_s: float | None = None,
    exploration: bool = False,
    constants: dict[str, dict[str, float]] | None = None,
) -> DryRunReport:
    """Run `episodes` base-policy episodes with the programs and a zero residual.

    `exploration`: then the same seeds again with the contract's exploration noise.
    `constants` (contract -> coordinate -> value, from `constant_residuals`): then the same
    seeds with that fixed residual (a contract not named keeps its zero residual).
    """
    names = [contract.name for contract in session.contracts]
    report = DryRunReport(
        confusion={name: Confusion() for name in names},
        clean={name: LocalRate() for name in names},
        noise={c.name: c.learner.exploration_noise for c in session.contracts},
    )
    for episode in _episodes(session, episodes, seed_start, max_episode_s, exploration=False):
        report.episodes.append(episode)
        for attempt in episode.attempts:
            report.confusion[attempt.contract].add(
                attempt.success, attempt.ground_truth, at_budget=attempt.out_of_budget
            )
            report.clean[attempt.contract].add(attempt.success)
    report.stopped = _stopped(session, "", len(report.episodes), episodes)
    if exploration and report.stopped is None:
        report.explored = {name: LocalRate() for name in names}
        ran = 0
        for episode in _episodes(session, episodes, seed_start, max_episode_s, exploration=True):
            ran += 1
            for attempt in episode.attempts:
                report.explored[attempt.contract].add(attempt.success)
        report.explored_episodes = ran
        report.stopped = _stopped(session, " of the pass with exploration noise", ran, episodes)
    if constants and report.stopped is None:
        report.constants = constants
        report.constant = {name: LocalRate() for name in names}
        actors = constant_actors(session, constants)
        ran = 0
        for episode in _episodes(session, episodes, seed_start, max_episode_s, False, actors):
            ran += 1
            for attempt in episode.attempts:
                report.constant[attempt.contract].add(attempt.success)
        report.stopped = _stopped(session, " of the pass with the constant residual", ran, episodes)
    # Only an episode that ran to its end tells that an entry never fires: one the operator's
    # stop cut short (at t=0, say) is no evidence, and one that never began is none at all.
    finished = sum(1 for episode in report.episodes if episode.end_reason != "stopped")
    for name, matrix in report.confusion.items():
        fired = sum(1 for e in report.episodes for a in e.attempts if a.contract == name)
        if fired == 0 and finished:
            report.flags.append(f"{name}: the entry never fired in {finished} episodes")
        if matrix.disagreements:
            report.flags.append(
                f"{name}: the verifier disagreed with ground truth on {matrix.disagreements} attempts "
                f"({matrix.false_positive} false successes, {matrix.false_negative} missed successes"
                + _budget_note(matrix)
                + ")"
            )
        flag = _exploration_flag(name, report)
        if flag:
            report.flags.append(flag)
    return report


def _episodes(
    session: Session,
    episodes: int,
    seed_start: int,
    max_episode_s: float | None,
    exploration: bool,
    actors: dict[str, ResidualActor] | None = None,
) -> Iterator[EpisodeResult]:
    """One pass over the seeds; the noise draws from its own seeded generator. The robot's
    operator's stop ends the episode in progress between attempts and the pass with it."""
    backend = session.backend
    runtime = Runtime(
        backend,
        session.base_policy,
        session.selector,
        session.bottlenecks(actors, exploration=exploration),
        RolloutMode.train,
        RolloutHooks(should_stop=lambda: operator_stop_requested(backend)),
        np.random.default_rng(seed_start),
        max_episode_s=max_episode_s,
    )
    for index in range(episodes):
        if operator_stop_requested(backend):
            return
        yield runtime.run_episode(seed_start + index)


def _stopped(session: Session, what: str, ran: int, episodes: int) -> str | None:
    """What `DryRunReport.stopped` says once the robot's operator has stopped the pass."""
    if not operator_stop_requested(session.backend):
        return None
    where = f"in episode {ran} of {episodes}" if ran else "before the first episode"
    return (
        f"stopped by the robot's operator {where}{what}: the report covers what ran, every "
        "attempt up to the stop counted"
    )


def constant_residuals(session: Session, specs: list[str]) -> dict[str, dict[str, float]]:
    """`COORD=VALUE` specs -> contract -> coordinate -> value, for every contract whose mask
    holds the coordinate; InputError naming the spec for a malformed one, a coordinate no
    contract corrects, or a value beyond a contract's bound."""
    result: dict[str, dict[str, float]] = {}
    for spec in specs:
        name, value = coordinate_value(spec, "--constant", "right.gripper=-0.25")
        holders = [c for c in session.contracts if name in c.action.mask]
        if not holders:
            masks = "; ".join(f"{c.name}: {', '.join(c.action.mask)}" for c in session.contracts)
            raise InputError(f"--constant {spec}: {name} is in no contract's action mask ({masks})")
        for contract in holders:
            bound = float(contract.action.bounds[name])
            if abs(value) > bound:
                raise InputError(
                    f"--constant {spec}: {value:g} is beyond {contract.name}'s bound of "
                    f"+-{bound:g} on {name}"
                )
            result.setdefault(contract.name, {})[name] = value
    return result


def constant_actors(
    session: Session, constants: dict[str, dict[str, float]]
) -> dict[str, ResidualActor]:
    """Per contract: an actor holding the normalised residual value / bound on its mask."""
    actors = {}
    for contract in session.contracts:
        values = constants.get(contract.name)
        if not values:
            continue
        layout = action_layout(contract, session.spec)
        normalised = [
            values.get(name, 0.0) / bound
            for name, bound in zip(contract.action.mask, layout.bounds, strict=True)
        ]
        actors[contract.name] = ResidualActor.constant(
            session.residual_dims(contract), normalised
        ).eval()
    return actors


def _budget_note(matrix: Confusion) -> str:
    if not matrix.missed_at_budget:
        return ""
    return (
        f", {matrix.missed_at_budget} of them ended by the motion budget while the ground truth "
        "held, before the postcondition had persisted for success.hold_s"
    )


def _exploration_flag(name: str, report: DryRunReport) -> str | None:
    """The flag for a noise that alone cuts local success below EXPLORATION_FLAG_RATIO of it."""
    if report.explored is None:
        return None
    explored = report.explored[name]
    clean = report.clean[name]
    if report.explored_episodes < len(report.episodes):  # a stop cut that pass short
        clean = LocalRate()  # compare the same seeds: the clean pass's first episodes
        for episode in report.episodes[: report.explored_episodes]:
            for attempt in episode.attempts:
                if attempt.contract == name:
                    clean.add(attempt.success)
    if not clean.successes or explored.rate is None or clean.rate is None:
        return None
    if explored.rate >= EXPLORATION_FLAG_RATIO * clean.rate:
        return None
    return (
        f"{name}: exploration noise alone (sigma {report.noise[name]:g} on a zero residual) cuts "
        f"local success from {clean.rate:.0%} ({clean.successes}/{clean.attempts}) to "
        f"{explored.rate:.0%} ({explored.successes}/{explored.attempts}): the learner's first "
        "attempts will mostly fail because of its own noise (learner.exploration_noise)"
    )
