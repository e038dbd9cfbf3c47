"""The programs a run uses: scaffolded files beside the contract, or generated in memory.

For a contract `contracts/lego_grasp.yaml` the files are `contracts/lego_grasp/
{selector,verifier,reset}.py` with a `manifest.json`. A file whose code is the
library's (only its header may differ) runs as the library class; a file that
differs (edited by a person, written by an agent) is used as it is, but only
after it has passed the subprocess checks of `parts_cli.programs.check`. Each file is read
once: the bytes read are the ones hashed, checked and imported, so a write to the file after
the check changes nothing. What was used is copied, with hashes, into the run folder
(`ProgramSet.copy_to`).
"""

from __future__ import annotations

import hashlib
import inspect
import linecache
import types
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract
from parts_cli.contract.predicate import CompiledExpression, compile_expression
from parts_cli.errors import InputError, Problem
from parts_cli.programs import compose
from parts_cli.programs.check import check_programs
from parts_cli.programs.compose import TaskSelector
from parts_cli.programs.generate import (
    PROGRAM_CLASSES,
    PROGRAM_FILES,
    contract_hash,
    is_generated_code,
    program_texts,
    sha256_text,
)
from parts_cli.programs.guard import ProgramError, build_guarded
from parts_cli.programs.interfaces import ResetProgram, Selector, Verifier
from parts_cli.programs.manifest import read_manifest, write_atomic
from parts_cli.programs.reset import ContractReset
from parts_cli.programs.selector import ContractSelector
from parts_cli.programs.verifier import ContractVerifier
from parts_cli.writes import strict_json

LIBRARY_CLASSES: dict[str, type] = {
    "selector.py": ContractSelector,
    "verifier.py": ContractVerifier,
    "reset.py": ContractReset,
}


class ProgramSource(NamedTuple):
    kind: str  # "selector", "verifier", "reset" or "compose"
    sha256: str
    text: str


@dataclass
class ProgramSet:
    """The selector, verifiers and reset programs of a run, and the code they came from."""

    selector: TaskSelector
    verifiers: dict[str, Verifier]
    resets: dict[str, ResetProgram]
    sources: dict[str, ProgramSource]  # "lego_grasp/verifier.py" -> (kind, sha256, text)
    origins: dict[str, str] = field(default_factory=dict)  # same keys -> where it came from
    notes: list[str] = field(default_factory=list)  # what a person should know (edits, drift)
    entries: dict[str, CompiledExpression] = field(default_factory=dict)  # name -> entry.when

    def entry_holds(self, name: str, obs: Observation) -> bool:
        """Whether `name`'s entry predicate holds on `obs` (for the reset program's rule)."""
        return self.entries[name].truth(obs.signals)

    def start_attempt(self, name: str, obs: Observation) -> None:
        """An attempt of `name` begins: both its verifier and reset program snapshot `at_entry`."""
        self.verifiers[name].start(obs)
        self.resets[name].start(obs)

    def copy_to(self, run_dir: Path) -> Path:
        """Write the programs used, with hashes and origins, into `run_dir/programs/`."""
        folder = run_dir / "programs"
        for key, source in self.sources.items():
            write_atomic(folder / key, source.text)
        index = {
            key: {"kind": s.kind, "sha256": s.sha256, "origin": self.origins.get(key, "")}
            for key, s in self.sources.items()
        }
        payload = {"programs": index, "notes": self.notes}
        index_path = folder / "programs.json"
        write_atomic(
            index_path, strict_json(payload, str(index_path), indent=2, sort_keys=True) + "\n"
        )
        return folder


def load_programs(
    contracts: Sequence[Contract], spec: TaskSpec, contract_paths: Sequence[Path] | None = None
) -> ProgramSet:
    """Build the programs of `contracts`; `contract_paths[i]` locates contract i's files."""
    selectors: dict[str, Selector] = {}
    programs = ProgramSet(TaskSelector([], {}), {}, {}, {})
    for index, contract in enumerate(contracts):
        path = contract_paths[index] if contract_paths and index < len(contract_paths) else None
        built = _contract_programs(contract, spec, path, programs)
        selectors[contract.name] = built["selector.py"]
        programs.verifiers[contract.name] = built["verifier.py"]
        programs.resets[contract.name] = built["reset.py"]
        programs.entries[contract.name] = compile_expression(
            contract.entry.when, spec, contract.arm, contract=contract.name, field="entry.when"
        )
    programs.selector = TaskSelector(contracts, selectors)
    compose_text = inspect.getsource(compose)
    programs.sources["task/compose.py"] = ProgramSource(
        "compose", sha256_text(compose_text), compose_text
    )
    programs.origins["task/compose.py"] = "library (parts_cli.programs.compose)"
    return programs


