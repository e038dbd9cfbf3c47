"""Reset program of one contract: prepares the next attempt with motion primitives.

After a success: run `reset.after_success` (e.g. lower the brick to the grasp
height, open, move back), then the next attempt starts in place ("retry"); with
no such steps the success changed the scene and it is restaged.
After a failure: run `reset.after_failure` (e.g. open), then

    retry in place   if retry_in_place and the entry holds and retries < max_retries
    otherwise        the fallback: restage (backend.restage), human
                     (backend.human.restore_scene) or stop (not ok)

Step arguments are expressions over the current signals and the attempt's
`at_entry(...)` snapshot (taken in `start()`), e.g. `z: at_entry(ee.z)`. Each
primitive has its own `max_steps`; the whole reset has `budget_steps`. A primitive
that fails, or a budget that runs out, is a reported failure (ok=False), never
an exception.
"""

from __future__ import annotations

from parts_cli.backends.protocol import Backend, Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract, Fallback, ResetStep
from parts_cli.contract.predicate import CompiledExpression, compile_expression
from parts_cli.programs.expressions import take_snapshot
from parts_cli.programs.interfaces import ResetResult


class ContractReset:
    """Reset program of one bottleneck: the retry-or-reset rule over backend primitives."""

    def __init__(self, contract: Contract, spec: TaskSpec) -> None:
        self.contract = contract
        self.rule = contract.reset
        self.entry = compile_expression(
            contract.entry.when, spec, contract.arm, contract=contract.name, field="entry.when"
        )
        self.args: dict[str, dict[str, CompiledExpression]] = {}
        for phase in ("after_success", "after_failure"):
            for index, step in enumerate(getattr(self.rule, phase)):
                self.args[f"{phase}[{index}]"] = {
                    key: compile_expression(
                        value,
                        spec,
                        contract.arm,
                        contract=contract.name,
                        field=f"reset.{phase}[{index}].args.{key}",
                    )
                    for key, value in step.args.items()
                    if isinstance(value, str)
                }
        self.seed = 0  # restage seeds: seed, seed + 1, ... (the runtime may set it)
        self.restages = 0
        self.snapshot: dict[str, float] | None = None

    def start(self, obs: Observation) -> None:
        """An attempt begins: record the `at_entry(...)` values of the reset steps."""
        expressions = [expr for args in self.args.values() for expr in args.values()]
        self.snapshot = take_snapshot([*expressions, self.entry], obs.signals)

    def reset(
        self, backend: Backend, obs: Observation, success: bool, retries: int, entry_holds: bool
    ) -> ResetResult:
        """Prepare the next attempt; `retries`: in-place retries of failures so far."""
        phase = "after_success" if success else "after_failure"
        steps, problem = self._run_steps(backend, phase)
        if problem:
            return ResetResult(ok=False, action="none", steps=steps, message=problem)
        if success:
            if self.rule.after_success:
                return ResetResult(ok=True, action="retry", steps=steps, message="reset in place")
            return self._restage(backend, steps, "the success changed the scene")
        if self.rule.after_failure:  # the steps moved the robot: read the entry again
            try:
                entry_holds = self.entry.truth(backend.observe().signals, self.snapshot)
            except Exception as error:
                return ResetResult(False, "none", steps, f"entry check failed: {error}")
        if self.rule.retry_in_place and entry_holds and retries < self.rule.max_retries:
            return ResetResult(ok=True, action="retry", steps=steps, message="retry in place")
        if not self.rule.retry_in_place:
            why = "retry in place is off"
        elif not entry_holds:
            why = "the entry no longer holds"
        else:
            why = f"{retries} in-place retries done (max_retries {self.rule.max_retries})"
        return self._fallback(backend, steps, why)

    def _run_steps(self, backend: Backend, phase: str) -> tuple[int, str]:
        """Run the phase's primitives in order; (steps used, problem or "")."""
        used = 0
        for index, step in enumerate(getattr(self.rule, phase)):
            left = self.rule.budget_steps - used
            if left <= 0:
                return (
                    used,
                    f"reset budget of {self.rule.budget_steps} steps spent before {step.primitive}",
                )
            try:
                params = self._params(backend, step, self.args[f"{phase}[{index}]"])
                result = backend.primitive(
                    step.primitive, self.contract.arm, min(step.max_steps, left), **params
                )
            except Exception as error:  # a backend or signal error is a reported reset failure
                return (
                    used,
                    f"reset.{phase}[{index}] {step.primitive}: {type(error).__name__}: {error}",
                )
            used += result.steps
            if not result.ok:
                detail = f": {result.message}" if result.message else ""
                return (
                    used,
                    f"reset.{phase}[{index}] {step.primitive} did not finish in {result.steps} steps{detail}",
                )
        return used, ""

    def _params(
        self, backend: Backend, step: ResetStep, compiled: dict[str, CompiledExpression]
    ) -> dict[str, float]:
        """The step's arguments: numbers as written, expressions on the signals now."""
        if self.snapshot is None and any(expr.snapshots for expr in compiled.values()):
            raise RuntimeError("start(obs) was not called for this attempt: no at_entry values")
        signals = backend.observe().signals if compiled else {}
        params: dict[str, float] = {}
        for key, value in step.args.items():
            params[key] = compiled[key](signals, self.snapshot) if key in compiled else float(value)
        return params

    def _fallback(self, backend: Backend, steps: int, why: str) -> ResetResult:
        if self.rule.fallback is Fallback.restage:
            return self._restage(backend, steps, why)
        if self.rule.fallback is Fallback.human:
            try:
                done = backend.human.restore_scene(self.contract.subtask, why)
            except Exception as error:
                return ResetResult(False, "human", steps, f"human reset failed: {error}")
            return ResetResult(
                done,
                "human",
                steps,
                f"{why}: human restored the scene"
                if done
                else f"{why}: human did not restore the scene",
            )
        return ResetResult(False, "none", steps, f"{why}: the contract's fallback is stop")

    def _restage(self, backend: Backend, steps: int, why: str) -> ResetResult:
        seed = self.seed + self.restages
        self.restages += 1
        try:
            backend.restage(self.contract.subtask, seed)
        except Exception as error:  # reported, so the runtime can call the human
            return ResetResult(
                False, "restage", steps, f"restage failed: {type(error).__name__}: {error}"
            )
        return ResetResult(
            True, "restage", steps, f"{why}: restaged {self.contract.subtask} (seed {seed})"
        )
