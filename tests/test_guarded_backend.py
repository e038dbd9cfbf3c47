"""`GuardedBackend`: what stands between the runtime (or a robot server) and a robot driver."""

from __future__ import annotations

import numpy as np
import pytest

from parts_cli.backends.protocol import MotionResult, Observation, TaskReport
from parts_cli.errors import PartsRuntimeError
from parts_cli.safety import EStopEngaged, GuardedBackend, SafetyConfig, current_command
from parts_cli.serve import resolve_backend
from parts_cli.tasks import get_task_spec

SPEC = get_task_spec("lego_sort")  # right.x, right.y, right.z, right.yaw, right.gripper
AXES = ("x", "y", "z", "yaw")


class Driver:
    """A robot driver with only the documented protocol (no `hold_command`): the pose follows
    each command and each `move_ee_to`; it records everything it was sent."""

    def __init__(self, task: str = "lego_sort") -> None:
        self.spec = SPEC
        self.human = None
        self.pose = np.array([0.1, 0.0, 0.2, 0.0, 1.0])
        self.sent: list[np.ndarray] = []
        self.primitives: list[tuple[str, dict[str, float]]] = []

    def reset(self, seed: int) -> Observation:
        self.pose = np.array([0.1, 0.0, 0.2, 0.0, 1.0])
        return self.observe()

    def restage(self, subtask: str, seed: int) -> Observation:
        self.pose = np.array([-0.1, 0.05, 0.05, 0.0, 1.0])
        return self.observe()

    def observe(self) -> Observation:
        signals = {f"right.ee.{axis}": float(v) for axis, v in zip(AXES, self.pose, strict=False)}
        signals["right.gripper.command"] = float(self.pose[4])
        return Observation(0.0, self.pose.astype(np.float32), signals, dict.fromkeys(signals, 0.0))

    def step(self, action: np.ndarray) -> Observation:
        assert np.isfinite(action).all()
        self.sent.append(np.array(action, dtype=np.float64))
        self.pose = np.array(action, dtype=np.float64)
        return self.observe()

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        self.primitives.append((name, params))
        if name == "move_ee_to":
            self.pose[:3] = [params["x"], params["y"], params["z"]]
        return MotionResult(True, 10)

    def robot_time(self) -> float:
        return 0.0

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        return None

    def task_report(self) -> TaskReport:
        return TaskReport(0.0, False, None, {})

    def close(self) -> None:
        pass


class NanHoldDriver(Driver):
    def hold_command(self) -> np.ndarray:
        held = self.pose.copy()
        held[0] = np.nan  # a driver that cannot read one joint back
        return held


class RateLimitedDriver(Driver):
    """An arm that moves toward its last command by at most 1 cm per step, as a real
    end-effector controller does, and repeats that command when asked to hold."""

    def __init__(self) -> None:
        super().__init__()
        self.command = self.pose.copy()

    def step(self, action: np.ndarray) -> Observation:
        assert np.isfinite(action).all()
        self.sent.append(np.array(action, dtype=np.float64))
        self.command = np.array(action, dtype=np.float64)
        self.pose[:3] += np.clip(self.command[:3] - self.pose[:3], -0.01, 0.01)
        self.pose[3:] = self.command[3:]
        return self.observe()

    def hold_command(self) -> np.ndarray:
        return self.command.copy()


class BlindDriver(Driver):
    """A driver that publishes no pose signals and has no `hold_command`."""

    def observe(self) -> Observation:
        return Observation(0.0, self.pose.astype(np.float32), {}, {})


def guarded(**safety: object) -> tuple[GuardedBackend, Driver]:
    driver = Driver()
    return GuardedBackend(driver, SafetyConfig(**safety)), driver  # type: ignore[arg-type]


def test_the_estop_stops_steps_primitives_resets_and_restages_until_released() -> None:
    robot, driver = guarded()
    robot.reset(0)
    robot.guard.estop("operator")
    robot.step(np.array([0.3, 0.0, 0.2, 0.0, 0.0]))
    assert robot.last is not None and robot.last.held
    assert driver.sent[-1].tolist() == pytest.approx([0.1, 0.0, 0.2, 0.0, 1.0])  # held where it was
    result = robot.primitive("move_ee_to", "right", 60, x=0.05, y=0.0, z=0.1)
    assert not result.ok and "e-stop" in result.message and driver.primitives == []
    with pytest.raises(EStopEngaged, match="reset refused"):
        robot.reset(1)
    with pytest.raises(EStopEngaged, match="restage refused"):
        robot.restage("grasp", 1)
    robot.guard.release("client")  # someone else's release does not count
    assert not robot.primitive("open", "right", 30).ok
    robot.guard.release("operator")
    assert robot.primitive("move_ee_to", "right", 60, x=0.05, y=0.0, z=0.1).ok
    assert driver.primitives == [("move_ee_to", {"x": 0.05, "y": 0.0, "z": 0.1})]


def test_open_and_close_are_refused_when_the_box_excludes_the_gripper_range_ends() -> None:
    """`open` drives the gripper to its range's high end, `close` to its low one: targets the
    workspace box must allow, like a primitive's explicit ones."""
    robot, driver = guarded(workspace={"right.gripper": (0.0, 0.5)})
    robot.reset(0)
    result = robot.primitive("open", "right", 30)
    assert not result.ok and "right.gripper=1 is outside [0, 0.5]" in result.message
    assert driver.primitives == []
    assert robot.primitive("close", "right", 30).ok  # 0 lies inside the box
    robot, driver = guarded(workspace={"right.gripper": (0.2, 1.0)})
    robot.reset(0)
    assert not robot.primitive("close", "right", 30).ok and robot.primitive("open", "right", 30).ok


