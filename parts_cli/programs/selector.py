"""Entry selector of one contract: the policy selector's per-bottleneck part.

The entry predicate (`entry.when`) must hold for `entry.frames` consecutive
observations before the bottleneck activates. Once active it stays LATCHED until
the runtime reports the attempt's end (the verifier's verdict or the motion
budget): entry conditions such as "gripper open" stop holding the moment the
residual acts, so they must not end the attempt. After an attempt the selector
re-arms only when the entry has gone false and then true again (or when the
runtime says the scene was put back at the entry, `rearm`). A recurring contract
activates again at every new entry; a non-recurring one at most until its first
success of the episode.

    frames:  entry  F T T T . . . . . . F F T T T
    count:          0 1 2 3
    select:               k k k k k k (latched until attempt_ended)
                                        armed again ^   ^ k
"""

from __future__ import annotations

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract
from parts_cli.contract.predicate import compile_expression


class ContractSelector:
    """Selector of one bottleneck: returns its name once the entry held `frames` times."""

    def __init__(self, contract: Contract, spec: TaskSpec) -> None:
        self.name = contract.name
        self.entry = compile_expression(
            contract.entry.when, spec, contract.arm, contract=contract.name, field="entry.when"
        )
        self.frames = contract.entry.frames
        self.recurs = contract.compose.recurs
        # A gap longer than this between observations breaks the consecutive count
        # (frames during another bottleneck's attempt were not seen by this one).
        self.max_gap_s = 1.5 / spec.control_hz
        self.reset()

    def reset(self) -> None:
        """A new episode begins: forget counts, latches and successes."""
        self.count = 0
        self.active = False  # latched: an attempt of this bottleneck is running
        self.armed = True  # the entry may activate (it went false since the last attempt)
        self.succeeded = False  # a success of this bottleneck in this episode
        self.last_time: float | None = None

    def entry_holds(self, obs: Observation) -> bool:
        """The entry predicate on this observation alone (no frame counting)."""
        return self.entry.truth(obs.signals)

    def select(self, obs: Observation) -> str | None:
        """This bottleneck's name while it is (or becomes) active, else None."""
        if self.active:
            return self.name
        if self.succeeded and not self.recurs:
            return None
        holds = self.entry_holds(obs)
        self._count_frame(obs.time, holds)
        if not holds:
            self.armed = True
            return None
        if self.armed and self.count >= self.frames:
            self.active = True
            return self.name
        return None

    def _count_frame(self, time: float, holds: bool) -> None:
        """Count consecutive qualifying observations; a gap in time restarts the count."""
        contiguous = self.last_time is not None and 0.0 <= time - self.last_time <= self.max_gap_s
        self.last_time = time
        if not holds:
            self.count = 0
        elif contiguous and self.armed:
            self.count += 1
        else:
            self.count = 1 if self.armed else 0

    def attempt_ended(self, name: str, success: bool) -> None:
        """The attempt ended: unlatch, and wait for the entry to go false before re-arming."""
        if name != self.name:
            return
        self.active = False
        self.armed = False
        self.count = 0
        self.succeeded = self.succeeded or success

    def rearm(self, name: str) -> None:
        """The scene was put back at this entry (retry in place, restage, human): count afresh."""
        if name != self.name:
            return
        self.active = False
        self.armed = True
        self.count = 0
        self.succeeded = False
        self.last_time = None
