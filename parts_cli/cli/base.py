"""`parts base ...`: record demonstrations, train the base policy, inspect a checkpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from pydantic import ValidationError
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from parts_cli.cli.common import console, handle_errors
from parts_cli.errors import InputError, Problem

DEFAULT_OUT = Path("runs/base_policy")

base_app = typer.Typer(
    help="The base policy pi_0: demonstrations, training, inspection.", no_args_is_help=True
)

TaskOption = Annotated[str, typer.Option("--task", help="Task name.")]


@base_app.command("demos")
@handle_errors
def demos_command(
    out: Annotated[Path, typer.Option("--out", help="Folder to write the demonstrations to.")],
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes to record.")] = 40,
    brick_size: Annotated[
        str, typer.Option("--brick-size", help="`demo` (large) or `test` (small) bricks.")
    ] = "demo",
    task: TaskOption = "lego_sort",
    seed: Annotated[
        int | None,
        typer.Option("--seed", help="First episode seed (default: the task's demo range)."),
    ] = None,
) -> None:
    """Record scripted demonstrations in the sim (one .npz per episode + meta.json)."""
    from parts_cli.policy.base_demos import record

    summary = record(out=out, episodes=episodes, brick_size=brick_size, task=task, seed=seed)
    console.print(f"[green]wrote[/] {summary}")


@base_app.command("train")
@handle_errors
def train_command(
    demos: Annotated[
        Path, typer.Option("--demos", help="Demonstration folder (from `parts base demos`).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint folder to write.")] = DEFAULT_OUT,
    epochs: Annotated[
        float | None, typer.Option("--epochs", help="Passes over the training pairs.")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Training seed.")] = None,
    chunk_size: Annotated[
        int | None, typer.Option("--chunk-size", help="C: actions per chunk.")
    ] = None,
    execute_steps: Annotated[
        int | None, typer.Option("--execute-steps", help="E: actions executed per query.")
    ] = None,
    max_minutes: Annotated[
        float | None, typer.Option("--max-minutes", help="Stop training after this wall time.")
    ] = None,
    task: TaskOption = "lego_sort",
) -> None:
    """Fine-tune the flow-matching base policy on demonstrations (reproduces the shipped one)."""
    from parts_cli.policy.base import save_checkpoint
    from parts_cli.policy.base_data import load_demos
    from parts_cli.policy.base_train import BaseTrainConfig, TrainProgress, train_base_policy
    from parts_cli.tasks import get_task_spec

    spec = get_task_spec(task)
    overrides: dict[str, float | int | None] = {
        "epochs": epochs,
        "seed": seed,
        "chunk_size": chunk_size,
        "execute_steps": execute_steps,
        "max_minutes": max_minutes,
    }
    try:
        config = BaseTrainConfig.model_validate(
            {key: value for key, value in overrides.items() if value is not None}
        )
    except ValidationError as error:
        problems = [
            Problem(what=e["msg"], where="--" + str(e["loc"][0]).replace("_", "-"))
            for e in error.errors()
        ]
        raise InputError("invalid training options", problems) from None
    demo_set = load_demos(demos)
    console.print(f"{len(demo_set.episodes)} episodes, {demo_set.steps} steps from {demos}")
    columns = (
        TextColumn("[bold]training"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} steps"),
        TextColumn("loss {task.fields[loss]:.4f}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console, transient=False) as progress:
        bar = progress.add_task("train", total=None, loss=float("nan"))

        def update(state: TrainProgress) -> None:
            progress.update(bar, completed=state.step, total=state.total_steps, loss=state.loss)

        net, policy_config = train_base_policy(demo_set, spec, config, on_progress=update)
    path = save_checkpoint(policy_config, net, out)
    training = policy_config.training
    console.print(
        f"[green]saved[/] {path} ({training['steps']} steps, {training['train_seconds']} s, "
        f"flow loss {training['final_flow_loss']:.4f})"
    )


@base_app.command("info")
@handle_errors
def info_command(
    checkpoint: Annotated[
        Path | None, typer.Argument(help="Checkpoint folder (default: the shipped one).")
    ] = None,
    task: TaskOption = "lego_sort",
) -> None:
    """Show a base-policy checkpoint: task, action space, C, E, rate, sizes, training, inference time."""
    from parts_cli.policy.base import load_base_policy
    from parts_cli.policy.base_eval import time_inference
    from parts_cli.tasks import get_task_spec

    policy = load_base_policy(checkpoint, get_task_spec(task))
    config = policy.config
    table = Table(title="base policy", show_header=False)
    rows = {
        "task": config.task,
        "actions": ", ".join(config.action_names),
        "chunk C / execute E": f"{policy.chunk_size} / {policy.execute_steps}",
        "control rate": f"{config.control_hz:g} Hz",
        "observation": f"{config.network.observation_dim} inputs (proprio appended: {config.use_proprio})",
        "features z": str(policy.feature_dim),
        "flow steps K": str(config.network.flow_steps),
        "parameters": f"{sum(p.numel() for p in policy.net.parameters()):,}",
        "demonstrations": f"{config.training.get('demo_episodes')} episodes, bricks {config.training.get('demo_brick_sizes')}",
        "trained": f"{config.training.get('steps')} steps, {config.training.get('train_seconds')} s",
        "inference": f"{time_inference(policy):.2f} ms per chunk (median, batch 1, CPU)",
    }
    for key, value in rows.items():
        table.add_row(key, str(value))
    console.print(table)


def register(app: typer.Typer) -> None:
    """Add `parts base ...` to the `parts` app."""
    app.add_typer(base_app, name="base")
