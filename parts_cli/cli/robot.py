"""`parts robot serve | catalogue | bench` and `parts base serve`: the network edges."""

from __future__ import annotations

import ipaddress
import os
import sys
import threading
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from parts_cli.cli.common import (
    PAUSED_NOTE,
    console,
    err_console,
    handle_errors,
    on_command_line,
)
from parts_cli.errors import InputError
from parts_cli.writes import strict_json

robot_app = typer.Typer(
    help="A robot behind a network boundary: serve it, read its catalogue, time the link.",
    no_args_is_help=True,
)

TOKEN_ENV = "PARTS_ROBOT_TOKEN"
POLICY_TOKEN_ENV = "PARTS_POLICY_TOKEN"
TokenOption = Annotated[
    str | None,
    typer.Option("--token", envvar=TOKEN_ENV, help="Shared secret every client must present."),
]
HostOption = Annotated[
    str, typer.Option("--host", help="Address to bind; loopback unless you say otherwise.")
]
TaskOption = Annotated[str, typer.Option("--task", help="Task the backend runs.")]


def _warn_if_exposed(host: str) -> None:
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    if not loopback:
        err_console.print(
            f"[yellow]warning:[/] listening on {escape(host)}: reachable from other machines, "
            "and the link has no TLS: the token and every frame cross the network in clear "
            "(use a trusted network, or an SSH tunnel to a loopback server)"
        )


def _warn_if_token_on_command_line(ctx: typer.Context, variable: str) -> None:
    """A `--token` given on the command line is in the process list of every local user."""
    if on_command_line(ctx, "token"):
        err_console.print(
            f"[yellow]warning:[/] --token is visible to other users in the process list; "
            f"prefer ${variable}"
        )


