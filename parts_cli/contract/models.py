"""Pydantic models of a contract. The JSON Schema for editors is generated from these.

Expressions (`when`, `postcondition`, ...) are strings in the predicate language of
`parts_cli.contract.predicate`; they are parsed and checked, never evaluated as Python.
"""

from __future__ import annotations

import enum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat

from parts_cli.catalogue import MAX_EPISODE_S

Expression = str  # a predicate-language expression, see parts_cli.contract.predicate

# Upper bounds of the sizes and durations the runtime turns into step counts, loops or
# allocations: generous for any real bottleneck, far below what would overflow or exhaust memory.
MAX_ATTEMPT_S = MAX_EPISODE_S  # one attempt's motion budget: 10 minutes of robot time at most
MAX_STEPS = 100_000  # control steps of one attempt, primitive or reset (about 55 min at 30 Hz)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)


class Entry(_Strict):
    """Where an attempt may start: the entry set E_k."""

    when: Expression
    """Entry predicate over the task's signals, e.g. `gripper.opening > 0.8 and wrist.brick_centered`."""
    frames: int = Field(default=3, ge=1, le=1000, strict=True)
    """Consecutive qualifying observations required before the bottleneck activates."""


class Action(_Strict):
    """What the residual may change: mask M_k, bounds B_k, command constraints C."""

    mask: list[str]
    """Correctable action coordinates by name (e.g. `right.gripper`); all others follow the base."""
    bounds: dict[str, StrictFloat]
    """Per masked coordinate, the residual bound B_k in the coordinate's own unit (m, rad, or normalised)."""
    clip: dict[str, tuple[StrictFloat, StrictFloat]] = Field(default_factory=dict)
    """Command clip range [low, high] per coordinate, applied after the residual is added."""
    smoothing: float = Field(default=0.0, ge=0.0, lt=1.0, strict=True)
    """Temporal smoothing of residual rows, exponential: u_t = s * u_{t-1} + (1 - s) * u_raw (0 = none)."""


class Evidence(_Strict):
    """Freshness rules for slow evidence (image-derived signals)."""

    signals: list[str] = Field(default_factory=list)
    """Signals whose capture timestamps decide persistence (e.g. `wrist.brick_held`)."""
    max_age_s: float = Field(default=0.25, gt=0.0, strict=True)
    """Evidence older than this (robot time minus capture time) is stale and ignored."""


class Success(_Strict):
    """The outcome criterion phi_k and how it is judged."""

    postcondition: Expression
    """Must hold (and persist `hold_s`) for success, e.g. `ee.z - at_entry(ee.z) >= 5 cm and wrist.brick_held`."""
    gates: list[Expression] = Field(default_factory=list)
    """Event gates: each must have been true at some step of the attempt before the postcondition is tested."""
    hold_s: float = Field(default=0.0, ge=0.0, le=MAX_ATTEMPT_S, strict=True)
    """Persistence: the postcondition must hold for this long, measured on evidence capture times."""
    evidence: Evidence = Field(default_factory=Evidence)
    """Freshness of the evidence behind the postcondition."""
    failure: Expression | None = None
    """Optional early failure predicate (e.g. the object fell); ends the attempt with failure."""
    uncertain: Expression | None = None
    """When this holds at the attempt's end, the verdict is uncertain and a human label is requested."""


class Budget(_Strict):
    """Motion budget of one attempt; the attempt ends with failure when it runs out."""

    max_s: float | None = Field(default=None, gt=0.0, le=MAX_ATTEMPT_S, strict=True)
    """Seconds of robot time per attempt."""
    max_steps: int | None = Field(default=None, gt=0, le=MAX_STEPS, strict=True)
    """Control steps per attempt (used when `max_s` is not given)."""


class ResetStep(_Strict):
    """One call of a backend motion primitive."""

    primitive: str
    """Primitive name from the backend's catalogue (`move_ee_to`, `open`, `close`, `hold`, `lower_until_contact`)."""
    args: dict[str, Expression | StrictFloat] = Field(default_factory=dict)
    """Arguments; expressions may use signals and `at_entry(...)`, e.g. `z: at_entry(ee.z)`."""
    max_steps: int = Field(default=120, gt=0, le=MAX_STEPS, strict=True)
    """Step budget of this primitive; exceeding it is a reported reset failure."""


class Fallback(str, enum.Enum):
    human = "human"
    """Ask a person to restore the scene (the simulated human in sim)."""
    restage = "restage"
    """Ask the backend to restage the subtask's entry state."""
    stop = "stop"
    """Stop the run, everything saved."""


class Reset(_Strict):
    """How the next attempt is prepared."""

    after_success: list[ResetStep] = Field(default_factory=list)
    """Training only: steps that undo a success (e.g. lower to the grasp height, open)."""
    after_failure: list[ResetStep] = Field(default_factory=list)
    """Steps after a failure before retrying in place (e.g. open)."""
    retry_in_place: bool = Field(default=True, strict=True)
    """After a failure, retry without restaging while the entry conditions still hold."""
    max_retries: int = Field(default=3, ge=0, le=100, strict=True)
    """Consecutive in-place retries before restaging."""
    budget_steps: int = Field(default=600, gt=0, le=MAX_STEPS, strict=True)
    """Total step budget of one reset; exceeding it is a reset failure."""
    fallback: Fallback = Fallback.restage
    """What to do when the reset program fails or the entry no longer holds."""


