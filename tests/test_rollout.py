"""The runtime loop on the fake grasp task: composition in the loop, guard, labels, resets, budget."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rollout_fakes import (
    CONTRACT,
    GRIPPER,
    HZ,
    Budget,
    FakeBackend,
    FakeBase,
    fake_session,
    make_contract,
)

from parts_cli.policy.residual import ResidualActor, ResidualDims
from parts_cli.replay import AttemptRecord
from parts_cli.rollout.loop import AttemptSummary, RolloutHooks, RolloutMode, Runtime
from parts_cli.rollout.session import Session

torch.set_num_threads(1)


class LoggingBase(FakeBase):
    """Remembers every chunk it returned, and at which backend step it was asked."""

    def __init__(self, backend: FakeBackend) -> None:
        super().__init__()
        self.backend = backend
        self.chunks: list[tuple[int, np.ndarray]] = []

    def infer(self, obs, noise=None):  # type: ignore[no-untyped-def]
        chunk = super().infer(obs, noise)
        self.chunks.append((self.backend.steps, chunk.actions.copy()))
        return chunk


class Collector:
    def __init__(self) -> None:
        self.summaries: list[AttemptSummary] = []
        self.records: list[AttemptRecord] = []

    def __call__(self, summary: AttemptSummary, record: AttemptRecord | None) -> None:
        self.summaries.append(summary)
        if record is not None:
            self.records.append(record)


def run(session: Session, mode: RolloutMode = RolloutMode.train, seconds: float = 6.0, **hooks):  # type: ignore[no-untyped-def]
    collector = Collector()
    runtime = Runtime(
        session.backend,
        session.base_policy,
        session.selector,
        session.bottlenecks(hooks.pop("actors", None), exploration=hooks.pop("explore", False)),
        mode,
        RolloutHooks(on_attempt=collector, record=True, **hooks),
        np.random.default_rng(0),
        max_episode_s=seconds,
    )
    return runtime.run_episode(7), collector


def constant_actor(value: float) -> ResidualActor:
    dims = ResidualDims(
        feature_dim=4, proprio_dim=6, chunk_size=4, action_dim=5, residual_dim=1, hidden=8
    )
    actor = ResidualActor(dims)
    with torch.no_grad():
        actor.head.bias.fill_(float(np.arctanh(value)))
    return actor


def executed_base_rows(base: LoggingBase) -> dict[int, np.ndarray]:
    """Backend step index -> the base action planned for it (latest query wins)."""
    rows: dict[int, np.ndarray] = {}
    for step, actions in base.chunks:
        for offset in range(base.execute_steps):
            rows[step + offset] = actions[offset]
    return rows


def test_zero_residual_sends_the_base_actions_bit_for_bit() -> None:
    session = fake_session()
    base = session.base_policy = LoggingBase(session.backend)  # type: ignore[assignment,arg-type]
    result, collector = run(session)
    assert len(collector.summaries) >= 3
    planned = executed_base_rows(base)
    for step, command in enumerate(session.backend.commands):  # type: ignore[attr-defined]
        assert command.astype(np.float32).tobytes() == planned[step].tobytes()
    assert result.charged_s == len(session.backend.commands) / HZ  # type: ignore[attr-defined]


@pytest.mark.parametrize("actor", [None, 0.0], ids=["passive", "deployed-zero"])
def test_in_evaluation_a_zero_residual_leaves_the_base_alone(actor: float | None) -> None:
    """Base-only evaluation (a passive contract), or a deployed actor that outputs zero: the
    attempts are counted, entered inside a chunk, yet the base is queried every E steps as if
    no contract ran (no re-query at an entry or a verdict), and every command is its own."""
    session = fake_session()
    base = session.base_policy = LoggingBase(session.backend)  # type: ignore[assignment,arg-type]
    base.execute_steps = 3  # entries then fall inside a chunk
    actors = None if actor is None else {"toy_grasp": constant_actor(actor)}
    _, collector = run(session, mode=RolloutMode.eval, actors=actors)
    assert collector.summaries  # the bottleneck's attempts were still judged
    assert any(round(s.start_s * HZ) % base.execute_steps for s in collector.summaries)
    assert [step for step, _ in base.chunks] == list(
        range(0, len(session.backend.commands), base.execute_steps)  # type: ignore[attr-defined]
    )
    planned = executed_base_rows(base)
    for step, command in enumerate(session.backend.commands):  # type: ignore[attr-defined]
        assert command.astype(np.float32).tobytes() == planned[step].tobytes()


def test_residual_moves_only_the_masked_coordinate_by_its_bound_from_its_entry() -> None:
    session = fake_session()
    base = session.base_policy = LoggingBase(session.backend)  # type: ignore[assignment,arg-type]
    _, collector = run(session, actors={"toy_grasp": constant_actor(-0.5)})
    planned = executed_base_rows(base)
    moved = 0
    for step, command in enumerate(session.backend.commands):  # type: ignore[attr-defined]
        expected = planned[step].astype(np.float64)
        assert np.array_equal(np.delete(command, GRIPPER), np.delete(expected, GRIPPER))
        if command[GRIPPER] != expected[GRIPPER]:
            moved += 1
            assert (
                abs(command[GRIPPER] - expected[GRIPPER] - (-0.25)) < 1e-6
                or command[GRIPPER] == 0.0
            )
    assert moved > 0
    commands = session.backend.commands  # type: ignore[attr-defined]
    for summary in collector.summaries:  # the correction starts at the entry's own step
        entry = round(summary.start_s * HZ)
        assert abs(commands[entry][GRIPPER] - planned[entry][GRIPPER]) > 1e-6 or (
            commands[entry][GRIPPER] == 0.0
        )
    for record in collector.records:
        assert record.residual.shape[1:] == (4, 1)
        assert np.allclose(record.residual, -0.5, atol=1e-6)


def test_an_entry_inside_a_chunk_corrects_its_remaining_rows() -> None:
    """The residual acts from the entry's step, not from the next base query."""
    session = fake_session()
    base = session.base_policy = LoggingBase(session.backend)  # type: ignore[assignment,arg-type]
    base.execute_steps = 3
    _, collector = run(session, mode=RolloutMode.eval, actors={"toy_grasp": constant_actor(-0.5)})
    planned = executed_base_rows(base)
    commands = session.backend.commands  # type: ignore[attr-defined]
    inside = [s for s in collector.summaries if round(s.start_s * HZ) % base.execute_steps]
    assert inside
    for summary in inside:
        entry = round(summary.start_s * HZ)
        assert commands[entry][GRIPPER] < planned[entry][GRIPPER] or commands[entry][GRIPPER] == 0.0


