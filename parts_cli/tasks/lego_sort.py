"""The `lego_sort` task's catalogue: 10 small bricks, three colour bins, 150 s.

The MuJoCo physics of this task lives in `parts_cli.backends.sim`; this module is
what any backend running the task (sim or a real robot) must publish.
"""

from __future__ import annotations

from parts_cli.catalogue import STANDARD_PRIMITIVES, Signal, TaskSpec, arm_actions

ARMS = ("right",)

SIGNALS = (
    # proprioception, per arm (contracts may write `ee.z` for `<arm>.ee.z`)
    Signal(name="ee.x", unit="m", description="end-effector x in the table frame", per_arm=True),
    Signal(name="ee.y", unit="m", description="end-effector y in the table frame", per_arm=True),
    Signal(name="ee.z", unit="m", description="end-effector (fingertip centre) z", per_arm=True),
    Signal(name="ee.yaw", unit="rad", description="end-effector yaw", per_arm=True),
    Signal(
        name="ee.height", unit="m", description="fingertip height above the table top", per_arm=True
    ),
    Signal(
        name="gripper.opening",
        unit="1",
        description="measured openness, 0 closed .. 1 open",
        per_arm=True,
    ),
    Signal(name="gripper.command", unit="1", description="commanded openness", per_arm=True),
    Signal(
        name="gripper.gap", unit="m", description="distance between the finger pads", per_arm=True
    ),
    Signal(
        name="gripper.contact",
        unit="bool",
        description="both finger pads touch an object",
        per_arm=True,
    ),
    Signal(name="gripper.force", unit="N", description="mean finger grip force", per_arm=True),
    Signal(
        name="ee.over_bin", unit="bool", description="the end effector is above a bin", per_arm=True
    ),
    # scene perception (from the simulator's segmentation / a real robot's detector)
    Signal(
        name="brick.distance",
        unit="m",
        description="planar distance from the EE to the nearest loose brick",
    ),
    Signal(
        name="brick.lift_height",
        unit="m",
        description="height of the brick nearest the gripper above the table",
    ),
    Signal(
        name="brick.in_bin",
        unit="bool",
        description="the brick nearest the gripper lies inside a bin",
    ),
    Signal(
        name="brick.width", unit="m", description="estimated width of the brick nearest the gripper"
    ),
    # image-derived evidence from the wrist camera (OpenCV on a rendered image, 10 Hz)
    Signal(
        name="wrist.brick_centered",
        unit="bool",
        description="wrist camera: a brick is near the image centre (between the fingers)",
        rate_hz=10.0,
    ),
    Signal(
        name="wrist.brick_held",
        unit="bool",
        description="wrist camera: a brick fills the space between the finger pads",
        rate_hz=10.0,
    ),
    Signal(
        name="wrist.brick_pixels",
        unit="px",
        description="wrist camera: brick-coloured pixels in the central region",
        rate_hz=10.0,
    ),
    # task state
    Signal(name="task.sorted", unit="1", description="bricks in their correct bin"),
    Signal(name="task.time", unit="s", description="robot time since the episode began"),
)

SPEC = TaskSpec(
    name="lego_sort",
    description="Sort 10 small bricks of three colours into three colour bins within 150 s.",
    arms=ARMS,
    signals=SIGNALS,
    actions=arm_actions("right"),
    primitives=STANDARD_PRIMITIVES,
    subtasks=("grasp",),
    control_hz=30.0,
    deadline_s=150.0,
)
