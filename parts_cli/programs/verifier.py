"""Success verifier of one contract: the local reward r_k of an attempt.

Per control step of an attempt:

1. Event gates (`success.gates`) latch the first time they hold.
2. `success.failure` holding ends the attempt with FAILURE.
3. Once every gate has latched, the postcondition must PERSIST for `hold_s`:
   - its physical part (conjuncts over proprioception and scene state) is timed
     on observation time: it must hold continuously;
   - its evidence part (conjuncts reading `success.evidence.signals`, e.g. a
     wrist-camera classifier at 10 Hz) is timed on the evidence's CAPTURE
     timestamps, not on how often a cached value is read. A negative sample
     clears the interval; stale samples (older than `max_age_s`), out-of-order
     samples and samples captured before the physical part held are rejected.
4. The motion budget running out ends the attempt with FAILURE, or UNCERTAIN
   (a human label is requested) when `success.uncertain` holds then.

`at_entry(...)` values are snapshotted in `start()`.
"""

from __future__ import annotations

import math
from typing import Any

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract
from parts_cli.contract.predicate import CompiledExpression, compile_expression
from parts_cli.programs.expressions import resolve_signal, split_conjuncts, take_snapshot
from parts_cli.programs.interfaces import Judgement, Verdict

_CLOCK_SLACK_S = 1e-6  # a capture this far past the observation is still its own


