"""End-effector control of the mocap-driven grippers, and their proprioception.

Each control step the mocap target of every arm moves toward the commanded pose
(x, y, z, yaw) by at most `max_speed / control_hz` (and `max_yaw_rate / control_hz`),
so a far command takes physical time; the hand follows the target through a soft
weld. Gripper openness g maps to each finger's position target g * max_gap / 2.

Action layout per arm (5): x, y, z, yaw, gripper. Proprio layout per arm (6):
ee x, y, z, yaw, gripper command, finger gap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from parts_cli.backends.sim.config import CONTROL_HZ, SimConfig
from parts_cli.backends.sim.scene import ARM_HOME, Scene

ACTION_PER_ARM = 5
PROPRIO_PER_ARM = 6
# A finger slide pulled this far past its stroke (m) has been caught behind an obstacle (a pad
# hooked on a bin wall while the weld drags the hand away): the pad breaks free, back to the
# stroke's end. Free motion and squeezes stay within 4 mm of the stroke's end (7 mm once in 40
# measured episodes), so this fires only on such hooks.
FINGER_BREAKAWAY = 0.01
ACTION_LOW = np.array([-0.6, -0.6, 0.0, -np.pi, 0.0])
ACTION_HIGH = np.array([0.6, 0.6, 0.6, np.pi, 1.0])


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class ArmReading:
    """Every arm's measured state at one instant (read once per control step)."""

    ee: np.ndarray  # (n_arms, 3) fingertip centres
    yaw: np.ndarray  # (n_arms,)
    gap: np.ndarray  # (n_arms,) pad gap (m)
    opening: np.ndarray  # (n_arms,) gap / max_gap
    force: np.ndarray  # (n_arms,) mean finger force (N)
    command: np.ndarray  # (n_arms, 5) last clipped command