def test_smoothing_runs_from_zero_at_every_entry() -> None:
    """u_t = s * u_{t-1} + (1 - s) * u_raw, from u = 0 at each attempt's entry: with s = 0.5
    and a constant -0.5 under the 0.5 bound, the offsets are -0.125, -0.1875, -0.21875, ..."""
    contract = make_contract(action={**CONTRACT["action"], "smoothing": 0.5})
    session = fake_session(contract)
    base = session.base_policy = LoggingBase(session.backend)  # type: ignore[assignment,arg-type]
    _, collector = run(session, actors={"toy_grasp": constant_actor(-0.5)})
    planned = executed_base_rows(base)
    commands = session.backend.commands  # type: ignore[attr-defined]
    assert len(collector.summaries) >= 3
    inside: set[int] = set()
    for summary in collector.summaries:
        entry, end = round(summary.start_s * HZ), round(summary.end_s * HZ)
        assert end - entry >= 5
        offsets = [
            float(commands[step][GRIPPER] - planned[step][GRIPPER]) for step in range(entry, end)
        ]
        expected = [-0.25 * (1.0 - 0.5 ** (k + 1)) for k in range(end - entry)]
        assert offsets[:3] == pytest.approx([-0.125, -0.1875, -0.21875], abs=1e-6)
        assert offsets == pytest.approx(expected, abs=1e-6)
        inside |= set(range(entry, end))
    for step, command in enumerate(commands):  # between attempts: the base's own command
        if step not in inside:
            assert command[GRIPPER] == planned[step][GRIPPER]


def test_an_entry_inside_a_chunk_starts_the_residual_chunk_at_its_first_row() -> None:
    """Entered at row k of the chunk in flight, U's row j corrects that chunk's row k + j and
    the transition records A-bar from row k on: the actor and the critic see U aligned with
    what runs, as after every base query."""
    session = fake_session()
    base = session.base_policy = LoggingBase(session.backend)  # type: ignore[assignment,arg-type]
    base.execute_steps = 3
    profile = np.array([-0.2, -0.4, -0.6, -0.8])
    actor = constant_actor(-0.5)
    with torch.no_grad():
        actor.head.bias.copy_(torch.as_tensor(np.arctanh(profile), dtype=torch.float32))
    _, collector = run(session, actors={"toy_grasp": actor})
    planned = executed_base_rows(base)
    commands = session.backend.commands  # type: ignore[attr-defined]
    starts = {step for step, _ in base.chunks}
    checked = 0
    for summary, record in zip(collector.summaries, collector.records, strict=True):
        entry = round(summary.start_s * HZ)
        query = max(step for step in starts if step <= entry)
        row = entry - query
        if row == 0:
            continue
        chunk = next(actions for step, actions in base.chunks if step == query)
        expected_nominal = chunk[np.minimum(np.arange(row, row + 4), 3)]
        assert np.array_equal(record.nominal[0], expected_nominal)
        for j in range(record.steps[0]):
            wanted = max(planned[entry + j][GRIPPER] + 0.5 * profile[j], 0.0)
            assert abs(commands[entry + j][GRIPPER] - wanted) < 1e-6
            checked += 1
    assert checked > 0


