"""`SimBackend`: the MuJoCo implementation of the backend protocol for `lego_sort`.

One control step (1/30 s) = one `mj_step(model, data, nstep=16)` at a 1/480 s timestep.
Every step publishes the whole signal catalogue of the task (per-arm signals as
`<arm>.<name>`), the base policy's state (`policy_input`, see `policy_input.py`) and,
every `evidence_every` steps when `evidence=True`, recomputes the wrist-camera signals.
"""

from __future__ import annotations

import mujoco
import numpy as np

from parts_cli.backends.protocol import Human, MotionResult, Observation, TaskReport
from parts_cli.backends.sim import policy_input
from parts_cli.backends.sim.arm import ArmController, proprio, wrap_angle
from parts_cli.backends.sim.bricks import (
    HELD_LIFT,
    BrickState,
    Layout,
    apply_layout,
    brick_state,
    held_by,
    sample_layout,
)
from parts_cli.backends.sim.config import APPROACH_GAP, SimConfig
from parts_cli.backends.sim.evidence import WristCamera
from parts_cli.backends.sim.human import SimulatedHuman
from parts_cli.backends.sim.robot import STATE_SPEC, SimRobot
from parts_cli.backends.sim.scene import Scene, build_scene
from parts_cli.backends.sim.signals import publish_signals
from parts_cli.backends.sim.tracker import LegoTracker
from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError
from parts_cli.tasks import get_task_spec

SIM_TASKS = ("lego_sort",)
MAX_SEED = 2**31 - 1
RESTAGE_CLOCK = (0.03, 0.93)  # a restaged entry's episode clock, in fractions of the deadline
GROUP_RADIUS = 0.03  # m: a brick this close to the fingertips is the one an attempt starts on


def check_seed(seed: object, where: str = "seed") -> int:
    """A seed must be an integer in [0, 2**31); anything else is an input error."""
    if (
        isinstance(seed, bool)
        or not isinstance(seed, int | np.integer)
        or not 0 <= int(seed) <= MAX_SEED
    ):
        raise InputError(f"{where}: impossible seed {seed!r} (an integer in 0..{MAX_SEED})")
    return int(seed)


