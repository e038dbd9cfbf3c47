"""After a training attempt: the reset program, then the human or a restage when it fails.

    reset program ok ("retry" in place, "restage", "human")  -> selector.rearm(k); the base goes on
    reset program failed, fallback stop                       -> the episode (and run) stops
    reset program failed otherwise                            -> the human restores the scene
    the human could not                                       -> backend.restage
    restage impossible                                        -> the episode ends
    no entry within the approach timeout (loop.py)            -> backend.restage

The reset program decides between retrying in place and restaging (the contract's
retry-or-reset rule) and calls the backend's primitives and `restage` itself. None of
this is charged to the rollout budget: no policy commands the robot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from parts_cli.backends.protocol import Backend, Observation
from parts_cli.contract.models import Fallback
from parts_cli.policy.protocol import BasePolicy
from parts_cli.programs.interfaces import Selector
from parts_cli.rollout.attempt import Bottleneck


@dataclass
class ResetOutcome:
    obs: Observation
    events: list[tuple[str, str]] = field(default_factory=list)  # (kind, detail)
    end_reason: str | None = None  # set when the episode cannot go on
    program_ok: bool = True  # the reset program did its job (no human, no restage needed)


def training_reset(
    backend: Backend,
    base_policy: BasePolicy,
    selector: Selector,
    bottleneck: Bottleneck,
    obs: Observation,
    success: bool,
    retries: dict[str, int],
) -> ResetOutcome:
    """Prepare the next attempt of `bottleneck`; `retries` (per contract) is updated in place."""
    name, contract = bottleneck.name, bottleneck.contract
    done = retries.get(name, 0)
    result = bottleneck.reset.reset(backend, obs, success, done, bottleneck.entry_holds(obs))
    outcome = ResetOutcome(obs=backend.observe(), program_ok=result.ok)
    outcome.events.append(("reset", f"{result.action} ok={result.ok}: {result.message}"))
    if result.ok:
        retries[name] = done + 1 if result.action == "retry" and not success else 0
        if result.action != "retry":
            base_policy.reset()  # a new scene: forget any history of the old one
        selector.rearm(name)
        return outcome
    if contract.reset.fallback == Fallback.stop:
        outcome.end_reason = "reset_failed"
        return outcome
    retries[name] = 0
    # Issue 4's rule: a reset program that fails calls the human (unless it already asked);
    # only when they cannot restore the scene does the fallback restage
    if result.action != "human" and backend.human.restore_scene(contract.subtask, result.message):
        outcome.events.append(("human", "scene restored"))
        outcome.obs = backend.observe()
        base_policy.reset()
        selector.rearm(name)
        return outcome
    return restage(backend, base_policy, selector, bottleneck, outcome)


def restage(
    backend: Backend,
    base_policy: BasePolicy,
    selector: Selector,
    bottleneck: Bottleneck,
    outcome: ResetOutcome | None = None,
) -> ResetOutcome:
    """backend.restage(subtask) with the bottleneck's next seed; the episode ends if impossible."""
    outcome = outcome or ResetOutcome(obs=backend.observe())
    seed = bottleneck.next_restage_seed()
    try:
        outcome.obs = backend.restage(bottleneck.contract.subtask, seed)
    except Exception as error:  # a backend that cannot restage: a new episode instead
        outcome.events.append(("restage", f"impossible: {type(error).__name__}: {error}"))
        outcome.end_reason = "restage_impossible"
        return outcome
    base_policy.reset()
    selector.rearm(bottleneck.name)
    outcome.events.append(("restage", f"seed {seed}"))
    return outcome