class ContractVerifier:
    """Verifier of one bottleneck: gates, persistence on capture times, failure, budget."""

    def __init__(self, contract: Contract, spec: TaskSpec) -> None:
        success = contract.success

        def compiled(text: str, field: str) -> CompiledExpression:
            return compile_expression(text, spec, contract.arm, contract=contract.name, field=field)

        self.gates = [compiled(text, f"success.gates[{i}]") for i, text in enumerate(success.gates)]
        self.evidence_signals = {
            resolve_signal(name, spec, contract.arm) for name in success.evidence.signals
        }
        conjuncts = [
            compiled(text, "success.postcondition")
            for text in split_conjuncts(success.postcondition)
        ]
        # Physical part: timed on obs.time. Evidence part: timed on capture times.
        self.physical = [c for c in conjuncts if not c.signals & self.evidence_signals]
        self.evidential = [c for c in conjuncts if c.signals & self.evidence_signals]
        self.failure = compiled(success.failure, "success.failure") if success.failure else None
        self.uncertain = (
            compiled(success.uncertain, "success.uncertain") if success.uncertain else None
        )
        self.hold_s = success.hold_s
        self.max_age_s = success.evidence.max_age_s
        self.max_s = contract.budget.max_s
        self.max_steps = contract.budget.max_steps if contract.budget.max_s is None else None
        if self.max_s is not None:  # the runtime's count of the same budget (Bottleneck.max_steps)
            self.max_steps = max(1, round(self.max_s * spec.control_hz))
        self.expressions = [
            *self.gates,
            *conjuncts,
            *(e for e in (self.failure, self.uncertain) if e),
        ]
        self.start_time = 0.0
        self._clear_attempt()

    def _clear_attempt(self) -> None:
        self.snapshot: dict[str, float] = {}
        self.gate_times: list[float | None] = [None] * len(self.gates)
        self.physical_since: float | None = None
        self.positive_first: float | None = None  # capture time of the interval's first positive
        self.positive_last: float | None = None  # capture time of its latest positive
        self.last_capture: float | None = None  # latest accepted capture time
        self.rejected = {
            "stale": 0, "out_of_order": 0, "missing": 0, "before_hold": 0, "future": 0
        }  # fmt: skip
        self.negatives = 0
        self.final: Judgement | None = None

    def start(self, obs: Observation) -> None:
        """An attempt begins: snapshot `at_entry(...)`, clear gates and hold intervals."""
        self._clear_attempt()
        self.start_time = obs.time
        self.snapshot = take_snapshot(self.expressions, obs.signals)

    def verify(self, obs: Observation, steps: int) -> Judgement:
        """The verdict after `steps` executed steps of the attempt (PENDING: keep going)."""
        if self.final is not None:
            return self.final
        self._latch_gates(obs)
        verdict, reason = Verdict.PENDING, ""
        if self.failure is not None and self.failure.truth(obs.signals, self.snapshot):
            verdict, reason = Verdict.FAILURE, f"failure predicate held: {self.failure.source}"
        elif self._postcondition_persisted(obs):
            verdict, reason = Verdict.SUCCESS, f"postcondition held for {self.hold_s:g} s"
        elif self._budget_spent(obs, steps):
            verdict, reason = Verdict.FAILURE, "motion budget spent"
            if self.uncertain is not None and self.uncertain.truth(obs.signals, self.snapshot):
                verdict = Verdict.UNCERTAIN
                reason = f"motion budget spent while `{self.uncertain.source}` holds"
        judgement = Judgement(verdict, self._evidence(obs, steps), reason)
        if verdict is not Verdict.PENDING:
            self.final = judgement
        return judgement

    def _latch_gates(self, obs: Observation) -> None:
        for index, gate in enumerate(self.gates):
            if self.gate_times[index] is None and gate.truth(obs.signals, self.snapshot):
                self.gate_times[index] = obs.time

    def _postcondition_persisted(self, obs: Observation) -> bool:
        """Physical part held `hold_s` on obs.time and evidence `hold_s` on capture times."""
        gates_done = all(time is not None for time in self.gate_times)
        if not gates_done or not all(c.truth(obs.signals, self.snapshot) for c in self.physical):
            self.physical_since = None
            self.positive_first = self.positive_last = None
            return False
        if self.physical_since is None:
            self.physical_since = obs.time
        physical_ok = obs.time - self.physical_since >= self.hold_s
        if not self.evidential:
            return physical_ok
        self._read_evidence(obs)
        if self.positive_first is None or self.positive_last is None:
            return False
        evidence_ok = self.positive_last - self.positive_first >= self.hold_s
        fresh = obs.time - self.positive_last <= self.max_age_s
        return physical_ok and evidence_ok and fresh

    def _read_evidence(self, obs: Observation) -> None:
        """Take the evidence sample of this observation into the positive interval, or reject it."""
        names = set().union(*(c.signals for c in self.evidential)) & self.evidence_signals
        capture = min(obs.signal_times.get(name, -math.inf) for name in names)
        if capture == self.last_capture:
            return  # the same sample read again: it says nothing new
        if self.last_capture is not None and capture < self.last_capture:
            self.rejected["out_of_order"] += 1
            return
        if capture == -math.inf:
            self.rejected["missing"] += 1
            return
        if capture > obs.time + _CLOCK_SLACK_S:  # from the future: a clock fault, never kept
            self.rejected["future"] += 1
            return
        if obs.time - capture > self.max_age_s:
            self.rejected["stale"] += 1
            return
        self.last_capture = capture
        if self.physical_since is not None and capture < self.physical_since:
            self.rejected["before_hold"] += 1
            return
        if not all(c.truth(obs.signals, self.snapshot) for c in self.evidential):
            self.negatives += 1
            self.positive_first = self.positive_last = None
            return
        gap_too_long = (
            self.positive_last is not None and capture - self.positive_last > self.max_age_s
        )
        if self.positive_first is None or gap_too_long:
            self.positive_first = capture
        self.positive_last = capture

    def _budget_spent(self, obs: Observation, steps: int) -> bool:
        """Spent by the clock or by the step count, whichever comes first: the runtime ends the
        attempt at the step count, so the verifier judges it (and asks about `uncertain`) there
        too, never leaving it to the runtime's plain budget failure."""
        by_clock = self.max_s is not None and obs.time - self.start_time >= self.max_s
        return by_clock or (self.max_steps is not None and steps >= self.max_steps)

    def _evidence(self, obs: Observation, steps: int) -> dict[str, Any]:
        """What the verifier saw, for human review and dry-run timelines."""
        first, last = self.positive_first, self.positive_last
        return {
            "elapsed_s": obs.time - self.start_time,
            "steps": steps,
            "gates": {
                gate.source: time for gate, time in zip(self.gates, self.gate_times, strict=True)
            },
            "physical_held_s": None
            if self.physical_since is None
            else obs.time - self.physical_since,
            "evidence_held_s": None if first is None or last is None else last - first,
            "last_capture": self.last_capture,
            "rejected": dict(self.rejected),
            "negatives": self.negatives,
            "at_entry": dict(self.snapshot),
            "signals": {
                name: obs.signals[name]
                for c in self.expressions
                for name in sorted(c.signals)
                if name in obs.signals
            },
        }
