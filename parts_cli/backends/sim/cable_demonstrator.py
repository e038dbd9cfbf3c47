"""A scripted demonstrator that solves `cable_insert`, with recoveries.

It reads what `CableSimBackend.policy_input` exposes (the connector's pose and grip, the
perceived destination port) and runs one phase machine:

    hover -> descend -> close -> pull --held?--> carry -> lower -> insert -> release -> rise -> done
      ^                            |  no           | dropped               <-+ not aligned
      +----------------------------+---------------+   reopen, re-approach    (back off, align)

It aims at the port the perception reports (the demonstration router's port is where its case
is), so on the test router it misses exactly as a policy fitted to it does. DART perturbations
(executed, not labelled) move the position target while approaching and carrying.
"""

from __future__ import annotations

import enum
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from parts_cli.backends.sim.cable import (
    CARRY_Z,
    COLLAR_TOP,
    GRASP_DEPTH,
    PLUG_HALF,
    SEATED_DEPTH,
    half_turn,
)
from parts_cli.backends.sim.scene import ARM_HOME

if TYPE_CHECKING:
    from parts_cli.backends.sim.cable import CableSimBackend


class CablePhase(str, enum.Enum):
    HOVER = "hover"
    DESCEND = "descend"
    CLOSE = "close"
    PULL = "pull"
    CARRY = "carry"
    LOWER = "lower"
    INSERT = "insert"
    RELEASE = "release"
    RISE = "rise"
    DONE = "done"
    REOPEN = "reopen"


MOVING = (CablePhase.HOVER, CablePhase.CARRY)  # where the large perturbations run
ALIGNING = (CablePhase.LOWER,)  # over the port, not yet going in: millimetre perturbations


