"""Running a coding agent that writes a contract's programs (`parts scaffold --agent CMD`).

Calling convention (also in the prompt the agent receives):

    CMD <prompt_file> <output_dir>

- CMD is split like a shell would split it (no shell runs); a relative path in it
  (with a `/`) that exists is taken relative to where `parts scaffold` was started.
- It runs with the environment of `parts scaffold` less the secrets of parts
  (PARTS_ROBOT_TOKEN and any other `PARTS_*` name ending in _TOKEN, _SECRET, _KEY or
  _PASSWORD; its own API key stays), in a fresh folder holding `PROMPT.md` (the prompt
  file), `contract.yaml`, `interfaces.py`, `catalogue.json` and
  `generated/{selector,verifier,reset}.py` (working programs to start from).
- It must write any of `selector.py`, `verifier.py`, `reset.py` into
  <output_dir> and exit 0 within the timeout (else it is killed). A CMD that is not
  found or not executable is an `InputError` (nothing is written).
- What it writes is accepted only if every file parses, imports in a subprocess,
  implements its interface and passes the smoke test; otherwise the generated
  programs are kept and the reasons are reported. Files it does not write stay
  as generated. What is checked and accepted is each file's bytes as read once after
  the agent exits (and whatever it left running is killed first; a process that left
  its process group is killed too and reported). Only the last lines of its output are
  kept, any bytes decoded leniently.
"""

from __future__ import annotations

import errno
import inspect
import os
import shlex
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract
from parts_cli.errors import InputError, PartsRuntimeError, Problem
from parts_cli.programs import interfaces
from parts_cli.programs.check import check_programs, read_programs, scrubbed_environment
from parts_cli.programs.child_process import Finished, run_with_timeout
from parts_cli.programs.generate import PROGRAM_FILES
from parts_cli.programs.manifest import write_atomic
from parts_cli.programs.prompt import agent_prompt

AGENT_ENV = "PARTS_AGENT"


@dataclass
class AgentOutcome:
    """What became of an agent's programs."""

    command: str
    accepted: dict[str, str] = field(default_factory=dict)  # file name -> text
    problems: list[str] = field(default_factory=list)  # why nothing was accepted
    notes: list[str] = field(default_factory=list)  # worth saying either way
    log_tail: str = ""  # the end of the agent's stdout and stderr
    exit_status: int | None = None  # None: killed at the timeout


def agent_command(option: str | None) -> str | None:
    """`--agent CMD`, else the `PARTS_AGENT` environment variable, else None (no agent)."""
    if option is not None:  # given, even blank: it is the command (never $PARTS_AGENT)
        if not option.strip():
            raise InputError("--agent: the command is empty (leave the flag out to run no agent)")
        return option.strip()
    return os.environ.get(AGENT_ENV, "").strip() or None


def command_argv(command: str, base: Path) -> list[str]:
    """Split CMD; relative paths in it that exist under `base` become absolute."""
    argv = shlex.split(command)
    return [
        str((base / part).absolute())
        if not os.path.isabs(part) and (base / part).exists() and os.sep in part
        else part
        for part in argv
    ]


def run_agent(
    command: str,
    contract: Contract,
    contract_text: str,
    spec: TaskSpec,
    generated: dict[str, str],
    *,
    timeout_s: float = 600.0,
    episodes: Sequence[Path] = (),
) -> AgentOutcome:
    """Run the agent in a fresh folder; accept its files only if they pass every check."""
    outcome = AgentOutcome(command)
    with tempfile.TemporaryDirectory(prefix="parts-agent-") as scratch:
        work, output = Path(scratch) / "work", Path(scratch) / "out"
        output.mkdir(parents=True)
        prompt = _prepare_workdir(work, contract, contract_text, spec, generated, episodes)
        argv = _agent_argv(command) + [str(prompt), str(output)]
        environment = scrubbed_environment(keep_foreign_secrets=True)
        try:
            finished = run_with_timeout(argv, work, timeout_s, env=environment)
        except OSError as error:
            raise _start_failure(argv[0], error) from None
        outcome.exit_status = finished.returncode
        outcome.log_tail = "\n".join((finished.stdout + finished.stderr).strip().splitlines()[-20:])
        outcome.notes.extend(_escape_notes(finished))
        if finished.returncode is None:
            outcome.problems.append(f"agent did not finish within {timeout_s:g} s (killed)")
        elif finished.returncode != 0:
            outcome.problems.append(f"agent exited with status {finished.returncode}")
        written = [name for name in PROGRAM_FILES if (output / name).is_file()]
        if not outcome.problems and not written:
            outcome.problems.append(
                f"agent wrote none of {', '.join(PROGRAM_FILES)} into the output folder"
            )
        sources: dict[str, bytes] = {}
        if not outcome.problems:
            sources, outcome.problems = read_programs(output, written)
        if not outcome.problems:
            outcome.problems = check_programs(sources, contract, spec, notes=outcome.notes)
        if not outcome.problems:  # the checked bytes, not the files again
            outcome.accepted = {name: source.decode("utf-8") for name, source in sources.items()}
    return outcome


def _escape_notes(finished: Finished) -> list[str]:
    """What to say about processes the agent left running outside its process group."""
    if not finished.escaped:
        return []
    if not finished.escaped_killed:
        return ["the agent left processes running outside its process group (not found to kill)"]
    pids = ", ".join(map(str, finished.escaped_killed))
    return [f"the agent left processes running outside its process group; killed pid {pids}"]


def _agent_argv(command: str) -> list[str]:
    """CMD split as a shell would; text that does not split is bad input."""
    try:
        argv = command_argv(command, Path.cwd())
    except ValueError as error:  # an unclosed quote
        raise InputError(
            f"--agent: {command!r} does not split into a command ({error})",
            [Problem(what=str(error), where="--agent", hint="quote as in a shell")],
        ) from None
    if not argv or not argv[0]:
        raise InputError("--agent: the command is empty", [Problem(what="empty", where="--agent")])
    return argv


def _start_failure(program: str, error: OSError) -> Exception:
    """Not found or not executable: bad input (exit 2); any other failure to start: exit 1."""
    reason = error.strerror or str(error)
    if isinstance(error, (FileNotFoundError, PermissionError)) or error.errno == errno.ENOEXEC:
        what = "not found" if isinstance(error, FileNotFoundError) else f"not executable ({reason})"
        return InputError(
            "--agent: the agent command cannot be started",
            [
                Problem(
                    what=f"{program}: {what}",
                    where="--agent",
                    hint="an executable on PATH or a path to one, run as CMD <prompt_file> <output_dir>",
                )
            ],
        )
    return PartsRuntimeError(f"--agent: {program} could not be started ({reason})")


def _prepare_workdir(
    work: Path,
    contract: Contract,
    contract_text: str,
    spec: TaskSpec,
    generated: dict[str, str],
    episodes: Sequence[Path],
) -> Path:
    """Write the agent's working folder; returns the prompt file."""
    write_atomic(work / "contract.yaml", contract_text)
    write_atomic(work / "interfaces.py", inspect.getsource(interfaces))
    write_atomic(work / "catalogue.json", spec.model_dump_json(indent=2) + "\n")
    for name, text in generated.items():
        write_atomic(work / "generated" / name, text)
    prompt = work / "PROMPT.md"
    write_atomic(prompt, agent_prompt(contract, contract_text, spec, episodes))
    return prompt
