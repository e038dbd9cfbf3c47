"""The MuJoCo sim backend: scenes built by the package, the simulated human, the demonstrator."""

from __future__ import annotations

from parts_cli.backends.sim.backend import SimBackend, check_seed
from parts_cli.backends.sim.config import SimConfig

__all__ = ["SimBackend", "SimConfig", "check_seed"]
