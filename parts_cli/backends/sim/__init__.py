"""The MuJoCo sim backend: scenes built by the package, the simulated human, the demonstrator.

Offscreen rendering needs `MUJOCO_GL` before mujoco is first imported; without a
display we default it to EGL (Mesa's llvmpipe works without a GPU).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from typing import Any  # noqa: E402

from parts_cli.backends.sim.backend import SimBackend, check_seed  # noqa: E402
from parts_cli.backends.sim.config import SimConfig  # noqa: E402

SIM_TASKS = ("lego_sort", "cable_insert")  # the tasks with a MuJoCo scene


def make_sim_backend(task: str, config: Any = None, **kw: Any) -> Any:
    """The sim backend of `task`: `SimBackend` (lego_sort, `config` a `SimConfig`) or
    `CableSimBackend` (cable_insert, `config` a `CableConfig`)."""
    if task == "cable_insert":
        from parts_cli.backends.sim.cable import CableSimBackend

        return CableSimBackend(task, config, **kw)
    return SimBackend(task, config, **kw)


__all__ = ["SIM_TASKS", "SimBackend", "SimConfig", "check_seed", "make_sim_backend"]