class SimBackend(SimRobot):
    """The sim robot and scene of one task (see the module docstring)."""

    def __init__(
        self,
        task: str = "lego_sort",
        config: SimConfig | None = None,
        *,
        human_error_rate: float = 0.0,
        human_seed: int = 0,
    ) -> None:
        self.spec: TaskSpec = get_task_spec(task)
        if task not in SIM_TASKS:
            from parts_cli.backends.sim import SIM_TASKS as ALL

            known = ", ".join(ALL)
            raise InputError(
                f"task {task!r} is not lego_sort's: build sim backends with make_sim_backend "
                f"(sim tasks: {known})"
                if task in ALL
                else f"task {task!r} has no sim scene yet (sim tasks: {known})"
            )
        self.config = (config or SimConfig()).model_copy(update={"arms": self.spec.arms})
        self.scene: Scene = build_scene(self.config)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.arms = ArmController(self.scene, self.config)
        self.action_dim = len(self.spec.actions)
        self.camera: WristCamera | None = None
        if self.config.evidence:
            cameras = {arm: h.camera for arm, h in self.scene.arms.items()}
            self.camera = WristCamera(self.model, cameras, self.config.wrist_size)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._base_inertia = self.model.body_inertia[self.scene.brick_bodies].copy()
        self._size_labels = tuple(f"{100 * w:.1f} cm" for w in self.scene.brick_widths)
        self._clock0 = 0.0
        self._steps = 0
        self._saved = np.empty(mujoco.mj_stateSize(self.model, STATE_SPEC))
        self.instabilities = 0  # numerical blow-ups recovered from (see _recover_instability)
        self.seed = 0
        self.layout: Layout = sample_layout(0, self.config, self.scene.brick_widths)
        self.tracker = self._new_tracker()
        self.state: BrickState = brick_state(self.scene, self.data, self.config.bricks.height, 2)
        self.reading = self.arms.read(self.data)
        # `human` is whoever answers for the robot (`parts robot serve --human terminal` puts a
        # person there); the simulated one is kept apart, its draws begun with every episode.
        self.simulated_human = SimulatedHuman(self, error_rate=human_error_rate, seed=human_seed)
        self.human: Human = self.simulated_human

    # -- protocol ---------------------------------------------------------------------------
    def reset(self, seed: int) -> Observation:
        """The task's initial state for `seed`: bricks scattered, gripper open at home."""
        self.seed = check_seed(seed)
        self._clock0 = 0.0
        self._start_episode(self.seed)
        self.simulated_human.begin_episode(self.seed)
        return self.observe()

    def _start_episode(self, seed: int) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.layout = sample_layout(seed, self.config, self.scene.brick_widths)
        apply_layout(
            self.scene, self.data, self.layout, self.config.bricks.height, self._base_inertia
        )
        self.arms.home(self.data)
        mujoco.mj_forward(self.model, self.data)
        self.tracker = self._new_tracker()
        self._steps = 0
        if self.camera is not None:
            self.camera.clear()
        self.refresh_state()

    def _free_velocities(self) -> list[int]:
        """The bricks' velocity addresses: what a recovered blow-up puts at rest."""
        return [int(address) for address in self.scene.brick_qvel]

    def refresh_state(self) -> None:
        """Recompute ground truth, task bookkeeping and (every few steps) wrist evidence."""
        self.state = brick_state(
            self.scene, self.data, self.config.bricks.height, 2 * len(self.arms.names)
        )
        self.reading = self.arms.read(self.data)
        reading = self.reading
        self.tracker.update(
            self.data.time,
            self.state,
            reading.ee[0],
            float(reading.opening[0]),
            float(reading.command[0, 4]),
        )
        if self.camera is not None and self._steps % self.config.evidence_every == 0:
            self.capture_evidence()

    def wrist_frame(self) -> np.ndarray:
        """(S, S, 3) uint8 image of the first arm's wrist camera (evidence on)."""
        assert self.camera is not None, "the wrist camera renders only with evidence on"
        return self.camera.frame(self.data, self.arms.names[0])

    def capture_evidence(self) -> None:
        """Render every wrist camera now and recompute the image-derived signals from them."""
        assert self.camera is not None, "the wrist camera renders only with evidence on"
        self.camera.capture(self.data, self.robot_time())

    def observe(self) -> Observation:
        now = self.robot_time()
        signals, times = publish_signals(self, now)
        return Observation(
            time=now,
            proprio=proprio(self.reading),
            signals=signals,
            signal_times=times,
            images={
                camera: self.render(camera, *self.config.image_size)
                for camera in self.config.images
            },
            policy_input=self.policy_input(),
            info={"seed": self.seed, "target": self.tracker.target, "episode_time": self.data.time},
        )

    def policy_input(self) -> np.ndarray:
        """(17 * n_arms,) float32, laid out as `policy_input.layout(arms)`."""
        out = np.zeros((len(self.arms.names), len(policy_input.FIELDS)), dtype=np.float32)
        reading = self.reading
        left = max(0.0, 1.0 - self.data.time / self.config.deadline_s)
        for k in range(len(self.arms.names)):
            policy_input.fill_arm(
                out[k], reading.ee[k], float(reading.yaw[k]), float(reading.command[k, 4]), float(reading.opening[k]),
                self.tracker.target, self.state, held_by(self.state, k),
                self.layout.perceived_width, self.layout.colour, left,
            )  # fmt: skip
        return out.reshape(-1)

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        from parts_cli.backends.sim.primitives import run_primitive

        return run_primitive(self, name, arm, max_steps, params)

    def restage(self, subtask: str, seed: int) -> Observation:
        """Entry state of `subtask`: for `grasp`, the gripper open a few cm above a random loose
        brick (the hand at one of its four yaws), at an episode time between 3% and 93% of the deadline."""
        self._check_subtask(subtask)
        seed = check_seed(seed)
        self._clock0 = self.robot_time()  # robot time stays monotonic across restaging
        self.seed = seed
        self._start_episode(seed)
        self.simulated_human.begin_episode(seed, restaged=True)
        rng = np.random.default_rng(seed + 7919)
        brick = int(rng.integers(len(self.layout.colour)))
        xy = self.layout.xy[brick] + rng.normal(0.0, 0.002, 2)
        yaw = float(self.layout.yaw[brick] + rng.normal(0.0, 0.03))
        height = float(rng.uniform(0.02, 0.04))
        # Where the base meets this entry in its episodes: mid-task (the policy observes the
        # time left; at t = 0 no hand is over a brick) and with the hand at any of the square
        # brick's four yaws (the hand turns the least way to each brick, so over an episode its
        # yaw wanders the whole circle). Local practice that saw neither did not carry over.
        self.data.time = float(rng.uniform(*RESTAGE_CLOCK) * self.config.deadline_s)
        self._clock0 -= self.data.time
        yaw = float(wrap_angle(yaw + int(rng.integers(4)) * np.pi / 2))
        openness = APPROACH_GAP / self.arms.max_gap
        self.arms.place(self.data, 0, np.array([xy[0], xy[1], height, yaw]), openness)
        self.tracker.target = brick
        mujoco.mj_forward(self.model, self.data)
        self.refresh_state()
        return self.observe()

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        """`grasp`: a brick is held by both pads of `arm` and lifted >= 3 cm above the table."""
        self._check_subtask(subtask)
        k = self.arm_index(arm)
        return bool(np.any(held_by(self.state, k) & (self.state.lift >= HELD_LIFT)))

    def ground_truth_group(self, subtask: str, arm: str) -> str | None:
        """`grasp`: the width ("2.3 cm") of the loose brick nearest `arm`'s fingertips, within
        GROUP_RADIUS; None when none is. Read as an attempt starts, to split local success by size."""
        self._check_subtask(subtask)
        k = self.arm_index(arm)
        loose = ~self.state.off_table & (self.state.bin < 0)
        offset = self.state.pos[:, :2] - self.reading.ee[k, :2]
        distance = np.where(loose, np.hypot(offset[:, 0], offset[:, 1]), np.inf)
        nearest = int(distance.argmin())
        return self._size_labels[nearest] if distance[nearest] <= GROUP_RADIUS else None

    def task_report(self) -> TaskReport:
        return self.tracker.report()

    def carried_geoms(self, k: int) -> set[int]:
        """Arm `k`'s hand geoms and the bricks both its pads touch (what moves with the hand)."""
        held = np.nonzero(held_by(self.state, k))[0]
        return set(self.scene.arms[self.arms.names[k]].geoms.tolist()) | set(
            self.scene.brick_geoms[held].tolist()
        )

    def _new_tracker(self) -> LegoTracker:
        return LegoTracker(
            self.layout.colour,
            self.config.deadline_s,
            group=self._size_labels,
            widths=self.scene.brick_widths,
            max_gap=self.arms.max_gap,
        )

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
            self.camera = None
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
