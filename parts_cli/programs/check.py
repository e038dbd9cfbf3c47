"""Checks that program files (edited by a person or written by an agent) are safe to use.

They must parse, import in a SUBPROCESS, implement the interfaces and pass the smoke
test of `parts_cli.programs.smoke`; only then may the runtime import them in-process.
"""

from __future__ import annotations

import ast
import json
import os
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract


@dataclass
class Finished:
    """How a child process ended."""

    returncode: int | None  # None: killed at the timeout
    stdout: str
    stderr: str


def run_with_timeout(argv: list[str], cwd: Path, timeout_s: float) -> Finished:
    """Run `argv` in its own process group; at the timeout kill the whole group."""
    process = subprocess.Popen(
        argv,
        cwd=cwd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = process.communicate(timeout=timeout_s)
        return Finished(process.returncode, stdout, stderr)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        stdout, stderr = process.communicate()
        return Finished(None, stdout, stderr)


def parse_problems(folder: Path, files: list[str]) -> list[str]:
    """Files that are missing or do not parse as Python."""
    problems = []
    for name in files:
        path = folder / name
        try:
            ast.parse(path.read_text(encoding="utf-8"), filename=name)
        except OSError as error:
            problems.append(f"{name}: cannot be read ({error.strerror or error})")
        except (SyntaxError, ValueError) as error:
            line = f":{error.lineno}" if isinstance(error, SyntaxError) and error.lineno else ""
            what = error.msg if isinstance(error, SyntaxError) else str(error)
            problems.append(f"{name}{line}: does not parse ({what})")
    return problems


def check_program_files(
    folder: Path, files: list[str], contract: Contract, spec: TaskSpec, *, timeout_s: float = 60.0
) -> list[str]:
    """Problems with the program `files` in `folder`; an empty list means they may be used."""
    problems = parse_problems(folder, files)
    if problems or not files:
        return problems
    with tempfile.TemporaryDirectory(prefix="parts-smoke-") as scratch:
        job = Path(scratch) / "job.json"
        payload = {
            "folder": str(folder.resolve()),
            "files": files,
            "contract": contract.model_dump(mode="json"),
            "spec": spec.model_dump(mode="json"),
        }
        job.write_text(json.dumps(payload), encoding="utf-8")
        argv = [sys.executable, "-m", "parts_cli.programs.smoke", str(job)]
        finished = run_with_timeout(argv, Path(scratch), timeout_s)
    if finished.returncode is None:
        return [f"smoke test did not finish within {timeout_s:g} s (killed)"]
    lines = finished.stdout.strip().splitlines()
    try:
        result = json.loads(lines[-1]) if lines else None
    except json.JSONDecodeError:
        result = None
    if not isinstance(result, dict) or "problems" not in result:
        tail = finished.stderr.strip().splitlines()[-3:]
        return [
            f"smoke test process exited with {finished.returncode} and no result: {' | '.join(tail)}"
        ]
    return [str(problem) for problem in result["problems"]]
