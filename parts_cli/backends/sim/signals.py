"""The named signals the sim publishes every control step (the task's whole catalogue).

Per-arm signals are published as `<arm>.<name>`; scene signals (`brick.*`, `task.*`)
by their plain names and refer to the first arm's gripper; wrist evidence keeps the
capture time of the frame it came from.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from parts_cli.backends.sim.bricks import bin_index, held_by

if TYPE_CHECKING:
    from parts_cli.backends.sim.backend import SimBackend

FAR = 1.0  # distance reported when there is no loose brick (m)


def _arm_signals(backend: SimBackend, out: dict[str, float]) -> None:
    reading, state = backend.reading, backend.state
    over = bin_index(reading.ee[:, :2], 0.0)
    ee, yaw, gap = reading.ee.tolist(), reading.yaw.tolist(), reading.gap.tolist()
    opening, force, command = (
        reading.opening.tolist(),
        reading.force.tolist(),
        reading.command[:, 4].tolist(),
    )
    for k, arm in enumerate(backend.arms.names):
        held = bool(held_by(state, k).any())
        out[f"{arm}.ee.x"] = ee[k][0]
        out[f"{arm}.ee.y"] = ee[k][1]
        out[f"{arm}.ee.z"] = ee[k][2]
        out[f"{arm}.ee.yaw"] = yaw[k]
        out[f"{arm}.ee.height"] = ee[k][2]  # the table top is z = 0
        out[f"{arm}.gripper.opening"] = opening[k]
        out[f"{arm}.gripper.command"] = command[k]
        out[f"{arm}.gripper.gap"] = gap[k]
        out[f"{arm}.gripper.contact"] = float(held)
        out[f"{arm}.gripper.force"] = force[k]
        out[f"{arm}.ee.over_bin"] = float(over[k] >= 0)


def _brick_signals(backend: SimBackend, out: dict[str, float]) -> None:
    state = backend.state
    offset = state.pos - backend.reading.ee[0]  # (N, 3)
    loose = (state.bin < 0) & ~state.off_table
    planar = offset[:, 0] ** 2 + offset[:, 1] ** 2
    out["brick.distance"] = float(np.sqrt(planar[loose].min())) if loose.any() else FAR
    nearest = int((planar + offset[:, 2] ** 2).argmin())
    out["brick.lift_height"] = float(state.lift[nearest])
    out["brick.in_bin"] = float(state.bin[nearest] >= 0)
    out["brick.width"] = float(backend.layout.perceived_width[nearest])
    out["task.sorted"] = float(backend.tracker.sorted_now.sum())
    out["task.time"] = float(backend.data.time)


def publish_signals(backend: SimBackend, now: float) -> tuple[dict[str, float], dict[str, float]]:
    """(signals, capture times) of the current state."""
    signals: dict[str, float] = {}
    _arm_signals(backend, signals)
    _brick_signals(backend, signals)
    times = dict.fromkeys(signals, now)
    if backend.camera is not None:
        signals.update(backend.camera.values)
        times.update(backend.camera.times)
    else:
        for name in ("wrist.brick_centered", "wrist.brick_held", "wrist.brick_pixels"):
            signals[name] = 0.0
            times[name] = -1.0
    return signals, times