class ArmController:
    """Holds every arm's command and drives mocap targets and finger actuators."""

    def __init__(self, scene: Scene, config: SimConfig) -> None:
        self.scene = scene
        self.config = config
        self.names = tuple(scene.arms)
        handles = [scene.arms[name] for name in self.names]
        self.mocap = np.array([h.mocap for h in handles])
        self.actuators = np.stack([h.actuators for h in handles])  # (n_arms, 2)
        self.finger_qpos = np.stack([h.finger_qpos for h in handles])  # (n_arms, 2)
        self.finger_qvel = np.stack([h.finger_qvel for h in handles])  # (n_arms, 2)
        self.ee_sites = np.array([h.ee_site for h in handles])
        self.hand_bodies = np.array([h.hand_body for h in handles])
        self.command = np.zeros((len(handles), ACTION_PER_ARM))  # last clipped command
        self.target = np.zeros((len(handles), 4))  # current mocap pose x, y, z, yaw
        gripper = config.gripper
        self.step_limit = np.array([gripper.max_speed] * 3 + [gripper.max_yaw_rate]) / CONTROL_HZ
        self.max_gap = gripper.max_gap
        self._low, self._high = ACTION_LOW.tolist(), ACTION_HIGH.tolist()
        self._limit = self.step_limit.tolist()
        self._mocap = self.mocap.tolist()
        self._actuators = self.actuators.tolist()

    def home(self, data: mujoco.MjData, openness: float = 1.0) -> None:
        """Put every arm at its home pose, gripper at `openness`, hand on its target."""
        for k, name in enumerate(self.names):
            pose = (*ARM_HOME.get(name, (0.0, -0.06, 0.14)), 0.0)
            self.place(data, k, np.array(pose), openness)

    def place(self, data: mujoco.MjData, arm: int, pose: np.ndarray, openness: float) -> None:
        """Teleport arm `arm` (target, hand and fingers) to `pose` (x, y, z, yaw) at rest."""
        handles = self.scene.arms[self.names[arm]]
        quat = np.array([np.cos(pose[3] / 2), 0.0, 0.0, np.sin(pose[3] / 2)])
        data.mocap_pos[handles.mocap] = pose[:3]
        data.mocap_quat[handles.mocap] = quat
        data.qpos[handles.hand_qpos : handles.hand_qpos + 3] = pose[:3]
        data.qpos[handles.hand_qpos + 3 : handles.hand_qpos + 7] = quat
        data.qvel[handles.hand_qvel : handles.hand_qvel + 6] = 0.0
        data.qpos[handles.finger_qpos] = openness * self.max_gap / 2
        data.qvel[handles.finger_qvel] = 0.0
        self.target[arm] = pose
        self.command[arm] = [*pose, openness]
        data.ctrl[handles.actuators] = openness * self.max_gap / 2

    def apply(self, data: mujoco.MjData, action: np.ndarray) -> None:
        """Clip `action` (n_arms * 5,), advance the targets one control step, set finger targets.

        Plain-float arithmetic: a handful of numbers per arm is faster without numpy calls.
        """
        values = action.tolist()
        low, high, limit = self._low, self._high, self._limit
        for k in range(len(self.names)):
            command = [
                min(max(v, lo), hi)
                for v, lo, hi in zip(values[5 * k : 5 * k + 5], low, high, strict=True)
            ]
            target = self.target[k].tolist()
            for i in range(3):
                target[i] += min(max(command[i] - target[i], -limit[i]), limit[i])
            turn = (command[3] - target[3] + math.pi) % (2 * math.pi) - math.pi
            yaw = (target[3] + min(max(turn, -limit[3]), limit[3]) + math.pi) % (
                2 * math.pi
            ) - math.pi
            target[3] = yaw
            self.command[k] = command
            self.target[k] = target
            data.mocap_pos[self._mocap[k]] = target[:3]
            data.mocap_quat[self._mocap[k]] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            finger = command[4] * self.max_gap / 2
            data.ctrl[self._actuators[k][0]] = finger
            data.ctrl[self._actuators[k][1]] = finger

    def free_caught_fingers(self, data: mujoco.MjData) -> bool:
        """Put a finger slide pulled past its stroke by more than `FINGER_BREAKAWAY` back at the
        stroke's end, at rest. MuJoCo's soft joint limit yields to the hand's weld, which pulls
        with no force bound, so a pad hooked behind a wall would otherwise stretch its slide
        centimetres open and leave the gripper unable to close for the rest of the episode.
        True when a finger broke free."""
        stroke = self.max_gap / 2
        caught = data.qpos[self.finger_qpos] > stroke + FINGER_BREAKAWAY
        if not caught.any():
            return False
        data.qpos[self.finger_qpos[caught]] = stroke
        data.qvel[self.finger_qvel[caught]] = 0.0
        return True

    def ee_pos(self, data: mujoco.MjData) -> np.ndarray:
        """(n_arms, 3) fingertip-centre positions."""
        return data.site_xpos[self.ee_sites]

    def ee_yaw(self, data: mujoco.MjData) -> np.ndarray:
        """(n_arms,) hand yaw from the body rotation matrices."""
        mats = data.xmat[self.hand_bodies]  # (n_arms, 9) row-major
        return np.arctan2(mats[:, 3], mats[:, 0])

    def gap(self, data: mujoco.MjData) -> np.ndarray:
        """(n_arms,) distance between the finger pads (m)."""
        return data.qpos[self.finger_qpos].sum(axis=1)

    def grip_force(self, data: mujoco.MjData) -> np.ndarray:
        """(n_arms,) mean absolute finger actuator force (N)."""
        return np.abs(data.actuator_force[self.actuators]).mean(axis=1)

    def read(self, data: mujoco.MjData) -> ArmReading:
        gap = self.gap(data)
        return ArmReading(
            ee=self.ee_pos(data),
            yaw=self.ee_yaw(data),
            gap=gap,
            opening=gap / self.max_gap,
            force=self.grip_force(data),
            command=self.command.copy(),
        )


def proprio(reading: ArmReading) -> np.ndarray:
    """(n_arms * 6,) float32: per arm ee x, y, z, yaw, gripper command, finger gap."""
    out = np.empty((len(reading.yaw), PROPRIO_PER_ARM), dtype=np.float32)
    out[:, :3] = reading.ee
    out[:, 3] = reading.yaw
    out[:, 4] = reading.command[:, 4]
    out[:, 5] = reading.gap
    return out.reshape(-1)