def test_the_base_replans_after_a_corrected_attempt_in_evaluation() -> None:
    """Handed back after a correction, the base is queried at once (its chunk in flight was
    planned for the uncorrected motion); after an attempt that sent only the base's actions
    it keeps its schedule."""
    for value, replans in ((-0.5, True), (0.0, False)):
        session = fake_session()
        base = session.base_policy = LoggingBase(session.backend)  # type: ignore[assignment,arg-type]
        base.execute_steps = 4  # C: verdicts then fall inside a chunk
        _, collector = run(
            session,
            mode=RolloutMode.eval,
            actors={"toy_grasp": constant_actor(value)},
            seconds=20.0,
        )
        query_steps = {step for step, _ in base.chunks}
        ends = [round(s.end_s * HZ) for s in collector.summaries]
        assert ends and any(end % base.execute_steps for end in ends)
        assert all(end in query_steps for end in ends) is replans


def test_nan_from_the_actor_never_reaches_the_backend_and_fails_the_attempt() -> None:
    session = fake_session()
    actor = constant_actor(0.1)
    with torch.no_grad():
        actor.head.bias.fill_(float("nan"))
    _, collector = run(session, actors={"toy_grasp": actor}, seconds=3.0)
    commands = session.backend.commands  # type: ignore[attr-defined]
    assert all(np.all(np.isfinite(c)) for c in commands)  # FakeBackend also asserts this per step
    guarded = [s for s in collector.summaries if s.source == "guard"]
    assert guarded and not any(s.success for s in guarded)
    first = guarded[0]
    entry_step = round(first.start_s * HZ)
    assert first.steps == 1
    assert np.array_equal(commands[entry_step], commands[entry_step - 1])  # the command was held


def test_uncertain_verdicts_are_labelled_by_the_human() -> None:
    success = {**CONTRACT["success"], "postcondition": "ee.z >= 50 cm", "uncertain": "brick.held"}
    contract = make_contract(success=success, budget={"max_s": 0.5})
    session = fake_session(contract)
    _, collector = run(session, seconds=4.0)
    labelled = [s for s in collector.summaries if s.verdict == "uncertain"]
    assert labelled and all(s.source == "human" for s in labelled)
    assert session.backend.human.labels == len(labelled)  # type: ignore[attr-defined]
    assert all(s.success == bool(s.ground_truth) for s in labelled)


def test_review_mode_asks_the_human_about_every_label_and_records_overrides() -> None:
    backend = FakeBackend()
    backend.human.wrong = True  # a reviewer who always disagrees
    session = fake_session(make_contract(labels="review"), backend)
    _, collector = run(session, seconds=4.0)
    assert collector.summaries
    assert backend.human.labels == len(collector.summaries)
    for summary in collector.summaries:
        assert summary.source == "override"
        assert summary.success == (summary.verdict != "success")


def test_review_mode_records_a_confirmed_label_as_reviewed_not_as_the_verifiers() -> None:
    """Every human label is recorded with its source: one the reviewer kept is `reviewed`."""
    backend = FakeBackend()
    session = fake_session(make_contract(labels="review"), backend)
    _, collector = run(session, seconds=4.0)
    assert collector.summaries and backend.human.labels == len(collector.summaries)
    assert {s.source for s in collector.summaries if s.verdict != "budget"} == {"reviewed"}
    assert {r.source for r in collector.records if r is not None} <= {"reviewed", "budget"}


