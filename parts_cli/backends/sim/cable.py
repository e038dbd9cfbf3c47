"""`cable_insert` in MuJoCo: unplug a connector from one router, plug it into another.

The scene: the table of `lego_sort`, the same mocap-driven parallel-jaw hand (`scene.arm_xml`),
two routers and a connector on a cable. Each router is a mocap body (so every episode can
place it anew) whose case carries a raised collar around a socket open at the top; the
connector (a free box) starts seated in the source router's socket, and a spatial tendon
from its top to the source router's back is the cable: slack, it pulls only once taut.

    socket mouth      COLLAR_TOP above the table, SOCKET_DEPTH deep, CLEARANCE per side
    seated            connector bottom at least SEATED_DEPTH below the mouth, inside it

The distribution shift: the base policy perceives a router by its case (centre and yaw,
`policy_input`) and has only seen the demonstration router, whose port sits at the case's
centre. The test router's port sits off that centre along the case's own x axis by a
per-episode amount in `TEST_PORT_SHIFT`, so the base aims beside the socket, the connector
lands on the collar and is let go there. The world-frame correction turns with the
router's yaw (drawn from +-ROUTER_YAW), which the hand's own yaw shows once it is aligned.

Per-episode stages (ground truth), each the fraction of episodes in which it held, whatever the
other stages did (the paper's Sec. IV-A; a seated connector was transported and unplugged first):

    unplug     connector out of the source socket and held            / episodes
    transport  held within PORT_NEAR of the destination port          / episodes
    insert     seated in the destination socket and let go            / episodes

Progress is the paper's (Sec. IV-A): one half for the unplug, one half for the insert, as reached
by the deadline (insert: seated then); full-task success is the connector seated and released.
Transport is a stage of the report, not of the progress.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from parts_cli.backends.protocol import Human, MotionResult, Observation, TaskReport
from parts_cli.backends.sim.arm import ArmController, proprio, wrap_angle
from parts_cli.backends.sim.config import CONTROL_HZ, SUBSTEPS, GripperConfig
from parts_cli.backends.sim.evidence import make_renderer
from parts_cli.backends.sim.robot import STATE_SPEC, SimRobot
from parts_cli.backends.sim.scene import ArmHandles, arm_handles, table_scene_xml
from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError
from parts_cli.tasks import get_task_spec

PLUG_HALF = (0.006, 0.008, 0.015)  # connector half extents: x, y (the gripper's closing axis), z
CLEARANCE = 0.0025  # socket gap per side (m)
CASE_HALF = (0.045, 0.035, 0.014)  # router case half extents
COLLAR_WALL = 0.004  # collar wall thickness (m)
CHAMFER = 0.002  # the mouth's lead-in: a 45-degree slope this wide (m) on every inner edge
CASE_TOP = 2 * CASE_HALF[2]  # the case's top face above the table
COLLAR_TOP = 0.040  # the socket's mouth above the table
SOCKET_DEPTH = COLLAR_TOP - CASE_TOP
SEATED_DEPTH = 0.008  # connector bottom this far below the mouth, inside it: seated
PORT_NEAR = 0.01  # planar distance to the port that counts as transported (m)
GRASP_DEPTH = 0.012  # the fingertips this far below the connector's top when gripping
ROUTER_YAW = 1.2  # router yaw drawn from +-ROUTER_YAW (rad)
SOURCE_REGION = ((-0.22, -0.10), (-0.04, 0.12))  # x range, y range of the source router
DEST_REGION = ((0.08, 0.22), (-0.04, 0.12))
TEST_PORT_SHIFT = (0.001, 0.0055)  # the test port's offset along the case's x axis (m), uniform
PERCEPTION_NOISE = 0.0002  # std (m) of the perceived router centre
CABLE_LENGTH = 0.6  # the cable's length (m): the tendon's upper limit
PORT_RGB = (0.95, 0.78, 0.05)  # the collar's colour, what `wrist.port_visible` looks for
PORT_PIXELS = 0.04  # collar-coloured fraction of the wrist frame's centre: the port is in view
# A connector jammed on the collar rocks in the closed pads, and MuJoCo drops a pad's contact
# for a step or two while it does; a grip sensor bridges such gaps while the fingers stay shut.
GRIP_HOLD_STEPS = 3
RESTAGE_HANDOVER = (0.01, 0.04)  # restaging hands over this far (m) short of the perceived port
RESTAGE_SCRIPT_S = 25.0  # the scripted carry that restages gives up after this long
FRAME_REACH = 0.02  # m: more than the connector travels between two wrist frames
CARRY_Z = 0.11  # fingertip height of the base's carry (the demonstrator's)
RouterModel = Literal["demo", "test"]
SIGNALS_PER_ARM = (
    "ee.x",
    "ee.y",
    "ee.z",
    "ee.yaw",
    "gripper.opening",
    "gripper.force",
    "wrench.fz",
)
POLICY_FIELDS: tuple[str, ...] = (
    "ee.x",
    "ee.y",
    "ee.z",
    "ee.yaw",
    "gripper.command",
    "gripper.opening",
    "plug.dx",
    "plug.dy",
    "plug.dz",
    "plug.dyaw",
    "plug.held",
    "port.dx",
    "port.dy",
    "port.dz",
    "port.dyaw",
    "plug.unplugged",
    "time.left",
)


class CableConfig(BaseModel):
    """Everything that fixes one `cable_insert` scene."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    arms: tuple[str, ...] = Field(default=("right",), description="Arms; the task has one.")
    router: RouterModel = Field(
        default="test",
        description="`demo`: the destination port at its case's centre (what the base policy "
        "was shown); `test`: the port off centre by TEST_PORT_SHIFT along the case's x axis.",
    )
    gripper: GripperConfig = Field(default_factory=lambda: GripperConfig())
    deadline_s: float = Field(
        default=60.0, gt=0, description="Episode deadline (s of simulated time)."
    )
    evidence: bool = Field(default=True, description="Render the wrist camera for its signal.")
    wrist_size: int = Field(default=64, description="Wrist-camera image side (px).")
    evidence_every: int = Field(
        default=3, ge=1, description="Render the wrist camera every N steps."
    )
    images: tuple[str, ...] = Field(default=(), description="Cameras rendered into observations.")
    image_size: tuple[int, int] = Field(
        default=(320, 240), description="Width, height of `images`."
    )


