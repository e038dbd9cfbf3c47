"""Reading a contract file (or a robot configuration) as YAML, keeping every node's position.

`yaml.compose` gives a node tree with marks; we construct the plain data from it
and record, per field path, where its value (and its key) starts, so that every
later error can say `file:line:col`. Duplicate keys are problems, never last-wins.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from parts_cli.errors import InputError, Problem

Loc = tuple[str | int, ...]
_BaseLoader = getattr(
    yaml, "CSafeLoader", yaml.SafeLoader
)  # libyaml when present: same nodes, 10x faster


class Loader(_BaseLoader):  # type: ignore[misc, valid-type]
    """The safe loader, reading `3e-4` and `1e5` as numbers (YAML 1.1 keeps them text)."""

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        """A scalar that resolves to a number or date but cannot be one (an integer over
        Python's 4300 digits, `2001-13-01`) is a YAML error at its position."""
        try:
            return super().construct_object(node, deep=deep)
        except ValueError as error:
            value = str(node.value)
            shown = value if len(value) <= 24 else f"{value[:20]}... ({len(value)} characters)"
            reason = str(error).split(";")[0]
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot read `{shown}`: {reason}", node.start_mark
            ) from None

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[str, Any]:
        """Keys are names, read as written: `1:` or `yes:` is the name "1" or "yes", never a
        number or a boolean. A key that is a list or a mapping, and YAML 1.1's merge key
        (`<<: *anchor`, which would move every merged field's position to the anchor), are
        errors at their position: a contract spells its fields out."""
        if not isinstance(node, yaml.MappingNode):
            return dict(super().construct_mapping(node, deep=deep))
        mapping: dict[str, Any] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    "merge keys (`<<`) are not supported: write the fields out",
                    key_node.start_mark,
                )
            if not isinstance(key_node, yaml.ScalarNode):
                shape = "list" if isinstance(key_node, yaml.SequenceNode) else "mapping"
                raise yaml.constructor.ConstructorError(
                    None, None, f"a key must be a name, not a {shape}", key_node.start_mark
                )
            mapping[str(key_node.value)] = self.construct_object(value_node, deep=deep)
        return mapping


Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def format_path(loc: Loc) -> str:
    """`("action", "bounds", "right.gripper")` -> `action.bounds.right.gripper`; indices as `[0]`."""
    text = ""
    for part in loc:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += f".{part}" if text else str(part)
    return text


@dataclass
class Located:
    """A YAML mapping with the 1-based (line, column) of each value and key."""

    path: Path
    data: dict[str, Any]
    values: dict[Loc, tuple[int, int]] = field(default_factory=dict)
    keys: dict[Loc, tuple[int, int]] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)  # found while reading (duplicate keys)

    def where(self, loc: Loc, *, key: bool = False) -> str:
        """`file:line:col` of the longest prefix of `loc` that exists (the key's mark if asked)."""
        for end in range(len(loc), -1, -1):
            prefix = loc[:end]
            if key and end == len(loc) and prefix in self.keys:
                line, col = self.keys[prefix]
                return f"{self.path}:{line}:{col}"
            if prefix in self.values:
                line, col = self.values[prefix]
                return f"{self.path}:{line}:{col}"
        return str(self.path)

    def has(self, loc: Loc) -> bool:
        return loc in self.values

    def problem(self, loc: Loc, what: str, hint: str = "", *, key: bool = False) -> Problem:
        return Problem(what=what, where=self.where(loc, key=key), field=format_path(loc), hint=hint)


@dataclass(frozen=True)
class YamlFile:
    """How the errors about one kind of YAML file describe it."""

    empty: str  # what an empty file is
    empty_hint: str
    mapping_hint: str  # what a top-level mapping of this kind looks like
    folder_hint: str  # for a folder given instead of a file; `{path}` is replaced


CONTRACT_FILE = YamlFile(
    empty="the file is empty",
    empty_hint="a contract is a YAML mapping",
    mapping_hint="write `name: ...`, `task: ...`",
    folder_hint="give the contract files, e.g. {path}/*.yaml",
)


def read_contract_yaml(path: Path) -> Located:
    """Read one contract file; anything that is not a single YAML mapping is an `InputError`."""
    return read_yaml_mapping(path, CONTRACT_FILE)


def read_yaml_mapping(path: Path, kind: YamlFile) -> Located:
    """Read one YAML file that must hold a single mapping; `Located.problems` lists its
    duplicate keys. An unreadable, empty or malformed file is an `InputError`."""
    text = _read_text(path, kind)
    loader = Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            raise _file_error(path, kind.empty, kind.empty_hint)
        data = loader.construct_document(node)
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
        what = f"not valid YAML: {error.problem or error.context}"
        raise InputError(f"{path}: not valid YAML", [Problem(what=what, where=where)]) from None
    except yaml.YAMLError as error:
        raise _file_error(path, f"not valid YAML: {error}") from None
    finally:
        loader.dispose()
    if not isinstance(data, dict):
        shape = "a list" if isinstance(data, list) else f"a {type(data).__name__}"
        raise _file_error(path, f"the document is {shape}, not a mapping", kind.mapping_hint)
    located = Located(path=path, data=data)
    _record(node, (), located)
    return located


MAX_YAML_BYTES = 1 << 20  # contracts and configurations are a few KiB; /dev/zero is not one


def _read_text(path: Path, kind: YamlFile) -> str:
    if path.is_dir():
        raise _file_error(path, "is a directory", kind.folder_hint.format(path=path))
    try:
        with path.open("rb") as file:
            raw = file.read(MAX_YAML_BYTES + 1)  # never more: a huge file is refused, not loaded
        if len(raw) > MAX_YAML_BYTES:
            raise _file_error(path, "larger than 1 MiB, the most a YAML file here may hold")
        return raw.decode("utf-8")
    except FileNotFoundError:
        raise _file_error(path, "no such file") from None
    except UnicodeDecodeError as error:
        raise _file_error(path, f"not UTF-8 text (byte {error.start})") from None
    except OSError as error:
        raise _file_error(path, f"cannot be read ({error.strerror or error})") from None


def _file_error(path: Path, what: str, hint: str = "") -> InputError:
    return InputError(f"{path}: {what}", [Problem(what=what, where=str(path), hint=hint)])


_MAX_NODES = 20_000  # aliases can multiply a small file into a huge tree


def _record(
    node: yaml.Node, loc: Loc, located: Located, above: frozenset[int] = frozenset()
) -> None:
    if id(node) in above:
        raise _file_error(located.path, "a YAML alias refers to a node that contains it")
    if len(located.values) > _MAX_NODES or len(loc) > 64:
        raise _file_error(located.path, "the document is too large or too deeply nested")
    above = above | {id(node)}
    located.values[loc] = (node.start_mark.line + 1, node.start_mark.column + 1)
    if isinstance(node, yaml.MappingNode):
        seen: set[str] = set()
        for key_node, value_node in node.value:
            key = str(key_node.value) if isinstance(key_node, yaml.ScalarNode) else "?"
            child = (*loc, key)
            if key in seen:
                line, col = key_node.start_mark.line + 1, key_node.start_mark.column + 1
                located.problems.append(
                    Problem(
                        what=f"duplicate key `{key}`",
                        where=f"{located.path}:{line}:{col}",
                        field=format_path(child),
                        hint="YAML keeps only the last one; remove the other",
                    )
                )
            seen.add(key)
            located.keys[child] = (key_node.start_mark.line + 1, key_node.start_mark.column + 1)
            _record(value_node, child, located, above)
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            _record(item, (*loc, index), located, above)
