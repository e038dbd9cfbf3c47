"""A toy task, contracts and observations for the program tests (not a test module)."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import STANDARD_PRIMITIVES, Signal, TaskSpec, arm_actions
from parts_cli.contract.models import Contract

HZ = 30.0

SPEC = TaskSpec(
    name="toy",
    description="A toy task for program tests.",
    arms=("right",),
    signals=(
        Signal(name="ee.x", unit="m", description="ee x", per_arm=True),
        Signal(name="ee.z", unit="m", description="ee z", per_arm=True),
        Signal(name="gripper.opening", unit="1", description="openness", per_arm=True),
        Signal(name="ready", unit="bool", description="entry A holds"),
        Signal(name="other", unit="bool", description="entry B holds"),
        Signal(name="held", unit="bool", description="camera: object held", rate_hz=10.0),
        Signal(name="fallen", unit="bool", description="the object fell"),
        Signal(name="unsure", unit="bool", description="the camera cannot tell"),
    ),
    actions=arm_actions("right"),
    primitives=STANDARD_PRIMITIVES,
    subtasks=("grasp", "place"),
    control_hz=HZ,
)

BASE: dict[str, Any] = {
    "name": "grab",
    "task": "toy",
    "subtask": "grasp",
    "arm": "right",
    "entry": {"when": "ready", "frames": 3},
    "action": {"mask": ["right.gripper"], "bounds": {"right.gripper": 0.5}},
    "success": {
        "gates": ["gripper.opening <= 0.6"],
        "postcondition": "ee.z - at_entry(ee.z) >= 5 cm and held",
        "hold_s": 1.0,
        "evidence": {"signals": ["held"], "max_age_s": 0.25},
        "failure": "fallen",
    },
    "budget": {"max_s": 6.0},
}


def _merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    merged = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def make_contract(**overrides: Any) -> Contract:
    """The base toy contract with sections deep-merged from `overrides`."""
    return Contract.model_validate(_merge(BASE, overrides))


DEFAULTS = {
    "right.ee.x": 0.1,
    "right.ee.z": 0.1,
    "right.gripper.opening": 1.0,
    "ready": 0.0,
    "other": 0.0,
    "held": 0.0,
    "fallen": 0.0,
    "unsure": 0.0,
}


def observation(
    time: float, times: dict[str, float] | None = None, **signals: float
) -> Observation:
    """An observation at `time`; signals by published name with dots as `__` (right__ee__z)."""
    values = dict(DEFAULTS)
    values.update({name.replace("__", "."): float(value) for name, value in signals.items()})
    signal_times = dict.fromkeys(values, time)
    signal_times.update(times or {})
    return Observation(time, np.zeros(6, dtype=np.float32), values, signal_times)