def _contract_programs(
    contract: Contract, spec: TaskSpec, path: Path | None, programs: ProgramSet
) -> dict[str, Any]:
    """The three program objects of one contract; records sources, origins and notes."""
    folder = path.parent / contract.name if path is not None else None
    generated = program_texts(contract, path)
    texts: dict[str, str] = {}
    on_disk: dict[str, bytes] = {}  # read once: hashed, checked and imported as these bytes
    edited: list[str] = []
    for filename in PROGRAM_FILES:
        file = folder / filename if folder is not None else None
        key = f"{contract.name}/{filename}"
        if file is not None and not file.is_file() and (file.is_symlink() or file.exists()):
            what = "a link to nothing" if file.is_symlink() and not file.exists() else "not a file"
            raise InputError(
                f"{file}: {what}",
                [
                    Problem(
                        what=f"the {filename.removesuffix('.py')} program is {what}",
                        where=str(file),
                        hint="put the program file back, or remove the entry to use the "
                        "generated program",
                    )
                ],
            )
        if file is not None and file.is_file():
            on_disk[filename] = file.read_bytes()
            texts[filename] = on_disk[filename].decode("utf-8", errors="replace")
            digest = hashlib.sha256(on_disk[filename]).hexdigest()
            programs.origins[key] = f"scaffolded file {file}"
            if not is_generated_code(filename, texts[filename]):
                edited.append(filename)
        else:
            texts[filename] = generated[filename]
            digest = sha256_text(texts[filename])
            programs.origins[key] = "generated in memory"
        kind = filename.removesuffix(".py")
        programs.sources[key] = ProgramSource(kind, digest, texts[filename])
    if folder is not None and on_disk:
        digests = {name: programs.sources[f"{contract.name}/{name}"].sha256 for name in on_disk}
        programs.notes.extend(_manifest_notes(contract, folder, digests, edited))
    built: dict[str, Any] = {}
    for filename in PROGRAM_FILES:
        if filename not in edited:
            built[filename] = LIBRARY_CLASSES[filename](contract, spec)
    if edited and folder is not None:
        sources = {filename: on_disk[filename] for filename in edited}
        _check_edited(contract, spec, folder, sources, programs.notes)
        for filename, source in sources.items():
            cls = _import_class(folder / filename, source, contract.name)
            built[filename] = build_guarded(cls, folder / filename, contract, spec)
            programs.origins[f"{contract.name}/{filename}"] += " (edited, checked)"
    return built


def _manifest_notes(
    contract: Contract, folder: Path, digests: dict[str, str], edited: list[str]
) -> list[str]:
    """What differs from the manifest: edited files, a changed contract, no manifest.
    `digests`: the hashes of the program files found in `folder`, as they were read."""
    manifest = read_manifest(folder)
    if manifest is None:
        return [f"{folder}: no manifest.json; files unlike the generated code count as edited"]
    notes = []
    if manifest.contract_sha256 != contract_hash(contract):
        notes.append(
            f"{folder}: contract {contract.name} changed since `parts scaffold` (the programs read it as it is now)"
        )
    for filename in PROGRAM_FILES:
        file = folder / filename
        recorded = manifest.recorded_hash(filename)
        if filename not in digests:
            continue
        if recorded is None:
            notes.append(f"{file}: not in the manifest")
        elif recorded != digests[filename]:
            notes.append(f"{file}: edited since it was generated; used as edited")
        elif filename in edited:
            origin = manifest.files[filename].get("origin", "?")
            notes.append(f"{file}: written by {origin}; checked and used")
    return notes


def _check_edited(
    contract: Contract, spec: TaskSpec, folder: Path, sources: dict[str, bytes], notes: list[str]
) -> None:
    """Edited files (`sources`: their bytes as read) must pass the subprocess checks before
    they are imported here."""
    problems = check_programs(sources, contract, spec, notes=notes)
    if problems:
        raise InputError(
            f"edited programs of contract {contract.name} in {folder} failed the checks",
            [
                Problem(
                    what=problem,
                    where=str(folder),
                    hint="fix the file, or run `parts scaffold --force` to regenerate it",
                )
                for problem in problems
            ],
        )


def _import_class(path: Path, source: bytes, contract_name: str) -> type:
    """Run `source`, the checked bytes of the program file `path`, as a module (never the file
    as it is now, which may have changed since the check) and return its program class."""
    digest = hashlib.sha256(source).hexdigest()[:12]
    module = types.ModuleType(f"parts_programs_{contract_name}_{path.stem}_{digest}")
    module.__file__ = str(path)
    code = compile(source, str(path), "exec", dont_inherit=True)
    lines = source.decode("utf-8").splitlines(keepends=True)
    linecache.cache[str(path)] = (len(source), None, lines, str(path))  # tracebacks quote these
    try:
        exec(code, module.__dict__)
    except Exception as error:  # it passed the same import in the checking child
        raise ProgramError(f"{path}: importing it raised {type(error).__name__}: {error}") from None
    cls = getattr(module, PROGRAM_CLASSES[path.name])
    assert isinstance(cls, type)
    return cls
