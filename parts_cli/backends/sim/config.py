"""Configuration of the MuJoCo sim: timing, gripper, bricks, randomisation.

Timing: the control period is 1/30 s and the physics timestep 1/480 s, so each
control step runs exactly `SUBSTEPS` = 16 physics steps (one `mj_step(..., nstep=16)`).

Gripper openness g in [0, 1] maps linearly to the commanded gap between the finger
pads, g * `max_gap`. Each finger is a slide joint driven by a position actuator with
stiffness `finger_kp` whose force is capped at `finger_force_max`: closing on a brick
of width w with a commanded gap c < w squeezes with about kp * (w - c) / 2 per finger
(capped), so a command close to the brick's width holds it only weakly and it can slip.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

CONTROL_HZ = 30.0
TIMESTEP = 1.0 / 480.0
SUBSTEPS = 16  # whole physics steps per control period: 16 * (1/480 s) = 1/30 s

# Brick widths (m) along the gripper's closing axis.
DEMO_BRICK_WIDTHS: tuple[float, ...] = (0.032,)
TEST_BRICK_WIDTHS: tuple[float, ...] = (0.026, 0.023)

# The demonstrator's fixed approach gap (m): only moderately wider than a demo brick.
APPROACH_GAP = 0.044

BrickSize = Literal["demo", "test"]


class GripperConfig(BaseModel):
    """A force-limited parallel-jaw gripper driven by a mocap target."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_gap: float = Field(default=0.05, description="Pad gap (m) at openness 1.")
    finger_kp: float = Field(default=75.0, description="Finger position-actuator stiffness (N/m).")
    finger_kv: float = Field(default=1.0, description="Finger joint damping (N s/m).")
    finger_force_max: float = Field(
        default=1.2, description="Force cap of each finger actuator (N)."
    )
    pad_compliance: float | None = Field(
        default=None,
        gt=0.0,
        description="Stiffness (N m/rad) of a sprung hinge at the top of each pad, so the pads "
        "tilt under a squeeze as an adaptive gripper's fingertips do; None: rigid pads.",
    )
    hard_finger_stops: bool = Field(
        default=False,
        description="End each finger slide in a hard stop instead of MuJoCo's soft joint limit, "
        "which a pad caught behind a bin wall is pulled past (up to `arm.FINGER_BREAKAWAY`, "
        "where it breaks free); off by default, "
        "because the shipped base policy was trained without it.",
    )
    pad_friction: float = Field(
        default=0.1, description="Pad friction; MuJoCo uses the max of the pair."
    )
    max_speed: float = Field(default=0.08, description="Velocity limit of the EE target (m/s).")
    max_yaw_rate: float = Field(default=2.0, description="Yaw-rate limit of the EE target (rad/s).")


class BrickConfig(BaseModel):
    """The bricks of `lego_sort` and the randomisation of their physics."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    count: int = Field(default=10, description="Bricks on the table.")
    height: float = Field(default=0.018, description="Brick height (m).")
    length_ratio: float = Field(default=1.0, description="Length / width of the footprint.")
    mass_range: tuple[float, float] = Field(
        default=(0.010, 0.020), description="Mass (kg), uniform per brick."
    )
    friction_range: tuple[float, float] = Field(
        default=(0.4, 0.8), description="Sliding friction, uniform per brick."
    )
    width_noise: float = Field(
        default=0.001, description="Std (m) of the perceived-width estimate."
    )


class SimConfig(BaseModel):
    """Everything that fixes one sim scene."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    arms: tuple[str, ...] = Field(default=("right",), description="Arms; each gets one gripper.")
    brick_size: BrickSize = Field(
        default="test", description="`demo` (large) or `test` (small) bricks."
    )
    gripper: GripperConfig = Field(
        default_factory=lambda: GripperConfig(), description="The gripper."
    )
    bricks: BrickConfig = Field(default_factory=lambda: BrickConfig(), description="The bricks.")
    deadline_s: float = Field(
        default=150.0, gt=0, description="Episode deadline (s of simulated time)."
    )
    evidence: bool = Field(
        default=True, description="Render the wrist camera for image-derived signals."
    )
    wrist_size: int = Field(default=64, description="Wrist-camera image side (px).")
    evidence_every: int = Field(
        default=3, ge=1, description="Render the wrist camera every N control steps."
    )
    images: tuple[str, ...] = Field(
        default=(), description="Cameras (`head`, `<arm>_wrist`) rendered into every observation."
    )
    image_size: tuple[int, int] = Field(
        default=(320, 240), description="Width, height of `images`."
    )

    def brick_widths(self) -> tuple[float, ...]:
        """Width of each brick, cycling through the size set."""
        sizes = DEMO_BRICK_WIDTHS if self.brick_size == "demo" else TEST_BRICK_WIDTHS
        return tuple(sizes[i % len(sizes)] for i in range(self.bricks.count))
