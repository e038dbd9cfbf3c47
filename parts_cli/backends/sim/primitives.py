"""Motion primitives of the sim (the reset programs' vocabulary), each with a step budget.

Every primitive steps the backend at the control rate, holding the other arms' commands,
and returns a `MotionResult`; an unreachable target or an exhausted budget is a reported
failure (`ok=False`), never an exception. Unknown names or missing parameters are input errors.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from parts_cli.backends.protocol import MotionResult
from parts_cli.backends.sim.arm import ACTION_PER_ARM, wrap_angle
from parts_cli.backends.sim.scene import TABLE_HALF
from parts_cli.errors import InputError

if TYPE_CHECKING:
    from parts_cli.backends.sim.backend import SimBackend

REACH_TOL = 0.004  # m
YAW_TOL = 0.05  # rad
WORKSPACE_Z = (0.0, 0.4)
SETTLED_GAP_SPEED = 1e-4  # m per control step: the fingers stopped


def _reachable(x: float, y: float, z: float) -> bool:
    return (
        abs(x) <= TABLE_HALF[0]
        and abs(y) <= TABLE_HALF[1]
        and WORKSPACE_Z[0] <= z <= WORKSPACE_Z[1]
    )


def _command(backend: SimBackend, k: int, **values: float) -> np.ndarray:
    action = backend.hold_command().reshape(-1, ACTION_PER_ARM)
    for index, name in enumerate(("x", "y", "z", "yaw", "gripper")):
        if name in values:
            action[k, index] = values[name]
    return action.reshape(-1)


def move_ee_to(
    backend: SimBackend, k: int, max_steps: int, params: dict[str, float]
) -> MotionResult:
    x, y, z = (float(params[key]) for key in ("x", "y", "z"))
    if not _reachable(x, y, z):
        return MotionResult(
            False, 0, f"target ({x:.3f}, {y:.3f}, {z:.3f}) m is outside the workspace"
        )
    yaw = float(backend.arms.command[k, 3])  # where it points now, untouched
    if "yaw" in params:  # a requested yaw the short way round (4.0 is -2.28, not a clip to pi)
        yaw = float(wrap_angle(float(params["yaw"])))
    action = _command(backend, k, x=x, y=y, z=z, yaw=yaw)
    for step in range(1, max_steps + 1):
        backend.step(action)
        error = np.linalg.norm(backend.arms.ee_pos(backend.data)[k] - [x, y, z])
        yaw_error = abs(float(wrap_angle(backend.arms.ee_yaw(backend.data)[k] - yaw)))
        if error <= REACH_TOL and yaw_error <= YAW_TOL:
            return MotionResult(True, step)
    return MotionResult(
        False,
        max_steps,
        f"did not reach the target in {max_steps} steps ({error * 100:.1f} cm off)",
    )


def _gripper_to(backend: SimBackend, k: int, max_steps: int, openness: float) -> MotionResult:
    action = _command(backend, k, gripper=openness)
    previous = float(backend.arms.gap(backend.data)[k])
    for step in range(1, max_steps + 1):
        backend.step(action)
        gap = float(backend.arms.gap(backend.data)[k])
        if step >= 3 and abs(gap - previous) < SETTLED_GAP_SPEED:
            return MotionResult(True, step)
        previous = gap
    return MotionResult(False, max_steps, f"the fingers were still moving after {max_steps} steps")


def open_gripper(
    backend: SimBackend, k: int, max_steps: int, params: dict[str, float]
) -> MotionResult:
    return _gripper_to(backend, k, max_steps, 1.0)


def close_gripper(
    backend: SimBackend, k: int, max_steps: int, params: dict[str, float]
) -> MotionResult:
    return _gripper_to(backend, k, max_steps, 0.0)


def hold(backend: SimBackend, k: int, max_steps: int, params: dict[str, float]) -> MotionResult:
    seconds = float(params["seconds"])
    if seconds < 0:
        return MotionResult(False, 0, f"cannot hold for {seconds:g} s")
    steps = int(round(seconds * backend.spec.control_hz))
    action = backend.hold_command()
    for _ in range(min(steps, max_steps)):
        backend.step(action)
    if steps > max_steps:
        return MotionResult(
            False, max_steps, f"holding {steps} steps exceeds the budget of {max_steps}"
        )
    return MotionResult(True, steps)


def lower_until_contact(
    backend: SimBackend, k: int, max_steps: int, params: dict[str, float]
) -> MotionResult:
    z = float(params["z"])
    if z < WORKSPACE_Z[0]:
        return MotionResult(False, 0, f"height {z:.3f} m is below the table")
    speed = backend.config.gripper.max_speed / backend.spec.control_hz
    target = float(backend.arms.target[k, 2])  # where the arm is headed now, not a stale command
    if z > target + REACH_TOL:  # lowering never raises the hand
        return MotionResult(False, 0, f"height {z:.3f} m is above the hand ({target:.3f} m)")
    for step in range(1, max_steps + 1):
        target = max(z, target - speed)
        backend.step(_command(backend, k, z=target))
        if _in_contact_below(backend, k):
            return MotionResult(True, step, "contact")
        if backend.arms.ee_pos(backend.data)[k, 2] <= z + REACH_TOL / 2:
            return MotionResult(True, step, "height reached")
    return MotionResult(
        False, max_steps, f"neither contact nor height {z:.3f} m within {max_steps} steps"
    )


def _in_contact_below(backend: SimBackend, k: int) -> bool:
    """The hand, or what its pads hold, touches anything else (the table, a brick, a router;
    a held object touching the hand's own fingers is not contact below)."""
    data, scene = backend.data, backend.scene
    if not data.ncon:
        return False
    pairs = data.contact.geom[: data.ncon]
    carried = backend.carried_geoms(k)
    for a, b in pairs:
        for mine, other in ((a, b), (b, a)):
            if mine in carried and other not in carried and scene.geom_pad[other] < 0:
                return True
    return False


PRIMITIVES: dict[str, Callable[[SimBackend, int, int, dict[str, float]], MotionResult]] = {
    "move_ee_to": move_ee_to,
    "open": open_gripper,
    "close": close_gripper,
    "hold": hold,
    "lower_until_contact": lower_until_contact,
}


def run_primitive(
    backend: SimBackend, name: str, arm: str, max_steps: int, params: dict[str, float]
) -> MotionResult:
    """Check the name and parameters against the task's catalogue, then run the primitive."""
    declared = backend.spec.primitive(name)
    if declared is None or name not in PRIMITIVES:
        raise InputError(f"unknown primitive {name!r} (known: {', '.join(PRIMITIVES)})")
    k = backend.arm_index(arm)
    missing = [p.name for p in declared.params if p.required and p.name not in params]
    if missing:
        raise InputError(f"primitive {name!r} needs parameter(s) {', '.join(missing)}")
    unknown = sorted(set(params) - {p.name for p in declared.params})
    if unknown:  # a typo (`yaww`) would be ignored, the primitive run without it
        raise InputError(f"primitive {name!r} takes no parameter(s) {', '.join(unknown)}")
    if max_steps < 1:
        raise InputError(f"primitive {name!r}: max_steps must be >= 1, got {max_steps}")
    for key, value in params.items():
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise InputError(f"primitive {name!r}: {key}={value!r} is not a number") from None
        if not np.isfinite(number):
            return MotionResult(False, 0, f"parameter {key}={value} is not finite")
    motion = PRIMITIVES[name]
    return backend.run_interruptibly(lambda: motion(backend, k, max_steps, params))