# -- scene ------------------------------------------------------------------------------------
def _router_xml(name: str) -> str:
    """A mocap router: its case, the collar's four walls around the socket, a cable anchor."""
    ix, iy = PLUG_HALF[0] + CLEARANCE, PLUG_HALF[1] + CLEARANCE
    t, h = COLLAR_WALL, SOCKET_DEPTH / 2
    cx, cy, cz = CASE_HALF
    rgba = f"{PORT_RGB[0]} {PORT_RGB[1]} {PORT_RGB[2]} 1"
    walls = ((0, iy + t / 2, ix + t, t / 2), (0, -iy - t / 2, ix + t, t / 2),
             (ix + t / 2, 0, t / 2, iy), (-ix - t / 2, 0, t / 2, iy))  # fmt: skip
    out = f"""
    <body name="{name}" mocap="true" pos="0 0 0">
      <geom name="{name}_case" type="box" pos="0 0 {cz}" size="{cx} {cy} {cz}"
            rgba="0.22 0.23 0.27 1" friction="0.5 0.005 0.0001"/>
      <geom name="{name}_label" type="box" pos="0 0 {CASE_TOP + 0.0005}" size="0.026 0.03 0.0005"
            rgba="{rgba}" contype="0" conaffinity="0"/>
      <site name="{name}_anchor" pos="{-cx} 0 {cz}" size="0.003"/>"""
    for k, (x, y, sx, sy) in enumerate(walls):
        out += f"""
      <geom name="{name}_collar{k}" type="box" pos="{x} {y} {CASE_TOP + h}" size="{sx} {sy} {h}"
            rgba="{rgba}" friction="0.3 0.005 0.0001"/>"""
    # The mouth's lead-in: a square bar turned 45 degrees along each inner top edge, whose upper
    # inner face is a CHAMFER-wide slope from the mouth down into the socket.
    c, half = CHAMFER, CHAMFER / np.sqrt(2)
    top = COLLAR_TOP - c
    bars = ((0, iy + c, ix, "1 0 0"), (0, -iy - c, ix, "1 0 0"),
            (ix + c, 0, iy, "0 1 0"), (-ix - c, 0, iy, "0 1 0"))  # fmt: skip
    for k, (x, y, length, axis) in enumerate(bars):
        out += f"""
      <geom name="{name}_leadin{k}" type="box" pos="{x} {y} {top}" size="{length if axis == "1 0 0" else half} {half if axis == "1 0 0" else length} {half}"
            axisangle="{axis} {np.pi / 4}" rgba="{rgba}" friction="0.3 0.005 0.0001"/>"""
    return out + "\n    </body>"


