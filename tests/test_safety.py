"""The final-command guard: box, per-step limits, NaN/out-of-range holds, e-stop."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from parts_cli.errors import InputError, PartsRuntimeError
from parts_cli.safety import CommandGuard, ResetFailureLimit, SafetyConfig, load_robot_config
from parts_cli.tasks import get_task_spec

SPEC = get_task_spec("lego_sort")  # right.x, right.y, right.z, right.yaw, right.gripper
HOME = np.array([0.0, 0.1, 0.2, 0.0, 1.0], dtype=np.float32)


def guard(**safety: object) -> CommandGuard:
    made = CommandGuard(SPEC, SafetyConfig(**safety))  # type: ignore[arg-type]
    made.reset(HOME)
    return made


def test_box_and_step_limits_reported() -> None:
    g = guard(
        workspace={"right.z": (0.05, 0.4)}, max_step_change={"right.x": 0.01, "right.gripper": 0.25}
    )
    out = g.check(np.array([0.3, 0.1, 0.01, 0.0, 0.0]))
    assert out.action is not None and not out.held
    assert out.action.tolist() == pytest.approx([0.01, 0.1, 0.05, 0.0, 0.75])
    assert [(c.coordinate, c.reason) for c in out.corrections] == [
        ("right.x", "step_limit"),
        ("right.z", "workspace"),
        ("right.gripper", "step_limit"),
    ]
    assert g.check(out.action).corrections == []  # a command inside every limit passes untouched


def test_nan_and_out_of_range_hold_the_previous_value() -> None:
    g = guard()
    out = g.check(np.array([np.nan, 0.1, 9.0, np.inf, 0.5]))
    assert out.action is not None
    assert out.action.tolist() == pytest.approx([0.0, 0.1, 0.2, 0.0, 0.5])
    assert {c.coordinate: c.reason for c in out.corrections} == {
        "right.x": "not_finite",
        "right.z": "out_of_range",
        "right.yaw": "not_finite",
    }


def test_nothing_to_hold_on_the_first_step_sends_nothing() -> None:
    g = CommandGuard(SPEC)
    out = g.check(np.array([np.nan, 0.1, 0.2, 0.0, 0.5]))
    assert out.action is None and out.held
    assert g.check(HOME).action is not None


def test_estop_holds_everything_until_released() -> None:
    g = guard()
    g.check(HOME)
    g.estop()
    out = g.check(HOME + 0.05)
    assert (
        out.held and out.action is not None and out.action.tolist() == pytest.approx(HOME.tolist())
    )
    assert {c.reason for c in out.corrections} == {"estop"}
    g.release()
    assert not g.check(HOME + 0.01).held
    assert g.counts["estop"] == 1


def test_wrong_shape_is_a_runtime_error() -> None:
    with pytest.raises(PartsRuntimeError, match=r"shape \(3,\)"):
        guard().check(np.zeros(3))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=5, max_size=5))
def test_any_command_leaves_the_guard_inside_every_limit(values: list[float]) -> None:
    g = guard(
        workspace={"right.z": (0.05, 0.4)},
        max_step_change={name: 0.02 for name in SPEC.action_names()},
    )
    out = g.check(np.array(values))
    assert out.action is not None and np.all(np.isfinite(out.action))
    assert np.all(np.abs(out.action - HOME) <= 0.02 + 1e-6)
    assert 0.05 - 1e-6 <= out.action[2] <= 0.4 + 1e-6


def test_robot_config_file_checked_against_the_task(tmp_path) -> None:
    path = tmp_path / "robot.yaml"
    path.write_text(
        "name: franka\nsafety:\n  workspace:\n    right.zz: [0.0, 0.3]\n    right.x: [0.2, 0.1]\n"
    )
    with pytest.raises(InputError) as error:
        load_robot_config(path, SPEC)
    rendered = [p.render() for p in error.value.problems]
    assert any("safety.workspace.right.zz" in r and "did you mean right.z?" in r for r in rendered)
    assert any("safety.workspace.right.x" in r and "exceeds" in r for r in rendered)
    path.write_text(
        "safety:\n  max_step_change: {right.x: 0.01}\n  max_consecutive_reset_failures: 2\n"
    )
    assert load_robot_config(path, SPEC).safety.max_step_change == {"right.x": 0.01}
    path.write_text("safety:\n  nonsense: 1\n")
    with pytest.raises(InputError) as error:
        load_robot_config(path, SPEC)
    assert error.value.problems[0].field == "safety.nonsense"


def test_a_workspace_box_outside_a_coordinates_range_is_refused(tmp_path) -> None:
    with pytest.raises(InputError) as error:
        CommandGuard(SPEC, SafetyConfig(workspace={"right.z": (5.0, 6.0)}))
    rendered = [p.render() for p in error.value.problems]
    assert any(
        "safety.workspace.right.z" in r and "outside the coordinate's range [0, 0.6]" in r
        for r in rendered
    )
    path = tmp_path / "robot.yaml"
    path.write_text("safety:\n  workspace: {right.gripper: [-2, -1]}\n")
    with pytest.raises(InputError, match="safety limits do not fit"):
        load_robot_config(path, SPEC)
    guard = CommandGuard(SPEC, SafetyConfig(workspace={"right.z": (0.5, 6.0)}))  # overlaps
    assert guard.box("right.z") == (0.5, 0.6)


def test_consecutive_reset_failures_stop_the_run() -> None:
    from rollout_fakes import FakeBackend, fake_session
    from test_rollout import run

    from parts_cli.backends.protocol import MotionResult

    class StuckGripper(FakeBackend):  # a robot whose gripper no longer opens
        safety = SafetyConfig(max_consecutive_reset_failures=2)

        def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
            self.primitives.append(name)
            return MotionResult(ok=False, steps=max_steps, message="gripper stuck")

    backend = StuckGripper(kind=1)  # a narrow brick: the base fails, the reset must open
    result, collector = run(fake_session(backend=backend), seconds=60.0)
    assert result.end_reason == "reset_failures"
    assert len(collector.records) == 2  # both attempts recorded before the stop
    assert any("2 reset failures in a row" in e.detail for e in result.events)
    limit = ResetFailureLimit(2)
    assert [limit.record(ok) for ok in (False, True, False, False)] == [False] * 3 + [True]


class _MovedByHuman:
    """A robot whose pose an operator changes by hand, reporting it as its hold command."""

    def __init__(self) -> None:
        self.spec = SPEC
        self.pose = HOME.astype(np.float64)
        self.sent: list[np.ndarray] = []
        self.human = self
        self.still: np.ndarray | None = None

    def hold_command(self) -> np.ndarray:
        return self.pose.copy()

    def still_command(self) -> np.ndarray | None:
        return self.still

    def observe(self):  # type: ignore[no-untyped-def]
        from parts_cli.backends.protocol import Observation

        return Observation(time=0.0, proprio=np.zeros(1), signals={}, signal_times={})

    def reset(self, seed: int):  # type: ignore[no-untyped-def]
        return self.observe()

    def step(self, action: np.ndarray):  # type: ignore[no-untyped-def]
        self.sent.append(np.asarray(action, dtype=np.float64))
        self.pose = self.sent[-1].copy()
        return self.observe()

    def label(self, subtask: str, evidence: dict) -> bool:
        return True

    def restore_scene(self, subtask: str, reason: str) -> bool:
        self.pose = self.pose + 0.2  # the operator carried the arm 20 cm away
        return True


def test_step_limits_count_from_where_a_human_restore_or_an_estop_leaves_the_robot() -> None:
    """After a scene restore by the human, the next step is limited from the restored pose, not
    from the command before it; across an e-stop on a robot that cannot say where it stopped,
    the limit keeps the last command as its reference instead of vanishing."""
    from parts_cli.safety import GuardedBackend

    robot = _MovedByHuman()
    guarded = GuardedBackend(robot, SafetyConfig(max_step_change={"right.x": 0.01}))  # type: ignore[arg-type]
    guarded.reset(0)
    assert guarded.human.restore_scene("grasp", "dropped") is True
    stay = robot.pose.copy()
    guarded.step(stay)  # "stay where you are": no jump back toward the old command
    assert robot.sent[-1][0] == pytest.approx(stay[0])
    guarded.estop("operator")
    guarded.step(stay + 0.2)
    guarded.release("operator")
    guarded.step(stay + 0.2)  # the first command after the release is limited
    assert robot.sent[-1][0] == pytest.approx(stay[0] + 0.01)


def test_a_command_clipped_to_a_limit_in_float32_is_sent_at_that_limit() -> None:
    """0.6 in float32 is 0.6000000238: a command saturated at right.z's high, as the runtime
    composes it and the wire carries it, is the limit, not out of range."""
    guard = CommandGuard(SPEC)
    at_limit = np.array([0.6, -0.6, 0.6, 0.0, 1.0], dtype=np.float32)
    assert float(at_limit[2]) > 0.6
    first = guard.check(at_limit)  # nothing to hold yet: a refusal would send nothing at all
    assert first.action is not None and not first.corrections
    assert np.array_equal(first.action, at_limit)
    guard.reset(np.array([0.0, 0.0, 0.58, 0.0, 1.0]))
    again = guard.check(at_limit)
    assert again.action is not None and not again.corrections
    assert again.action[2] == np.float32(0.6)
    beyond = guard.check(np.array([0.0, 0.0, 0.6001, 0.0, 1.0], dtype=np.float32))
    assert [c.reason for c in beyond.corrections] == ["out_of_range"]  # past rounding: refused
