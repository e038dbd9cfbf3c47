"""A scripted demonstrator that solves `lego_sort`, with recoveries.

It reads the simulator's state (the same quantities `policy_input` exposes) and runs
one phase machine per brick:

    hover -> descend -> close -> lift --held?--> carry -> lower -> release -> rise -> (next)
      ^                            |  no                 | dropped
      +----------------------------+---------------------+   (reopen, re-approach the same brick)

With `notice_distance` set, a lost brick is seen late instead, the way a policy executing
open-loop chunks sees it: the lift always goes on into the carry, and only once the brick
is `notice_distance` behind the hand (planar; the policy sees the target's offset) does
the demonstrator stop, reopen in place (`reopen`) and re-approach as on any approach. A
failed grasp then costs more time than a slip seen at the top of the lift. The measured
openness tells the way back apart from the carry, so a policy fitted to it has no point
where going on and going back balance (turning back without stopping to reopen has one).

Approach openness is fixed (`APPROACH_GAP`, only moderately wider than a demo brick);
the closing command is `(width - squeeze) / max_gap`, where `width` is the target's
true width (`closure="true"`, the default: demonstrations close on the real brick, so
the command does not follow the noise of the perceived width), its perceived width
(`"perceived"`), or the demonstration brick width whatever the brick (`"demo"`: how a
policy fitted to large bricks behaves on small ones).
`closing_offset` is added to the openness while closing and lifting only (what a grasp
residual would learn). Once the lifted brick is verified held, the carry squeezes with
`carry_grip` (closed), as a teleoperator holds the trigger down while transporting. `imperfect_rate` misaligns some approaches on purpose,
so that the demonstrations contain missed grasps and their recoveries.

Every decision depends on what the policy observes, never on a hidden timer that a
memoryless policy could not see: after a failed lift the demonstrator goes straight back
to hovering over the brick with the gripper reopening, and only descends once the
measured openness is back at the approach openness.

Like a policy that reacts to its own gripper state, the descent ends (and the grasp
proceeds) as soon as the measured openness drops CLOSING_SEEN below the approach
openness: a correction that narrows the gripper during the descent starts the grasp
too early, so only a correction applied while closing helps.
"""

from __future__ import annotations

import enum
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from parts_cli.backends.sim.bricks import held_by
from parts_cli.backends.sim.config import APPROACH_GAP, DEMO_BRICK_WIDTHS
from parts_cli.backends.sim.policy_input import symmetric_yaw
from parts_cli.backends.sim.scene import ARM_HOME, BIN_CENTRES

if TYPE_CHECKING:
    from parts_cli.backends.sim.backend import SimBackend


class Phase(str, enum.Enum):
    HOVER = "hover"
    DESCEND = "descend"
    CLOSE = "close"
    LIFT = "lift"
    CARRY = "carry"
    LOWER = "lower"
    RELEASE = "release"
    RISE = "rise"
    REOPEN = "reopen"


CLOSING_SEEN = 0.05  # measured openness this far below the approach: the grasp has begun
PLACING = (Phase.CARRY, Phase.LOWER, Phase.RELEASE, Phase.RISE)
APPROACHING = (Phase.HOVER, Phase.DESCEND)


