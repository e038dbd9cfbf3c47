"""`parts train` (online residual RL in the bottlenecks) and `parts dry-run` (program review)."""

from __future__ import annotations

import contextlib
import math
import signal
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.live import Live
from rich.markup import escape
from rich.table import Table

from parts_cli.backends.protocol import operator_stop_requested
from parts_cli.cli.common import (
    RobotConfigOption,
    StopFlag,
    console,
    err_console,
    handle_errors,
    on_command_line,
    watch_operator_keys,
)
from parts_cli.cli.evaluate import unique_coordinates
from parts_cli.errors import InputError
from parts_cli.human import OperatorStop
from parts_cli.runs import parse_duration
from parts_cli.writes import check_output, write_json, write_output

if TYPE_CHECKING:  # torch loads only when a command runs, not for `parts --help`
    from parts_cli.learner.online import OnlineTrainer, TrainStatus
    from parts_cli.rollout.dry_run import DryRunReport, LocalRate

ContractOption = Annotated[
    list[Path] | None,
    typer.Option("--contract", "-c", help="Contract file; repeat for several bottlenecks."),
]
BackendOption = Annotated[
    str,
    typer.Option("--backend", help="`sim` (default), `remote://HOST:PORT` or `module:Class`."),
]
# Training episodes are seeded 100000 + 10000 * seed + i (parts_cli.learner.online) and their
# restages 1000 * that + ...: up to seed 69 they stay below the dry-run (800000), held-out local
# (900000) and selection (950000) seeds, and the restage seeds within the sim's 2**31 - 1.
MAX_TRAIN_SEED = 69

BasePolicyOption = Annotated[
    str | None,
    typer.Option(
        "--base-policy",
        help="Checkpoint folder, or `ws://HOST:PORT` (openpi server); default: the shipped one.",
    ),
]