class CableDemoConfig(BaseModel):
    """How the scripted cable demonstrator moves."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hover_z: float = Field(default=0.1, description="Fingertip height above the connector (m).")
    carry_z: float = Field(default=CARRY_Z, description="Transport height (m).")
    lower_gap: float = Field(
        default=0.006, description="Connector bottom above the mouth before inserting (m)."
    )
    insert_speed: float = Field(default=0.025, description="Insertion speed (m/s).")
    push: float = Field(default=0.003, description="Target this far below seated (m).")
    align_tol: float = Field(default=0.0015, description="Planar alignment before going down (m).")
    close_s: float = Field(default=0.6, description="Time given to the fingers to close (s).")
    release_s: float = Field(default=0.5, description="Time given to the fingers to open (s).")
    aim_noise: float = Field(default=0.0003, description="Std of the per-attempt planar aim (m).")
    perturb_rate: float = Field(default=0.0, ge=0.0, description="DART perturbations per second.")
    perturb_s: tuple[float, float] = Field(default=(0.3, 0.8), description="Their duration (s).")
    perturb_xy: float = Field(default=0.03, ge=0.0, description="Their planar radius (m).")
    perturb_fine_xy: float = Field(
        default=0.004,
        ge=0.0,
        description="Planar radius (m) of the perturbations over the port (aligning, at five times "
        "`perturb_rate`), so the demonstrations show millimetre corrections where insertion "
        "needs them.",
    )
    perturb_z: float = Field(default=0.02, ge=0.0, description="Their largest upward offset (m).")


class CableDemonstrator:
    """One action per control step for the arm of a `CableSimBackend`."""

    def __init__(
        self, backend: CableSimBackend, config: CableDemoConfig | None = None, seed: int = 0
    ) -> None:
        self.backend = backend
        self.config = config or CableDemoConfig()
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.phase = CablePhase.HOVER
        self.phase_steps = 0
        self.aim = np.zeros(2)
        self.perturb_steps = 0
        self.perturb_offset = np.zeros(3)

    def _set(self, phase: CablePhase) -> None:
        self.phase = phase
        self.phase_steps = 0
        if phase in (CablePhase.HOVER, CablePhase.LOWER):
            self.aim = self.rng.normal(0.0, self.config.aim_noise, 2)

    def perturb(self, action: np.ndarray) -> np.ndarray:
        """The executed action: `action` plus the current DART perturbation, if any."""
        config, hz = self.config, self.backend.spec.control_hz
        fine = self.phase in ALIGNING
        if self.phase not in MOVING and not fine:
            self.perturb_steps = 0  # going down to contact: no perturbation
        rate = 5 * config.perturb_rate if fine else config.perturb_rate  # the aligning is short
        idle = self.perturb_steps <= 0 and rate > 0
        if idle and (fine or self.phase in MOVING) and self.rng.random() < rate / hz:
            self.perturb_steps = int(self.rng.uniform(*config.perturb_s) * hz)
            radius = (config.perturb_fine_xy if fine else config.perturb_xy) * np.sqrt(
                self.rng.random()
            )
            angle = self.rng.uniform(-np.pi, np.pi)
            rise = 0.0 if fine else self.rng.uniform(0, config.perturb_z)
            self.perturb_offset = np.array([radius * np.cos(angle), radius * np.sin(angle), rise])
        if self.perturb_steps <= 0:
            return action
        self.perturb_steps -= 1
        executed = action.copy()
        executed[:3] += self.perturb_offset
        return executed

    def act(self) -> np.ndarray:
        """(A,) the next action."""
        backend, config = self.backend, self.config
        hz = backend.spec.control_hz
        self.phase_steps += 1
        steps, phase = self.phase_steps, self.phase
        state, reading = backend.state, backend.reading
        ee, ee_yaw = reading.ee[0], float(reading.yaw[0])
        held = state.held(0)
        grip_z = state.pos[2] + PLUG_HALF[2] - GRASP_DEPTH  # fingertips where they grip
        plug_yaw = ee_yaw + half_turn(state.yaw - ee_yaw)
        port = backend.layout.perceived_dest + self.aim
        port_yaw = ee_yaw + half_turn(float(backend.layout.dest[2]) - ee_yaw)
        hold_z = ee[2] - (state.bottom - COLLAR_TOP)  # fingertip height for the bottom at the mouth
        if phase == CablePhase.HOVER:
            target = state.pos[:2] + self.aim
            if (
                np.linalg.norm(ee[:2] - target) <= config.align_tol
                and abs(ee[2] - config.hover_z) < 0.005
            ):
                self._set(CablePhase.DESCEND)
            return self._action([*target, config.hover_z], plug_yaw, 1.0)
        if phase == CablePhase.DESCEND:
            if np.linalg.norm(ee[:2] - state.pos[:2] - self.aim) > 0.003:
                self._set(CablePhase.HOVER)  # pushed off the connector: align again
            elif ee[2] <= grip_z + 0.002:
                self._set(CablePhase.CLOSE)
            return self._action([*(state.pos[:2] + self.aim), grip_z], plug_yaw, 1.0)
        if phase == CablePhase.CLOSE:
            if steps >= config.close_s * hz:
                self._set(CablePhase.PULL)
            return self._action([ee[0], ee[1], grip_z], plug_yaw, 0.0)
        if phase == CablePhase.PULL:
            if not held and steps > 3:
                self._set(CablePhase.REOPEN)
            elif ee[2] >= config.carry_z - 0.005:
                self._set(CablePhase.CARRY)
            return self._action([ee[0], ee[1], config.carry_z], plug_yaw, 0.0)
        if phase == CablePhase.REOPEN:
            if reading.opening[0] >= 0.9:
                self._set(CablePhase.HOVER)
            return self._action([ee[0], ee[1], max(ee[2], config.hover_z)], ee_yaw, 1.0)
        if not held and phase in (CablePhase.CARRY, CablePhase.LOWER, CablePhase.INSERT):
            self._set(CablePhase.REOPEN)
            return self._action(list(ee), ee_yaw, 1.0)
        if phase == CablePhase.CARRY:
            if np.linalg.norm(state.tip[:2] - port) <= 0.004:
                self._set(CablePhase.LOWER)
            return self._action([*self._ee_over(port), config.carry_z], port_yaw, 0.0)
        if phase in (CablePhase.LOWER, CablePhase.INSERT):
            return self._insert_action(ee, hold_z, port, port_yaw)
        if phase == CablePhase.RELEASE:
            if steps >= config.release_s * hz:
                self._set(CablePhase.RISE)
            return self._action(list(ee), ee_yaw, 1.0)
        if phase == CablePhase.RISE:
            if ee[2] >= config.carry_z - 0.005:
                self._set(CablePhase.DONE)
            return self._action([ee[0], ee[1], config.carry_z], ee_yaw, 1.0)
        home = ARM_HOME[backend.arms.names[0]]
        return self._action(list(home), ee_yaw, 1.0)

    def _insert_action(
        self, ee: np.ndarray, hold_z: float, port: np.ndarray, port_yaw: float
    ) -> np.ndarray:
        """Lower and insert as a funnel, every choice read from the observation: over the port
        and aligned within `align_tol`, go down; not aligned, come up to `lower_gap` above the
        mouth (a connector stalled on the collar backs off the same way) and align; seated
        deeper than SEATED_DEPTH, let go."""
        config, state = self.config, self.backend.state
        error = float(np.linalg.norm(state.tip[:2] - port))
        depth = COLLAR_TOP - state.bottom
        if depth >= SEATED_DEPTH + 0.002:
            self._set(CablePhase.RELEASE)
            return self._action(list(ee), float(self.backend.reading.yaw[0]), 1.0)
        xy = self._ee_over(port)
        if error <= config.align_tol or (depth > 0.001 and error <= 2 * config.align_tol):
            self.phase = CablePhase.INSERT
            step = config.insert_speed / self.backend.spec.control_hz
            z = max(hold_z - SEATED_DEPTH - config.push, ee[2] - 4 * step)
        else:
            self.phase = CablePhase.LOWER
            z = hold_z + config.lower_gap
        return self._action([*xy, z], port_yaw, 0.0)

    def _ee_over(self, port: np.ndarray) -> np.ndarray:
        """The fingertip position that puts the connector's tip over `port` (the grip's planar
        offset from the fingertips carried along)."""
        backend = self.backend
        return port + (backend.reading.ee[0, :2] - backend.state.tip[:2])

    def _action(
        self, position: list[float] | np.ndarray, yaw: float, openness: float
    ) -> np.ndarray:
        action = self.backend.hold_command()
        action[:3] = position
        action[3] = yaw
        action[4] = float(np.clip(openness, 0.0, 1.0))
        return action
