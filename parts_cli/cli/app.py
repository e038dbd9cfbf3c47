"""The `parts` command: every subcommand is registered here from its own module."""

from __future__ import annotations

import os

# Offscreen rendering without a GPU: must be set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
# One OpenMP thread per process unless the user sets another count (training commands set their
# own): rollouts run batch-1 networks that gain nothing from intra-op threads, and spinning
# OpenMP threads starve every other process on the machine (two `parts eval` side by side on
# 2 cores: 78 s each with torch's default threads, 13 s with one). Before anything imports torch.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import typer  # noqa: E402

from parts_cli import __version__  # noqa: E402

app = typer.Typer(
    name="parts",
    help="PARTS: adapt a pretrained robot policy with RL on its bottleneck subtasks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"parts {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Show the version."
    ),
) -> None:
    """PARTS: adapt a pretrained robot policy with RL on its bottleneck subtasks."""


def _register() -> None:
    from parts_cli.cli import base, bench, contract, evaluate, robot, scaffold, train

    for module in (contract, scaffold, train, evaluate, base, bench, robot):
        module.register(app)


_register()


def main() -> None:
    app()
