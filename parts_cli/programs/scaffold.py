"""`parts scaffold`: write a contract's three programs and their manifest.

Files go to `<contract folder>/<contract name>/` (or `--out`): `selector.py`,
`verifier.py`, `reset.py` and `manifest.json` (the sha256 of each file as written
and the contract's content hash). A file edited since it was generated (its hash
differs from the manifest), or one the manifest does not know, is never
overwritten unless `force`; nothing is written at all then.

With an agent, the files scaffold reads (the contract, and the programs and manifest
already in the folder) are hashed before the agent runs and again after: if the agent
changed any of them, its programs would describe inputs that no longer hold, so they
are refused (`PartsRuntimeError`) and nothing is written.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from parts_cli import __version__
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.load import load_contract
from parts_cli.errors import InputError, PartsRuntimeError, Problem
from parts_cli.programs.agent import AgentOutcome, run_agent
from parts_cli.programs.generate import PROGRAM_FILES, contract_hash, program_texts, sha256_text
from parts_cli.programs.manifest import MANIFEST, Manifest, read_manifest, write_atomic
from parts_cli.tasks import get_task_spec


@dataclass
class ScaffoldResult:
    """What `scaffold` did."""

    folder: Path
    written: list[str] = field(default_factory=list)  # files (re)written
    unchanged: list[str] = field(default_factory=list)  # already identical
    origins: dict[str, str] = field(default_factory=dict)  # file -> "generated" / "agent: CMD"
    agent: AgentOutcome | None = None


def scaffold(
    contract_path: Path,
    *,
    out: Path | None = None,
    force: bool = False,
    agent: str | None = None,
    agent_timeout_s: float = 600.0,
    episodes: Sequence[Path] = (),
    spec: TaskSpec | None = None,
) -> ScaffoldResult:
    """Write the programs of the contract at `contract_path`; bad input raises `InputError`."""
    contract_before = file_digests([contract_path])  # before it is read: any later edit shows
    contract = load_contract(contract_path, spec)
    spec = spec or get_task_spec(contract.task)
    folder = out if out is not None else contract_path.parent / contract.name
    if folder.exists() and not folder.is_dir():
        raise InputError(
            f"{folder} is not a folder",
            [Problem(what="exists and is a file", where=str(folder), hint="choose another --out")],
        )
    texts = program_texts(contract, contract_path)
    not_files = [
        folder / name
        for name in (*texts, MANIFEST)
        if ((folder / name).exists() or (folder / name).is_symlink())
        and not (folder / name).is_file()
    ]
    if not_files:  # found before anything is written (or an agent is run)
        raise InputError(
            f"{not_files[0]}: not a file",
            [
                Problem(what="a folder or a dangling link where a program file goes", where=str(p))
                for p in not_files
            ],
        )
    if not force:
        refuse_edited(folder, texts)
    result = ScaffoldResult(folder, origins=dict.fromkeys(texts, "generated"))
    if agent:
        inputs = [folder / name for name in (*PROGRAM_FILES, MANIFEST)]
        before = {**contract_before, **file_digests(inputs)}
        contract_text = contract_path.read_text(encoding="utf-8")
        result.agent = run_agent(
            agent,
            contract,
            contract_text,
            spec,
            texts,
            timeout_s=agent_timeout_s,
            episodes=episodes,
        )
        refuse_changed_inputs(before, file_digests([contract_path, *inputs]))
        texts.update(result.agent.accepted)
        result.origins.update(dict.fromkeys(result.agent.accepted, f"agent: {agent}"))
    before_manifest = read_manifest(folder)
    files = dict(before_manifest.files) if before_manifest is not None else {}
    try:
        for name, text in texts.items():
            path = folder / name
            if path.is_file() and path.read_bytes() == text.encode("utf-8"):
                result.unchanged.append(name)
            else:
                write_atomic(path, text)
                result.written.append(name)
            files[name] = {"sha256": sha256_text(text), "origin": result.origins[name]}
    finally:  # also after a failed write: the files written so far are recorded as generated
        manifest = Manifest(
            contract=contract.name,
            contract_path=str(contract_path),
            contract_sha256=contract_hash(contract),
            files=files,
            parts_version=__version__,
        )
        write_atomic(folder / MANIFEST, manifest.to_json())
    return result


def file_digests(paths: Sequence[Path]) -> dict[Path, str | None]:
    """The sha256 of each file's bytes; None for one that is missing or unreadable."""
    digests: dict[Path, str | None] = {}
    for path in paths:
        try:
            digests[path] = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError:
            digests[path] = None
    return digests


def refuse_changed_inputs(before: dict[Path, str | None], after: dict[Path, str | None]) -> None:
    """Raise `PartsRuntimeError` naming every input file the agent changed while it ran."""
    changed = [path for path in before if after.get(path) != before[path]]
    if changed:
        raise PartsRuntimeError(
            f"{changed[0]} changed while the agent ran; its programs are refused "
            "and nothing was written",
            [
                Problem(
                    what="changed while the agent ran (its sha256 differs)",
                    where=str(path),
                    hint="the agent must write only into its output folder",
                )
                for path in changed
            ],
        )


def refuse_edited(folder: Path, texts: dict[str, str]) -> None:
    """Raise `InputError` naming every file that overwriting would lose edits of."""
    manifest = read_manifest(folder) if folder.is_dir() else None
    problems = []
    for name in PROGRAM_FILES:
        path = folder / name
        if not path.is_file():
            continue
        current = path.read_bytes()  # bytes: a file that is not UTF-8 any more was edited too
        recorded = manifest.recorded_hash(name) if manifest else None
        if recorded is not None and hashlib.sha256(current).hexdigest() != recorded:
            what = f"edited since it was generated (its sha256 differs from {MANIFEST})"
        elif recorded is None and current != texts[name].encode("utf-8"):
            what = f"exists but {MANIFEST} has no record of it"
        else:
            continue
        problems.append(
            Problem(
                what=what,
                where=str(path),
                hint="use --force to overwrite it, or move your edits away first",
            )
        )
    if problems:
        raise InputError(f"refusing to overwrite {len(problems)} file(s) in {folder}", problems)