def scene_xml(config: CableConfig) -> str:
    """The MJCF text of the `cable_insert` scene."""
    px, py, pz = PLUG_HALF
    objects = f"""{_router_xml("source")}
    {_router_xml("dest")}
    <body name="plug" pos="0 0 {CASE_TOP + pz}">
      <freejoint name="plug_free"/>
      <geom name="plug" type="box" size="{px} {py} {pz}" mass="0.01" rgba="0.92 0.92 0.9 1"
            friction="0.8 0.03 0.0001" condim="4"/>
      <site name="plug_top" pos="{-px} 0 {pz}" size="0.002"/>
    </body>"""
    tendons = f"""
  <tendon>
    <spatial name="cable" limited="true" range="0 {CABLE_LENGTH}" width="0.002"
             rgba="0.1 0.1 0.1 1">
      <site site="plug_top"/>
      <site site="source_anchor"/>
    </spatial>
  </tendon>"""
    # The cable, a cylinder across the wrist camera's view, took 1.7 of its 2 ms per frame with
    # 28 facets; with 16, `wrist.port_visible` was the same on every step of 12 demonstrations.
    return table_scene_xml(
        "parts_cable_insert", config.gripper, config.arms, objects, sleep=False, tendons=tendons,
        slices=16,
    )  # fmt: skip


@dataclass
class CableScene:
    """The compiled model and the indices the backend reads every step."""

    model: mujoco.MjModel
    arms: dict[str, ArmHandles]
    plug_body: int
    plug_geom: int
    plug_qpos: int
    plug_qvel: int
    routers: dict[str, int]  # name -> mocap index
    router_geoms: np.ndarray  # every geom of both routers
    dest_case: int  # the destination case's geom (moved off the socket for the test router)
    geom_pad: np.ndarray  # (ngeom,) pad index (arm * 2 + side), -1 if none
    table_geom: int


def build_cable_scene(config: CableConfig) -> CableScene:
    model = mujoco.MjModel.from_xml_string(scene_xml(config))
    arms = {arm: arm_handles(model, arm) for arm in config.arms}

    def body(name: str) -> int:
        return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name))

    joint = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "plug_free"))
    routers = {name: int(model.body_mocapid[body(name)]) for name in ("source", "dest")}
    router_bodies = [body(name) for name in routers]
    geom_pad = np.full(model.ngeom, -1, dtype=np.int64)
    for k, handles in enumerate(arms.values()):
        geom_pad[handles.pads] = 2 * k + np.arange(2)
    return CableScene(
        model=model,
        arms=arms,
        plug_body=body("plug"),
        plug_geom=int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "plug")),
        plug_qpos=int(model.jnt_qposadr[joint]),
        plug_qvel=int(model.jnt_dofadr[joint]),
        routers=routers,
        router_geoms=np.nonzero(np.isin(model.geom_bodyid, router_bodies))[0],
        dest_case=int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "dest_case")),
        geom_pad=geom_pad,
        table_geom=int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")),
    )


