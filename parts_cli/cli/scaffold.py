"""`parts scaffold CONTRACT`: write the selector, verifier and reset programs of a contract."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from parts_cli.cli.common import console, err_console, handle_errors
from parts_cli.errors import InputError, PartsRuntimeError, Problem
from parts_cli.programs.agent import AGENT_ENV, AgentOutcome, agent_command
from parts_cli.programs.scaffold import ScaffoldResult, scaffold
from parts_cli.writes import check_output

MAX_AGENT_TIMEOUT_S = 86_400.0  # a day


def _timeout(value: float) -> float:
    """`--agent-timeout`: positive seconds, at most a day (NaN compares false to every bound)."""
    if not (math.isfinite(value) and 0 < value <= MAX_AGENT_TIMEOUT_S):
        raise typer.BadParameter(
            f"{value:g} is not a number of seconds in (0, {MAX_AGENT_TIMEOUT_S:g}]"
        )
    return value


def register(app: typer.Typer) -> None:
    """Add `parts scaffold` to the `parts` app."""
    app.command("scaffold")(scaffold_command)


@handle_errors
def scaffold_command(
    contract: Annotated[Path, typer.Argument(help="The contract YAML file.")],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Folder for the programs (default: beside the contract, named after it)."
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Overwrite files edited since they were generated.")
    ] = False,
    agent: Annotated[
        str | None,
        typer.Option(
            "--agent",
            help=f"Coding-agent command, run as `CMD <prompt_file> <output_dir>` in a fresh folder (or ${AGENT_ENV}).",
        ),
    ] = None,
    agent_timeout: Annotated[
        float,
        typer.Option(
            "--agent-timeout", callback=_timeout, help="Seconds before the agent is killed."
        ),
    ] = 600.0,
    episodes: Annotated[
        list[Path] | None,
        typer.Option("--episodes", help="Recorded episodes to show the agent (repeatable)."),
    ] = None,
) -> None:
    """Write selector.py, verifier.py and reset.py for CONTRACT, with a manifest of their hashes.

    With --agent, the agent's files replace the generated ones only if every file it wrote
    passes every check (parse, import in a subprocess, interfaces, smoke test). Exit 0 only
    then; exit 1 if the agent failed, was killed at the timeout, wrote nothing, wrote
    anything rejected, or changed the contract (the generated programs are kept).
    """
    if out is not None:
        check_output(out, "--out", folder=True)
    missing = [path for path in episodes or [] if not path.exists()]
    if missing:
        raise InputError(
            f"--episodes: {missing[0]} does not exist",
            [Problem(what="no such file or folder", where=str(path)) for path in missing],
        )
    command = agent_command(agent)
    if episodes and command is None:
        raise InputError(
            f"--episodes: recorded episodes are shown to an agent; give --agent CMD (or ${AGENT_ENV})"
        )
    result = scaffold(
        contract,
        out=out,
        force=force,
        agent=command,
        agent_timeout_s=agent_timeout,
        episodes=episodes or [],
    )
    _render(result)
    if result.agent is not None and not result.agent.accepted:
        raise PartsRuntimeError(f"{_why_rejected(result.agent)}; the generated programs are kept")


def _why_rejected(outcome: AgentOutcome) -> str:
    """The one-line reason none of the agent's programs were accepted."""
    if outcome.exit_status is None:
        return "the agent was killed at the timeout"
    if outcome.exit_status != 0:
        return f"the agent exited with status {outcome.exit_status}"
    first = outcome.problems[0] if outcome.problems else "no reason given"
    more = f" and {len(outcome.problems) - 1} more" if len(outcome.problems) > 1 else ""
    return f"the agent's programs were rejected ({first}{more})"


def _render(result: ScaffoldResult) -> None:
    console.print(f"[bold]programs in[/] {escape(str(result.folder))}", highlight=False)
    for name, origin in result.origins.items():
        state = "written" if name in result.written else "unchanged"
        console.print(f"  {name:<12} {state:<10} {origin}", highlight=False, markup=False)
    outcome = result.agent
    if outcome is None:
        return
    for note in outcome.notes:
        err_console.print(f"[yellow]note:[/] {escape(note)}", highlight=False)
    if outcome.accepted:
        console.print(
            f"[green]agent accepted:[/] {escape(', '.join(outcome.accepted))}", highlight=False
        )
        return
    err_console.print("[yellow]agent's programs rejected; the generated programs are kept:[/]")
    for problem in outcome.problems:
        err_console.print(f"  {problem}", highlight=False, markup=False)
    if outcome.log_tail:
        err_console.print("  agent output (last lines):", highlight=False)
        for line in outcome.log_tail.splitlines()[-8:]:
            err_console.print(f"    {line}", highlight=False, markup=False)