class DemoConfig(BaseModel):
    """How the scripted demonstrator moves."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    closure: Literal["true", "perceived", "demo"] = Field(
        default="true",
        description="Width used for the closing command: the brick's, its perceived, or a demo brick's.",
    )
    squeeze: float = Field(
        default=0.014, description="Closing command = width - squeeze (m of gap)."
    )
    approach_gap: float = Field(default=APPROACH_GAP, description="Pad gap while approaching (m).")
    closing_offset: float = Field(
        default=0.0, description="Openness added while closing and lifting (a residual's job)."
    )
    descent_offset: float = Field(
        default=0.0,
        description="Openness added during the final descent (a constant correction would do this).",
    )
    carry_grip: float = Field(
        default=0.0,
        description="Openness commanded once the lifted brick is verified held (carry).",
    )
    hover_z: float = Field(
        default=0.04, description="Fingertip height above the target before descending (m)."
    )
    grasp_z: float = Field(
        default=0.006, description="Fingertip height at which the gripper closes (m)."
    )
    carry_z: float = Field(default=0.12, description="Transport height (m).")
    release_z: float = Field(
        default=0.06, description="Fingertip height at which a brick is released (m)."
    )
    notice_distance: float | None = Field(
        default=None,
        gt=0.0,
        description="None: a lost brick is seen at the top of the lift; else when this far behind (m).",
    )
    transit_radius: float = Field(
        default=0.03, description="Farther than this from the target, travel at carry height (m)."
    )
    descend_speed: float = Field(default=0.03, description="Speed of the final descent (m/s).")
    hover_timeout_s: float = Field(
        default=4.0, description="Descend anyway after hovering this long (s)."
    )
    drop_jitter: float = Field(
        default=0.02, description="Uniform jitter of the release point in the bin (m)."
    )
    close_s: float = Field(default=0.7, description="Time given to the fingers to close (s).")
    release_s: float = Field(default=0.5, description="Time given to the fingers to open (s).")
    align_tol: float = Field(
        default=0.003, description="Planar alignment needed before descending (m)."
    )
    closure_noise: float = Field(
        default=0.03, description="Std of the per-attempt closing openness (a policy's spread)."
    )
    approach_noise: float = Field(
        default=0.0015, description="Std of the per-attempt planar aim (m)."
    )
    imperfect_rate: float = Field(
        default=0.0, description="Fraction of approaches misaligned on purpose."
    )
    imperfect_offset: float = Field(
        default=0.9, description="Misalignment, in brick widths, across the pads."
    )
    perturb_rate: float = Field(
        default=0.0,
        ge=0.0,
        description="Perturbations started per second of approach (DART: executed, not labelled).",
    )
    perturb_s: tuple[float, float] = Field(
        default=(0.3, 1.0), description="Duration range of one perturbation (s)."
    )
    perturb_xy: float = Field(
        default=0.06, ge=0.0, description="Radius of the planar perturbation offset (m)."
    )
    perturb_z: float = Field(
        default=0.04, ge=0.0, description="Largest upward perturbation offset (m)."
    )


class Demonstrator:
    """Produces one action per control step for arm 0 of a `SimBackend`."""

    def __init__(
        self, backend: SimBackend, config: DemoConfig | None = None, seed: int = 0
    ) -> None:
        self.backend = backend
        self.config = config or DemoConfig()
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.HOVER
        self.phase_steps = 0
        self.offset = np.zeros(2)
        self.brick = -1
        self.yaw = 0.0
        self.new_attempt = True
        self.descend_z = 0.0
        self.grip_jitter = 0.0
        self.drop_jitter = np.zeros(2)
        self.perturb_steps = 0
        self.perturb_offset = np.zeros(3)

    def perturb(self, action: np.ndarray) -> np.ndarray:
        """The action to execute: `action` (the label) plus the current perturbation, if any.

        As in DART, a recorder executes the perturbed command and records the clean one,
        so the demonstrations show how the demonstrator corrects states off its own path.
        Perturbations start only while approaching (hover, descend) and move the position
        target, never the gripper.
        """
        config = self.config
        starts = config.perturb_rate / self.backend.spec.control_hz  # chance per control step
        idle = self.perturb_steps <= 0 and config.perturb_rate > 0 and self.phase in APPROACHING
        if idle and self.rng.random() < starts:
            low, high = config.perturb_s
            self.perturb_steps = int(self.rng.uniform(low, high) * self.backend.spec.control_hz)
            radius = config.perturb_xy * np.sqrt(self.rng.random())
            angle = self.rng.uniform(-np.pi, np.pi)
            self.perturb_offset = np.array(
                [
                    radius * np.cos(angle),
                    radius * np.sin(angle),
                    self.rng.uniform(0.0, config.perturb_z),
                ]
            )
        if self.perturb_steps <= 0:
            return action
        self.perturb_steps -= 1
        executed = action.copy()
        executed[:3] += self.perturb_offset
        return executed

    def _set(self, phase: Phase) -> None:
        self.phase = phase
        self.phase_steps = 0
        if phase == Phase.HOVER:
            self.new_attempt = True

    def closure(self) -> float:
        """Closing openness for the current target brick."""
        backend, config = self.backend, self.config
        brick = max(self.brick, 0)
        if config.closure == "demo":
            width = DEMO_BRICK_WIDTHS[0]
        elif config.closure == "perceived":
            width = float(backend.layout.perceived_width[brick])
        else:
            width = float(backend.scene.brick_widths[brick])
        openness = (width - config.squeeze) / backend.arms.max_gap + self.grip_jitter
        return float(np.clip(openness, 0.0, 1.0))

    def act(self) -> np.ndarray:
        """(A,) the next action."""
        backend, config = self.backend, self.config
        self.phase_steps += 1
        target = backend.tracker.target
        ee = backend.arms.ee_pos(backend.data)[0]
        max_gap = backend.arms.max_gap
        approach = config.approach_gap / max_gap
        if target < 0:
            home = ARM_HOME[backend.arms.names[0]]
            return self._action(np.array(home), self.yaw, 1.0)
        if target != self.brick and self.phase not in PLACING:
            self.brick = target
            self._set(Phase.HOVER)
            self.drop_jitter = self.rng.uniform(-config.drop_jitter, config.drop_jitter, 2)
        if self.new_attempt:
            self._start_attempt(ee)
        brick = backend.state.pos[target]
        held = bool(held_by(backend.state, 0)[target])
        grip = self.closure()
        return self._phase_action(ee, brick, held, approach, grip)

    def _start_attempt(self, ee: np.ndarray) -> None:
        backend, config = self.backend, self.config
        self.new_attempt = False
        brick_yaw = float(backend.state.yaw[self.brick])
        ee_yaw = float(backend.arms.ee_yaw(backend.data)[0])
        self.yaw = ee_yaw + float(symmetric_yaw(brick_yaw - ee_yaw))
        self.offset = self.rng.normal(0.0, config.approach_noise, 2)
        self.grip_jitter = float(self.rng.normal(0.0, config.closure_noise))
        if config.imperfect_rate and self.rng.random() < config.imperfect_rate:
            width = float(backend.scene.brick_widths[self.brick])
            side = self.rng.choice([-1.0, 1.0])
            # along the hand's x axis (across the pads): the pads catch only an edge
            self.offset += (
                side
                * config.imperfect_offset
                * width
                * np.array([np.cos(self.yaw), np.sin(self.yaw)])
            )

    def _phase_action(
        self, ee: np.ndarray, brick: np.ndarray, held: bool, approach: float, grip: float
    ) -> np.ndarray:
        config, phase, steps = self.config, self.phase, self.phase_steps
        hz = self.backend.spec.control_hz
        aim = brick[:2] + self.offset
        if phase == Phase.HOVER:
            near = np.linalg.norm(ee[:2] - aim) <= config.transit_radius
            reached = (
                np.linalg.norm(ee[:2] - aim) <= config.align_tol
                and abs(ee[2] - config.hover_z) < 0.004
            )
            opened = self.backend.reading.opening[0] >= approach - CLOSING_SEEN
            if opened and (reached or steps > config.hover_timeout_s * hz):
                self._set(Phase.DESCEND)
                self.descend_z = float(ee[2])
            height = config.hover_z if near else config.carry_z
            return self._action(np.array([*aim, height]), self.yaw, approach)
        if phase == Phase.DESCEND:
            self.descend_z = max(config.grasp_z, self.descend_z - config.descend_speed / hz)
            closing = self.backend.reading.opening[0] < approach - CLOSING_SEEN
            if ee[2] <= config.grasp_z + 0.002 or steps > 5 * hz or closing:
                self._set(Phase.CLOSE)
            return self._action(
                np.array([*aim, self.descend_z]), self.yaw, approach + config.descent_offset
            )
        if phase == Phase.CLOSE:
            if steps >= config.close_s * hz:
                self._set(Phase.LIFT)
            return self._action(
                np.array([*aim, config.grasp_z]), self.yaw, grip + config.closing_offset
            )
        if phase == Phase.LIFT:
            if ee[2] >= config.carry_z - 0.005:
                lifted = held and self.backend.state.lift[self.brick] >= 0.03
                late = config.notice_distance is not None  # seen on the way, if lost
                self._set(Phase.CARRY if lifted or late else Phase.HOVER)
            return self._action(
                np.array([ee[0], ee[1], config.carry_z]), self.yaw, grip + config.closing_offset
            )
        return self._place_action(ee, held, approach)

    def _place_action(self, ee: np.ndarray, held: bool, approach: float) -> np.ndarray:
        config, phase, steps = self.config, self.phase, self.phase_steps
        hz = self.backend.spec.control_hz
        drop = BIN_CENTRES[self.backend.layout.colour[self.brick]] + self.drop_jitter
        if phase == Phase.CARRY:
            if not held and self._lost(ee, steps):
                self._set(Phase.HOVER if config.notice_distance is None else Phase.REOPEN)
            elif np.linalg.norm(ee[:2] - drop) <= 0.005:
                self._set(Phase.LOWER)
            return self._action(np.array([*drop, config.carry_z]), self.yaw, config.carry_grip)
        if phase == Phase.REOPEN:
            if self.backend.reading.opening[0] >= approach - CLOSING_SEEN:
                self._set(Phase.HOVER)  # open, high, away from the brick: an ordinary approach
            return self._action(ee.copy(), self.yaw, approach)
        if phase == Phase.LOWER:
            if ee[2] <= config.release_z + 0.004:
                self._set(Phase.RELEASE)
            return self._action(np.array([*drop, config.release_z]), self.yaw, config.carry_grip)
        if phase == Phase.RELEASE:
            if steps >= config.release_s * hz:
                self._set(Phase.RISE)
            return self._action(np.array([*drop, config.release_z]), self.yaw, 1.0)
        if ee[2] >= config.carry_z - 0.005:
            self.brick = -1  # done: the tracker picks the next target
            self._set(Phase.HOVER)
        return self._action(np.array([*drop, config.carry_z]), self.yaw, 1.0)

    def _lost(self, ee: np.ndarray, steps: int) -> bool:
        """The carried brick, not held, is seen lost: at once, or once left far enough behind."""
        if self.config.notice_distance is None:
            return steps > 3
        behind = self.backend.state.pos[self.brick, :2] - ee[:2]
        return float(np.hypot(*behind)) > self.config.notice_distance

    def _action(self, position: np.ndarray, yaw: float, openness: float) -> np.ndarray:
        action = self.backend.hold_command()
        action[:3] = position
        action[3] = yaw
        action[4] = float(np.clip(openness, 0.0, 1.0))
        return action
