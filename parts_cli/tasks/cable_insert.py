"""The `cable_insert` task's catalogue: unplug a cable from one router, plug it into another.

Contracts are checked against it; the sim publishes it (`parts_cli.backends.sim.cable`).
"""

from __future__ import annotations

from parts_cli.catalogue import STANDARD_PRIMITIVES, Signal, TaskSpec, arm_actions

SIGNALS = (
    Signal(name="ee.x", unit="m", description="end-effector x", per_arm=True),
    Signal(name="ee.y", unit="m", description="end-effector y", per_arm=True),
    Signal(name="ee.z", unit="m", description="end-effector z", per_arm=True),
    Signal(name="ee.yaw", unit="rad", description="end-effector yaw", per_arm=True),
    Signal(name="gripper.opening", unit="1", description="measured openness", per_arm=True),
    Signal(name="gripper.force", unit="N", description="grip force", per_arm=True),
    Signal(name="wrench.fz", unit="N", description="wrist force along z", per_arm=True),
    Signal(name="plug.held", unit="bool", description="the connector is in the gripper"),
    Signal(name="plug.offset_x", unit="m", description="connector tip minus port centre, x"),
    Signal(name="plug.offset_y", unit="m", description="connector tip minus port centre, y"),
    Signal(name="plug.depth", unit="m", description="insertion depth of the connector in the port"),
    Signal(name="plug.seated", unit="bool", description="the connector is latched in the port"),
    Signal(
        name="wrist.port_visible",
        unit="bool",
        description="wrist camera: the destination port is visible",
        rate_hz=10.0,
    ),
    Signal(name="task.unplugged", unit="bool", description="the cable left the source router"),
    Signal(name="task.time", unit="s", description="robot time since the episode began"),
)

SPEC = TaskSpec(
    name="cable_insert",
    description="Unplug a cable from a source router and insert it into a destination router.",
    arms=("right",),
    signals=SIGNALS,
    actions=arm_actions("right"),
    primitives=STANDARD_PRIMITIVES,
    subtasks=("unplug", "insert"),
    control_hz=30.0,
    deadline_s=60.0,
)
