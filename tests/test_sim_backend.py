"""The MuJoCo sim backend of lego_sort: real physics, a few hundred steps per test."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from parts_cli.backends.protocol import Backend, Human
from parts_cli.backends.sim import SimBackend, SimConfig
from parts_cli.backends.sim import policy_input as layout
from parts_cli.backends.sim.config import TEST_BRICK_WIDTHS
from parts_cli.errors import InputError


@pytest.fixture(scope="module")
def backend() -> Iterator[SimBackend]:
    sim = SimBackend("lego_sort", SimConfig(evidence=False))
    yield sim
    sim.close()


def _wiggle(sim: SimBackend, steps: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    action = sim.hold_command()
    out = []
    for _ in range(steps):
        action[:3] += rng.normal(0.0, 0.004, 3)
        action[2] = np.clip(action[2], 0.01, 0.2)
        action[4] = rng.uniform(0.2, 1.0)
        policy_input = sim.step(action).policy_input
        assert policy_input is not None
        out.append(policy_input)
    return out


def test_implements_the_protocol(backend: SimBackend) -> None:
    assert isinstance(backend, Backend)
    assert isinstance(backend.human, Human)


def test_reset_and_steps_are_deterministic_by_seed(backend: SimBackend) -> None:
    first = backend.reset(1001)
    run_a = _wiggle(backend, 200, seed=5)
    second = backend.reset(1001)
    run_b = _wiggle(backend, 200, seed=5)
    assert first.signals == second.signals
    np.testing.assert_array_equal(np.stack(run_a), np.stack(run_b))
    other = backend.reset(1002)
    assert other.policy_input is not None and first.policy_input is not None
    assert not np.array_equal(other.policy_input, first.policy_input)


def test_step_shapes_signals_and_no_nan(backend: SimBackend) -> None:
    backend.reset(1003)
    _wiggle(backend, 300, seed=1)
    obs = backend.observe()
    assert obs.proprio.shape == (6,) and obs.proprio.dtype == np.float32
    assert obs.policy_input is not None and obs.policy_input.shape == (len(layout.FIELDS),)
    assert np.all(np.isfinite(obs.policy_input)) and np.all(np.isfinite(obs.proprio))
    expected = {f"right.{s.name}" if s.per_arm else s.name for s in backend.spec.signals}
    assert set(obs.signals) == expected == set(obs.signal_times)
    assert all(np.isfinite(v) for v in obs.signals.values())
    assert obs.time == pytest.approx(10.0, abs=1e-6)


def test_bad_input_is_an_input_error(backend: SimBackend) -> None:
    for seed in (-1, 2**40, "7", 1.5, True):
        with pytest.raises(InputError, match="impossible seed"):
            backend.reset(seed)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="unknown task"):
        SimBackend("lego_sortt")
    with pytest.raises(InputError, match="make_sim_backend"):
        SimBackend("cable_insert")  # a sim task, but not this backend's
    with pytest.raises(InputError, match="unknown arm"):
        backend.ground_truth("grasp", "left")
    with pytest.raises(InputError, match="unknown subtask"):
        backend.restage("insert", 2000)
    with pytest.raises(InputError, match="shape"):
        backend.step(np.zeros(3))


def test_nan_action_holds_the_last_command(backend: SimBackend) -> None:
    backend.reset(1004)
    before = backend.hold_command()
    backend.step(np.full(5, np.nan))
    np.testing.assert_array_equal(backend.hold_command(), before)


def test_restage_gives_a_grasp_entry_state(backend: SimBackend) -> None:
    t0 = backend.robot_time()
    obs = backend.restage("grasp", 2500)
    assert backend.robot_time() == pytest.approx(t0)  # robot time goes on without a jump
    deadline = backend.config.deadline_s
    # a mid-task clock, as where the base meets this entry in its episodes (never t = 0)
    assert 0.03 * deadline <= obs.info["episode_time"] <= 0.93 * deadline
    assert obs.policy_input is not None
    left = obs.policy_input[layout.FIELDS.index("time.left")]
    assert left == pytest.approx(1.0 - obs.info["episode_time"] / deadline, abs=1e-6)
    assert abs(obs.policy_input[layout.FIELDS.index("target.dyaw")]) <= 0.15  # aligned
    s = obs.signals
    assert s["right.gripper.opening"] >= 0.8
    assert 0.005 <= s["right.ee.height"] <= 0.06
    assert s["brick.distance"] <= 0.02 and s["brick.in_bin"] == 0.0
    assert obs.policy_input is not None and obs.policy_input[13] == 1.0  # target.valid
    assert backend.ground_truth("grasp", "right") is False


def test_an_attempt_is_labelled_with_the_size_of_the_brick_under_the_fingers(
    backend: SimBackend,
) -> None:
    """The group that splits local success by brick size is the restaged target's own width,
    from ground truth, and there is none with the hand away from every brick."""
    backend.reset(2501)
    assert backend.ground_truth_group("grasp", "right") is None  # at home, over no brick
    sizes = set()
    for seed in range(12):
        backend.restage("grasp", 2600 + seed)
        width = backend.scene.brick_widths[backend.tracker.target]
        assert backend.ground_truth_group("grasp", "right") == f"{100 * width:.1f} cm"
        sizes.add(width)
    assert sizes == set(TEST_BRICK_WIDTHS)
    with pytest.raises(InputError):
        backend.ground_truth_group("grasp", "left")


def test_restaged_hands_meet_the_brick_at_all_four_yaws(backend: SimBackend) -> None:
    """The square brick's four grasps, as an episode's hand (which turns the least way to each
    brick) meets them: restaging only the one nearest the brick's own yaw left local practice
    without the hand yaws of most natural entries."""
    yaw = layout.FIELDS.index("ee.yaw")
    quarters = set()
    for seed in range(40):
        obs = backend.restage("grasp", 7000 + seed)
        assert obs.policy_input is not None
        quarters.add(int(np.floor(obs.policy_input[yaw] / (np.pi / 2))) % 4)
    assert quarters == {0, 1, 2, 3}


def test_the_deadline_freezes_progress_on_its_own_step() -> None:
    """MuJoCo's clock sums the timestep, so the deadline's own step can read 0.9999999999999971
    s: the progress is taken there, not one step later (a training attempt runs on past it)."""
    sim = SimBackend("lego_sort", SimConfig(evidence=False, deadline_s=1.0))
    sim.reset(1000)
    hold = sim.hold_command()
    for _ in range(30):
        sim.step(hold)
    assert sim.data.time < 1.0
    assert sim.task_report().details["deadline_reached"]
    sim.close()


def test_a_brick_sorted_after_the_deadline_earns_no_progress() -> None:
    """The script grasps brick 0 by 5 s and sorts it at 9.4 s (see test_sim_physics); with an
    8 s deadline the episode's report stays what the deadline found while the arm runs on."""
    from parts_cli.backends.sim.demonstrator import DemoConfig, Demonstrator

    sim = SimBackend("lego_sort", SimConfig(evidence=False, deadline_s=8.0))
    sim.reset(1006)
    demonstrator = Demonstrator(sim, DemoConfig(closure="perceived", closure_noise=0.0), seed=0)
    for _ in range(240):  # to the deadline's own step
        sim.step(demonstrator.act())
    at_deadline = sim.task_report()
    assert at_deadline.details["deadline_reached"] and at_deadline.details["sorted"] == 0
    assert at_deadline.stages["grasp"] == (1, 1) and at_deadline.progress == 0.0
    for _ in range(120):  # a training attempt may run on past it
        sim.step(demonstrator.act())
    later = sim.task_report()
    assert int(sim.tracker.sorted_now.sum()) == 1  # the brick really is in its bin now
    assert later.progress == at_deadline.progress == 0.0
    assert not later.success and later.completion_s is None
    assert later.stages == at_deadline.stages  # transport and place after it are not counted
    assert later.details["sorted"] == 0
    sim.close()
