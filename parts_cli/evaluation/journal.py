"""Finished evaluation episodes, kept as each one ends, so that a stopped `parts eval` continues.

    <eval folder>/journal/<policy>.jsonl   one line per finished episode:
        {"fingerprint": ..., "seed": ..., "outcome": EpisodeOutcome as JSON}

A line is appended and fsynced when its episode ends; a kill -9 can tear only the last line,
which is skipped on reading. With `resume`, an episode is taken from the journal instead of run
again when its policy's fingerprint is unchanged: the package version, the name, the backend,
the contracts, the programs' hashes, the base-policy checkpoint's config and weights, every
residual's weights, the notes (a constant residual's values) and the episode length. A served
base policy (`ws://`) cannot be fingerprinted, so its episodes always run again. Without
`resume` the journal starts afresh.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from parts_cli.errors import InputError, Problem
from parts_cli.evaluation.summary import EpisodeOutcome
from parts_cli.policy.edit_choice import EditChoice
from parts_cli.writes import strict_json

if TYPE_CHECKING:
    from parts_cli.evaluation.episodes import EvalTarget


def file_hash(path: Path) -> str | None:
    if not path.is_file():
        return None
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def base_checkpoint_hashes(
    base_policy: str, task: str = "lego_sort"
) -> dict[str, str | None] | None:
    """The hashes of a local base-policy checkpoint's files (config: normalisation, E, noise);
    None for a served policy, whose weights cannot be seen from here."""
    from parts_cli.policy.base import CONFIG_FILE, SHIPPED_CHECKPOINTS, WEIGHTS_FILE

    if "://" in base_policy:
        return None
    shipped = base_policy in ("shipped", "bundled")
    folder = SHIPPED_CHECKPOINTS.get(task, Path("-")) if shipped else Path(base_policy)
    return {name: file_hash(folder / name) for name in (CONFIG_FILE, WEIGHTS_FILE)}


def fingerprint(target: EvalTarget, max_episode_s: float | None) -> str | None:
    """What decides a policy's episodes, hashed (see the module docstring); None when it cannot
    be known (a served base policy), and then nothing is taken from the journal."""
    from parts_cli import __version__

    base = base_checkpoint_hashes(target.base_policy, target.session.spec.name)
    if base is None:
        return None
    digest = hashlib.sha256()
    sources = getattr(target.session.programs, "sources", {})
    opened = target.session.opened_with
    described: dict[str, Any] = {
        "parts": __version__,
        "name": target.name,
        "backend": opened.backend if opened is not None else type(target.session.backend).__name__,
        "contracts": [contract.model_dump(mode="json") for contract in target.session.contracts],
        "programs": {
            key: getattr(source, "sha256", None) for key, source in sorted(sources.items())
        },
        "base_policy": target.base_policy,
        "base_checkpoint": base,
        "notes": list(target.notes),
        "max_episode_s": max_episode_s,
    }
    digest.update(json.dumps(described, sort_keys=True, default=str).encode())
    modules: list[tuple[str, torch.nn.Module]] = sorted((target.actors or {}).items())
    choice = target.session.base_policy
    if isinstance(choice, EditChoice):  # EXPO-FT's critic picks what runs too
        modules.append(("edit_choice_critic", choice.critic))
    for name, module in modules:
        digest.update(name.encode())
        for key, tensor in sorted(module.state_dict().items()):
            digest.update(key.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _journal_lines(path: Path) -> tuple[list[str], bool]:
    """The journal's lines, and whether a kill tore the last one (no newline after it).

    Lines are written as ASCII JSON, so a complete line that is not UTF-8 text was damaged
    after it was written: an input error naming the file and line. A torn last line that is
    not text is skipped, like any torn line that does not parse.
    """
    *complete, last = path.read_bytes().split(b"\n")  # `last`: b"" or the torn line
    lines = []
    for number, line in enumerate(complete, start=1):
        try:
            lines.append(line.decode("utf-8"))
        except UnicodeDecodeError as error:
            where = f"{path}:{number}"
            raise InputError(
                f"{where}: a damaged journal line (not UTF-8 text)",
                [Problem(what=str(error), where=where,
                         hint="move the journal aside, or evaluate without --resume")],
            ) from None  # fmt: skip
    if last:
        with contextlib.suppress(UnicodeDecodeError):
            lines.append(last.decode("utf-8"))
    return lines, bool(last)


class EpisodeJournal:
    """The journal of one evaluation folder: what is done, and each episode as it ends."""

    def __init__(
        self,
        folder: Path,
        targets: Sequence[EvalTarget],
        max_episode_s: float | None = None,
        resume: bool = False,
    ) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self.paths = {target.name: folder / f"{target.name}.jsonl" for target in targets}
        self.fingerprints = {target.name: fingerprint(target, max_episode_s) for target in targets}
        self.done: dict[tuple[str, int], EpisodeOutcome] = {}
        for name, path in self.paths.items():
            if resume:
                self.done.update(self._read(name, path))
            else:
                path.unlink(missing_ok=True)

    def _read(self, name: str, path: Path) -> dict[tuple[str, int], EpisodeOutcome]:
        found: dict[tuple[str, int], EpisodeOutcome] = {}
        if not path.is_file():
            return found
        lines, torn = _journal_lines(path)
        if torn:  # torn by a kill: the next line starts afresh
            with open(path, "a", encoding="utf-8") as stream:
                stream.write("\n")
        for line in lines:
            try:
                entry = json.loads(line)
                if self.fingerprints[name] is not None and entry["fingerprint"] == self.fingerprints[name]:  # fmt: skip
                    found[(name, int(entry["seed"]))] = EpisodeOutcome.from_json(entry["outcome"])
            except (ValueError, KeyError, TypeError, AttributeError):
                continue  # torn by a kill, of another version, or damaged: the episode runs again
        return found

    def outcome(self, name: str, seed: int) -> EpisodeOutcome | None:
        return self.done.get((name, seed))

    def record(self, name: str, seed: int, outcome: EpisodeOutcome) -> None:
        """Append one finished episode, durably, before anything else happens."""
        line = {"fingerprint": self.fingerprints[name], "seed": seed, "outcome": outcome.to_json()}
        with open(self.paths[name], "a", encoding="utf-8") as stream:
            stream.write(strict_json(line, str(self.paths[name])) + "\n")
            stream.flush()
            os.fsync(stream.fileno())
        self.done[(name, seed)] = outcome