def test_training_resets_retry_then_restage_and_are_not_charged() -> None:
    # A narrow brick every time: the base's 0.45 never holds it, so every attempt fails, and
    # the entry fires again right after the reset opens the gripper.
    contract = make_contract(entry={"when": "gripper.opening >= 0.8", "frames": 1})
    session = fake_session(contract, FakeBackend(kind=1))
    result, collector = run(session, seconds=6.0)
    backend = session.backend
    assert "open" in backend.primitives and backend.restages > 0  # type: ignore[attr-defined]
    kinds = [e.kind for e in result.events]
    assert kinds.count("entry") == len(collector.summaries) == kinds.count("verdict")
    assert not any(summary.success for summary in collector.summaries)
    resets = [e.detail for e in result.events if e.kind == "reset"]
    assert len(resets) >= 4 and len(resets) == len(collector.summaries)
    for number, detail in enumerate(resets):  # max_retries 1: one retry, then a restage
        if number % 2 == 0:
            assert detail.startswith("retry ok=True") and "retry in place" in detail
        else:
            assert detail.startswith("restage ok=True")
            assert "1 in-place retries done (max_retries 1)" in detail
    assert backend.restages == len(resets) // 2  # type: ignore[attr-defined]
    assert result.charged_s == backend.steps / HZ  # type: ignore[attr-defined]


def test_a_failed_reset_calls_the_human_then_restages() -> None:
    """Issue 4's rule, whatever the fallback (`restage` or `human`): a reset program that fails
    calls the human; here the fake human restages the scene."""
    from parts_cli.backends.protocol import MotionResult

    asked = {}
    for fallback in ("restage", "human"):
        contract = make_contract(reset={**CONTRACT["reset"], "fallback": fallback})
        session = fake_session(contract)
        backend = session.backend
        backend.primitive = lambda *a, **k: MotionResult(False, 1, "jammed")  # type: ignore[method-assign]
        run(session, seconds=6.0)
        asked[fallback] = backend.human.restores  # type: ignore[attr-defined]
        assert backend.restages > 0  # type: ignore[attr-defined]
    assert asked["restage"] > 0 and asked["human"] > 0


def test_eval_mode_hands_back_to_the_base_without_resets() -> None:
    session = fake_session()
    result, collector = run(session, RolloutMode.eval, seconds=6.0)
    backend = session.backend
    assert collector.summaries  # the grasp was attempted
    assert backend.primitives == [] and backend.restages == 0  # type: ignore[attr-defined]
    assert "reset" not in [e.kind for e in result.events]


def test_eval_mode_ends_the_episode_where_the_contract_says_stop() -> None:
    """`evaluation: {handoff: stop}` ends the episode at the first verified success,
    `on_failure: stop` at the first failure; by default the base goes on."""
    ended = {}
    for rule in ({"handoff": "stop", "on_failure": "stop"}, {}):
        session = fake_session(make_contract(evaluation=rule))
        result, collector = run(session, RolloutMode.eval, seconds=20.0)
        assert collector.summaries
        ended[bool(rule)] = (result.end_reason, len(collector.summaries))
    first = collector.summaries[0].success
    assert ended[True] == ("handoff_stop" if first else "failure_stop", 1)
    assert ended[False][0] != ended[True][0] and ended[False][1] >= 1


def test_records_hold_chunk_transitions_with_rewards_summing_to_the_label() -> None:
    session = fake_session()
    _, collector = run(session, seconds=10.0, explore=True)
    assert any(r.success for r in collector.records) and any(
        not r.success for r in collector.records
    )
    for record in collector.records:
        n = record.transitions
        assert record.rewards.shape == (n, 4) and record.steps.shape == (n,)
        assert record.local_reward == float(record.success)
        assert record.done.tolist() == [0.0] * (n - 1) + [1.0]
        assert np.array_equal(record.next_states[:-1], record.states[1:])
        # E = 2 rows run per chunk; the first chunk is the one in flight at the entry
        assert 1 <= record.steps[0] <= 2 and record.steps[1:-1].tolist() == [2] * max(n - 2, 0)
        assert record.steps[-1] >= 1
        assert np.all(np.abs(record.residual) <= 1.0)


def test_budget_ends_the_episode_and_abandons_the_attempt_in_progress() -> None:
    session = fake_session()
    budget = Budget(0.5)  # the base reaches the entry at ~0.13 s; the attempt needs longer
    result, collector = run(session, seconds=10.0, budget=budget)
    assert result.end_reason == "budget"
    assert abs(budget.spent - 0.5) < 1.0 / HZ
    assert collector.summaries == []  # the unfinished attempt was never recorded


def carry_contract():  # type: ignore[no-untyped-def]
    """A second bottleneck of the fake task: while carrying, correct the height (right.z)."""
    return make_contract(
        name="toy_carry",
        entry={"when": "gripper.opening <= 0.6 and ee.z >= 5 cm", "frames": 1},
        action={"mask": ["right.z"], "bounds": {"right.z": 0.01}},
        success={"postcondition": "ee.z >= 7 cm", "hold_s": 0.1},
        budget={"max_s": 1.0},
        reset={"retry_in_place": False, "fallback": "restage"},
        compose={"recurs": True},
    )


