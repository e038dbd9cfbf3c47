"""Checks that program files (edited by a person or written by an agent) are safe to use.

They must parse, import in a SUBPROCESS, implement the interfaces and pass the smoke
test of `parts_cli.programs.smoke`; only then may the runtime import them in-process.

What is checked is the program's bytes as the caller read them once (`check_programs`);
the caller then uses exactly those bytes, never the file again. The child writes its
verdict to a pipe the parent made (not to stdout, where the programs' own prints go),
bound to a random nonce and to the hashes of the bytes it checked, and must exit 0.

The child confines itself first (`parts_cli.programs.confine`): no network at all, a read-only
file system, bounded memory, no core dumps. The limit: the programs run inside the
checking child, so they can do anything else that child can, including reading the user's
files and finding the pipe and the nonce and forging a verdict. The check is
a behavioural gate that catches broken, confused or lazily forging programs; the real
isolation is that nothing of them runs in the main process before the gate passes. The
child (and the agent, see `parts_cli.programs.agent`) runs without the secrets of the
environment (`scrubbed_environment`), under the deadline and output bound of
`parts_cli.programs.child_process`.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import secrets
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract
from parts_cli.programs.child_process import run_with_timeout
from parts_cli.writes import strict_json

SECRET_SUFFIXES = ("_TOKEN", "_SECRET", "_KEY", "_PASSWORD")
MAX_PROBLEMS = 20  # a verdict stays well below a pipe's buffer (64 KiB): the child never blocks
MAX_PROBLEM_CHARS = 500
UNCONFINED = "parts check: not confined: "  # the child's stderr lines the parent passes on


def is_secret(name: str) -> bool:
    """A variable that holds a credential: PARTS_ROBOT_TOKEN, OPENAI_API_KEY, DB_PASSWORD..."""
    return name.upper().endswith(SECRET_SUFFIXES)


def scrubbed_environment(*, keep_foreign_secrets: bool = False) -> dict[str, str]:
    """This process's environment without its secrets, for untrusted children. With
    `keep_foreign_secrets`, only the secrets of parts (`PARTS_*`) go: an agent keeps its API key."""
    return {
        name: value
        for name, value in os.environ.items()
        if not is_secret(name) or (keep_foreign_secrets and not name.upper().startswith("PARTS_"))
    }


def read_programs(folder: Path, files: list[str]) -> tuple[dict[str, bytes], list[str]]:
    """The bytes of each of `files` in `folder`, read once, and the files that cannot be read."""
    sources: dict[str, bytes] = {}
    problems = []
    for name in files:
        try:
            sources[name] = (folder / name).read_bytes()
        except OSError as error:
            problems.append(f"{name}: cannot be read ({error.strerror or error})")
    return sources, problems


def parse_problems(sources: Mapping[str, bytes]) -> list[str]:
    """Sources that are not UTF-8 Python."""
    problems = []
    for name, source in sources.items():
        try:
            ast.parse(source.decode("utf-8"), filename=name)
        except (SyntaxError, ValueError) as error:  # UnicodeDecodeError is a ValueError
            line = f":{error.lineno}" if isinstance(error, SyntaxError) and error.lineno else ""
            what = error.msg if isinstance(error, SyntaxError) else str(error)
            problems.append(f"{name}{line}: does not parse ({what})")
        except (RecursionError, MemoryError):
            problems.append(f"{name}: does not parse (nested too deeply for the parser)")
    return problems


def check_programs(
    sources: Mapping[str, bytes],
    contract: Contract,
    spec: TaskSpec,
    *,
    timeout_s: float = 60.0,
    notes: list[str] | None = None,
) -> list[str]:
    """Problems with the programs `sources` (file name -> the exact bytes that will be used);
    an empty list means those bytes may be imported in this process. What the checking child
    could not take from itself (`parts_cli.programs.confine`) is appended to `notes`."""
    problems = parse_problems(sources)
    if problems or not sources:
        return problems
    digests = {name: hashlib.sha256(source).hexdigest() for name, source in sources.items()}
    nonce = secrets.token_hex(16)
    with tempfile.TemporaryDirectory(prefix="parts-smoke-") as scratch:
        programs = Path(scratch) / "programs"
        programs.mkdir()
        for name, source in sources.items():  # a private copy: nobody edits it after the read
            (programs / name).write_bytes(source)
        read_end, write_end = os.pipe()  # the verdict's channel: the child gets the write end
        job = Path(scratch) / "job.json"
        payload = {
            "folder": str(programs),
            "files": list(sources),
            "contract": contract.model_dump(mode="json"),
            "spec": spec.model_dump(mode="json"),
            "nonce": nonce,
            "verdict_fd": write_end,
        }
        job.write_text(strict_json(payload, str(job)), encoding="utf-8")
        argv = [sys.executable, "-m", "parts_cli.programs.check", str(job)]
        with os.fdopen(read_end, "rb") as verdict_pipe:
            try:
                finished = run_with_timeout(
                    argv, Path(scratch), timeout_s, env=scrubbed_environment(), pass_fds=[write_end]
                )
            finally:
                os.close(write_end)
            verdict = _read_verdict(verdict_pipe, nonce, digests)
    if notes is not None:
        notes.extend(
            "the programs were checked with " + line.removeprefix(UNCONFINED).strip()
            for line in finished.stderr.splitlines()
            if line.startswith(UNCONFINED)
        )
    if finished.returncode is None:
        return [f"smoke test did not finish within {timeout_s:g} s (killed)"]
    if finished.returncode != 0 or verdict is None:
        tail = " | ".join(finished.stderr.strip().splitlines()[-3:])
        status = finished.returncode
        return [f"smoke test process exited with {status} and no valid verdict: {tail}"]
    return verdict


def _read_verdict(pipe: BinaryIO, nonce: str, digests: dict[str, str]) -> list[str] | None:
    """The problems the child reported on `pipe`; None unless the verdict is well formed,
    carries `nonce` and names exactly the bytes that were sent (`digests`)."""
    os.set_blocking(pipe.fileno(), False)  # a grandchild may hold the write end: take what is there
    raw = pipe.read() or b""
    try:
        verdict = json.loads(raw.decode("utf-8"))
    except ValueError:
        return None
    if not isinstance(verdict, dict) or set(verdict) != {"nonce", "files", "ok", "problems"}:
        return None
    problems = verdict["problems"]
    if not isinstance(problems, list) or not all(isinstance(p, str) for p in problems):
        return None
    if verdict["nonce"] != nonce or verdict["files"] != digests:
        return None
    if verdict["ok"] is not (problems == []):
        return None
    return problems


def main(argv: list[str]) -> int:
    """The checking child: `python -m parts_cli.programs.check JOB.json` (see `check_programs`)."""
    from parts_cli.programs.confine import confine

    job_path = Path(argv[0])
    job: dict[str, Any] = json.loads(job_path.read_text(encoding="utf-8"))
    job_path.unlink()  # the nonce is not left on disk for the programs to read
    # Then, while this process has one thread (the kernel's condition for an unprivileged
    # namespace; numpy's thread pool starts with the smoke test's import below), the
    # confinement: from here on no network and a read-only file system.
    for missing in confine():
        print(f"{UNCONFINED}{missing}", file=sys.stderr, flush=True)
    from parts_cli.programs.smoke import check_file

    verdict_stream = os.fdopen(int(job["verdict_fd"]), "w", encoding="utf-8")
    contract = Contract.model_validate(job["contract"])
    spec = TaskSpec.model_validate(job["spec"])
    folder = Path(job["folder"])
    sys.stdout = sys.stderr  # what the programs print goes to stderr
    digests: dict[str, str] = {}
    problems: list[str] = []
    for name in job["files"]:
        digests[name] = hashlib.sha256((folder / name).read_bytes()).hexdigest()
        problems.extend(check_file(folder / name, contract, spec))
    if len(problems) > MAX_PROBLEMS:
        more = len(problems) - MAX_PROBLEMS + 1
        problems = problems[: MAX_PROBLEMS - 1] + [f"... and {more} more"]
    problems = [problem[:MAX_PROBLEM_CHARS] for problem in problems]
    verdict = {"nonce": job["nonce"], "files": digests, "ok": not problems, "problems": problems}
    verdict_stream.write(strict_json(verdict))
    verdict_stream.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
