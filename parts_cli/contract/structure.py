"""Structural validation: pydantic errors turned into located `Problem`s with hints.

Each top-level section is also validated on its own, so that the semantic checks
can still run on the sections that are well formed while another one is broken.
"""

from __future__ import annotations

import difflib
import types
import typing
from typing import Any

from pydantic import BaseModel, TypeAdapter, ValidationError

from parts_cli.contract.models import Contract
from parts_cli.contract.source import Loc, Located
from parts_cli.errors import Problem


def validate_structure(located: Located) -> tuple[Contract | None, dict[str, Any], list[Problem]]:
    """The contract if it is well formed, else its well-formed parts and the problems.

    The parts are the valid top-level fields, and for a broken section (a model) a
    partial model holding only its valid fields, so the catalogue checks still run
    on everything that can be checked.
    """
    try:
        return Contract.model_validate(located.data), {}, []
    except ValidationError as error:
        problems = _problems(located, error)
        broken = [loc for loc in _locs(located, error) if loc]
    return None, _good_sections(located.data, broken), problems


def _good_sections(data: dict[str, Any], broken: list[Loc]) -> dict[str, Any]:
    sections: dict[str, Any] = {}
    for name, info in Contract.model_fields.items():
        inside = {loc[1] for loc in broken if loc[0] == name and len(loc) > 1}
        if (name,) in broken and not inside:
            continue
        annotation = _unwrap(info.annotation)
        if name not in data:
            if not info.is_required():
                sections[name] = info.get_default(call_default_factory=True)
        elif not inside:
            value = _valid(info.annotation, data[name])
            if value is not _INVALID:
                sections[name] = value
        elif (
            isinstance(data[name], dict)
            and isinstance(annotation, type)
            and issubclass(annotation, BaseModel)
        ):
            sections[name] = _partial(annotation, data[name], {str(part) for part in inside})
    return sections


_INVALID = object()


def _valid(annotation: Any, value: Any) -> Any:
    try:
        return TypeAdapter(annotation).validate_python(value)
    except ValidationError:
        return _INVALID


def _partial(model: type[BaseModel], data: dict[str, Any], broken: set[str]) -> BaseModel:
    """A model holding only the fields that validated; the others are absent (use getattr)."""
    good: dict[str, Any] = {}
    for name, info in model.model_fields.items():
        if name in broken:
            continue
        if name in data:
            value = _valid(info.annotation, data[name])
            if value is not _INVALID:
                good[name] = value
        elif not info.is_required():
            good[name] = info.get_default(call_default_factory=True)
    return model.model_construct(**good)


def _locs(located: Located, error: ValidationError) -> list[Loc]:
    return [_data_loc(located, tuple(item["loc"]), item["type"]) for item in error.errors()]


def _data_loc(located: Located, loc: Loc, kind: str) -> Loc:
    """Drop pydantic's union tags (`str`, `float`) so the path names a place in the file."""
    if kind == "missing":
        return loc
    for end in range(len(loc), 0, -1):
        if located.has(loc[:end]):
            return loc[:end]
    return loc


def _problems(located: Located, error: ValidationError) -> list[Problem]:
    merged: dict[Loc, Problem] = {}
    for item in error.errors():
        loc = _data_loc(located, tuple(item["loc"]), item["type"])
        what, hint = _explain(loc, item)
        if loc in merged:  # several union members failed on one value
            if what not in merged[loc].what:
                merged[loc].what += f"; {what}"
            continue
        merged[loc] = located.problem(loc, what, hint, key=item["type"] == "extra_forbidden")
    return list(merged.values())


def _explain(loc: Loc, item: Any) -> tuple[str, str]:
    kind, message = item["type"], item["msg"]
    parent = _model_at(loc[:-1])
    if kind == "extra_forbidden":
        allowed = list(parent.model_fields) if parent else []
        close = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
        hint = f"did you mean `{close[0]}`?" if close else f"allowed: {', '.join(allowed)}"
        return "unknown field", hint
    if kind == "missing":
        if parent is not None and str(loc[-1]) in parent.model_fields:
            doc = (parent.model_fields[str(loc[-1])].description or "").split(". ")[0]
            return "required field is missing", f"add `{loc[-1]}:`" + (f" ({doc})" if doc else "")
        return "required value is missing", "a clip range is [low, high]"
    if kind == "too_long" and len(loc) >= 2 and loc[-2] == "clip":
        return message[0].lower() + message[1:], "a clip range is [low, high]"
    return message[0].lower() + message[1:], ""


def _model_at(loc: Loc) -> type[BaseModel] | None:
    """The model class that sits at a field path of a contract, if any."""
    current: Any = Contract
    for part in loc:
        current = _unwrap(current)
        if isinstance(current, type) and issubclass(current, BaseModel):
            info = current.model_fields.get(str(part))
            if info is None:
                return None
            current = info.annotation
        else:
            origin, args = typing.get_origin(current), typing.get_args(current)
            if origin in (list, tuple) and args:
                current = args[0]
            elif origin is dict and len(args) == 2:
                current = args[1]
            else:
                return None
    current = _unwrap(current)
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def _unwrap(annotation: Any) -> Any:
    """`X | None` -> `X`."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        return members[0] if len(members) == 1 else annotation
    return annotation
