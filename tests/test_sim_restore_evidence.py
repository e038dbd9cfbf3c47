"""After the simulated operator moves things, the wrist evidence shows the scene as it is now."""

from __future__ import annotations

import os

import mujoco
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from parts_cli.backends.sim.backend import SimBackend  # noqa: E402
from parts_cli.backends.sim.cable import CableConfig, CableSimBackend  # noqa: E402
from parts_cli.backends.sim.config import SimConfig  # noqa: E402


def test_the_cable_operators_restore_renders_the_wrist_view_at_once() -> None:
    sim = CableSimBackend("cable_insert", CableConfig(evidence_every=30))
    try:
        sim.reset(3)
        for _ in range(31):  # the last frame is a whole second behind the restore
            sim.step(sim.hold_command())
        assert sim.human.restore_scene("insert", "failed") is True
        obs = sim.observe()
        assert obs.signal_times["wrist.port_visible"] == obs.time
    finally:
        sim.close()


def test_the_lego_operators_restore_renders_the_wrist_view_at_once() -> None:
    sim = SimBackend("lego_sort", SimConfig(evidence_every=30))
    try:
        sim.reset(5)
        for _ in range(31):
            sim.step(_hold(sim))
        address = sim.scene.brick_qpos[0]
        sim.data.qpos[address : address + 3] = [0.0, 0.0, -0.5]  # knocked off the table
        mujoco.mj_forward(sim.model, sim.data)
        sim.refresh_state()
        assert sim.state.off_table[0]
        assert sim.human.restore_scene("grasp", "a brick fell off the table") is True
        obs = sim.observe()
        assert not sim.state.off_table[0]
        for name in ("wrist.brick_centered", "wrist.brick_held"):
            assert obs.signal_times[name] == obs.time, name
    finally:
        sim.close()


def _hold(sim: SimBackend) -> np.ndarray:
    from parts_cli.safety import current_command

    command = current_command(sim, sim.observe())
    assert command is not None
    return command
