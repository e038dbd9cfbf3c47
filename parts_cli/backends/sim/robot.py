"""What both sim backends share: arm names, subtask checks, cameras, held commands, clock."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from parts_cli.backends.protocol import MotionResult, Observation
from parts_cli.backends.sim.arm import ACTION_PER_ARM, ArmController
from parts_cli.backends.sim.config import CONTROL_HZ, SUBSTEPS
from parts_cli.backends.sim.evidence import make_renderer
from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # what a step saves to undo a blow-up


class MotionInterrupted(Exception):
    """A motion primitive under way was interrupted (`SimRobot.interrupt`)."""


class SimRobot:
    """A mixin of `SimBackend` and `CableSimBackend`: the parts of the backend protocol (and its
    optional extras) that depend only on the hand, the model and the task's catalogue."""

    spec: TaskSpec
    arms: ArmController
    model: mujoco.MjModel
    data: mujoco.MjData
    _renderers: dict[tuple[int, int], mujoco.Renderer]
    _clock0: float
    _saved: np.ndarray  # the state before the last step (mj_getState, STATE_SPEC)
    _steps: int
    action_dim: int
    instabilities: int
    breakaways = 0  # finger slides freed after being pulled past their stroke

    def refresh_state(self) -> None:
        raise NotImplementedError  # each backend reads its own ground truth

    def observe(self) -> Observation:
        raise NotImplementedError

    def _free_velocities(self) -> list[int]:
        """Velocity addresses of the free bodies (6 each) put at rest after a blow-up."""
        return []

    _in_primitive = False
    _interrupted = False

    def interrupt(self) -> None:
        """Stop a motion primitive under way before its next control step. Called from another
        thread (the e-stop key, a client gone), so it only sets a flag."""
        self._interrupted = True

    def run_interruptibly(self, motion: Callable[[], MotionResult]) -> MotionResult:
        """Run a primitive so that `interrupt()` ends it, the robot left where it got to."""
        self._interrupted, self._in_primitive = False, True
        steps = self._steps
        try:
            return motion()
        except MotionInterrupted:
            return MotionResult(False, self._steps - steps, "interrupted (e-stop)")
        finally:
            self._in_primitive = False

    def step(self, action: np.ndarray) -> Observation:
        """One control period with `action` (A,) in the task's action order."""
        if self._in_primitive and self._interrupted:
            raise MotionInterrupted
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise InputError(
                f"action has shape {action.shape}, the task expects ({self.action_dim},)"
            )
        if not np.all(np.isfinite(action)):
            action = self.arms.command.reshape(-1).copy()  # hold the last command
        self.arms.apply(self.data, action)
        mujoco.mj_getState(self.model, self.data, self._saved, STATE_SPEC)
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        if self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
            self._recover_instability()
        if self.arms.free_caught_fingers(self.data):
            mujoco.mj_forward(self.model, self.data)
            self.breakaways += 1
        self._steps += 1
        self.refresh_state()
        return self.observe()

    def _recover_instability(self) -> None:
        """MuJoCo reset the state after a numerical blow-up: go back one step, the free bodies
        at rest, and step again."""
        self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number = 0
        mujoco.mj_setState(self.model, self.data, self._saved, STATE_SPEC)
        for address in self._free_velocities():
            self.data.qvel[address : address + 6] = 0.0
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.instabilities += 1

    def robot_time(self) -> float:
        return self._clock0 + float(self.data.time)

    def arm_index(self, arm: str) -> int:
        if arm not in self.arms.names:
            raise InputError(
                f"unknown arm {arm!r} (arms of {self.spec.name}: {', '.join(self.arms.names)})"
            )
        return self.arms.names.index(arm)

    def _check_subtask(self, subtask: str) -> None:
        if subtask not in self.spec.subtasks:
            known = ", ".join(self.spec.subtasks)
            raise InputError(f"unknown subtask {subtask!r} for {self.spec.name} (known: {known})")

    @property
    def render_limit(self) -> tuple[int, int]:
        """(width, height): the largest image the scene's offscreen framebuffer renders."""
        return int(self.model.vis.global_.offwidth), int(self.model.vis.global_.offheight)

    def render(self, camera: str = "head", width: int = 320, height: int = 240) -> np.ndarray:
        """(height, width, 3) uint8 image of a named camera (`head` or `<arm>_wrist`)."""
        cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam < 0:
            raise InputError(f"unknown camera {camera!r}")
        most = self.render_limit
        if not (0 < width <= most[0] and 0 < height <= most[1]):
            raise InputError(
                f"image size {width}x{height}: the scene renders at most {most[0]}x{most[1]}"
            )
        key = (width, height)
        if key not in self._renderers:
            self._renderers[key] = make_renderer(self.model, height, width)
        renderer = self._renderers[key]
        renderer.update_scene(self.data, camera=cam)
        return renderer.render()

    def hold_command(self) -> np.ndarray:
        """(A,) the last command of every arm (what `step` repeats to keep on course: an arm
        still on its way to a far command goes on toward it)."""
        return self.arms.command.reshape(-1).copy()

    def still_command(self) -> np.ndarray:
        """(A,) the command that stops every arm where it is now: its current target pose
        (which the hand is on, up to the weld's lag) and its last gripper command, so that a
        held brick or connector stays held. What an e-stop holds."""
        still = self.arms.command.copy()
        still[:, :4] = self.arms.target
        return still.reshape(-1)

    def info(self) -> dict[str, Any]:
        return {"control_hz": CONTROL_HZ, "substeps": SUBSTEPS, "action_per_arm": ACTION_PER_ARM}
