"""The low-dimensional state the sim's base policy sees (`Observation.policy_input`).

Per arm (prefix `<arm>.`), 17 float32 values, in this order:

    ee.x, ee.y, ee.z          fingertip centre (m, table frame)
    ee.yaw                    hand yaw (rad)
    gripper.command           last commanded openness [0, 1]
    gripper.opening           measured openness [0, 1]
    target.dx, .dy, .dz       target brick centre minus fingertip centre (m)
    target.dyaw               brick yaw minus hand yaw, wrapped to [-pi/4, pi/4) (square bricks)
    target.width              the perceived width of the target brick (m; noisy estimate)
    target.lift               target brick bottom above the table (m)
    target.held               both finger pads touch the target brick (0/1)
    target.valid              a target exists (0/1); the target features are 0 when not
    bin.dx, bin.dy            centre of the target's colour bin minus fingertip (m)
    time.left                 fraction of the deadline still left [0, 1]

The target is the brick the task rule (`tracker.LegoTracker.choose_target`) targets next.
"""

from __future__ import annotations

import numpy as np

from parts_cli.backends.sim.arm import wrap_angle
from parts_cli.backends.sim.bricks import BrickState
from parts_cli.backends.sim.scene import BIN_CENTRES

FIELDS: tuple[str, ...] = (
    "ee.x",
    "ee.y",
    "ee.z",
    "ee.yaw",
    "gripper.command",
    "gripper.opening",
    "target.dx",
    "target.dy",
    "target.dz",
    "target.dyaw",
    "target.width",
    "target.lift",
    "target.held",
    "target.valid",
    "bin.dx",
    "bin.dy",
    "time.left",
)


def layout(arms: tuple[str, ...]) -> list[str]:
    """Names of the policy-input entries, in order."""
    return [f"{arm}.{name}" for arm in arms for name in FIELDS]


def symmetric_yaw(angle: np.ndarray | float) -> np.ndarray:
    """Wrap an angle to [-pi/4, pi/4): a square brick looks the same every quarter turn."""
    return (np.asarray(angle) + np.pi / 4) % (np.pi / 2) - np.pi / 4


def fill_arm(
    out: np.ndarray,
    ee: np.ndarray,
    yaw: float,
    command: float,
    opening: float,
    target: int,
    state: BrickState,
    held: np.ndarray,
    perceived_width: np.ndarray,
    colour: np.ndarray,
    time_left: float,
) -> None:
    """Write one arm's 17 entries into `out` (a view of the policy input)."""
    out[:3] = ee
    out[3] = yaw
    out[4] = command
    out[5] = opening
    out[16] = time_left
    if target < 0:
        out[6:16] = 0.0
        return
    out[6:9] = state.pos[target] - ee
    out[9] = symmetric_yaw(wrap_angle(state.yaw[target] - yaw))
    out[10] = perceived_width[target]
    out[11] = state.lift[target]
    out[12] = float(held[target])
    out[13] = 1.0
    out[14:16] = BIN_CENTRES[colour[target]] - ee[:2]