@robot_app.command("serve")
@handle_errors
def serve_command(
    ctx: typer.Context,
    token: TokenOption = None,
    backend: Annotated[
        str, typer.Option("--backend", help="`sim` or `module:Class` (the robot's driver).")
    ] = "sim",
    task: TaskOption = "lego_sort",
    host: HostOption = "127.0.0.1",
    port: Annotated[
        int, typer.Option("--port", min=0, max=65535, help="TCP port (0: any free one).")
    ] = 8765,
    robot_config: Annotated[
        Path | None,
        typer.Option("--robot-config", help="YAML robot configuration (safety limits)."),
    ] = None,
    human: Annotated[
        str,
        typer.Option(
            "--human", help="Who answers labels and resets: `backend` (its own) or `terminal`."
        ),
    ] = "backend",
) -> None:
    """Expose a backend over the network for `--backend remote://HOST:PORT`.

    Keys at the server's terminal, each + Enter: `e` engages the e-stop (no command,
    primitive, reset or restage reaches the robot) and `r` releases it (a client releases
    only an e-stop it engaged itself); `p` pauses (the robot holds still; the client's next
    step, primitive, reset or restage waits, not charged to its rollout budget) and `p` again
    resumes; `s` asks the connected client's run to stop cleanly at its next safe point,
    everything saved.
    """
    from parts_cli.human import OperatorKeys, TerminalHuman
    from parts_cli.safety import load_robot_config
    from parts_cli.serve import resolve_backend
    from parts_cli.serve.robot_server import host_robot

    if token is None or not token.strip():
        raise InputError(f"--token: the robot server needs a token (or set ${TOKEN_ENV})")
    _warn_if_token_on_command_line(ctx, TOKEN_ENV)
    if backend.startswith("remote://"):
        raise InputError(
            "--backend: a robot server serves a local backend (sim or module:Class), not remote://"
        )
    if human not in ("backend", "terminal"):
        raise InputError(f"--human: expected `backend` or `terminal`, got {human!r}")
    config = load_robot_config(robot_config) if robot_config else None  # before anything is built

    keys = OperatorKeys(console=err_console)  # e, r, p and s; other lines answer the prompts

    def make_backend():  # runs on the server's robot thread
        made = resolve_backend(backend, task, guarded=False)  # the server guards it
        if human == "terminal":
            made.human = TerminalHuman(ask=keys.ask, console=err_console)
        return made

    server, service = host_robot(make_backend, token, host=host, port=port, config=config)

    def operator_key(command: str) -> None:
        if command == "pause":
            paused = service.toggle_pause()
            err_console.print(PAUSED_NOTE if paused else "resumed")
            return
        if command == "stop":
            stopping = service.request_stop()
            err_console.print(
                "stop requested: the client's run stops at its next safe point, everything saved"
                if stopping
                else "no client controls the robot: nothing to stop"
            )
            return
        service.estop("operator", command == "estop")
        by = ", ".join(sorted(service.guard.stopped_by))
        err_console.print(f"e-stop [bold red]ENGAGED[/] by the {by}" if by else "e-stop released")

    def input_closed() -> None:  # EOF: say so once, as it happens (the server goes on)
        answers = (
            "; no human here answers labels or scene restores (each is refused to the client)"
            if human == "terminal"
            else ""
        )
        err_console.print(
            f"[yellow]standard input closed[/]: the e, r, p and s keys are no longer read{answers}"
        )

    keys.on_command = operator_key
    keys.on_end = input_closed
    keys.start()
    _warn_if_exposed(host)
    if not sys.stdin.isatty():  # systemd, nohup, docker without -i: no one types the keys
        err_console.print(
            "[yellow]warning:[/] standard input is not a terminal: the e-stop, pause and stop keys "
            "may never be read; use the robot's own stop (or a client's e-stop)"
        )
    console.print(
        f"robot server for [bold]{escape(task)}[/] ({escape(backend)}) on "
        f"remote://{escape(host)}:{server.port}; Ctrl-C stops",
        soft_wrap=True,
    )
    console.print(
        "keys, each + Enter: e e-stop (nothing moves until r), p pause/resume, "
        "s stop the client's run"
    )
    server.start()
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        console.print("stopping: the robot holds still")
    finally:
        stopped = server.stop()
        service.close()
    if not stopped:  # a handler still waits on the robot (an operator prompt): do not hang on exit
        console.print("a request was still waiting on the robot; exiting anyway")
        sys.stdout.flush()
        os._exit(0)


@robot_app.command("catalogue")
@handle_errors
def catalogue_command(
    ctx: typer.Context,
    url: Annotated[str, typer.Argument(help="remote://HOST:PORT of a robot server.")],
    token: TokenOption = None,
    json_output: Annotated[
        bool, typer.Option("--json", help="Print the TaskSpec as JSON.")
    ] = False,
) -> None:
    """Print the signals, action coordinates and primitives a robot server publishes."""
    _warn_if_token_on_command_line(ctx, TOKEN_ENV)
    from parts_cli.serve import fetch_catalogue

    spec = fetch_catalogue(url, token)
    if json_output:
        typer.echo(spec.model_dump_json(indent=2))
        return
    table = Table(
        title=f"{spec.name}: {len(spec.signals)} signals, {len(spec.actions)} action coordinates"
    )
    for column in ("kind", "name", "unit", "description"):
        table.add_column(column)
    for signal in spec.signals:
        table.add_row("signal", signal.name, signal.unit, signal.description)
    for coordinate in spec.actions:
        table.add_row(
            "action", coordinate.name, coordinate.unit, f"[{coordinate.low}, {coordinate.high}]"
        )
    for primitive in spec.primitives:
        table.add_row("primitive", primitive.name, "", primitive.description)
    console.print(table)


def _bench_observation():
    """A sim observation of lego_sort with three 224x224 frames attached (captured once)."""
    import numpy as np

    from parts_cli.backends.sim import SimBackend

    sim = SimBackend("lego_sort")
    obs = sim.reset(0)
    sim.close()
    rng = np.random.default_rng(0)
    obs.images = {
        name: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
        for name in ("high", "left", "right")
    }
    return obs, sim.spec