def two_contract_session() -> Session:
    from rollout_fakes import SPEC

    from parts_cli.programs.compose import TaskSelector
    from parts_cli.programs.interfaces import Selector
    from parts_cli.programs.reset import ContractReset
    from parts_cli.programs.selector import ContractSelector
    from parts_cli.programs.verifier import ContractVerifier

    session = fake_session()
    carry = carry_contract()
    contracts = [session.contracts[0], carry]
    selectors: dict[str, Selector] = {c.name: ContractSelector(c, SPEC) for c in contracts}
    session.contracts = contracts
    session.selector = TaskSelector(contracts, selectors)
    session.verifiers[carry.name] = ContractVerifier(carry, SPEC)
    session.resets[carry.name] = ContractReset(carry, SPEC)
    return session


def test_several_contracts_each_get_their_own_attempts_and_masks() -> None:
    session = two_contract_session()
    base = session.base_policy = LoggingBase(session.backend)  # type: ignore[assignment,arg-type]
    actors = {"toy_grasp": constant_actor(-0.2), "toy_carry": constant_actor(0.5)}
    result, collector = run(session, RolloutMode.eval, seconds=4.0, actors=actors)
    names = [s.contract for s in collector.summaries]
    assert "toy_grasp" in names and "toy_carry" in names
    planned = executed_base_rows(base)
    for step, command in enumerate(session.backend.commands):  # type: ignore[attr-defined]
        expected = planned[step].astype(np.float64)
        changed = {i for i in range(5) if command[i] != expected[i]}
        assert changed <= {GRIPPER} or changed <= {2}  # one contract's mask at a time
    records = {r.contract for r in collector.records}
    assert records == {"toy_grasp", "toy_carry"}
    carry = [r for r in collector.records if r.contract == "toy_carry"][0]
    assert carry.residual.shape[1:] == (4, 1)


def test_training_restages_when_the_base_does_not_reach_an_entry() -> None:
    session = fake_session(make_contract(entry={"when": "ee.z >= 50 cm", "frames": 1}))
    result, collector = run(session, seconds=5.0, approach_timeout_s=1.0)
    assert collector.summaries == []
    restages = [e for e in result.events if e.kind == "restage"]
    assert len(restages) == 4 and "no entry for 1 s" in restages[0].detail
    assert session.backend.restages == 4  # type: ignore[attr-defined]
    eval_result, _ = run(
        fake_session(make_contract(entry={"when": "ee.z >= 50 cm"})),
        RolloutMode.eval,
        seconds=3.0,
        approach_timeout_s=1.0,
    )
    assert not [e for e in eval_result.events if e.kind == "restage"]  # evaluation never restages


@pytest.mark.parametrize("fault", ["link", "driver"])
def test_a_robot_failing_during_an_attempt_records_it_failed_then_stops(fault: str) -> None:
    """The robot server goes away mid-attempt, or an in-process driver raises: the attempt is
    recorded as a failure (source `link`, never a success, its transitions kept), and the
    error (a RobotFault: exit 1, no traceback) ends the episode."""
    from parts_cli.errors import RobotFault
    from parts_cli.safety import GuardedBackend
    from parts_cli.serve.errors import RobotLinkError

    class Dies(FakeBackend):
        attempt_steps = 0

        def step(self, action: np.ndarray):  # type: ignore[no-untyped-def]
            if self.opening < 0.95 or self.attempt_steps:  # closing: inside an attempt
                self.attempt_steps += 1
                if self.attempt_steps == 3 and fault == "link":
                    raise RobotLinkError("remote://127.0.0.1:1: the robot server closed the link")
                if self.attempt_steps == 3:
                    raise RuntimeError("joint 4 over temperature")
            return super().step(action)

    driver = Dies()
    session = fake_session(backend=driver if fault == "link" else GuardedBackend(driver))
    collector = Collector()
    runtime = Runtime(
        session.backend,
        session.base_policy,
        session.selector,
        session.bottlenecks(),
        RolloutMode.train,
        RolloutHooks(on_attempt=collector, record=True),
        np.random.default_rng(0),
        max_episode_s=6.0,
    )
    said = "closed the link" if fault == "link" else "failed in step: RuntimeError: joint 4"
    with pytest.raises(RobotFault, match=said):
        runtime.run_episode(7)
    assert collector.summaries, "the attempt in progress was dropped"
    last = collector.summaries[-1]
    assert (last.success, last.source, last.ground_truth) == (False, "link", None)
    record = collector.records[-1]
    assert record.source == "link" and not record.success and record.steps.sum() >= 1
