"""Grasp physics, primitives, stages and wrist evidence on the real MuJoCo scene."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from parts_cli.backends.sim import SimBackend, SimConfig
from parts_cli.backends.sim.config import GripperConfig
from parts_cli.backends.sim.demonstrator import DemoConfig, Demonstrator, Phase
from parts_cli.errors import InputError


@pytest.fixture(scope="module")
def backend() -> Iterator[SimBackend]:
    sim = SimBackend("lego_sort", SimConfig(evidence=False))
    yield sim
    sim.close()


def _grasp_and_lift(sim: SimBackend, seed: int, squeeze: float) -> bool:
    """Restage over a brick, close to (width - squeeze), lift 8 cm; is it still held 1 s later?"""
    sim.restage("grasp", seed)
    brick = sim.tracker.target
    x, y = sim.state.pos[brick, :2]
    assert sim.primitive("move_ee_to", "right", 90, x=float(x), y=float(y), z=0.006).ok
    width = float(sim.scene.brick_widths[brick])
    action = sim.hold_command()
    action[4] = (width - squeeze) / sim.config.gripper.max_gap
    for _ in range(20):
        sim.step(action)
    assert sim.primitive("move_ee_to", "right", 120, x=float(x), y=float(y), z=0.086).ok
    assert sim.primitive("hold", "right", 30, seconds=1.0).ok
    return bool(sim.ground_truth("grasp", "right"))


@pytest.mark.parametrize("seed", [2001, 2002])
def test_too_small_a_closure_slips_and_a_proper_one_holds(backend: SimBackend, seed: int) -> None:
    assert _grasp_and_lift(backend, seed, squeeze=0.014) is True
    assert _grasp_and_lift(backend, seed, squeeze=0.0) is False  # closing to the width: no grip


def test_compliant_pads_splay_further_the_harder_they_squeeze() -> None:
    """`pad_compliance`: each pad hangs from a sprung hinge and its tip tilts outward (left pad
    +, right pad -) in proportion to the squeeze; the default scene has rigid pads."""
    rigid = SimBackend("lego_sort", SimConfig(evidence=False))
    names = {rigid.scene.model.joint(j).name for j in range(rigid.scene.model.njnt)}
    assert not {"right_phl", "right_phr"} & names
    rigid.close()
    sim = SimBackend(
        "lego_sort", SimConfig(evidence=False, gripper=GripperConfig(pad_compliance=0.05))
    )
    model = sim.scene.model
    hinges = [model.jnt_qposadr[model.joint(f"right_ph{side}").id] for side in "lr"]
    tilts = []
    for squeeze in (0.004, 0.012, 0.02):
        sim.restage("grasp", 2001)
        assert np.allclose(sim.data.qpos[hinges], 0.0)  # a restage starts from parallel pads
        brick = sim.tracker.target
        x, y = sim.state.pos[brick, :2]
        assert sim.primitive("move_ee_to", "right", 90, x=float(x), y=float(y), z=0.006).ok
        action = sim.hold_command()
        width = float(sim.scene.brick_widths[brick])
        action[4] = (width - squeeze) / sim.config.gripper.max_gap
        for _ in range(20):
            sim.step(action)
        left, right = sim.data.qpos[hinges]
        assert left == pytest.approx(-right, abs=0.01)  # symmetric
        tilts.append(float(left))
    sim.close()
    assert 0.01 < tilts[0] < tilts[1] < tilts[2] < 0.5, tilts


def _pull_a_caught_pad(backend: SimBackend) -> tuple[float, float]:
    """The left pad hangs just behind the green bin's front wall and the hand pulls 6 cm away from
    it: (the slide's largest travel past its stroke (m), the largest measured openness)."""
    from parts_cli.backends.sim.scene import BIN_CENTRES, BIN_HALF_INNER

    backend.reset(1006)
    half_gap = backend.config.gripper.max_gap / 2
    wall_back = BIN_CENTRES[1, 1] - BIN_HALF_INNER[1]  # the wall's inner face (y)
    hand_y = wall_back - half_gap + 0.004  # the open left pad starts 4 mm inside the bin
    backend.arms.place(backend.data, 0, np.array([0.0, hand_y, 0.004, 0.0]), openness=1.0)
    fingers = backend.arms.finger_qpos[0]
    pull = np.array([0.0, hand_y - 0.06, 0.004, 0.0, 1.0])  # 6 cm toward the robot, still open
    stroke, opening = [], []
    for _ in range(60):
        backend.step(pull)
        stroke.append(float(backend.data.qpos[fingers].max()))
        opening.append(float(backend.reading.opening[0]))
    return max(stroke) - half_gap, max(opening)


def test_a_caught_pad_breaks_free_and_the_gripper_still_closes(backend: SimBackend) -> None:
    """MuJoCo's soft limit yields to the hand's weld, so the wall pulls the slide past its stroke;
    at `FINGER_BREAKAWAY` the pad breaks free, back at the stroke's end, and the gripper closes."""
    from parts_cli.backends.sim.arm import FINGER_BREAKAWAY

    freed = backend.breakaways
    travel, opening = _pull_a_caught_pad(backend)
    assert backend.breakaways == freed + 1
    assert 0.005 < travel <= FINGER_BREAKAWAY + 0.001  # caught, then freed near the threshold
    assert opening < 1.25
    close = backend.hold_command()
    close[4] = 0.0
    for _ in range(30):
        backend.step(close)
    assert backend.reading.opening[0] < 0.01


def test_a_hard_finger_stop_keeps_a_caught_pad_within_its_stroke() -> None:
    """`hard_finger_stops`: the wall cannot pull the slide past its stroke at all."""
    config = SimConfig(evidence=False, gripper=GripperConfig(hard_finger_stops=True))
    hard = SimBackend("lego_sort", config)
    travel, opening = _pull_a_caught_pad(hard)
    assert hard.breakaways == 0
    hard.close()
    assert travel < 0.001  # within 1 mm of the stroke
    assert opening < 1.05  # and the measured openness stays what the fingers can do


def test_primitives_succeed_and_report_failure(backend: SimBackend) -> None:
    backend.reset(1005)
    assert backend.primitive("move_ee_to", "right", 120, x=0.05, y=-0.05, z=0.1).ok
    assert backend.primitive("open", "right", 30).ok
    assert backend.primitive("close", "right", 30).ok
    assert backend.primitive("hold", "right", 15, seconds=0.3).ok
    lowered = backend.primitive("lower_until_contact", "right", 200, z=0.0)
    assert lowered.ok and backend.observe().signals["right.ee.z"] < 0.01
    far = backend.primitive("move_ee_to", "right", 50, x=2.0, y=0.0, z=0.1)
    assert not far.ok and "outside" in far.message
    short = backend.primitive("move_ee_to", "right", 3, x=-0.25, y=0.05, z=0.2)
    assert not short.ok and short.steps == 3
    assert not backend.primitive("hold", "right", 5, seconds=1.0).ok
    with pytest.raises(InputError, match="unknown primitive"):
        backend.primitive("teleport", "right", 5)
    with pytest.raises(InputError, match="needs parameter"):
        backend.primitive("move_ee_to", "right", 5, x=0.0)
    # a typo is not ignored, a negative hold is no success, lowering never raises the hand
    with pytest.raises(InputError, match="takes no parameter"):
        backend.primitive("move_ee_to", "right", 5, x=0.0, y=0.0, z=0.1, yaww=1.0)
    negative = backend.primitive("hold", "right", 5, seconds=-2.0)
    assert not negative.ok and negative.steps == 0
    z = backend.observe().signals["right.ee.z"]
    up = backend.primitive("lower_until_contact", "right", 50, z=z + 0.2)
    assert not up.ok and "above the hand" in up.message
    assert backend.observe().signals["right.ee.z"] < z + 0.01
    # a yaw beyond pi is reached the short way round, and held there
    assert backend.primitive("move_ee_to", "right", 150, x=0.05, y=0.0, z=0.12, yaw=4.0).ok
    assert backend.primitive("hold", "right", 15, seconds=0.3).ok
    yaw = backend.observe().signals["right.ee.yaw"]
    assert abs((yaw - (4.0 - 2 * np.pi) + np.pi) % (2 * np.pi) - np.pi) < 0.05


def test_task_report_stages_follow_one_pick_and_place(backend: SimBackend) -> None:
    backend.reset(1006)
    demonstrator = Demonstrator(backend, DemoConfig(closure="perceived", closure_noise=0.0), seed=0)
    for _ in range(1500):
        backend.step(demonstrator.act())
        if backend.tracker.places_ok >= 1:
            break
    report = backend.task_report()
    assert report.stages["place"] == (1, 1)
    assert report.stages["transport"] == (1, 1)
    assert report.stages["grasp"][0] == 1
    assert report.stages["approach"][0] >= 1
    assert report.progress == pytest.approx(0.1) and not report.success


def test_a_target_the_arm_never_engages_is_deferred_as_a_failed_approach(
    backend: SimBackend,
) -> None:
    """The arm hovers at home: after TARGET_TIMEOUT_S the rule gives up on its target."""
    from parts_cli.backends.sim.config import CONTROL_HZ
    from parts_cli.backends.sim.tracker import MAX_FAILURES, TARGET_TIMEOUT_S

    backend.reset(1006)
    first = backend.tracker.target
    hover = backend.hold_command()
    steps = int((TARGET_TIMEOUT_S + 1.0) * CONTROL_HZ)
    targets = []
    for _ in range(steps):
        backend.step(hover)
        targets.append(backend.tracker.target)
    changed = targets.index(next(t for t in targets if t != first))
    assert changed / CONTROL_HZ == pytest.approx(TARGET_TIMEOUT_S, abs=0.1)
    assert backend.tracker.failures[first] == MAX_FAILURES
    report = backend.task_report()
    assert report.details["deferred_targets"] == 1
    assert report.stages["approach"] == (0, 1)  # the first target: a failed approach
    assert len(set(targets)) == 2 and targets[-1] >= 0  # a new target, not none
    for _ in range(
        int(TARGET_TIMEOUT_S * CONTROL_HZ)
    ):  # still hovering: the next target goes the same way
        backend.step(hover)
    assert backend.task_report().details["deferred_targets"] == 2


def _first_failed_grasp(sim: SimBackend, notice: float | None) -> tuple[list[Phase], list[float]]:
    """A closure 1 cm wider than the script's lets brick 0 go: phases and hand-brick distances."""
    sim.reset(1006)
    config = DemoConfig(
        closure="perceived", closure_noise=0.0, closing_offset=0.2, notice_distance=notice
    )
    demonstrator = Demonstrator(sim, config, seed=0)
    phases, distances = [], []
    for _ in range(900):
        sim.step(demonstrator.act())
        ee = sim.arms.ee_pos(sim.data)[0]
        phases.append(demonstrator.phase)
        distances.append(float(np.hypot(*(sim.state.pos[0, :2] - ee[:2]))))
        if len(sim.tracker.attempts) >= 2:
            break
    first, second = sim.tracker.attempts[:2]
    assert first["brick"] == second["brick"] == 0 and not first["success"]
    return phases, distances


def test_a_lost_brick_is_seen_at_the_top_of_the_lift_or_late_on_the_way(
    backend: SimBackend,
) -> None:
    phases, distances = _first_failed_grasp(backend, None)
    lifted = phases.index(Phase.LIFT)
    assert Phase.CARRY not in phases and max(distances[lifted:]) < 0.02  # back over the brick
    phases, distances = _first_failed_grasp(backend, 0.08)
    seen = phases.index(Phase.REOPEN)
    assert phases[seen - 1] == Phase.CARRY and distances[seen] > 0.08  # carried on, then seen
    after = phases[seen:]
    assert Phase.HOVER in after and Phase.CLOSE in after and Phase.LOWER not in phases


def test_human_labels_from_truth_and_restores_a_fallen_brick() -> None:
    sim = SimBackend("lego_sort", SimConfig(evidence=False), human_error_rate=1.0)
    sim.reset(1007)
    assert sim.human.label("grasp", {"arm": "right"}) is True  # truth False, always flipped
    address = sim.scene.brick_qpos[0]
    sim.data.qpos[address : address + 3] = [0.6, 0.0, -0.5]  # on the floor
    sim.step(sim.hold_command())
    assert sim.state.off_table[0]
    assert sim.human.restore_scene("grasp", "brick fell") is True
    assert not sim.state.off_table[0] and sim.state.on_table[0]
    sim.close()


def test_wrist_evidence_is_rendered_at_10_hz_and_sees_a_held_brick() -> None:
    sim = SimBackend("lego_sort", SimConfig(evidence=True, brick_size="test"))
    sim.reset(1008)
    times = []
    for _ in range(6):
        obs = sim.step(sim.hold_command())
        times.append(obs.signal_times["wrist.brick_held"])
    assert times == pytest.approx([0.0, 0.0, 0.1, 0.1, 0.1, 0.2], abs=1e-6)
    assert obs.signal_times["right.ee.z"] == pytest.approx(0.2, abs=1e-6)
    demonstrator = Demonstrator(sim, DemoConfig(closure="perceived", closure_noise=0.0), seed=0)
    held, centred = [], []
    for _ in range(600):
        obs = sim.step(demonstrator.act())
        if demonstrator.phase.value == "carry":
            held.append(obs.signals["wrist.brick_held"])
        if demonstrator.phase.value == "descend":
            centred.append(obs.signals["wrist.brick_centered"])
    assert held and np.mean(held) > 0.9
    assert centred and centred[-1] == 1.0
    sim.close()