def _minutes(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    return f"{int(seconds // 60)}:{int(seconds % 60):02d}"


def status_table(status: TrainStatus) -> Table:
    """The live display: budget, attempts, local success, updates, losses, ETA."""
    table = Table(title=f"parts train  {status.run_dir}", show_header=False, expand=False)
    table.add_column(style="bold")
    table.add_column()
    spent, total = status.budget_spent_s, status.budget_total_s
    table.add_row(
        "budget", f"{_minutes(spent)} used / {_minutes(total)}  ({_minutes(total - spent)} left)"
    )
    table.add_row("attempts", f"{status.attempts} ({status.successes} successes)")
    table.add_row(
        "local success",
        f"recent {status.recent_rate:.0%} (last {len(status.recent)}), overall {status.success_rate:.0%}"
        " [dim](with exploration noise)[/]",
    )
    table.add_row("learner updates", str(status.updates))
    losses = ", ".join(
        f"{k} {v:.3g}" for k, v in status.losses.items() if k in ("critic_loss", "actor_loss", "q1")
    )
    table.add_row("last losses", losses or "-")
    table.add_row("wall / ETA", f"{_minutes(status.wall_s)} / {_minutes(status.eta_s)}")
    return table


def run_trainer(trainer: OnlineTrainer, quiet: bool) -> TrainStatus:
    """Run with the live display and the Ctrl-C handler installed."""
    stop = StopFlag("attempt")
    trainer.stop_requested = stop
    previous = signal.signal(signal.SIGINT, stop.handle)
    try:
        if quiet:
            return trainer.run(release=False)  # the command holds the run's lock to its end
        if not console.is_terminal:  # a log file: the final table once, not a live one
            status = trainer.run(release=False)
            console.print(status_table(status))
            return status
        with Live(status_table(trainer.status), console=console, refresh_per_second=4) as live:
            trainer.on_progress = lambda status: live.update(status_table(status))
            status = trainer.run(release=False)
            live.update(status_table(status))
            return status
    finally:
        signal.signal(signal.SIGINT, previous)


def group_split(base: dict[str, Any], trained: dict[str, Any]) -> str:
    """The split by group (`; 2.6 cm 38/40 -> 40/40, ...`), where the backend labels attempts."""
    parts = []
    for group in dict.fromkeys([*base, *trained]):
        before, after = (
            f"{row[group]['successes']}/{row[group]['attempts']}" if group in row else "-"
            for row in (base, trained)
        )
        parts.append(f"{group} {before} -> {after}")
    return "; " + ", ".join(parts) if parts else ""


def held_out_report(trainer: OnlineTrainer, attempts: int) -> dict[str, Any]:
    """Local success of the base (zero residual) and the trained residual on held-out seeds."""
    from parts_cli.evaluation.local_curve import BASE, CheckpointInfo, CurvePoint
    from parts_cli.learner.metrics import plot_learning_curve
    from parts_cli.rollout.local_eval import evaluate_local

    actors = {name: nets.actor.eval() for name, nets in trainer.networks.items()}
    base = evaluate_local(trainer.session, None, attempts)
    trained = evaluate_local(trainer.session, actors, attempts)
    report = {
        name: {
            "base": base[name].to_json(),
            "trained": trained[name].to_json(),
            "budget_spent_s": trainer.ledger.spent_s,
        }
        for name in base
    }
    write_json(trainer.run_dir / "local_eval.json", report)
    at_end = CheckpointInfo("trained", trainer.ledger.spent_s, trainer.status.attempts)
    curve = [CurvePoint(CheckpointInfo(BASE, 0.0, 0), base), CurvePoint(at_end, trained)]
    plot_learning_curve(trainer.run_dir, trainer.all_records(), curve=curve)
    return report


def render_dry_run(report: DryRunReport) -> None:
    """Per-episode timelines, the confusion matrix per contract, and the flags."""
    for episode in report.episodes:
        table = Table(
            title=f"episode seed {episode.seed}: {episode.end_reason}, progress {episode.report.progress:.2f}"
        )
        for column in ("t (s)", "event", "contract", "detail"):
            table.add_column(column)
        for event in episode.events:
            table.add_row(f"{event.time:.1f}", event.kind, event.contract, event.detail)
        console.print(table)
    for name, matrix in report.confusion.items():
        table = Table(title=f"{name}: verifier label vs ground truth at the verdict")
        table.add_column("")
        table.add_column("truth: success")
        table.add_column("truth: failure")
        table.add_row("label: success", str(matrix.true_positive), str(matrix.false_positive))
        table.add_row("label: failure", str(matrix.false_negative), str(matrix.true_negative))
        console.print(table)
        agreement = matrix.agreement
        extra = f", {matrix.unknown} without ground truth" if matrix.unknown else ""
        if matrix.missed_at_budget:
            extra += f"; {matrix.missed_at_budget} missed successes ended by the motion budget"
        console.print(f"agreement: {'-' if agreement is None else f'{agreement:.0%}'}{extra}")
    if report.explored is not None or report.constant is not None:
        console.print(local_success_table(report))
    for flag in report.flags:
        console.print(f"[bold yellow]flag:[/] {escape(flag)}")
    if not report.flags and report.stopped is not None:  # not every entry had its episodes
        console.print("[yellow]no flags in what ran before the stop[/]")
    elif not report.flags:
        console.print(
            "[green]no flags: every entry fired and the verifier agreed with ground truth[/]"
        )


def local_success_table(report: DryRunReport) -> Table:
    """Local success (verifier labels) before any learning: the zero residual, with the
    exploration noise and with a constant residual (the passes that ran)."""
    table = Table(title="local success before any learning (verifier labels, same seeds)")
    columns = ["contract", "zero residual"]
    if report.explored is not None:
        columns += ["+ exploration noise (sigma)"]
    if report.constant is not None:
        columns += ["constant residual"]
    for column in columns:
        table.add_column(column)

    def cell(rate: LocalRate | None) -> str:
        if rate is None or rate.rate is None:
            return "-"
        return f"{rate.rate:.0%} ({rate.successes}/{rate.attempts})"

    for name, clean in report.clean.items():
        row = [name, cell(clean)]
        if report.explored is not None:
            row.append(f"{cell(report.explored[name])} ({report.noise[name]:g})")
        if report.constant is not None:
            values = report.constants.get(name, {})
            spec = ", ".join(f"{coord} {value:+g}" for coord, value in values.items())
            row.append(f"{cell(report.constant[name])} ({spec or 'zero'})")
        table.add_row(*row)
    return table


def _start_baseline(
    kind: str, contracts: list[Path], config: Any, runs_dir: Path, run: str | None
) -> OnlineTrainer:
    """A full-task baseline run built from the one PARTS contract it is compared with."""
    from parts_cli.baselines import BASELINES, start_baseline_run

    if kind not in BASELINES:
        raise InputError(f"--baseline {kind!r}: use one of {', '.join(BASELINES)}")
    if len(contracts) != 1:
        raise InputError("--baseline: give exactly one --contract (the one it is compared with)")
    return start_baseline_run(kind, contracts[0], config, runs_dir, run)


def _resume_trainer(runs_dir: Path, run: str | None, budget_s: float | None) -> OnlineTrainer:
    """Resume a PARTS run or a baseline run, whichever the folder holds."""
    from parts_cli.baselines import resume_baseline_run
    from parts_cli.learner.train import resume_run

    if _resumes_baseline(runs_dir, run):
        return resume_baseline_run(runs_dir, run, budget_s)
    return resume_run(runs_dir, run, budget_s)


def _resumes_baseline(runs_dir: Path, run: str | None) -> bool:
    from parts_cli.evaluation.targets import is_baseline_dir
    from parts_cli.runs import resolve_run

    return is_baseline_dir(resolve_run(runs_dir, run))


def register(app: typer.Typer) -> None:
    """Add `train` and `dry-run` to the `parts` app."""

    @app.command("train")
    @handle_errors
    def train(
        ctx: typer.Context,
        contract: ContractOption = None,
        resume_run: Annotated[
            str | None, typer.Argument(help="With --resume: the run (default: runs/latest).")
        ] = None,
        budget: Annotated[
            str | None, typer.Option("--budget", help="Total rollout budget: 20m, 90s, 1h.")
        ] = None,
        backend: BackendOption = "sim",
        robot_config: RobotConfigOption = None,
        base_policy: BasePolicyOption = None,
        seed: Annotated[
            int,
            typer.Option(
                "--seed",
                min=0,
                max=MAX_TRAIN_SEED,
                help="Seed of episodes, noise and networks.",
            ),
        ] = 0,
        run: Annotated[
            str | None, typer.Option("--run", help="Run folder name (default: a timestamp).")
        ] = None,
        resume: Annotated[
            bool, typer.Option("--resume", help="Continue a stopped or killed run.")
        ] = False,
        runs_dir: Annotated[
            Path, typer.Option("--runs-dir", help="Where run folders live.")
        ] = Path("runs"),
        checkpoint_every: Annotated[
            int | None,
            typer.Option(
                "--checkpoint-every",
                min=1,
                help="Attempts between checkpoints (default: 25; a full-task baseline: every "
                "episode).",
            ),
        ] = None,
        eval_attempts: Annotated[
            int,
            typer.Option(
                "--eval-attempts",
                min=0,
                help="Held-out local attempts at the end (base and trained).",
            ),
        ] = 0,
        quiet: Annotated[bool, typer.Option("--quiet", help="No live display.")] = False,
        baseline: Annotated[
            str | None,
            typer.Option(
                "--baseline",
                help="`full-task`, `full-task-masked` (full-task RL from the contract), `dsrl`"
                " (steer the base's noise), `rlt` (RL from the contract's entry to the deadline)"
                " or `expo-ft` (full-task RL that also fine-tunes the base), same budget.",
            ),
        ] = None,
    ) -> None:
        """Train a residual per bottleneck with TD3+BC until the rollout budget is spent."""
        from parts_cli.evaluation.targets import is_baseline_dir
        from parts_cli.learner.online import TrainConfig
        from parts_cli.learner.train import start_run

        budget_s = parse_duration(budget) if budget is not None else None
        check_output(runs_dir, "--runs-dir", folder=True)
        if eval_attempts and (baseline or (resume and _resumes_baseline(runs_dir, resume_run))):
            raise InputError(
                "--eval-attempts: a full-task baseline run has no bottleneck attempts to evaluate "
                "locally; evaluate it on the complete task with `parts eval --run RUN`"
            )
        if resume:
            if contract or baseline:
                raise InputError(
                    "--resume continues a run with its own contracts; drop --contract/--baseline"
                )
            given = [
                "--" + name.replace("_", "-")
                for name in ("seed", "backend", "robot_config", "base_policy", "checkpoint_every")
                if on_command_line(ctx, name)
            ]
            if given:
                raise InputError(
                    f"--resume continues a run with its own settings; drop {', '.join(given)}"
                )
            if run is not None:  # `--resume --run NAME` names the run as `--resume NAME` does
                if resume_run is not None and resume_run != run:
                    raise InputError(f"--resume {resume_run} --run {run}: two runs; give one")
                resume_run = run
            trainer = _resume_trainer(runs_dir, resume_run, budget_s)
        else:
            if not contract:
                raise InputError("--contract: give at least one contract file (or --resume a run)")
            if resume_run is not None:
                raise InputError(
                    f"unexpected argument {resume_run!r} (a run name goes with --resume or --run)"
                )
            cadence = {} if checkpoint_every is None else {"checkpoint_every": checkpoint_every}
            config = TrainConfig(
                contracts=[str(path) for path in contract],
                backend=backend,
                robot_config=str(robot_config.resolve()) if robot_config else None,
                base_policy=base_policy,
                seed=seed,
                budget_s=budget_s if budget_s is not None else 1200.0,
                **cadence,
            )
            if baseline is not None:
                trainer = _start_baseline(baseline, contract, config, runs_dir, run)
            else:
                trainer = start_run(config, runs_dir, run)
        watch_operator_keys([trainer.session.backend])  # an in-process robot's e, r, p, s
        # the run's lock, held from its making (or resuming) to the end; the robot closed at it
        with trainer.lock, contextlib.closing(trainer.session.backend):
            status = run_trainer(trainer, quiet)
            console.print(
                f"[bold]{status.end_reason}[/]: {status.attempts} attempts, local success with exploration "
                f"noise {status.success_rate:.0%} (recent {status.recent_rate:.0%}), {status.updates} updates, "
                f"run folder {escape(str(trainer.run_dir))}"
            )
            if status.left_out:
                err_console.print(
                    f"[yellow]warning:[/] {status.left_out} attempts held NaN or infinite values "
                    "(base chunk, features or observation): recorded in the replay, not learned from"
                )
            if is_baseline_dir(trainer.run_dir):  # started or resumed: no local attempts
                console.print(
                    f"[dim]the complete task against the base: parts eval --run "
                    f"{escape(str(trainer.run_dir))}[/]"
                )
            else:
                console.print(
                    f"[dim]without the noise, every checkpoint on held-out seeds: "
                    f"parts eval --local --run {escape(str(trainer.run_dir))}[/]"
                )
            if eval_attempts and operator_stop_requested(trainer.session.backend):
                console.print(
                    "[yellow]held-out attempts skipped: the robot's operator stopped the run[/]"
                )
            elif eval_attempts:
                try:
                    report = held_out_report(trainer, eval_attempts)
                except OperatorStop as stop:  # the run is saved: it ends as a stopped run does
                    console.print(
                        f"[yellow]held-out attempts: {escape(stop.message)}; local_eval.json not "
                        "written[/]"
                    )
                    return
                for name, row in report.items():
                    console.print(
                        f"held-out local success of {name}: base {row['base']['success_rate']:.0%} -> "
                        f"trained {row['trained']['success_rate']:.0%} ({row['trained']['attempts']} attempts)"
                        + group_split(row["base"]["groups"], row["trained"]["groups"])
                    )

    @app.command("dry-run")
    @handle_errors
    def dry_run_command(
        contract: ContractOption = None,
        episodes: Annotated[
            int, typer.Option("--episodes", min=1, max=1000, help="Base-policy episodes.")
        ] = 5,
        backend: BackendOption = "sim",
        robot_config: RobotConfigOption = None,
        base_policy: BasePolicyOption = None,
        json_path: Annotated[
            Path | None, typer.Option("--json", help="Also write the report as JSON.")
        ] = None,
        episode_seconds: Annotated[
            float | None,
            typer.Option(
                "--episode-seconds", min=1.0, help="Shorter episodes than the task's deadline."
            ),
        ] = None,
        exploration: Annotated[
            bool,
            typer.Option(
                "--exploration",
                help="Run the seeds again with the contract's exploration noise on the zero "
                "residual and compare local success (flags a noise that alone halves it).",
            ),
        ] = False,
        constant: Annotated[
            list[str] | None,
            typer.Option(
                "--constant",
                callback=unique_coordinates,
                help="COORD=VALUE: run the seeds again with this fixed residual (action units, "
                "within the contract's bound; repeat for several coordinates) and compare local "
                "success: the correction that needs no learning.",
            ),
        ] = None,
    ) -> None:
        """Review the programs: base policy + programs + zero residual, verifier vs ground truth."""
        from parts_cli.rollout.dry_run import constant_residuals, dry_run
        from parts_cli.rollout.session import open_session

        if not contract:
            raise InputError("--contract: give at least one contract file")
        if json_path is not None:
            check_output(json_path, "--json")
        session = open_session(contract, backend, base_policy, robot_config=robot_config)
        with contextlib.closing(session.backend):  # the robot closed once the episodes ran
            deadline = session.backend.spec.deadline_s
            if episode_seconds is not None:
                if not math.isfinite(episode_seconds):
                    raise InputError(f"--episode-seconds: {episode_seconds} is not a finite number")
                if deadline and episode_seconds > deadline:
                    raise InputError(
                        f"--episode-seconds: {episode_seconds:g} s is longer than "
                        f"{session.backend.spec.name}'s deadline of {deadline:g} s"
                    )
            watch_operator_keys([session.backend])
            constants = constant_residuals(session, constant or [])
            report = dry_run(
                session,
                episodes,
                max_episode_s=episode_seconds,
                exploration=exploration,
                constants=constants,
            )
        render_dry_run(report)
        if json_path is not None:
            write_output(json_path, report.to_json())
        if report.stopped is not None:  # `s` at the robot: ends like a Ctrl-C, what ran shown
            err_console.print(f"[yellow]{escape(report.stopped)}[/]", highlight=False)
            raise KeyboardInterrupt  # exit 130, as `parts eval` after the operator's stop
