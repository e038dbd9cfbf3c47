"""`parts base ...`: record demonstrations, train the base policy, inspect a checkpoint."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Annotated, Any, cast

import typer
from pydantic import ValidationError
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from parts_cli.backends.protocol import Backend, TaskReport
from parts_cli.cli.common import StopFlag, console, handle_errors, on_command_line
from parts_cli.cli.evaluate import MAX_SEED
from parts_cli.errors import InputError, Problem
from parts_cli.writes import check_output, write_output

DEFAULT_OUT = Path("runs/base_policy")

base_app = typer.Typer(
    help="The base policy pi_0: demonstrations, training, inspection.", no_args_is_help=True
)

TaskOption = Annotated[str, typer.Option("--task", help="Task name.")]


@base_app.command("demos")
@handle_errors
def demos_command(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="Folder to write the demonstrations to.")],
    episodes: Annotated[int, typer.Option("--episodes", help="Episodes to record.")] = 32,
    brick_size: Annotated[
        str,
        typer.Option(
            "--brick-size",
            "--router",
            help="`demo` (large bricks) or `test` (the small ones); for cable_insert the router "
            "model (`demo`: its port at the case's centre, `test`: the shifted port). `--router` "
            "is the same option.",
        ),
    ] = "demo",
    task: TaskOption = "lego_sort",
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace a non-empty --out.")
    ] = False,
    imperfect_rate: Annotated[
        float,
        typer.Option("--imperfect-rate", help="Fraction of approaches misaligned on purpose."),
    ] = 0.1,
    perturb_rate: Annotated[
        float,
        typer.Option(
            "--perturb-rate",
            help="DART perturbations per second of approach (executed; the correction is recorded).",
        ),
    ] = 0.3,
    notice_distance: Annotated[
        float | None,
        typer.Option(
            "--notice-distance",
            help="See a lost brick only this far along the carry (m); default: at the top of the lift.",
        ),
    ] = None,
) -> None:
    """Record scripted demonstrations in the sim (one .npz per episode + meta.json)."""
    from parts_cli.demos import demos

    lego_only = {"imperfect_rate": "--imperfect-rate", "notice_distance": "--notice-distance"}
    given = [flag for name, flag in lego_only.items() if on_command_line(ctx, name)]
    if task == "cable_insert" and given:
        raise InputError(
            f"{' and '.join(given)}: options of the LEGO demonstrator; cable_insert's takes "
            "--perturb-rate"
        )
    check_output(out, "--out", folder=True, replaced=True)

    def report(summary: dict[str, Any]) -> None:
        console.print(
            f"seed {summary['seed']}: {summary['steps']} steps, progress {summary['progress']:.2f}",
            highlight=False,
        )

    meta = demos(
        out,
        episodes=episodes,
        brick_size=brick_size,
        imperfect_rate=imperfect_rate,
        perturb_rate=perturb_rate,
        notice_distance=notice_distance,
        overwrite=overwrite,
        on_episode=report,
        task=task,
    )
    console.print(f"[green]wrote[/] {len(meta['episodes'])} episodes to {escape(str(out))}")


@base_app.command("train")
@handle_errors
def train_command(
    demos: Annotated[
        Path,
        typer.Option(
            "--demos",
            help="Demonstration folder (from `parts base demos`), or `bundled`: those the shipped "
            "base was trained on.",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint folder to write.")] = DEFAULT_OUT,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace the base-policy checkpoint in --out.")
    ] = False,
    epochs: Annotated[
        float | None, typer.Option("--epochs", help="Passes over the training pairs.")
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", min=0, max=MAX_SEED, help="Training seed.")
    ] = None,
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
    from parts_cli.policy.base import bundled_demos, check_checkpoint_out, save_checkpoint
    from parts_cli.policy.base_data import load_demos
    from parts_cli.policy.base_train import (
        BaseTrainConfig,
        TrainProgress,
        check_demos,
        train_base_policy,
    )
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
            Problem(
                what=e["msg"],
                where="--" + str(e["loc"][0]).replace("_", "-")
                if e["loc"]
                else "--execute-steps, --chunk-size",
            )
            for e in error.errors()
        ]
        raise InputError("invalid training options", problems) from None
    check_output(out, "--out", folder=True, replaced=True)
    check_checkpoint_out(out, overwrite=overwrite)  # before the demos are read or a step trained
    bundled = str(demos) == "bundled"
    demo_set = load_demos(bundled_demos(task) if bundled else demos)
    check_demos(demo_set, spec)  # their task, rate and actions: before the first step
    source = f"the bundled demonstrations, {demo_set.folder}" if bundled else str(demos)
    console.print(
        f"{len(demo_set.episodes)} episodes, {demo_set.steps} steps from {source}", markup=False
    )
    columns = (
        TextColumn("[bold]training"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} steps"),
        TextColumn("loss {task.fields[loss]:.4f}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    stop = StopFlag("step")
    previous = signal.signal(signal.SIGINT, stop.handle)
    try:
        with Progress(*columns, console=console, transient=False) as progress:
            bar = progress.add_task("train", total=None, loss=float("nan"))

            def update(state: TrainProgress) -> None:
                progress.update(bar, completed=state.step, total=state.total_steps, loss=state.loss)

            net, policy_config = train_base_policy(
                demo_set, spec, config, on_progress=update, should_stop=stop
            )
        if bundled:  # recorded by name, not by this installation's path to them
            policy_config.training["demos"] = "bundled"
        path = save_checkpoint(policy_config, net, out)  # a stopped training is saved too
    finally:
        signal.signal(signal.SIGINT, previous)
    training = policy_config.training
    if training["stopped_early"] is not None:
        why = "by Ctrl-C" if training["stopped_early"] == "interrupted" else "by --max-minutes"
        console.print(
            f"[yellow]stopped {why}[/] after {training['steps']} of {training['total_steps']} steps"
        )
    console.print(
        f"[green]saved[/] {escape(str(path))} ({training['steps']} steps, {training['train_seconds']} s, "
        f"flow loss {training['final_flow_loss']:.4f})"
    )


@base_app.command("info")
@handle_errors
def info_command(
    checkpoint: Annotated[
        Path | None, typer.Argument(help="Checkpoint folder (default: the shipped one).")
    ] = None,
    task: Annotated[
        str | None,
        typer.Option("--task", help="Check it against this task (default: the checkpoint's own)."),
    ] = None,
) -> None:
    """Show a base-policy checkpoint: task, action space, C, E, rate, sizes, training, inference time."""
    from parts_cli.policy.base import load_base_policy, shipped_checkpoint, weights_digest
    from parts_cli.policy.base_eval import time_inference
    from parts_cli.tasks import get_task_spec

    if task is None and checkpoint is None:
        task = "lego_sort"  # the shipped default's
    spec = get_task_spec(task) if task else None
    folder = checkpoint if checkpoint is not None else shipped_checkpoint(spec)
    policy = load_base_policy(folder, spec)
    config = policy.config
    training = config.training
    table = Table(title="base policy", show_header=False)
    rows = {
        "task": config.task,
        "actions": ", ".join(config.action_names),
        "chunk C / execute E": f"{policy.chunk_size} / {policy.execute_steps}",
        "control rate": f"{config.control_hz:g} Hz",
        "observation": f"{len(config.input_indices)} of its {config.policy_input_dim} inputs"
        + (f" and {config.proprio_dim} proprio" if config.use_proprio else ""),
        "features z": str(policy.feature_dim),
        "flow steps K": str(config.network.flow_steps),
        "parameters": f"{sum(p.numel() for p in policy.net.parameters()):,}",
        "demonstrations": _demonstrations(training),
        "weights sha256": weights_digest(folder)[:16],
        "trained": f"{training.get('steps')} steps, {training.get('train_seconds')} s"
        + (
            f" (stopped early: {training['stopped_early']})"
            if training.get("stopped_early")
            else ""
        ),
        "inference": f"{time_inference(policy):.2f} ms per chunk (median, batch 1, CPU)",
    }
    for key, value in rows.items():
        table.add_row(key, str(value))
    console.print(table)


def _demonstrations(training: dict[str, Any]) -> str:
    """What the checkpoint was trained on, as far as its training record says."""
    shown = f"{training.get('demo_episodes', '?')} episodes"
    widths = training.get("demo_brick_widths")
    numbers = isinstance(widths, list) and all(isinstance(w, int | float) for w in widths)
    if widths and numbers:
        sizes = ", ".join(f"{100 * w:g} cm" for w in sorted(set(widths)))
        shown += f", {training.get('demo_brick_size')} bricks of {sizes}"
    elif widths:
        shown += f", brick widths recorded as {widths!r}"
    if training.get("demos") == "bundled":
        shown += " (bundled: `--demos bundled`)"
    return shown


@base_app.command("eval")
@handle_errors
def eval_command(
    checkpoint: Annotated[
        Path | None, typer.Argument(help="Checkpoint folder (default: the shipped one).")
    ] = None,
    seeds: Annotated[
        str, typer.Option("--seeds", help="Evaluation seeds, `A-B` or `A,B`.")
    ] = "1000-1019",
    brick_size: Annotated[
        str,
        typer.Option(
            "--brick-size",
            "--router",
            help="`test` or `demo` bricks; for cable_insert the router (`--router` is the same).",
        ),
    ] = "test",
    task: TaskOption = "lego_sort",
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Write the summary as JSON.")
    ] = None,
) -> None:
    """Full-task episodes of the base policy alone in the sim, measured from ground truth."""

    from parts_cli.backends.sim import SIM_TASKS, SimConfig, make_sim_backend
    from parts_cli.backends.sim.cable import CableConfig
    from parts_cli.evaluation.episodes import parse_seeds
    from parts_cli.policy.base import load_base_policy
    from parts_cli.policy.base_eval import evaluate_base
    from parts_cli.tasks import get_task_spec

    if task not in SIM_TASKS:
        raise InputError(f"--task: {task!r} has no sim scene (sim tasks: {', '.join(SIM_TASKS)})")
    if brick_size not in ("demo", "test"):
        raise InputError(f"--brick-size/--router: {brick_size!r} is not `demo` or `test`")
    seed_list = parse_seeds(seeds, 20, task)
    if json_path is not None:
        check_output(json_path, "--json")
    policy = load_base_policy(checkpoint, get_task_spec(task))
    config: Any = (
        CableConfig(router=brick_size, evidence=False)  # type: ignore[arg-type]
        if task == "cable_insert"
        else SimConfig.model_validate({"brick_size": brick_size, "evidence": False})
    )

    def report(seed: int, episode: TaskReport) -> None:
        stages = "  ".join(f"{k} {s}/{t}" for k, (s, t) in episode.stages.items())
        console.print(f"seed {seed}: progress {episode.progress:.2f}  {stages}", highlight=False)

    def make_backend() -> Backend:
        return cast(Backend, make_sim_backend(task, config))

    summary = evaluate_base(make_backend, policy, seed_list, report)
    what = f"{brick_size} router" if task == "cable_insert" else f"{brick_size} bricks"
    table = Table(title=f"base policy, {task}, {len(seed_list)} episodes, {what}")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_row("progress", f"{summary.progress:.3f}")
    table.add_row("full-task success", f"{summary.success_rate:.2f}")
    for stage, (successes, trials) in summary.stages.items():
        rate = summary.stage_rate(stage)
        table.add_row(stage, f"{rate:.3f} ({successes}/{trials})" if rate is not None else "-")
    table.add_row("inference", f"{summary.to_json()['infer_ms_median']:.2f} ms/chunk (median)")
    console.print(table)
    if json_path is not None:
        write_output(json_path, summary.to_json())


def register(app: typer.Typer) -> None:
    """Add `parts base ...` to the `parts` app."""
    app.add_typer(base_app, name="base")