def test_the_estop_stops_an_arm_on_its_way_to_a_far_command_where_it_is() -> None:
    driver = RateLimitedDriver()
    robot = GuardedBackend(driver)  # type: ignore[arg-type]
    robot.reset(0)
    robot.step(np.array([0.3, 0.0, 0.2, 0.0, 1.0]))  # 20 cm away: one step moves it 1 cm
    assert driver.pose[0] == pytest.approx(0.11)
    robot.guard.estop("operator")
    for _ in range(20):
        robot.step(np.array([0.3, 0.0, 0.2, 0.0, 1.0]))
    assert driver.pose[0] == pytest.approx(0.11)  # not one step further toward 0.3
    assert robot.last is not None and robot.last.held
    assert driver.sent[-1].tolist() == pytest.approx([0.11, 0.0, 0.2, 0.0, 1.0])
    robot.guard.release("operator")
    robot.step(np.array([0.3, 0.0, 0.2, 0.0, 1.0]))
    assert driver.pose[0] == pytest.approx(0.12)  # on its way again once released


def test_the_estop_stops_the_sim_arm_within_a_step_of_travel() -> None:
    from parts_cli.backends.sim import SimBackend

    robot = GuardedBackend(SimBackend("lego_sort"))
    obs = robot.reset(1000)
    command = np.array([obs.signals[f"right.ee.{a}"] for a in AXES] + [1.0], dtype=np.float32)
    command[2] = 0.55  # far above: the sim's target climbs 8 cm/s toward it
    robot.step(command)
    robot.guard.estop("operator")
    start = robot.observe().signals["right.ee.z"]
    for _ in range(30):
        obs = robot.step(command)
    assert abs(obs.signals["right.ee.z"] - start) < 0.003  # 8 cm/s would be 8 cm in 1 s
    assert robot.last is not None and robot.last.held


def test_a_step_limit_on_a_robot_that_cannot_say_where_it_is_stops_the_run() -> None:
    robot = GuardedBackend(BlindDriver(), SafetyConfig(max_step_change={"right.x": 0.01}))  # type: ignore[arg-type]
    with pytest.raises(PartsRuntimeError, match="does not say where it is"):
        robot.reset(0)
    unlimited = GuardedBackend(BlindDriver())  # type: ignore[arg-type]
    unlimited.reset(0)  # no step limit: nothing to count from is fine


def test_primitive_targets_must_be_finite_and_inside_the_box() -> None:
    robot, driver = guarded(workspace={"right.z": (0.02, 0.4)})
    robot.reset(0)
    for params, why in (
        ({"x": float("nan"), "y": 0.0, "z": 0.1}, "not finite"),
        ({"x": 0.0, "y": 0.0, "z": float("inf")}, "not finite"),
        ({"x": 0.0, "y": 0.0, "z": 0.5}, "right.z=0.5 is outside [0.02, 0.4]"),
        ({"x": 0.9, "y": 0.0, "z": 0.1}, "right.x=0.9 is outside [-0.6, 0.6]"),
    ):
        result = robot.primitive("move_ee_to", "right", 60, **params)
        assert not result.ok and why in result.message
    assert not robot.primitive("hold", "right", 30, seconds=float("nan")).ok
    assert driver.primitives == []  # nothing of it reached the driver
    assert robot.primitive("hold", "right", 30, seconds=0.5).ok


def test_the_step_limit_counts_from_where_the_robot_is_after_a_reset_or_a_primitive() -> None:
    robot, driver = guarded(max_step_change={"right.x": 0.01})
    robot.reset(0)  # the driver has no hold_command: the pose is read off the observation
    robot.step(np.array([0.35, 0.0, 0.2, 0.0, 1.0]))
    assert driver.sent[-1][0] == pytest.approx(0.11)
    robot.primitive("move_ee_to", "right", 60, x=-0.2, y=0.0, z=0.1)
    robot.step(np.array([0.3, 0.0, 0.1, 0.0, 1.0]))
    assert driver.sent[-1][0] == pytest.approx(-0.19)
    robot.restage("grasp", 3)
    robot.step(np.array([0.3, 0.05, 0.05, 0.0, 1.0]))
    assert driver.sent[-1][0] == pytest.approx(-0.09)


def test_a_hold_command_that_is_not_finite_never_poisons_later_commands() -> None:
    driver = NanHoldDriver()
    robot = GuardedBackend(driver, SafetyConfig(max_step_change={"right.x": 0.01}))
    robot.reset(0)
    assert current_command(driver, None) is None  # the NaN read-back is not a command to hold
    robot.step(np.array([0.105, 0.0, 0.2, 0.0, 0.5]))
    assert robot.last is not None and robot.last.corrections == []
    assert driver.sent[-1].tolist() == pytest.approx([0.105, 0.0, 0.2, 0.0, 0.5])


def test_an_in_process_robot_runs_behind_the_guard() -> None:
    robot = resolve_backend(f"{__name__}:Driver", "lego_sort")
    assert isinstance(robot, GuardedBackend)
    robot.reset(0)
    robot.step(np.array([np.nan, 0.0, 0.2, 0.0, 7.0]))  # NaN and out of range: held
    assert robot.inner.sent[-1].tolist() == pytest.approx([0.1, 0.0, 0.2, 0.0, 1.0])
    bare = resolve_backend(f"{__name__}:Driver", "lego_sort", guarded=False)
    assert isinstance(bare, Driver) and not isinstance(bare, GuardedBackend)  # the caller guards