# -- layout -----------------------------------------------------------------------------------
@dataclass
class CableLayout:
    """One seeded episode: where the routers stand, where the test port sits, what is seen."""

    source: np.ndarray  # (3,) x, y, yaw of the source router
    dest: np.ndarray  # (3,) x, y, yaw of the destination router
    port_shift: float  # the destination port's offset along its case's x axis (m)
    perceived_dest: np.ndarray  # (2,) the destination case centre the perception reports

    def port(self, which: str = "dest") -> np.ndarray:
        """(2,) the socket's centre in the table frame."""
        x, y, yaw = self.dest if which == "dest" else self.source
        shift = self.port_shift if which == "dest" else 0.0
        return np.array([x + shift * np.cos(yaw), y + shift * np.sin(yaw)])


def sample_cable_layout(seed: int, router: RouterModel) -> CableLayout:
    rng = np.random.default_rng(seed)

    def pose(region: tuple[tuple[float, float], tuple[float, float]]) -> np.ndarray:
        (x0, x1), (y0, y1) = region
        return np.array(
            [rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-ROUTER_YAW, ROUTER_YAW)]
        )

    source, dest = pose(SOURCE_REGION), pose(DEST_REGION)
    shift = float(rng.uniform(*TEST_PORT_SHIFT)) if router == "test" else 0.0
    return CableLayout(source, dest, shift, dest[:2] + rng.normal(0.0, PERCEPTION_NOISE, 2))


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


# -- ground truth -----------------------------------------------------------------------------
@dataclass
class PlugState:
    """Ground truth of the connector at one instant."""

    pos: np.ndarray  # (3,) centre
    yaw: float
    tip: np.ndarray  # (3,) the bottom face's centre (the connector may tilt in the grip)
    bottom: float  # lowest point of the bottom face above the table (m)
    upright: bool
    touch: np.ndarray  # (n_pads,) the connector touches each pad
    offset: np.ndarray  # (2,) bottom centre minus the destination port's centre
    depth: float  # below the destination mouth, 0 unless inside the socket's footprint
    in_source: bool  # still in the source socket
    seated: bool
    fz: float  # z force the routers and table exert on the connector and the hand (N)
    grip: bool = False  # the first arm holds it (contact, bridged over GRIP_HOLD_STEPS; below)

    def held(self, arm: int = 0) -> bool:
        """Both pads of `arm` hold the connector (the first arm's bridged, see `grip`)."""
        return self.grip if arm == 0 else bool(self.touch[2 * arm] and self.touch[2 * arm + 1])


