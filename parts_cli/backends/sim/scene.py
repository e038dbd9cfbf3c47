"""The MuJoCo scene, built as MJCF text by the package (nothing is downloaded).

Frames: the table top is the plane z = 0; x to the right, y away from the robot.
Each arm is a free-floating hand welded (softly) to a mocap target, with gravity
compensation, two finger pads on slide joints along the hand's y axis (each pad optionally
on a sprung hinge, `GripperConfig.pad_compliance`; the slides' ends optionally hard,
`GripperConfig.hard_finger_stops`), a site `ee` at the fingertip centre
and a wrist camera looking down between the fingers.

The bins sit along the far edge (y = BIN_Y); bricks are scattered in front of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from parts_cli.backends.sim.config import TIMESTEP, GripperConfig, SimConfig

TABLE_HALF = (0.36, 0.30)
BIN_COLOURS: tuple[str, ...] = ("red", "green", "blue")
BIN_CENTRES = np.array([[-0.17, 0.215], [0.0, 0.215], [0.17, 0.215]])  # (3, 2) x, y
BIN_HALF_INNER = (0.06, 0.05)  # inner half extents x, y
BIN_WALL = (0.004, 0.03)  # half thickness, height
BRICK_REGION = ((-0.27, 0.27), (-0.22, 0.09))  # x range, y range of initial brick centres
ARM_HOME: dict[str, tuple[float, float, float]] = {
    "right": (0.0, -0.06, 0.14),
    "left": (-0.2, -0.06, 0.14),
}
COLOUR_RGB: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.08, 0.08),
    "green": (0.08, 0.65, 0.12),
    "blue": (0.1, 0.22, 0.9),
}
PAD_HALF = (0.008, 0.003, 0.015)  # pad half extents: x (width), y (thickness), z (height)
CAMERA_HEIGHT = 0.058  # wrist camera above the fingertips (m)
WRIST_FOVY = 62.0
# `GripperConfig.hard_finger_stops`: the slides' limits as stiff as the timestep allows and nearly
# rigid. MuJoCo's default soft limit gives about 0.5 mm per newton on a finger this light, so a pad
# caught behind a bin wall lets the hand's weld pull its slide past the stroke (it breaks free at
# `arm.FINGER_BREAKAWAY`).
HARD_FINGER_STOP = f'solreflimit="{2 * TIMESTEP} 1" solimplimit="0.99 0.999 0.001"'


def arm_xml(arm: str, gripper: GripperConfig) -> tuple[str, str, str, str]:
    """(worldbody xml, actuator xml, equality xml, contact-exclude xml) for one arm."""
    hx, hy, hz = ARM_HOME.get(arm, (0.0, -0.06, 0.14))
    half_gap = gripper.max_gap / 2
    px, py, pz = PAD_HALF
    hinged = gripper.pad_compliance is not None
    stop = HARD_FINGER_STOP if gripper.hard_finger_stops else ""
    fingers = ""
    for side, sign in (("l", 1.0), ("r", -1.0)):
        pad = f"""<geom name="{arm}_pad_{side}" type="box" size="{px} {py} {pz}"
              pos="0 {sign * py} {-pz if hinged else pz}" mass="0.02" rgba="0.12 0.12 0.12 1"
              friction="{gripper.pad_friction} 0.005 0.0001" condim="4"/>"""
        if hinged:  # the pad hangs from a sprung hinge at its top edge and tilts under a squeeze
            pad = f"""<body name="{arm}_padhinge_{side}" pos="0 0 {2 * pz}" gravcomp="1">
          <joint name="{arm}_ph{side}" type="hinge" axis="1 0 0" range="-0.5 0.5"
                 stiffness="{gripper.pad_compliance}" damping="0.002" armature="0.0001"/>
          {pad}
        </body>"""
        fingers += f"""
      <body name="{arm}_finger_{side}" pos="0 0 0" gravcomp="1">
        <joint name="{arm}_f{side}" type="slide" axis="0 {sign} 0" range="0 {half_gap}"
               damping="{gripper.finger_kv}" armature="0.01" {stop}/>
        {pad}
        <geom name="{arm}_link_{side}" type="box" size="0.005 0.002 0.013"
              pos="0 {sign * (py + 0.001)} {2 * pz + 0.013}" contype="0" conaffinity="0"
              mass="0.005" rgba="0.3 0.3 0.3 1"/>
      </body>"""
    body = f"""
    <body name="{arm}_target" mocap="true" pos="{hx} {hy} {hz}"/>
    <body name="{arm}_hand" pos="{hx} {hy} {hz}" gravcomp="1">
      <freejoint name="{arm}_hand_free"/>
      <geom name="{arm}_palm" type="box" size="0.014 {half_gap + 0.012} 0.006"
            pos="0 0 {CAMERA_HEIGHT + 0.012}" mass="0.3" rgba="0.35 0.35 0.38 1"/>
      <site name="{arm}_ee" pos="0 0 0" size="0.003" rgba="1 1 0 0"/>
      <camera name="{arm}_wrist" pos="0 0 {CAMERA_HEIGHT}" xyaxes="0 1 0 -1 0 0" fovy="{WRIST_FOVY}"/>
      {fingers}
    </body>"""
    kp, fmax = gripper.finger_kp, gripper.finger_force_max
    actuators = "".join(
        f"""
    <position name="{arm}_f{side}" joint="{arm}_f{side}" kp="{kp}" ctrlrange="0 {half_gap}"
              forcerange="{-fmax} {fmax}" forcelimited="true"/>"""
        for side in ("l", "r")
    )
    equality = f"""
    <weld body1="{arm}_target" body2="{arm}_hand" solref="0.02 1" solimp="0.95 0.99 0.001"/>"""
    exclude = "".join(
        f'\n    <exclude body1="{arm}_hand" body2="{arm}_finger_{side}"/>' for side in ("l", "r")
    )
    if hinged:
        exclude += "".join(
            f'\n    <exclude body1="{arm}_hand" body2="{arm}_padhinge_{side}"/>' for side in "lr"
        )
    return body, actuators, equality, exclude


def _bins_xml() -> str:
    ix, iy = BIN_HALF_INNER
    t, h = BIN_WALL
    out = ""
    for colour, (cx, cy) in zip(BIN_COLOURS, BIN_CENTRES, strict=True):
        r, g, b = (0.55 + 0.35 * c for c in COLOUR_RGB[colour])
        rgba = f"{r:.3f} {g:.3f} {b:.3f} 1"
        walls = (
            (cx, cy + iy + t, ix + 2 * t, t),
            (cx, cy - iy - t, ix + 2 * t, t),
            (cx + ix + t, cy, t, iy),
            (cx - ix - t, cy, t, iy),
        )
        for k, (x, y, sx, sy) in enumerate(walls):
            out += f"""
    <geom name="bin_{colour}_{k}" type="box" pos="{x} {y} {h / 2}" size="{sx} {sy} {h / 2}"
          rgba="{rgba}" friction="0.3 0.005 0.0001"/>"""
    return out


def _bricks_xml(config: SimConfig) -> str:
    out = ""
    h = config.bricks.height
    for i, width in enumerate(config.brick_widths()):
        length = width * config.bricks.length_ratio
        x = -0.3 + 0.06 * i
        out += f"""
    <body name="brick{i}" pos="{x} -0.25 {h / 2}">
      <freejoint name="brick{i}_free"/>
      <geom name="brick{i}" type="box" size="{width / 2} {length / 2} {h / 2}" mass="0.012"
            rgba="0.8 0.1 0.1 1" friction="0.6 0.005 0.0001" condim="4"/>
    </body>"""
    return out


def table_scene_xml(
    model: str,
    gripper: GripperConfig,
    arms: tuple[str, ...],
    objects: str,
    *,
    sleep: bool,
    tendons: str = "",
    slices: int = 28,
) -> str:
    """The MJCF text of a scene on this table: timing, lighting, table, head camera and the
    hands of `arms`, around a task's `objects` (worldbody XML) and `tendons` (a tendon block).
    `sleep`: resting bodies sleep (MuJoCo's island sleeping). `slices`: the facets around a
    rendered cylinder or capsule (MuJoCo's default 28); llvmpipe's time goes into them."""
    arm_parts = [arm_xml(arm, gripper) for arm in arms]
    tx, ty = TABLE_HALF
    option = f'<option timestep="{TIMESTEP}" integrator="Euler" cone="elliptic" impratio="10"'
    option += '>\n    <flag sleep="enable"/>\n  </option>' if sleep else "/>"
    return f"""<mujoco model="{model}">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <!-- stiff contacts (time constant 5 ms, >= 2 timesteps): light bricks would sink otherwise -->
    <geom solref="0.005 1"/>
  </default>
  {option}
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="{slices}"/>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <worldbody>
    <light pos="0 -0.3 1.2" dir="0 0.25 -1" castshadow="false" diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="2 2 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="table" type="box" pos="0 0 -0.02" size="{tx} {ty} 0.02"
          rgba="0.72 0.68 0.6 1" friction="0.3 0.005 0.0001"/>
    <camera name="head" pos="0 -0.62 0.55" xyaxes="1 0 0 0 0.66 0.75" fovy="55"/>
    {objects}
    {"".join(part[0] for part in arm_parts)}
  </worldbody>{tendons}
  <actuator>{"".join(part[1] for part in arm_parts)}
  </actuator>
  <equality>{"".join(part[2] for part in arm_parts)}
  </equality>
  <contact>{"".join(part[3] for part in arm_parts)}
  </contact>
</mujoco>"""


def scene_xml(config: SimConfig) -> str:
    """The MJCF text of the `lego_sort` scene for `config`."""
    objects = f"{_bins_xml()}\n    {_bricks_xml(config)}"
    return table_scene_xml("parts_lego_sort", config.gripper, config.arms, objects, sleep=True)


@dataclass
class ArmHandles:
    """Indices of one arm's parts in the compiled model."""

    name: str
    mocap: int  # mocap index of the target body
    hand_body: int
    hand_qpos: int  # qpos address of the hand's free joint
    hand_qvel: int
    finger_qpos: np.ndarray  # (2,) qpos addresses of the finger slides
    finger_qvel: np.ndarray  # (2,)
    actuators: np.ndarray  # (2,) actuator ids
    pads: np.ndarray  # (2,) geom ids
    geoms: np.ndarray  # every geom of the hand and its fingers
    ee_site: int
    camera: int


@dataclass
class Scene:
    """The compiled model and the indices the backend reads every step."""

    model: mujoco.MjModel
    arms: dict[str, ArmHandles]
    brick_bodies: np.ndarray  # (N,)
    brick_geoms: np.ndarray  # (N,)
    brick_qpos: np.ndarray  # (N,) qpos address of each brick's free joint
    brick_qvel: np.ndarray  # (N,)
    brick_widths: np.ndarray  # (N,)
    geom_brick: np.ndarray  # (ngeom,) brick index of a geom, -1 if none
    geom_pad: np.ndarray  # (ngeom,) pad index (arm * 2 + side), -1 if none
    table_geom: int


def arm_handles(model: mujoco.MjModel, arm: str) -> ArmHandles:
    def jid(name: str) -> int:
        return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name))

    def gid(name: str) -> int:
        return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name))

    target = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_target"))
    fingers = [jid(f"{arm}_f{side}") for side in ("l", "r")]
    free = jid(f"{arm}_hand_free")
    hand = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_hand"))
    return ArmHandles(
        name=arm,
        mocap=int(model.body_mocapid[target]),
        hand_body=hand,
        hand_qpos=int(model.jnt_qposadr[free]),
        hand_qvel=int(model.jnt_dofadr[free]),
        finger_qpos=np.array([model.jnt_qposadr[j] for j in fingers]),
        finger_qvel=np.array([model.jnt_dofadr[j] for j in fingers]),
        actuators=np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{arm}_f{s}") for s in "lr"]
        ),
        pads=np.array([gid(f"{arm}_pad_{side}") for side in ("l", "r")]),
        geoms=np.nonzero(model.body_rootid[model.geom_bodyid] == hand)[0],
        ee_site=int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{arm}_ee")),
        camera=int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, f"{arm}_wrist")),
    )


