"""`manifest.json` beside scaffolded programs: what was generated, with hashes."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from parts_cli import writes
from parts_cli.errors import InputError, Problem

MANIFEST = "manifest.json"


def write_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` atomically (see `parts_cli.writes.write_atomic`)."""
    writes.write_atomic(path, text)


@dataclass
class Manifest:
    """Hashes of the program files as `parts scaffold` wrote them."""

    contract: str  # contract name
    contract_path: str
    contract_sha256: str  # content hash, see generate.contract_hash
    files: dict[str, dict[str, str]] = field(default_factory=dict)  # name -> {sha256, origin}
    parts_version: str = ""

    def recorded_hash(self, filename: str) -> str | None:
        entry = self.files.get(filename)
        return entry.get("sha256") if entry else None

    def to_json(self) -> str:
        payload: dict[str, Any] = {
            "contract": self.contract,
            "contract_path": self.contract_path,
            "contract_sha256": self.contract_sha256,
            "parts_version": self.parts_version,
            "files": self.files,
        }
        return writes.strict_json(payload, indent=2, sort_keys=True) + "\n"


def read_manifest(folder: Path) -> Manifest | None:
    """The folder's manifest, None when there is none; a corrupt one is an input error."""
    path = folder / MANIFEST
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return Manifest(
            contract=str(data["contract"]),
            contract_path=str(data.get("contract_path", "")),
            contract_sha256=str(data["contract_sha256"]),
            files={
                str(k): {str(a): str(b) for a, b in v.items()} for k, v in data["files"].items()
            },
            parts_version=str(data.get("parts_version", "")),
        )
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        if isinstance(error, KeyError):
            what = f"no {error.args[0]!r} field"
        elif isinstance(error, OSError | json.JSONDecodeError | UnicodeDecodeError):
            what = str(error).splitlines()[0][:200]
        else:
            what = "not the map of contract, hashes and files that `parts scaffold` writes"
        raise InputError(
            f"{path}: a damaged program manifest ({what})",
            [
                Problem(
                    what=what,
                    where=str(path),
                    hint="`parts scaffold CONTRACT --force` writes the programs and it again",
                )
            ],
        ) from None