def _inside(offset: np.ndarray, yaw: float, rel_yaw: float, margin: float) -> bool:
    """The connector's centre lies within the socket's footprint (router frame), yaw aligned."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([c * offset[0] + s * offset[1], -s * offset[0] + c * offset[1]])
    aligned = abs(float(wrap_angle(2 * rel_yaw))) / 2 <= 0.2
    return bool(
        abs(local[0]) <= CLEARANCE + margin and abs(local[1]) <= CLEARANCE + margin and aligned
    )


def plug_state(
    scene: CableScene, data: mujoco.MjData, layout: CableLayout, hands: list[set[int]]
) -> PlugState:
    pos = data.xpos[scene.plug_body].copy()
    mat = data.xmat[scene.plug_body]
    yaw = float(np.arctan2(mat[3], mat[0]))
    upright = bool(mat[8] >= 0.95)
    axis = np.array([mat[2], mat[5], mat[8]])  # the connector's own z axis in the table frame
    tip = pos - PLUG_HALF[2] * axis
    bottom = float(tip[2] - PLUG_HALF[0] * abs(mat[6]) - PLUG_HALF[1] * abs(mat[7]))
    touch = np.zeros(2 * len(hands), dtype=bool)
    fz = 0.0
    pairs = [(int(a), int(b)) for a, b in data.contact.geom[: data.ncon]]
    for a, b in pairs:
        for mine, other in ((a, b), (b, a)):
            if mine == scene.plug_geom and scene.geom_pad[other] >= 0:
                touch[scene.geom_pad[other]] = True
    carried = set().union(*hands)
    if touch[0] and touch[1]:  # held by the first arm: the connector moves with the hand
        carried.add(scene.plug_geom)
    force = np.zeros(6)
    for i, (a, b) in enumerate(pairs):
        if (a in carried) != (b in carried):
            mujoco.mj_contactForce(scene.model, data, i, force)
            world = data.contact.frame[i].reshape(3, 3).T @ force[:3]  # on geom 2, from geom 1
            fz += float(world[2] if b in carried else -world[2])
    offset = tip[:2] - layout.port("dest")
    depth = 0.0
    dest_yaw = float(layout.dest[2])
    if _inside(offset, dest_yaw, yaw - dest_yaw, 0.004):
        depth = max(0.0, COLLAR_TOP - bottom)
    src_offset = tip[:2] - layout.port("source")
    src_yaw = float(layout.source[2])
    in_source = _inside(src_offset, src_yaw, yaw - src_yaw, 0.004) and bottom < COLLAR_TOP - 0.001
    seated = upright and depth >= SEATED_DEPTH and _inside(offset, dest_yaw, yaw - dest_yaw, 0.0005)
    return PlugState(pos, yaw, tip, bottom, upright, touch, offset, depth, in_source, seated, fz)


@dataclass
class CableTracker:
    """The stages of one episode, updated every control step."""

    deadline_s: float
    unplugged_s: float | None = None
    transported_s: float | None = None
    completion_s: float | None = None
    seated_now: bool = False
    released_now: bool = False
    drops: int = 0
    time: float = 0.0
    at_deadline: TaskReport | None = None
    _held: bool = field(default=False, repr=False)

    def update(self, time: float, state: PlugState) -> None:
        self.time = time
        held = state.held(0)
        if self._held and not held and not state.seated:
            self.drops += 1
        self._held = held
        if (
            self.unplugged_s is None
            and held
            and not state.in_source
            and state.bottom > COLLAR_TOP + 0.005
        ):
            self.unplugged_s = time
        near = float(np.hypot(*state.offset)) <= PORT_NEAR and state.bottom <= COLLAR_TOP + 0.03
        if self.unplugged_s is not None and self.transported_s is None and held and near:
            self.transported_s = time
        self.seated_now = state.seated
        self.released_now = state.seated and not held
        if self.transported_s is not None and self.completion_s is None and self.released_now:
            self.completion_s = time
        if self.at_deadline is None and time >= self.deadline_s - 1e-9:  # a hair under: its step
            self.at_deadline = self._report_now()

    def report(self) -> TaskReport:
        """The stages now or, once the deadline has passed (a training attempt may run on past
        it), as its step found them."""
        return self.at_deadline or self._report_now()

    def _report_now(self) -> TaskReport:
        unplugged = self.unplugged_s is not None
        transported = self.transported_s is not None
        inserted = transported and self.released_now
        progress = (int(unplugged) + int(inserted)) / 2  # the paper's: one half per stage
        return TaskReport(
            progress=progress,
            success=inserted,
            completion_s=self.completion_s if inserted else None,
            stages={
                "unplug": (int(unplugged), 1),
                "transport": (int(transported), 1),
                "insert": (int(inserted), 1),
            },
            details={"drops": self.drops},
        )


# -- evidence ---------------------------------------------------------------------------------
def port_pixels(rgb: np.ndarray) -> float:
    """Fraction of the frame's central region (the middle half in both directions, below the
    fingers) in the collar's colour (saturated yellow), with OpenCV."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    height, width = hsv.shape[:2]
    central = hsv[height // 4 : 3 * height // 4, width // 4 : 3 * width // 4]
    mask = cv2.inRange(central, (18, 150, 120), (35, 255, 255))
    return float(np.count_nonzero(mask)) / mask.size


# -- backend ----------------------------------------------------------------------------------
class CableSimBackend(SimRobot):
    """The MuJoCo `cable_insert` robot and scene behind the backend protocol."""

    # Demonstrations go on this long past completion, so that a policy fitted to them has seen
    # the hand let go and rise away (without it, one re-closed on the seated connector).
    demo_tail_s = 2.0

    def __init__(
        self,
        task: str = "cable_insert",
        config: CableConfig | None = None,
        *,
        human_error_rate: float = 0.0,
        human_seed: int = 0,
    ) -> None:
        from parts_cli.backends.sim.backend import check_seed
        from parts_cli.backends.sim.human import CableHuman

        self._check_seed = check_seed
        self.spec: TaskSpec = get_task_spec(task)
        if task != "cable_insert":
            raise InputError(f"CableSimBackend runs cable_insert, not {task!r}")
        self.config = (config or CableConfig()).model_copy(update={"arms": self.spec.arms})
        self.scene = build_cable_scene(self.config)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.arms = ArmController(self.scene, self.config)  # type: ignore[arg-type]
        self.action_dim = len(self.spec.actions)
        self._hand_geoms = [set(h.geoms.tolist()) for h in self.scene.arms.values()]
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._wrist: mujoco.Renderer | None = None
        if self.config.evidence:
            self._wrist = make_renderer(self.model, self.config.wrist_size, self.config.wrist_size)
        self._camera = next(iter(self.scene.arms.values())).camera
        self.port_visible = (0.0, -1.0)  # value, capture time
        self._clock0 = 0.0
        self._steps = 0
        self._grip_lost = GRIP_HOLD_STEPS + 1
        self._frames_unseen = False  # restaging's scripted carry, where no one sees a frame
        self._saved = np.empty(mujoco.mj_stateSize(self.model, STATE_SPEC))
        self.instabilities = 0  # numerical blow-ups recovered from
        self.seed = 0
        self.layout = sample_cable_layout(0, self.config.router)
        self.tracker = CableTracker(self.config.deadline_s)
        self._start_episode(0)
        self.simulated_human = CableHuman(self, error_rate=human_error_rate, seed=human_seed)
        self.human: Human = self.simulated_human  # as in SimBackend: a person may answer instead

    # -- protocol ---------------------------------------------------------------------------
    def reset(self, seed: int) -> Observation:
        """The initial state of `seed`: the connector seated in the source router, hand home."""
        self.seed = self._check_seed(seed)
        self._clock0 = 0.0
        self._start_episode(self.seed)
        self.simulated_human.begin_episode(self.seed)
        return self.observe()

    def _start_episode(self, seed: int) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.layout = layout = sample_cable_layout(seed, self.config.router)
        # Each router's body stands at its socket; the destination case sits -port_shift along
        # the body's x axis from it, so the case centre (what is perceived) is layout.dest.
        self.model.geom_pos[self.scene.dest_case] = [-layout.port_shift, 0.0, CASE_HALF[2]]
        for name, pose in (("source", layout.source), ("dest", layout.dest)):
            mocap = self.scene.routers[name]
            self.data.mocap_pos[mocap] = [*layout.port(name), 0.0]
            self.data.mocap_quat[mocap] = _yaw_quat(float(pose[2]))
        self._seat_plug(layout.port("source"), float(layout.source[2]))
        self.arms.home(self.data)
        mujoco.mj_forward(self.model, self.data)
        self.tracker = CableTracker(self.config.deadline_s)
        self._steps = 0
        self._grip_lost = GRIP_HOLD_STEPS + 1
        self.port_visible = (0.0, -1.0)
        self.refresh_state()

    def _seat_plug(self, xy: np.ndarray, yaw: float, z: float | None = None) -> None:
        address = self.scene.plug_qpos
        self.data.qpos[address : address + 3] = [
            xy[0],
            xy[1],
            CASE_TOP + PLUG_HALF[2] if z is None else z,
        ]
        self.data.qpos[address + 3 : address + 7] = _yaw_quat(yaw)
        self.data.qvel[self.scene.plug_qvel : self.scene.plug_qvel + 6] = 0.0

    def _free_velocities(self) -> list[int]:
        """The connector's velocity address: what a recovered blow-up puts at rest."""
        return [self.scene.plug_qvel]

    def refresh_state(self) -> None:
        self.state = state = plug_state(self.scene, self.data, self.layout, self._hand_geoms)
        self.reading = reading = self.arms.read(self.data)
        contact = bool(state.touch[0] and state.touch[1])
        self._grip_lost = 0 if contact else self._grip_lost + 1
        shut = reading.command[0, 4] < 0.5 and reading.opening[0] < 0.5
        state.grip = contact or (self._grip_lost <= GRIP_HOLD_STEPS and shut)
        self.tracker.update(float(self.data.time), self.state)
        due = self._steps % self.config.evidence_every == 0 and not self._frames_unseen
        if self._wrist is not None and due:
            self.capture_evidence()

    def wrist_frame(self) -> np.ndarray:
        """(S, S, 3) uint8 image of the wrist camera (evidence on)."""
        assert self._wrist is not None, "the wrist camera renders only with evidence on"
        self._wrist.update_scene(self.data, camera=self._camera)
        return self._wrist.render()

    def capture_evidence(self) -> None:
        """Render the wrist camera now and recompute `wrist.port_visible` from it."""
        fraction = port_pixels(self.wrist_frame())
        self.port_visible = (float(fraction >= PORT_PIXELS), self.robot_time())

    def observe(self) -> Observation:
        now = self.robot_time()
        signals, times = self._signals(now)
        return Observation(
            time=now,
            proprio=proprio(self.reading),
            signals=signals,
            signal_times=times,
            images={c: self.render(c, *self.config.image_size) for c in self.config.images},
            policy_input=self.policy_input(),
            info={
                "seed": self.seed,
                "episode_time": float(self.data.time),
                "done": self.tracker.completion_s is not None,  # seated and let go: nothing left
            },
        )

    def _signals(self, now: float) -> tuple[dict[str, float], dict[str, float]]:
        reading, state = self.reading, self.state
        arm = self.arms.names[0]
        out = {
            f"{arm}.ee.x": float(reading.ee[0, 0]),
            f"{arm}.ee.y": float(reading.ee[0, 1]),
            f"{arm}.ee.z": float(reading.ee[0, 2]),
            f"{arm}.ee.yaw": float(reading.yaw[0]),
            f"{arm}.gripper.opening": float(reading.opening[0]),
            f"{arm}.gripper.force": float(reading.force[0]),
            f"{arm}.wrench.fz": state.fz,
            "plug.held": float(state.held(0)),
            "plug.offset_x": float(state.offset[0]),
            "plug.offset_y": float(state.offset[1]),
            "plug.depth": state.depth,
            "plug.seated": float(state.seated),
            "task.unplugged": float(self.tracker.unplugged_s is not None),
            "task.time": float(self.data.time),
        }
        times = dict.fromkeys(out, now)
        out["wrist.port_visible"], times["wrist.port_visible"] = self.port_visible
        return out, times

    def policy_input(self) -> np.ndarray:
        """(17,) float32 in `POLICY_FIELDS` order: what the base policy sees."""
        reading, state, layout = self.reading, self.state, self.layout
        ee, yaw = reading.ee[0], float(reading.yaw[0])
        grip_point = state.pos + [0.0, 0.0, PLUG_HALF[2] - GRASP_DEPTH]
        port = np.array([*layout.perceived_dest, COLLAR_TOP])
        bottom = np.array([state.tip[0], state.tip[1], state.bottom])
        return np.array(
            [
                *ee, yaw, reading.command[0, 4], reading.opening[0],
                *(grip_point - ee), half_turn(state.yaw - yaw), float(state.held(0)),
                *(port - bottom), half_turn(float(layout.dest[2]) - yaw),
                float(self.tracker.unplugged_s is not None),
                max(0.0, 1.0 - self.data.time / self.config.deadline_s),
            ],
            dtype=np.float32,
        )  # fmt: skip

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        from parts_cli.backends.sim.primitives import run_primitive

        return run_primitive(self, name, arm, max_steps, params)  # type: ignore[arg-type]

    def restage(self, subtask: str, seed: int) -> Observation:
        """`insert`: the state in which the base's carry meets the contract's entry. The sim runs
        the scripted demonstrator from the initial state of `seed` (unplug, carry) and hands
        over while it is still carrying, 1-4 cm short of the perceived port: the connector as a
        real grasp holds it, the hand moving as a carry moves, at the episode time a carry
        takes. Entries restaged at rest over the port did not carry over to the full task. If
        the script loses the connector, the operator's placement (`hold_plug_over_port`) is
        used instead. The robot clock runs on through it (none of it is charged: no policy
        commands the robot)."""
        from parts_cli.backends.sim.cable_demonstrator import (
            CableDemoConfig,
            CableDemonstrator,
            CablePhase,
        )

        self._check_subtask(subtask)
        if subtask != "insert":
            raise InputError(f"restaging {subtask!r} is not supported (only insert)")
        seed = self._check_seed(seed)
        self._clock0 = self.robot_time()
        self.seed = seed
        self._start_episode(seed)
        self.simulated_human.begin_episode(seed, restaged=True)
        rng = np.random.default_rng(seed + 7919)
        handover = float(rng.uniform(*RESTAGE_HANDOVER))
        script = CableDemonstrator(self, CableDemoConfig(perturb_rate=0.3), seed=seed + 7919)
        steps, every = int(RESTAGE_SCRIPT_S * CONTROL_HZ), self.config.evidence_every
        try:
            for index in range(steps):
                # A wrist frame is rendered only where it can still be the one the handover
                # reports: within FRAME_REACH of the handover distance, or in the script's last
                # frames. Farther out the next frame replaces it unseen (the carry moves under
                # 1 cm between two frames), and most of the carry renders nothing.
                distance = float(np.linalg.norm(self.state.tip[:2] - self.layout.perceived_dest))
                self._frames_unseen = index < steps - every and distance > handover + FRAME_REACH
                self.step(script.perturb(script.act()))
                near = np.linalg.norm(self.state.tip[:2] - self.layout.perceived_dest) <= handover
                if script.phase == CablePhase.CARRY and near and self.state.held(0):
                    return self.observe()
        finally:
            self._frames_unseen = False
        self.hold_plug_over_port(rng)
        return self.observe()

    def hold_plug_over_port(self, rng: np.random.Generator) -> None:
        """Put the connector in the closed gripper at carry height over the destination port,
        the hand at the router's yaw and a few mm off the perceived port (what the simulated
        operator does, and what restaging falls back on). The episode's stages then count the
        connector as unplugged and carried over."""
        now = float(self.data.time)
        if self.tracker.unplugged_s is None:
            self.tracker.unplugged_s = now
        if self.tracker.transported_s is None:
            self.tracker.transported_s = now
        yaw = float(self.layout.dest[2] + rng.normal(0.0, 0.02))
        xy = self.layout.perceived_dest + rng.normal(0.0, 0.002, 2)
        ee_z = CARRY_Z + float(rng.uniform(-0.005, 0.005))
        plug_z = ee_z + GRASP_DEPTH - PLUG_HALF[2]
        self._seat_plug(xy, yaw, plug_z)
        self.arms.place(self.data, 0, np.array([xy[0], xy[1], ee_z, yaw]), 0.0)
        handles = self.scene.arms[self.arms.names[0]]
        self.data.qpos[handles.finger_qpos] = PLUG_HALF[1]  # the pads on the connector's faces
        mujoco.mj_forward(self.model, self.data)
        for _ in range(3):  # the grip settles before the first observation
            mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.refresh_state()
        if self._wrist is not None:  # the hand was moved: no frame from before it stays current
            self.capture_evidence()

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        """`insert`: seated and let go; `unplug`: out of the source socket and held."""
        self._check_subtask(subtask)
        self.arm_index(arm)
        if subtask == "insert":
            return bool(self.state.seated and not self.state.held(0))
        return bool(self.tracker.unplugged_s is not None and self.state.held(0))

    def task_report(self) -> TaskReport:
        return self.tracker.report()

    def carried_geoms(self, k: int) -> set[int]:
        """The hand's geoms and the connector when its pads hold it (what `lower_until_contact`
        does not count as contact below)."""
        carried = set(self._hand_geoms[k])
        if self.state.held(k):
            carried.add(self.scene.plug_geom)
        return carried

    def close(self) -> None:
        for renderer in [*self._renderers.values(), *([self._wrist] if self._wrist else [])]:
            renderer.close()
        self._renderers.clear()
        self._wrist = None


def half_turn(angle: float) -> float:
    """Wrap to [-pi/2, pi/2): the connector and the socket are the same turned half a turn."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)
