"""The runtime loop: one generic implementation for training, dry runs and evaluation.

    every step:   no attempt active -> g_t = selector.select(obs); a name starts an attempt
    every E steps: query the base -> A-bar (C, A), z (an attempt starts on the chunk in
                  flight; only noise steering queries afresh at an entry)
    active k:     a_t = clip(a-bar_t + B_k * M_k * u_t); otherwise a_t = a-bar_t
    attempt ends: verifier verdict (uncertain -> human label) or motion budget
      train: reset program (retry in place / restage / human), the base continues
      eval:  hand back to the base policy (no reset; it re-plans at once if the attempt
             changed a command, else its chunk runs on), so a zero residual is the base alone

Only `backend.step` time is charged to the rollout budget: the robot is then commanded by
a policy (the base's approach included); resets, human waits and learner updates are not.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from parts_cli.backends.protocol import Backend, Observation, TaskReport
from parts_cli.errors import PartsRuntimeError, RobotFault
from parts_cli.policy.protocol import BaseChunk, BasePolicy
from parts_cli.programs.interfaces import Selector, Verdict
from parts_cli.replay import AttemptRecord
from parts_cli.rollout.attempt import Attempt, Bottleneck
from parts_cli.rollout.composition import is_finite
from parts_cli.rollout.labels import (
    DEADLINE_LABEL,
    GUARD_LABEL,
    Label,
    budget_label,
    link_label,
    resolve_label,
)
from parts_cli.rollout.resets import restage, training_reset
from parts_cli.safety import ResetFailureLimit, current_command


class RolloutMode(str, enum.Enum):
    train = "train"  # training resets after every attempt, restaging for local practice
    eval = "eval"  # a verified success hands control back to the base; no resets


class ChargedBudget(Protocol):
    """The rollout budget the loop charges robot time to."""

    @property
    def exhausted(self) -> bool: ...

    def charge(self, seconds: float) -> None: ...


@dataclass
class TimelineEvent:
    time: float  # robot time (s) since the episode began, counting only policy steps
    kind: str  # "entry", "verdict", "reset", "restage", "human", "end"
    contract: str
    detail: str = ""


@dataclass
class AttemptSummary:
    """What every caller sees of a finished attempt."""

    contract: str
    success: bool
    source: str  # verifier, human, override, budget, guard
    verdict: str  # the verifier's own verdict
    reason: str
    steps: int
    start_s: float
    end_s: float
    ground_truth: bool | None  # backend.ground_truth(subtask, arm) at the verdict
    episode_seed: int
    out_of_budget: bool = False  # the attempt had run its whole motion budget
    group: str | None = None  # backend.ground_truth_group(subtask, arm) at the entry, if it has one


@dataclass
class RolloutHooks:
    """Where the loop reports to its caller (all optional)."""

    on_attempt: Callable[[AttemptSummary, AttemptRecord | None], None] | None = None
    should_stop: Callable[[], bool] | None = None  # checked between attempts
    budget: ChargedBudget | None = None
    record: bool = False  # build AttemptRecords (replay) for `on_attempt`
    approach_timeout_s: float | None = None  # train: restage when no entry fires this long


@dataclass
class EpisodeResult:
    seed: int
    steps: int
    charged_s: float
    end_reason: str  # "deadline", "budget", "stopped", "task_complete", "restage_impossible", ...
    report: TaskReport
    attempts: list[AttemptSummary] = field(default_factory=list)
    events: list[TimelineEvent] = field(default_factory=list)


@dataclass
class _Episode:
    seed: int
    obs: Observation
    chunk: BaseChunk | None = None
    cursor: int = 0  # next row of the chunk to execute
    attempt: Attempt | None = None
    last_command: np.ndarray | None = None
    steps: int = 0
    elapsed: float = 0.0  # charged robot time of this episode
    idle_since: float = 0.0  # elapsed when the last attempt ended (or the scene was restaged)
    last_bottleneck: str | None = None
    attempt_group: str | None = None
    retries: dict[str, int] = field(default_factory=dict)
    ended: str | None = None
    result_attempts: list[AttemptSummary] = field(default_factory=list)
    events: list[TimelineEvent] = field(default_factory=list)

    def event(self, kind: str, contract: str = "", detail: str = "") -> None:
        self.events.append(TimelineEvent(round(self.elapsed, 3), kind, contract, detail))


class Runtime:
    """Runs episodes of the base policy with the bottlenecks' residuals switched in."""

    def __init__(
        self,
        backend: Backend,
        base_policy: BasePolicy,
        selector: Selector,
        bottlenecks: dict[str, Bottleneck],
        mode: RolloutMode,
        hooks: RolloutHooks | None = None,
        rng: np.random.Generator | None = None,
        max_episode_s: float | None = None,
    ) -> None:
        self.backend = backend
        self.base = base_policy
        self.selector = selector
        self.bottlenecks = bottlenecks
        self.mode = mode
        self.hooks = hooks or RolloutHooks()
        self.rng = rng or np.random.default_rng(0)
        self.max_episode_s = max_episode_s or backend.spec.deadline_s or 150.0
        self.dt = 1.0 / backend.spec.control_hz
        # A robot's configuration may stop the run after reset failures in a row (the sim has none).
        safety = getattr(backend, "safety", None)
        self.reset_failure_limit = ResetFailureLimit(
            getattr(safety, "max_consecutive_reset_failures", None) or 0
        )
        # A backend may label what an attempt acts on from its ground truth (the sim: the
        # brick's size), so that local success can be split by it; the protocol does not ask it.
        self._group_of: Callable[[str, str], str | None] | None = getattr(
            backend, "ground_truth_group", None
        )

    def run_episode(self, seed: int) -> EpisodeResult:
        """One episode from the task's initial state until the deadline, budget or a stop."""
        episode = _Episode(seed=seed, obs=self.backend.reset(seed))
        episode.last_command = current_command(self.backend, episode.obs)
        self.base.reset()
        reseed = getattr(self.base, "reseed", None)
        if reseed is not None:  # the same seed draws the same base noise (paired comparisons)
            reseed(seed)
        self.selector.reset()
        for index, bottleneck in enumerate(self.bottlenecks.values()):
            bottleneck.seed_restages(seed * 1000 + index * 200)
        try:
            while (reason := self._end_reason(episode)) is None:
                if episode.attempt is None:
                    name = self.selector.select(episode.obs)
                    if name is not None:
                        self._begin_attempt(episode, name)
                    elif self._approach_timed_out(episode):
                        self._restage(episode)
                        continue
                if episode.chunk is None or episode.cursor >= self.base.execute_steps:
                    self._query(episode)
                self._step(episode)
                if episode.attempt is not None:
                    self._judge(episode)
        except RobotFault as error:  # a driver's fault, a lost link: nothing more reaches it
            if episode.attempt is not None:  # failed, never a success; recorded, then the error
                self._finish_attempt(episode, link_label(error), link_lost=True)
            raise
        episode.event("end", detail=reason)
        return EpisodeResult(
            seed=seed,
            steps=episode.steps,
            charged_s=episode.elapsed,
            end_reason=reason,
            report=self.backend.task_report(),
            attempts=episode.result_attempts,
            events=episode.events,
        )

    def _end_reason(self, episode: _Episode) -> str | None:
        budget = self.hooks.budget
        if episode.ended is not None:
            return episode.ended
        if budget is not None and budget.exhausted:
            return "budget"  # an attempt still running is abandoned, never recorded
        if episode.elapsed >= self.max_episode_s - 1e-9:
            if episode.attempt is None:
                return "deadline"
            if self.mode == RolloutMode.eval:  # the task's deadline cuts the attempt: a failure
                self._finish_attempt(episode, DEADLINE_LABEL)
                return "deadline"
            # training: the attempt runs to its verdict or motion budget first
        if episode.attempt is None:
            if self.hooks.should_stop is not None and self.hooks.should_stop():
                return "stopped"
            if episode.steps % round(1.0 / self.dt) == 0 and self.backend.task_report().success:
                return "task_complete"
        return None

    def _approach_timed_out(self, episode: _Episode) -> bool:
        """Training: the base has not reached an entry for `approach_timeout_s` of policy time."""
        timeout = self.hooks.approach_timeout_s
        return (
            self.mode == RolloutMode.train
            and timeout is not None
            and episode.elapsed - episode.idle_since >= timeout
        )

    def _restage(self, episode: _Episode) -> None:
        name = episode.last_bottleneck or next(iter(self.bottlenecks))
        outcome = restage(self.backend, self.base, self.selector, self.bottlenecks[name])
        episode.obs, episode.chunk, episode.idle_since = outcome.obs, None, episode.elapsed
        episode.last_command = current_command(self.backend, episode.obs)  # hold here, not before
        for kind, detail in outcome.events:
            episode.event(kind, name, f"no entry for {self.hooks.approach_timeout_s:g} s: {detail}")
        episode.ended = outcome.end_reason

    def _begin_attempt(self, episode: _Episode, name: str) -> None:
        bottleneck = self.bottlenecks[name]
        bottleneck.verifier.start(episode.obs)
        bottleneck.reset.start(episode.obs)
        contract = bottleneck.contract
        group_of = self._group_of
        episode.attempt_group = group_of(contract.subtask, contract.arm) if group_of else None
        episode.attempt = Attempt(
            bottleneck=bottleneck,
            start_time=episode.elapsed,
            max_steps=bottleneck.max_steps(self.backend.spec.control_hz),
            rng=self.rng,
            chunk_s=self.base.execute_steps * self.dt,
        )
        in_flight = episode.chunk is not None and episode.cursor < self.base.execute_steps
        if in_flight and bottleneck.noise_bound is None:
            # The residual corrects the chunk in flight from its current row on (paper eq. 1:
            # the nominal action plus the active bottleneck's residual); the base keeps its own
            # query schedule, so a zero residual is the base alone, action for action.
            episode.attempt.new_chunk(episode.chunk, episode.obs, episode.cursor)  # type: ignore[arg-type]
        else:  # the schedule's query is due now, or noise steering picks a fresh query's x_0
            episode.chunk = None
        episode.event("entry", name)

    def _query(self, episode: _Episode) -> None:
        episode.chunk = self.base.infer(episode.obs)
        episode.cursor = 0
        if episode.attempt is not None:
            episode.attempt.new_chunk(episode.chunk, episode.obs)
            noise = episode.attempt.steering_noise()
            if noise is not None:  # DSRL: the chunk the base generates from the chosen x_0
                episode.chunk = self.base.infer(episode.obs, noise=noise)

    def _step(self, episode: _Episode) -> None:
        assert episode.chunk is not None
        command: np.ndarray | None = episode.chunk.actions[episode.cursor]
        if episode.attempt is not None:
            command = episode.attempt.command(command, episode.cursor)  # type: ignore[arg-type]
        if command is None or not is_finite(command):
            if episode.attempt is not None:
                episode.attempt.failed_by_guard = True
                episode.attempt.corrected = True  # a hold is not the base's row: it re-plans
            if episode.last_command is None and episode.steps == 0:
                raise PartsRuntimeError(
                    "the base policy's first action is not finite; nothing to hold"
                )
            command = episode.last_command  # hold: NaN never reaches the backend
        if command is None:  # a reset moved the robot to a pose it does not report: send nothing
            episode.obs, charged = self.backend.observe(), self.dt
        else:
            before = self.backend.robot_time()
            episode.obs = self.backend.step(command)
            charged = max(self.backend.robot_time() - before, 0.0) or self.dt
        episode.last_command = command
        episode.cursor += 1
        episode.steps += 1
        episode.elapsed += charged
        if self.hooks.budget is not None:
            self.hooks.budget.charge(charged)
        if episode.attempt is not None:
            episode.attempt.executed()

    def _judge(self, episode: _Episode) -> None:
        attempt = episode.attempt
        assert attempt is not None
        contract = attempt.bottleneck.contract
        evidence: dict[str, Any] = {}
        if attempt.failed_by_guard:
            label = GUARD_LABEL
        else:
            judgement = attempt.bottleneck.verifier.verify(episode.obs, attempt.steps)
            evidence = dict(judgement.evidence)
            if judgement.verdict != Verdict.PENDING:
                label = resolve_label(judgement, contract, self.backend.human)
            elif attempt.out_of_budget:
                label = budget_label(contract, self.backend.human, evidence)
            else:
                return
        self._finish_attempt(episode, label)

    def _finish_attempt(self, episode: _Episode, label: Label, link_lost: bool = False) -> None:
        """Record the attempt's verdict; then (not after a lost link) hand back or reset."""
        attempt = episode.attempt
        assert attempt is not None
        bottleneck = attempt.bottleneck
        contract = bottleneck.contract
        truth = None if link_lost else self.backend.ground_truth(contract.subtask, contract.arm)
        self.selector.attempt_ended(bottleneck.name, label.success)
        summary = AttemptSummary(
            contract=bottleneck.name,
            success=label.success,
            source=label.source,
            verdict=label.verdict,
            reason=label.reason,
            steps=attempt.steps,
            start_s=attempt.start_time,
            end_s=episode.elapsed,
            ground_truth=truth,
            episode_seed=episode.seed,
            out_of_budget=attempt.out_of_budget,
            group=episode.attempt_group,
        )
        meta = {"episode_seed": episode.seed, "verdict": label.verdict, "reason": label.reason}
        meta.update({"ground_truth": truth, "steps": attempt.steps})
        if episode.attempt_group is not None:
            meta["ground_truth_group"] = episode.attempt_group
        record = attempt.record(label.success, label.source, meta) if self.hooks.record else None
        episode.attempt = None
        if (
            self.mode == RolloutMode.train
            or attempt.corrected
            or bottleneck.noise_bound is not None
        ):
            # Resets move the robot, a corrected attempt left it off the path the chunk in
            # flight was planned for, and a steered chunk is not the base's own: the base
            # re-plans from here. An attempt that sent only the base's actions changes nothing.
            episode.chunk = None
        episode.idle_since, episode.last_bottleneck = episode.elapsed, bottleneck.name
        episode.result_attempts.append(summary)
        episode.event(
            "verdict", bottleneck.name, f"{label.verdict} -> {label.success} ({label.source})"
        )
        if self.hooks.on_attempt is not None:
            self.hooks.on_attempt(summary, record)
        if link_lost:
            return
        if self.mode == RolloutMode.eval:  # the contract's evaluation section: hand back, or end
            rule = bottleneck.contract.evaluation
            if (rule.handoff if label.success else rule.on_failure) == "stop":
                episode.ended = "handoff_stop" if label.success else "failure_stop"
        if self.mode == RolloutMode.train:
            outcome = training_reset(
                self.backend,
                self.base,
                self.selector,
                bottleneck,
                episode.obs,
                label.success,
                episode.retries,
            )
            episode.obs = outcome.obs
            episode.last_command = current_command(self.backend, episode.obs)  # it moved
            for kind, detail in outcome.events:
                episode.event(kind, bottleneck.name, detail)
            episode.ended = outcome.end_reason
            if self.reset_failure_limit.record(outcome.program_ok):
                episode.ended = "reset_failures"
                episode.event("end", bottleneck.name, self.reset_failure_limit.message())
