"""The MuJoCo sim backend: scenes built by the package, the simulated human, the demonstrator.

Offscreen rendering needs `MUJOCO_GL` before mujoco is first imported; without a
display we default it to EGL (Mesa's llvmpipe works without a GPU).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from parts_cli.backends.sim.backend import SimBackend, check_seed  # noqa: E402
from parts_cli.backends.sim.config import SimConfig  # noqa: E402

__all__ = ["SimBackend", "SimConfig", "check_seed"]
