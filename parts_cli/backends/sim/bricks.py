"""Bricks of `lego_sort`: seeded layout and physics randomisation, and their state each step.

Everything here is ground truth from the simulator (positions, contacts), computed
with vectorised numpy over all bricks at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from parts_cli.backends.sim.config import SimConfig
from parts_cli.backends.sim.scene import (
    BIN_CENTRES,
    BIN_COLOURS,
    BIN_HALF_INNER,
    BIN_WALL,
    BRICK_REGION,
    COLOUR_RGB,
    TABLE_HALF,
    Scene,
)

MIN_SPACING = 0.055  # between initial brick centres (m)
HELD_LIFT = 0.03
BIN_STACK_HEIGHT = 0.1  # a brick inside a bin's walls below this height lies in the bin  # a brick this far above the table, touched by both pads, is held and lifted


@dataclass
class Layout:
    """One seeded episode's bricks."""

    xy: np.ndarray  # (N, 2)
    yaw: np.ndarray  # (N,)
    colour: np.ndarray  # (N,) bin index of each brick's colour
    mass: np.ndarray  # (N,)
    friction: np.ndarray  # (N,)
    perceived_width: np.ndarray  # (N,) width estimate the perception reports


def free_positions(
    rng: np.random.Generator, count: int, occupied: np.ndarray | None = None
) -> np.ndarray:
    """(count, 2) brick centres in the brick region, at least MIN_SPACING from each other."""
    placed: list[np.ndarray] = [] if occupied is None else list(occupied)
    out: list[np.ndarray] = []
    (x0, x1), (y0, y1) = BRICK_REGION
    for _ in range(count):
        for _attempt in range(2000):
            candidate = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if all(np.linalg.norm(candidate - other) >= MIN_SPACING for other in placed):
                break
        placed.append(candidate)
        out.append(candidate)
    return np.array(out).reshape(count, 2)


def sample_layout(seed: int, config: SimConfig, widths: np.ndarray) -> Layout:
    """The bricks of episode `seed`: positions, yaw, colours, mass, friction."""
    rng = np.random.default_rng(seed)
    count = config.bricks.count
    colours = np.arange(count) % len(BIN_COLOURS)
    rng.shuffle(colours)
    mass_lo, mass_hi = config.bricks.mass_range
    fr_lo, fr_hi = config.bricks.friction_range
    return Layout(
        xy=free_positions(rng, count),
        yaw=rng.uniform(-np.pi / 4, np.pi / 4, count),
        colour=colours,
        mass=rng.uniform(mass_lo, mass_hi, count),
        friction=rng.uniform(fr_lo, fr_hi, count),
        perceived_width=widths + rng.normal(0.0, config.bricks.width_noise, count),
    )


def apply_layout(
    scene: Scene, data: mujoco.MjData, layout: Layout, height: float, base_inertia: np.ndarray
) -> None:
    """Write a layout into the model (mass, friction, colour) and the state (poses at rest)."""
    model = scene.model
    bodies, geoms = scene.brick_bodies, scene.brick_geoms
    model.body_mass[bodies] = layout.mass
    model.body_inertia[bodies] = base_inertia * (layout.mass / 0.012)[:, None]
    model.geom_friction[geoms, 0] = layout.friction
    rgb = np.array([COLOUR_RGB[BIN_COLOURS[c]] for c in layout.colour])
    model.geom_rgba[geoms, :3] = rgb
    for i, address in enumerate(scene.brick_qpos):
        data.qpos[address : address + 3] = [layout.xy[i, 0], layout.xy[i, 1], height / 2]
        data.qpos[address + 3 : address + 7] = [
            np.cos(layout.yaw[i] / 2),
            0,
            0,
            np.sin(layout.yaw[i] / 2),
        ]
    for address in scene.brick_qvel:
        data.qvel[address : address + 6] = 0.0


@dataclass
class BrickState:
    """Ground truth of all bricks at one instant."""

    pos: np.ndarray  # (N, 3) centres
    yaw: np.ndarray  # (N,)
    lift: np.ndarray  # (N,) bottom height above the table (m)
    bin: np.ndarray  # (N,) index of the bin the brick lies in, -1 if none
    above_bin: np.ndarray  # (N,) index of the bin the brick is above (any height), -1 if none
    near_bin: np.ndarray  # (N,) bool, over a bin's footprint including its walls
    touch: np.ndarray  # (N, n_pads) brick touches pad
    off_table: np.ndarray  # (N,) bool, fell off the table
    on_table: np.ndarray  # (N,) bool, resting on the table top outside any bin


_BIN_HALF = np.array(BIN_HALF_INNER)
_NEAR_MARGIN = 2 * BIN_WALL[0] + 0.015  # walls plus about half a brick
_BIN_IDS = np.arange(len(BIN_CENTRES))


def bin_index(xy: np.ndarray, margin: float) -> np.ndarray:
    """(N,) bin whose inner area (shrunk by `margin`) contains each point, -1 if none."""
    rel = np.abs(xy[:, None, :] - BIN_CENTRES[None, :, :])  # (N, 3, 2)
    inside = (rel <= _BIN_HALF - margin).all(axis=2)  # (N, 3)
    return (inside * (_BIN_IDS + 1)).max(axis=1) - 1


def brick_state(scene: Scene, data: mujoco.MjData, height: float, n_pads: int) -> BrickState:
    """Read every brick's ground truth from `data` (positions, bins, pad contacts)."""
    pos = data.xpos[scene.brick_bodies]  # fancy indexing copies
    quat = data.xquat[scene.brick_bodies]
    yaw = 2 * np.arctan2(quat[:, 3], quat[:, 0])
    lift = pos[:, 2] - height / 2
    rel = np.abs(pos[:, None, :2] - BIN_CENTRES[None, :, :])  # (N, 3, 2)
    inside = (rel <= _BIN_HALF).all(axis=2)
    above = (inside * (_BIN_IDS + 1)).max(axis=1) - 1
    near_bin = (rel <= _BIN_HALF + _NEAR_MARGIN).all(axis=2).any(axis=1)
    in_bin = np.where(pos[:, 2] < BIN_STACK_HEIGHT, above, -1)
    touch = np.zeros((len(pos), n_pads), dtype=bool)
    ncon = data.ncon
    if ncon:
        pairs = data.contact.geom[:ncon]  # (ncon, 2)
        brick = scene.geom_brick[pairs]
        pad = scene.geom_pad[pairs]
        hit = (brick[:, 0] >= 0) & (pad[:, 1] >= 0)
        touch[brick[hit, 0], pad[hit, 1]] = True
        hit = (brick[:, 1] >= 0) & (pad[:, 0] >= 0)
        touch[brick[hit, 1], pad[hit, 0]] = True
    off = (pos[:, 2] < -0.03) | (np.abs(pos[:, :2]) > TABLE_HALF).any(axis=1)
    on_table = (in_bin < 0) & ~off & (lift < 0.004)
    return BrickState(pos, yaw, lift, in_bin, above, near_bin, touch, off, on_table)


def held_by(state: BrickState, arm: int) -> np.ndarray:
    """(N,) bool: both pads of `arm` touch the brick."""
    return state.touch[:, 2 * arm] & state.touch[:, 2 * arm + 1]