class Evaluation(_Strict):
    """Full-task evaluation behaviour."""

    handoff: Literal["base", "stop"] = "base"
    """After a verified success control returns to the base policy (`base`; no training reset runs), or the episode ends (`stop`)."""
    on_failure: Literal["base", "stop"] = "base"
    """After a failed attempt in evaluation the base policy continues (`base`; it may re-enter), or the episode ends (`stop`)."""


class LabelsMode(str, enum.Enum):
    auto = "auto"
    """The verifier's labels are used as they are."""
    review = "review"
    """A human reviews every verifier label (and may override it)."""


class Learner(_Strict):
    """TD3+BC learner settings for this bottleneck. Defaults follow the paper."""

    lambda_q: float = Field(default=1.0, ge=0.0, strict=True)
    """lambda_Q: weight of the critic value in the actor loss."""
    lambda_plus: float = Field(default=2.5, ge=0.0, strict=True)
    """lambda_+: BC weight towards executed residuals of successful attempts."""
    lambda_minus: float = Field(default=0.1, ge=0.0, strict=True)
    """lambda_-: penalty weight on residuals of failed attempts."""
    bc_q_filter: bool = Field(default=False, strict=True)
    """Clone a successful attempt's residual only where the critic values it above the actor's own (Nair et al.'s Q-filter); off: every success, as in the paper."""
    reference_dropout: float = Field(default=0.3, ge=0.0, le=1.0, strict=True)
    """Fraction of each batch whose nominal chunk is zeroed."""
    exploration_noise: float = Field(default=0.3, ge=0.0, strict=True)
    """Std of Gaussian noise added to the normalised residual before clipping."""
    exploration_correlation_s: float = Field(default=0.0, ge=0.0, strict=True)
    """Correlation time tau (s) of the exploration noise, drawn once per residual chunk: AR(1) across an attempt's chunks with rho = exp(-chunk duration / tau); 0 = independent chunks."""
    target_noise: float = Field(default=0.2, ge=0.0, strict=True)
    """Std of target policy smoothing noise."""
    target_noise_clip: float = Field(default=0.5, ge=0.0, strict=True)
    """Clip of the target policy noise."""
    gamma: float = Field(default=0.99, gt=0.0, le=1.0, strict=True)
    """Per-step discount; a chunk bootstraps with gamma^n, n the control steps it ran (C when whole chunks run)."""
    tau: float = Field(default=0.005, gt=0.0, le=1.0, strict=True)
    """Polyak rate of the target networks."""
    policy_delay: int = Field(default=2, ge=1, le=100, strict=True)
    """Critic updates per actor update."""
    batch_size: int = Field(default=256, ge=1, le=65_536, strict=True)
    """Minibatch size."""
    learning_rate: float = Field(default=3e-4, gt=0.0, strict=True)
    """Adam learning rate of actor and critics."""
    hidden: int = Field(default=256, ge=1, le=4096, strict=True)
    """Width of the hidden layers."""
    updates_per_attempt: int = Field(default=32, ge=0, le=10_000, strict=True)
    """Gradient updates after each recorded attempt."""
    warmup_attempts: int = Field(default=8, ge=0, le=10_000, strict=True)
    """Attempts collected before the first update."""


class Compose(_Strict):
    """How this contract composes with the task's other contracts."""

    requires: list[str] = Field(default_factory=list)
    """Contracts (by name) that must have succeeded, in order, before this one may start."""
    alternatives: str | None = Field(default=None, pattern=r"^[a-z][a-z0-9_]*$")
    """Group name: of contracts in one group whose entries hold, the highest `priority` is chosen."""
    priority: int = Field(default=0, strict=True)
    """Priority within an alternatives group (higher wins)."""
    recurs: bool = Field(default=False, strict=True)
    """The bottleneck activates again at every new entry (one grasp per brick)."""


class Contract(_Strict):
    """One bottleneck subtask: where it starts, what RL may change, what success is, how to reset."""

    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    """Contract name (lower snake case); the residual, replay and checkpoints are keyed by it."""
    task: str
    """Task this bottleneck belongs to (e.g. `lego_sort`)."""
    subtask: str
    """The task's subtask this bottleneck targets (the backend restages and judges it)."""
    arm: str
    """Arm whose signals bare names refer to (`gripper.opening` means `<arm>.gripper.opening`)."""
    description: str = ""
    """Free text for people."""
    entry: Entry
    """Where an attempt may start (entry set E_k)."""
    action: Action
    """What the residual may change (mask M_k, bounds B_k, clip ranges, smoothing)."""
    success: Success
    """What counts as success (postcondition phi_k, gates, persistence, evidence)."""
    budget: Budget
    """Motion budget of one attempt."""
    reset: Reset = Field(default_factory=Reset)
    """How the next attempt is prepared after a verdict (training only)."""
    evaluation: Evaluation = Field(default_factory=Evaluation)
    """What happens after the attempt in full-task evaluation."""
    labels: LabelsMode = LabelsMode.auto
    """`auto`, or `review`: a human reviews the verifier's labels."""
    learner: Learner = Field(default_factory=Learner)
    """Optional TD3+BC overrides; every default follows the paper."""
    compose: Compose = Field(default_factory=Compose)
    """How this contract composes with the task's other contracts (chains, alternatives, recurrence)."""
