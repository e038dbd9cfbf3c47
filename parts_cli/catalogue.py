"""What a backend publishes for a task: named signals, action coordinates, primitives.

Contracts are checked against a `TaskSpec`; the runtime lays out actions in
`TaskSpec.actions` order. A task module (sim) or a robot server (real) builds one.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from parts_cli.errors import InputError


def coordinate_value(text: str, flag: str, example: str) -> tuple[str, float]:
    """`COORD=VALUE` (a command-line flag's argument) -> (coordinate, finite value); an
    InputError naming the flag and `example` for anything else."""
    name, sep, number = text.partition("=")
    name = name.strip()
    try:
        value = float(number)
    except ValueError:
        value = None
    if not sep or not name or value is None:
        raise InputError(f"{flag} {text!r}: expected COORDINATE=VALUE, e.g. {example}")
    if not math.isfinite(value):
        raise InputError(f"{flag} {text!r}: {number.strip()} is not a finite number")
    return name, value


MAX_EPISODE_S = 600.0  # the longest episode a task may declare (a full-task attempt is one)

# Units a signal or coordinate may carry. Literals in predicates are converted to
# the SI unit of their dimension ("5 cm" -> 0.05 m) and checked against the signal's unit.
UNITS: dict[str, tuple[str, float]] = {
    # unit: (dimension's SI unit, factor to SI)
    "m": ("m", 1.0),
    "cm": ("m", 0.01),
    "mm": ("m", 0.001),
    "s": ("s", 1.0),
    "ms": ("s", 0.001),
    "rad": ("rad", 1.0),
    "deg": ("rad", 3.141592653589793 / 180.0),
    "N": ("N", 1.0),
    "px": ("px", 1.0),
    "1": ("1", 1.0),  # dimensionless / normalised
    "bool": ("bool", 1.0),
}


class Signal(BaseModel):
    """One named observation a predicate may read."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: str = Field(description="Dotted name, e.g. `ee.z` or `wrist.brick_held`.")
    unit: str = Field(
        description="SI unit (`m`, `s`, `rad`, `N`, `px`), `1` for normalised, `bool`."
    )
    description: str = Field(description="What the signal means, in one line.")
    rate_hz: float | None = Field(
        default=None,
        gt=0.0,
        description="Update rate when slower than control (image-derived evidence).",
    )
    per_arm: bool = Field(
        default=False,
        description="Published once per arm as `<arm>.<name>`; contracts may write the bare name.",
    )


class ActionCoordinate(BaseModel):
    """One coordinate of the robot's action vector."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: str = Field(description="`<arm>.<axis>`, e.g. `right.x`, `right.gripper`.")
    unit: str = Field(description="`m` for translations, `rad` for rotations, `1` for gripper.")
    low: float = Field(description="Lowest commandable value.")
    high: float = Field(description="Highest commandable value.")
    description: str = ""


class PrimitiveParam(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    unit: str = "1"
    description: str = ""
    required: bool = True


class Primitive(BaseModel):
    """A motion primitive the backend offers to reset programs."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    description: str
    params: tuple[PrimitiveParam, ...] = ()

    @field_validator("params")
    @classmethod
    def _unique_params(cls, params: tuple[PrimitiveParam, ...]) -> tuple[PrimitiveParam, ...]:
        _unique("parameter", (param.name for param in params))
        return params


class TaskSpec(BaseModel):
    """Everything a backend declares about one task."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: str
    description: str
    arms: tuple[str, ...]
    signals: tuple[Signal, ...]
    actions: tuple[ActionCoordinate, ...]
    primitives: tuple[Primitive, ...]
    subtasks: tuple[str, ...] = Field(
        default=(), description="Subtasks the backend can restage and judge from ground truth."
    )
    control_hz: float = Field(default=30.0, gt=0.0)
    deadline_s: float | None = Field(default=None, gt=0.0, le=MAX_EPISODE_S)

    @field_validator("arms", "subtasks")
    @classmethod
    def _unique_words(cls, names: tuple[str, ...]) -> tuple[str, ...]:
        _unique("name", names)
        return names

    @field_validator("signals", "actions", "primitives")
    @classmethod
    def _unique_entries(
        cls, entries: tuple[Signal, ...] | tuple[ActionCoordinate, ...] | tuple[Primitive, ...]
    ) -> tuple[Signal, ...] | tuple[ActionCoordinate, ...] | tuple[Primitive, ...]:
        _unique("name", (entry.name for entry in entries))
        return entries

    def signal(self, name: str) -> Signal | None:
        for signal in self.signals:
            if signal.name == name:
                return signal
        return None

    def signal_names(self) -> list[str]:
        return [signal.name for signal in self.signals]

    def action_names(self) -> list[str]:
        return [coordinate.name for coordinate in self.actions]

    def action_index(self, name: str) -> int:
        return self.action_names().index(name)

    def coordinate(self, name: str) -> ActionCoordinate | None:
        for coordinate in self.actions:
            if coordinate.name == name:
                return coordinate
        return None

    def primitive(self, name: str) -> Primitive | None:
        for primitive in self.primitives:
            if primitive.name == name:
                return primitive
        return None


def _unique(what: str, names: Iterable[str]) -> None:
    """A name given twice would make one entry shadow the other: a `ValueError`."""
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise ValueError(f"{what} `{name}` is given twice; names must be unique")
        seen.add(name)


def arm_actions(arm: str, *, gripper: bool = True) -> tuple[ActionCoordinate, ...]:
    """The end-effector action coordinates of one arm: position, yaw, gripper openness."""
    coordinates = [
        ActionCoordinate(name=f"{arm}.x", unit="m", low=-0.6, high=0.6, description="EE x target"),
        ActionCoordinate(name=f"{arm}.y", unit="m", low=-0.6, high=0.6, description="EE y target"),
        ActionCoordinate(name=f"{arm}.z", unit="m", low=0.0, high=0.6, description="EE z target"),
        ActionCoordinate(
            name=f"{arm}.yaw", unit="rad", low=-3.1416, high=3.1416, description="EE yaw target"
        ),
    ]
    if gripper:
        coordinates.append(
            ActionCoordinate(
                name=f"{arm}.gripper",
                unit="1",
                low=0.0,
                high=1.0,
                description="gripper openness: 0 closed, 1 fully open",
            )
        )
    return tuple(coordinates)


STANDARD_PRIMITIVES: tuple[Primitive, ...] = (
    Primitive(
        name="move_ee_to",
        description="Move one arm's end effector to a position (and optional yaw), holding the gripper.",
        params=(
            PrimitiveParam(name="x", unit="m"),
            PrimitiveParam(name="y", unit="m"),
            PrimitiveParam(name="z", unit="m"),
            PrimitiveParam(name="yaw", unit="rad", required=False),
        ),
    ),
    Primitive(name="open", description="Open the gripper fully and wait until it is open."),
    Primitive(name="close", description="Close the gripper and wait until it stops."),
    Primitive(
        name="hold",
        description="Hold the current command for a number of seconds.",
        params=(PrimitiveParam(name="seconds", unit="s"),),
    ),
    Primitive(
        name="lower_until_contact",
        description="Lower the end effector until contact or until it reaches a height.",
        params=(PrimitiveParam(name="z", unit="m"),),
    ),
)


def load_task_spec(path: Path) -> TaskSpec:
    """A task catalogue from a JSON file (a `TaskSpec` as JSON, e.g. a real robot's).

    Bad files are an `InputError` naming the file and, for a bad entry, its field path.
    """
    from parts_cli.errors import InputError, Problem

    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        problem = Problem(what=f"cannot read the catalogue ({error})", where=str(path))
        raise InputError(f"{path}: cannot read the catalogue", [problem]) from None
    try:
        spec = TaskSpec.model_validate_json(text)
    except ValidationError as error:
        problems = [
            Problem(
                what=str(item["ctx"]["error"]) if item["type"] == "value_error" else item["msg"],
                where=str(path),
                field=".".join(str(part) for part in item["loc"]),
            )
            for item in error.errors()
        ]
        raise InputError(f"{path}: not a valid task catalogue", problems) from None
    # A catalogue's values are SI: predicates convert their literals ("2 cm" -> 0.02 m), never
    # the signals, so a signal published in cm would compare 100 times wrong.
    si = [unit for unit, (base, factor) in UNITS.items() if unit == base and factor == 1.0]
    unknown = [s.name for s in spec.signals if s.unit not in si]
    unknown += [c.name for c in spec.actions if c.unit not in si or not c.low < c.high]
    unknown += [
        f"{primitive.name}({param.name})"
        for primitive in spec.primitives
        for param in primitive.params
        if param.unit not in si
    ]
    if unknown:
        problem = Problem(
            what=f"entries with a unit that is not SI or an empty range: {', '.join(unknown)}",
            where=str(path),
            hint=f"publish values in {', '.join(si)} (e.g. m, not cm)",
        )
        raise InputError(f"{path}: not a valid task catalogue", [problem])
    return spec
