"""Our domain objects as wire maps (Observation, MotionResult, TaskReport), and back.

Used by the robot server / remote backend and by the `parts` preset of the openpi
mapping, so a served base policy sees exactly the observation the local one would.
Values that msgpack cannot carry (an arbitrary object in `info`) travel as text.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from parts_cli.backends.protocol import MotionResult, Observation, TaskReport
from parts_cli.serve.wire import WireError

_PLAIN = (bool, int, float, str, bytes, type(None), np.ndarray, np.generic)


def plain(value: Any, depth: int = 0) -> Any:
    """`value` reduced to what msgpack-numpy carries (tuples as lists, objects as text)."""
    if depth > 16:
        return str(value)
    if isinstance(value, _PLAIN):
        return value
    if isinstance(value, dict):
        return {str(key): plain(item, depth + 1) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [plain(item, depth + 1) for item in value]
    return str(value)


def _field(message: dict[str, Any], name: str, kinds: type | tuple[type, ...]) -> Any:
    if name not in message:
        raise WireError(f"missing field {name!r}")
    value = message[name]
    if not isinstance(value, kinds):
        raise WireError(f"field {name!r} has type {type(value).__name__}")
    return value


def _float_map(message: dict[str, Any], name: str) -> dict[str, float]:
    raw = _field(message, name, dict)
    try:
        return {str(key): float(value) for key, value in raw.items()}
    except (TypeError, ValueError) as error:
        raise WireError(f"field {name!r} must map names to numbers") from error


def observation_to_wire(obs: Observation) -> dict[str, Any]:
    return {
        "time": float(obs.time),
        "proprio": np.asarray(obs.proprio, dtype=np.float32),
        "signals": {name: float(value) for name, value in obs.signals.items()},
        "signal_times": {name: float(value) for name, value in obs.signal_times.items()},
        "images": dict(obs.images),
        "policy_input": obs.policy_input,
        "info": plain(obs.info),
    }


def _numbers(message: dict[str, Any], name: str) -> np.ndarray:
    """An array of real numbers (ints or floats; not text, bools or complex values)."""
    array = _field(message, name, np.ndarray)
    if array.dtype.kind not in "iuf":
        raise WireError(f"field {name!r} must be an array of numbers, not of {array.dtype}")
    return array


def _time(message: dict[str, Any]) -> float:
    value = _field(message, "time", (int, float))
    if isinstance(value, bool) or not math.isfinite(value):
        raise WireError(f"field 'time' is {value!r}, not a finite number of seconds")
    return float(value)


def _optional_map(message: dict[str, Any], name: str) -> dict[str, Any]:
    value = message.get(name)
    if value is not None and not isinstance(value, dict):
        raise WireError(f"field {name!r} must be a map or nil, not {type(value).__name__}")
    return dict(value or {})


def observation_from_wire(message: dict[str, Any]) -> Observation:
    images = _field(message, "images", dict)
    for camera, image in images.items():
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3:
            raise WireError(f"image {camera!r} must be an (H, W, 3) uint8 array")
        if image.shape[0] < 1 or image.shape[1] < 1 or image.shape[2] != 3:
            raise WireError(f"image {camera!r} is {image.shape}, not (H, W, 3) with H, W >= 1")
    policy_input = (
        _numbers(message, "policy_input") if message.get("policy_input") is not None else None
    )
    return Observation(
        time=_time(message),
        proprio=_numbers(message, "proprio").astype(np.float32, copy=False),
        signals=_float_map(message, "signals"),
        signal_times=_float_map(message, "signal_times"),
        images={str(camera): image for camera, image in images.items()},
        policy_input=policy_input,
        info=_optional_map(message, "info"),
    )


def motion_to_wire(result: MotionResult) -> dict[str, Any]:
    return {"ok": bool(result.ok), "steps": int(result.steps), "message": str(result.message)}


def motion_from_wire(message: dict[str, Any]) -> MotionResult:
    if not isinstance(message, dict):
        raise WireError(f"a motion result must be a map, not {type(message).__name__}")
    return MotionResult(
        ok=bool(_field(message, "ok", bool)),
        steps=int(_field(message, "steps", int)),
        message=str(message.get("message", "")),
    )


def report_to_wire(report: TaskReport) -> dict[str, Any]:
    return {
        "progress": float(report.progress),
        "success": bool(report.success),
        "completion_s": report.completion_s,
        "stages": {name: [int(done), int(tried)] for name, (done, tried) in report.stages.items()},
        "details": plain(report.details),
    }


def report_from_wire(message: dict[str, Any]) -> TaskReport:
    if not isinstance(message, dict):
        raise WireError(f"a task report must be a map, not {type(message).__name__}")
    stages = _field(message, "stages", dict)
    completion = message.get("completion_s")
    if completion is not None and (
        isinstance(completion, bool) or not isinstance(completion, int | float)
    ):
        raise WireError(f"field 'completion_s' is {completion!r}, not a number of seconds or nil")
    try:
        parsed = {str(name): (int(pair[0]), int(pair[1])) for name, pair in stages.items()}
    except (TypeError, ValueError, IndexError, KeyError, OverflowError) as error:  # inf counts
        raise WireError("field 'stages' must map names to [successes, trials]") from error
    return TaskReport(
        progress=float(_field(message, "progress", (int, float))),
        success=bool(_field(message, "success", bool)),
        completion_s=None if completion is None else float(completion),
        stages=parsed,
        details=_optional_map(message, "details"),
    )