@robot_app.command("bench")
@handle_errors
def bench_command(
    steps: Annotated[
        int, typer.Option("--steps", min=10, help="Timed round trips per row.")
    ] = 2000,
    queries: Annotated[int, typer.Option("--queries", min=10, help="Timed openpi queries.")] = 300,
    json_output: Annotated[bool, typer.Option("--json", help="Print the rows as JSON.")] = False,
) -> None:
    """Loopback latency of one control step through the robot server, and of an openpi query."""
    from parts_cli.errors import PartsError
    from parts_cli.serve.loopback_bench import openpi_rows, robot_step_row

    rows = [robot_step_row(0, steps, 2.0), robot_step_row(3, steps, 10.0)]
    obs, spec = _bench_observation()
    try:
        from parts_cli.policy.base import load_base_policy

        policy = load_base_policy(spec=spec)
    except PartsError:
        policy = None
    rows += openpi_rows(policy, spec, obs, queries)
    if json_output:
        typer.echo(strict_json([{**asdict(row), "met": row.met} for row in rows], indent=2))
        return
    table = Table(title="loopback latency (ms)")
    for column in ("what", "n", "p50", "p99", "mean", "goal p99", "met"):
        table.add_column(column, justify="left" if column == "what" else "right")
    for row in rows:
        met = "" if row.met is None else ("[green]yes[/]" if row.met else "[red]no[/]")
        goal = "" if row.goal_p99_ms is None else f"{row.goal_p99_ms:g}"
        table.add_row(
            row.name,
            str(row.samples),
            f"{row.p50_ms:.3f}",
            f"{row.p99_ms:.3f}",
            f"{row.mean_ms:.3f}",
            goal,
            met,
        )
    console.print(table)
    for note in {row.note for row in rows if row.note}:
        console.print(f"note: {note}", markup=False)


def base_serve_command(
    ctx: typer.Context,
    checkpoint: Annotated[
        Path | None,
        typer.Option("--checkpoint", help="Base-policy checkpoint (default: the bundled one)."),
    ] = None,
    task: TaskOption = "lego_sort",
    host: HostOption = "127.0.0.1",
    port: Annotated[
        int, typer.Option("--port", min=0, max=65535, help="TCP port (0: any free one).")
    ] = 8000,
    token: Annotated[
        str | None,
        typer.Option(
            "--token",
            envvar=POLICY_TOKEN_ENV,
            help="API key every client must send (openpi's `Authorization: Api-Key`).",
        ),
    ] = None,
) -> None:
    """Serve a base policy over openpi's websocket protocol (for `--base-policy ws://...`)."""
    from parts_cli.serve import resolve_base_policy
    from parts_cli.serve.policy_server import host_policy
    from parts_cli.tasks import get_task_spec

    if token is None or not token.strip():
        raise InputError(f"--token: the policy server needs a token (or set ${POLICY_TOKEN_ENV})")
    _warn_if_token_on_command_line(ctx, POLICY_TOKEN_ENV)
    spec = get_task_spec(task)
    policy = resolve_base_policy(str(checkpoint) if checkpoint else None, spec)
    server = host_policy(policy, host=host, port=port, task=task, token=token)
    _warn_if_exposed(host)
    console.print(
        f"base policy for [bold]{escape(task)}[/] on ws://{escape(host)}:{server.port} "
        "(openpi protocol); Ctrl-C stops",
        soft_wrap=True,
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        console.print("stopped")


def register(app: typer.Typer) -> None:
    """Add `parts robot ...`, and `serve` to the `parts base` group (made if it is missing)."""
    app.add_typer(robot_app, name="robot")
    base_group = next(
        (group.typer_instance for group in app.registered_groups if group.name == "base"), None
    )
    if base_group is None:
        base_group = typer.Typer(help="The base policy pi_0.", no_args_is_help=True)
        app.add_typer(base_group, name="base")
    base_group.command("serve")(handle_errors(base_serve_command))