def build_scene(config: SimConfig) -> Scene:
    """Compile the scene of `config` and collect the indices the backend needs."""
    model = mujoco.MjModel.from_xml_string(scene_xml(config))
    arms = {arm: arm_handles(model, arm) for arm in config.arms}
    count = config.bricks.count
    bodies = np.array(
        [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"brick{i}") for i in range(count)]
    )
    geoms = np.array(
        [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"brick{i}") for i in range(count)]
    )
    joints = [
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"brick{i}_free") for i in range(count)
    ]
    geom_brick = np.full(model.ngeom, -1, dtype=np.int64)
    geom_brick[geoms] = np.arange(count)
    geom_pad = np.full(model.ngeom, -1, dtype=np.int64)
    for k, handles in enumerate(arms.values()):
        geom_pad[handles.pads] = 2 * k + np.arange(2)
    return Scene(
        model=model,
        arms=arms,
        brick_bodies=bodies,
        brick_geoms=geoms,
        brick_qpos=np.array([model.jnt_qposadr[j] for j in joints]),
        brick_qvel=np.array([model.jnt_dofadr[j] for j in joints]),
        brick_widths=np.array(config.brick_widths()),
        geom_brick=geom_brick,
        geom_pad=geom_pad,
        table_geom=int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")),
    )
