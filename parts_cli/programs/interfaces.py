"""The three program interfaces. Generated files and agents' files implement these.

Each program is constructed as `Program(contract, spec)` (contract: `Contract`,
spec: `TaskSpec`); they run beside the control loop and never command motors,
except the reset program through the backend's motion primitives.

How the runtime calls them (one attempt of bottleneck k):

    selector.select(obs) every step while none is active -> "k" (latched from then on)
    verifier.start(obs); reset_program.start(obs)          at the attempt's first step
    verifier.verify(obs, steps) every step                 until a verdict is not PENDING
    selector.attempt_ended("k", success)
    training: reset_program.reset(backend, obs, success, retries, entry_holds)
              then, when the result is ok, selector.rearm("k")
    evaluation: a success hands control back to the base policy (no reset program)

Files in `contracts/<name>/`: `selector.py` defines `ContractSelector` (the entry
selector of that one contract; the task-level selector composes them),
`verifier.py` defines `ContractVerifier`, `reset.py` defines `ContractReset`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from parts_cli.backends.protocol import Backend, Observation


class Verdict(str, enum.Enum):
    PENDING = "pending"  # no verdict yet: keep going
    SUCCESS = "success"
    FAILURE = "failure"
    UNCERTAIN = "uncertain"  # ask a human for the label


@dataclass
class Judgement:
    verdict: Verdict
    evidence: dict[str, Any] = field(default_factory=dict)
    reason: str = ""


@dataclass
class ResetResult:
    ok: bool  # the scene is ready for the next attempt
    action: str  # "retry", "restage", "human", "none"
    steps: int = 0
    message: str = ""


@runtime_checkable
class Selector(Protocol):
    """Decides g_t: which bottleneck is active, or None for the base policy."""

    def reset(self) -> None:
        """A new episode begins."""
        ...

    def select(self, obs: Observation) -> str | None:
        """Called every control step while no bottleneck is active; a name activates it."""
        ...

    def attempt_ended(self, name: str, success: bool) -> None:
        """The attempt of bottleneck `name` ended; the selector re-arms and advances chains."""
        ...

    def rearm(self, name: str) -> None:
        """Training: a reset put the scene back at `name`'s entry (retry in place, restage,
        human). The entry may activate again after its frames although it never went
        false, and whatever `name` requires counts as done."""
        ...


@runtime_checkable
class Verifier(Protocol):
    """Produces the local reward r_k of one attempt."""

    def start(self, obs: Observation) -> None:
        """An attempt begins: take the `at_entry(...)` snapshots, clear the hold interval."""
        ...

    def verify(self, obs: Observation, steps: int) -> Judgement:
        """Called every control step of the attempt; `steps` executed so far."""
        ...


@runtime_checkable
class ResetProgram(Protocol):
    """Prepares the next attempt after a verdict, with the backend's motion primitives."""

    def start(self, obs: Observation) -> None:
        """An attempt begins: record the `at_entry(...)` values its reset steps use."""
        ...

    def reset(
        self, backend: Backend, obs: Observation, success: bool, retries: int, entry_holds: bool
    ) -> ResetResult:
        """`retries`: failed attempts retried in place so far; `entry_holds`: entry predicate now."""
        ...
