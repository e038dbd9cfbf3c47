"""`parts eval` (full-task evaluation against the base) and `parts retrain` (curate, retrain, pick)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from parts_cli.cli.common import (
    RobotConfigOption,
    console,
    counted,
    err_console,
    fitted_table,
    handle_errors,
    on_command_line,
    operator_stop_ends_like_ctrl_c,
    resume_hint,
    watch_operator_keys,
)
from parts_cli.errors import InputError, Problem
from parts_cli.human import OperatorStop

RUNS_ROOT = Path("runs")
MAX_SEED = 2**32 - 1  # what numpy's and torch's generators take (derived seeds stay below 2**64)


def unique_coordinates(specs: list[str] | None) -> list[str] | None:
    """`--constant` and `--offset` checks: a coordinate given twice would silently keep the last one."""
    seen: set[str] = set()
    for spec in specs or []:
        name = spec.partition("=")[0].strip()
        if name in seen:
            raise typer.BadParameter(f"{name} is given twice; give each coordinate once")
        seen.add(name)
    return specs


RunsOption = Annotated[
    list[str] | None,
    typer.Option(
        "--run",
        help="Run folder (name under runs/ or a path); repeat to compare. Default: runs/latest.",
    ),
]


@handle_errors
def eval_command(
    run: RunsOption = None,
    episodes: Annotated[
        int,
        typer.Option(
            "--episodes", min=1, help="Episodes per policy (seeds from the first evaluation seed)."
        ),
    ] = 20,
    seeds: Annotated[
        str | None,
        typer.Option(
            "--seeds", help="Seeds: a range 1000-1019 or a list 1000,1002; overrides --episodes."
        ),
    ] = None,
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Also write the evaluation JSON here.")
    ] = None,
    video: Annotated[
        bool, typer.Option("--video", help="MP4s (head + wrist cameras) of the first episodes.")
    ] = False,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Take the episodes that a stopped or killed evaluation of the same policies "
            "finished in the same folder from its journal instead of running them again.",
        ),
    ] = False,
    video_episodes: Annotated[
        int,
        typer.Option("--video-episodes", min=1, help="Episodes per policy filmed with --video."),
    ] = 1,
    base_only: Annotated[
        bool,
        typer.Option("--base-only", help="Evaluate the base policy alone (contracts passive)."),
    ] = False,
    task: Annotated[
        str | None, typer.Option("--task", help="Task of --base-only (e.g. lego_sort).")
    ] = None,
    contract: Annotated[
        list[Path] | None,
        typer.Option(
            "--contract",
            help="--base-only: the task's contracts (default: the task's contracts/*.yaml here, "
            "else those of the repo).",
        ),
    ] = None,
    backend: Annotated[
        str, typer.Option("--backend", help="--base-only: `sim` or module:Class.")
    ] = "sim",
    robot_config: RobotConfigOption = None,
    base_policy: Annotated[
        str | None,
        typer.Option(
            "--base-policy", help="--base-only: base-policy checkpoint (default: the shipped one)."
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Folder for report.md, the chart and JSON (default: <run>/eval)."
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers",
            min=1,
            help="Processes sharing the episodes (sim; same results). Default: one per core, at most 8.",
        ),
    ] = None,
    local: Annotated[
        bool,
        typer.Option(
            "--local",
            help="Instead: held-out local success of each checkpoint of the run(s), without "
            "noise, on the same seeds (the learning curve); writes local_curve.json and the PNG.",
        ),
    ] = False,
    attempts: Annotated[
        int, typer.Option("--attempts", min=1, help="--local: attempts per checkpoint.")
    ] = 40,
    checkpoints: Annotated[
        str,
        typer.Option(
            "--checkpoints", help="--local: `all`, `current`, or names (ckpt_000100,...)."
        ),
    ] = "all",
    constant: Annotated[
        list[str] | None,
        typer.Option(
            "--constant",
            callback=unique_coordinates,
            help="COORD=VALUE: also the base with this fixed residual on the same seeds (a "
            "`constant` policy; with --local a row beside the checkpoints). Action units, within "
            "the contract's bound; repeat for several coordinates.",
        ),
    ] = None,
    offset: Annotated[
        list[str] | None,
        typer.Option(
            "--offset",
            callback=unique_coordinates,
            help="COORD=VALUE: also the base with this fixed offset on its action at every step "
            "(an `offset` policy; the correction of a calibration error, against --constant's "
            "bottleneck-only one). Action units; repeat for several coordinates.",
        ),
    ] = None,
) -> None:
    """Full-task episodes of the base policy and of each run's residuals, on the same seeds."""
    from parts_cli.evaluation.evaluate import evaluate_targets
    from parts_cli.evaluation.parallel import default_workers
    from parts_cli.evaluation.plan import plan_evaluation
    from parts_cli.writes import check_output

    if json_path is not None:
        check_output(json_path, "--json")
    if out is not None:
        check_output(out, "--out", folder=True)
    if video and resume:
        raise InputError("--video films episodes as they run; with --resume some would not run")
    base_only_flags = {
        "--task": task is not None,
        "--contract": bool(contract),
        "--base-policy": base_policy is not None,
        "--robot-config": robot_config is not None,  # a run's robot runs with its own
    }
    misplaced = [flag for flag, given in base_only_flags.items() if given]
    if misplaced and not base_only:
        verb = "goes" if len(misplaced) == 1 else "go"
        raise InputError(
            f"{', '.join(misplaced)} {verb} with --base-only: a run is evaluated with its own "
            "task, contracts, base policy and robot configuration (add --base-only, or drop them)"
        )
    if local:
        full_task_only = {"--base-only": base_only, "--video": video, "--seeds": seeds is not None}
        full_task_only.update(
            {"--resume": resume, "--out": out is not None, "--offset": bool(offset)}
        )
        clashing = [flag for flag, given in full_task_only.items() if given]
        if clashing:
            raise InputError(f"--local: {', '.join(clashing)} apply to full-task evaluation only")
        eval_local(
            run or [], attempts, checkpoints, json_path, workers or default_workers(), constant
        )
        return

    plan = plan_evaluation(
        RUNS_ROOT,
        run or [],
        episodes,
        seeds,
        base_only,
        task,
        contract or [],
        backend,
        base_policy,
        out,
        constant or [],
        offset or [],
        robot_config,
    )
    from parts_cli.runs import RunLock

    total = len(plan.targets) * len(plan.seeds)
    with contextlib.closing(plan):  # the targets' robots, closed once at the end
        # The folder's lock first: a second evaluation into it is refused before it says anything.
        watch_operator_keys([target.session.backend for target in plan.targets])
        with RunLock(plan.folder, "evaluating"):
            names = ", ".join(t.name for t in plan.targets)
            on = f"{counted(len(plan.seeds), 'seed')} ({counted(total, 'episode')})"
            console.print(f"evaluating {names} on {on}", markup=False)
            hint = resume_hint(
                f"finished episodes are in {plan.folder / 'journal'}; "
                "the same command with --resume runs only the rest"
            )
            with console.status("") as status, hint:

                def on_episode(name: str, seed: int, outcome: object) -> None:
                    status.update(
                        f"{name}: seed {seed} progress {getattr(outcome, 'progress', 0):.2f}"
                    )

                with operator_stop_ends_like_ctrl_c():  # `s` at the robot, between episodes
                    evaluation, paths = evaluate_targets(
                        plan.targets,
                        plan.seeds,
                        plan.folder,
                        json_path,
                        video_episodes if video else 0,
                        on_episode,
                        workers=workers or default_workers(),
                        resume=resume,
                    )
    if evaluation.reused_episodes:
        console.print(
            f"{evaluation.reused_episodes} of {total} episodes taken from {plan.folder / 'journal'}",
            markup=False,
        )
    console.print(evaluation_table(evaluation))
    for table in (group_table(evaluation), failure_table(evaluation)):
        if table is not None:
            console.print(table)
    for key in ("report", "chart", "json"):
        console.print(f"{key}: {paths[key]}", markup=False)
    films = sorted((plan.folder / "videos").glob("*.mp4")) if video else []
    if films:
        from parts_cli.evaluation.video import h264_available

        codec = "H.264" if h264_available() else "MPEG-4 Part 2: no H.264 encoder in PyAV here"
        console.print(f"videos: {plan.folder / 'videos'} ({len(films)} MP4, {codec})", markup=False)
    if json_path is not None:
        console.print(f"json: {json_path}")


def eval_local(
    runs: list[str],
    attempts: int,
    checkpoints: str,
    json_path: Path | None,
    workers: int,
    constants: list[str] | None = None,
) -> None:
    """`parts eval --local`: each run's checkpoints on the same held-out seeds, in a table;
    with `constants`, a fixed residual on those seeds too (a row of its own). The robot's
    operator's stop (`s`) ends it at the next safe point, the points finished written, like
    a Ctrl-C (exit 130)."""
    with operator_stop_ends_like_ctrl_c():
        _eval_local(runs, attempts, checkpoints, json_path, workers, constants)


def _eval_local(
    runs: list[str],
    attempts: int,
    checkpoints: str,
    json_path: Path | None,
    workers: int,
    constants: list[str] | None,
) -> None:
    from parts_cli.evaluation.local_curve import select_checkpoints
    from parts_cli.evaluation.targets import run_target
    from parts_cli.rollout.session import RobotLinks
    from parts_cli.runs import resolve_run

    run_dirs = [resolve_run(RUNS_ROOT, name) for name in runs] or [resolve_run(RUNS_ROOT, None)]
    chosen = {run_dir: select_checkpoints(run_dir, checkpoints) for run_dir in run_dirs}
    # Every run opened and checked before any episode; an in-process robot's keys read.
    links = RobotLinks()  # runs trained on one robot (served, or in-process) share it
    with contextlib.closing(links):  # closed once, at the end
        targets = {run_dir: run_target(run_dir, links=links) for run_dir in run_dirs}
        watch_operator_keys([target.session.backend for target in targets.values()])
        _local_points(targets, chosen, attempts, workers, json_path, constants)


def _local_points(
    targets: dict[Path, Any],
    chosen: dict[Path, list[Any]],
    attempts: int,
    workers: int,
    json_path: Path | None,
    constants: list[str] | None,
) -> None:
    """Each run's points (and the constant's row) on its opened target, then the JSON."""
    from parts_cli.evaluation.local_curve import constant_point, local_curve
    from parts_cli.rollout.dry_run import constant_residuals
    from parts_cli.writes import write_output

    run_dirs = list(targets)
    fixed = {  # run -> contract -> coordinate -> value
        run_dir: constant_residuals(targets[run_dir].session, list(constants))
        for run_dir in run_dirs
        if constants
    }
    payload: dict[str, Any] = {}
    constant_payload: dict[str, Any] = {}
    for run_dir, points in chosen.items():
        console.print(
            f"{run_dir}: {len(points)} points x {attempts}+ held-out attempts (seeds from 900000)"
        )
        with console.status("") as status:
            curve = local_curve(
                run_dir,
                points,
                attempts,
                workers,
                on_point=lambda point: status.update(f"{point.checkpoint.name} done"),
                target=targets[run_dir],
            )
        extra = []
        if run_dir in fixed:
            with console.status("a constant residual on the same seeds"):
                try:
                    fixed_point = constant_point(targets[run_dir].session, fixed[run_dir], attempts)
                except OperatorStop as stop:
                    raise OperatorStop(
                        f"{stop.message} of the constant residual: {run_dir / 'local_curve.json'} "
                        "is written, without the constant's row"
                    ) from None
            extra.append((fixed_point.label, fixed_point.results))
            constant_payload[str(run_dir)] = fixed_point.to_json()
        console.print(local_curve_table(run_dir, curve, extra))
        groups = local_group_table(curve, extra)
        if groups is not None:
            console.print(groups)
        console.print(f"json: {run_dir / 'local_curve.json'}", markup=False)
        console.print(f"chart: {run_dir / 'learning_curve.png'}", markup=False)
        payload[str(run_dir)] = [point.to_json() for point in curve]
    if json_path is not None:
        data: dict[str, Any] = {"attempts": attempts, "runs": payload}
        if constant_payload:
            data["constants"] = constant_payload
        write_output(json_path, data)
        console.print(f"json: {json_path}")


def local_curve_table(
    run_dir: Path, curve: list[Any], extra: list[tuple[str, dict[str, Any]]] | None = None
) -> Table:
    """A row per checkpoint of the curve, then one per `extra` (label, contract -> result)."""
    from parts_cli.evaluation.stats import wilson_interval

    contracts = sorted({name for point in curve for name in point.results})
    header = ["checkpoint", "budget", "attempts"]
    for name in contracts:
        header += [name, "95% CI", "truth"]
    rows = []
    for point in curve:
        info = point.checkpoint
        attempts = "-" if info.attempts is None else str(info.attempts)
        rows.append(([info.name, f"{info.budget_spent_s / 60:.1f} min", attempts], point.results))
    rows += [([label, "-", "-"], results) for label, results in extra or []]
    cells = []
    for row, results in rows:
        for name in contracts:
            result = results[name]
            low, high = wilson_interval(result.successes, result.attempts)
            row.append(f"{result.success_rate:.1%} {result.successes}/{result.attempts}")
            row += [f"{low:.2f}-{high:.2f}", f"{result.true_success_rate:.0%}"]
        cells.append(row)
    return fitted_table(f"{run_dir.name}: held-out local success per checkpoint", header, cells)


def local_group_table(
    curve: list[Any], extra: list[tuple[str, dict[str, Any]]] | None = None
) -> Table | None:
    """The same rows split by what each attempt acted on (the sim: brick size); None if unsplit."""
    rows = [(point.checkpoint.name, point.results) for point in curve] + list(extra or [])
    columns = sorted(
        {(name, group) for _, results in rows for name in results for group in results[name].groups}
    )
    if not columns:
        return None
    header = ["checkpoint"] + [f"{name} {group}" for name, group in columns]
    cells = []
    for label, results in rows:
        row = [label]
        for name, group in columns:
            counts = results[name].groups.get(group) if name in results else None
            row.append(
                f"{counts.successes / counts.attempts:.0%} {counts.successes}/{counts.attempts}"
                if counts and counts.attempts
                else "-"
            )
        cells.append(row)
    title = "by group (the verifier's labels; ground truth in local_curve.json)"
    return fitted_table(title, header, cells)


def evaluation_table(evaluation: object) -> Table:
    from parts_cli.evaluation.report import Evaluation, summary_rows

    assert isinstance(evaluation, Evaluation)
    header, rows = summary_rows(evaluation)
    return fitted_table(
        f"{evaluation.task}: {len(evaluation.seeds)} episodes per policy (95% CI)", header, rows
    )


def group_table(evaluation: object) -> Table | None:
    from parts_cli.evaluation.report import group_rows

    return _split_table(evaluation, group_rows, "stages by group (ground truth, 95% CI)")


def failure_table(evaluation: object) -> Table | None:
    from parts_cli.evaluation.report import failure_rows

    return _split_table(evaluation, failure_rows, "failed trials by cause (ground truth)")


def _split_table(
    evaluation: object, rows_of: Callable[[Any], tuple[list[str], list[list[str]]]], title: str
) -> Table | None:
    """A per-stage split's table, or None where no backend reported that split."""
    from parts_cli.evaluation.report import Evaluation

    assert isinstance(evaluation, Evaluation)
    header, rows = rows_of(evaluation)
    return fitted_table(title, header, rows) if header else None


@handle_errors
def retrain_command(
    ctx: typer.Context,
    rho: Annotated[
        float | None,
        typer.Option(
            "--rho",
            help="Fraction of failed attempts kept in the curated set, in [0, 1] (to retrain).",
        ),
    ] = None,
    run: Annotated[
        str | None, typer.Option("--run", help="Run folder (default: runs/latest).")
    ] = None,
    select: Annotated[
        str,
        typer.Option(
            "--select",
            help="`prompt` (ask the operator), `best` (the stated rule) or a candidate's number.",
        ),
    ] = "prompt",
    from_retraining: Annotated[
        str | None,
        typer.Option(
            "--from",
            help="Select among the candidates of an unselected retraining (r1, r2 ...) "
            "instead of retraining (one stopped at the robot, or whose prompt was interrupted).",
        ),
    ] = None,
    candidates: Annotated[
        int, typer.Option("--candidates", min=1, help="Candidate checkpoints to save and score.")
    ] = 4,
    updates: Annotated[
        int, typer.Option("--updates", min=1, help="Offline TD3+BC updates of the fresh networks.")
    ] = 2000,
    local_eval: Annotated[
        int,
        typer.Option(
            "--local-eval",
            min=0,
            help="Attempts per bottleneck of local evaluation per candidate (robot time is charged).",
        ),
    ] = 0,
    seed: Annotated[
        int | None,
        typer.Option(
            "--seed", min=0, max=MAX_SEED, help="Seed of curation and the fresh networks."
        ),
    ] = None,
    holdout: Annotated[
        float,
        typer.Option(
            "--holdout",
            min=0.0,
            max=0.49,
            help="Fraction of the curated attempts kept out of training to score the "
            "candidates' losses on (0: all train, as in the paper).",
        ),
    ] = 0.0,
) -> None:
    """Success-reweighted retraining: curate D~ = successes + rho of failures, retrain fresh networks, pick."""
    from parts_cli.evaluation.local import run_local_scorer
    from parts_cli.learner.curation import check_rho
    from parts_cli.learner.retrain import RetrainConfig, candidate_marks, retrain
    from parts_cli.runs import BudgetLedger, exclusive, resolve_run

    choice = _parse_select(select)
    if from_retraining is not None:
        training = ["--rho", "--candidates", "--updates", "--local-eval", "--seed", "--holdout"]
        given = [flag for flag in training if on_command_line(ctx, flag[2:].replace("-", "_"))]
        if given:
            verb = "sets" if len(given) == 1 else "set"
            raise InputError(
                f"--from selects among a retraining's candidates without retraining: "
                f"{', '.join(given)} {verb} up a new retraining (drop {'it' if len(given) == 1 else 'them'})"
            )
        retrain_id = _retrain_id(from_retraining)
        run_dir = resolve_run(RUNS_ROOT, run)
        with exclusive(run_dir, "retraining"):  # not beside a `parts train` of the same run
            _select_from(run_dir, retrain_id, choice)
        return
    if rho is None:
        raise InputError(
            "--rho is required to retrain (or --from r<k> to select among the candidates of "
            "a retraining already made)"
        )
    check_rho(rho)
    config = RetrainConfig(
        rho=rho,
        candidates=candidates,
        updates=updates,
        local_eval=local_eval,
        seed=seed,
        holdout=holdout,
    )
    made = len(candidate_marks(config))
    if isinstance(choice, int) and not 1 <= choice <= made:
        raise InputError(
            f"--select: there will be no candidate {choice}",
            [Problem(what=f"{counted(made, 'candidate')} (--candidates {candidates}, --updates "
                          f"{updates})", where="--select", hint=f"a number from 1 to {made}")],
        )  # fmt: skip
    run_dir = resolve_run(RUNS_ROOT, run)
    if local_eval > 0:
        ledger = BudgetLedger.load(run_dir / "state.json")
        if ledger.exhausted:
            raise InputError(
                f"--local-eval: run {run_dir.name} has spent its whole rollout budget "
                f"({ledger.spent_s / 60:.1f} of {ledger.total_s / 60:.1f} min), so a local evaluation "
                "has no robot time to be charged to; drop --local-eval (`best` then takes the last "
                "candidate), or stop the online phase (Ctrl-C) before its budget is spent"
            )
    # not beside a `parts train` of the same run; `s` at the robot ends it like a Ctrl-C
    with (
        exclusive(run_dir, "retraining"),
        operator_stop_ends_like_ctrl_c(),
        contextlib.ExitStack() as stack,
    ):
        scorer = run_local_scorer(run_dir) if local_eval > 0 else None
        if scorer is not None:
            stack.callback(scorer.session.backend.close)  # the robot closed at the end
            watch_operator_keys([scorer.session.backend])  # an in-process robot's e, r, p, s
        with console.status("curating the replay") as status:
            result = retrain(run_dir, config, scorer, on_stage=lambda text: status.update(text))
        for name, curated in result.curated.items():
            c = curated.composition()
            console.print(
                f"{name}: D~ = {c['successes']} successes + {c['failures_kept']}/{c['failures_total']} failures (rho {rho}, seed {c['seed']})"
            )
        console.print(candidate_table(result))
        if result.stopped is not None:  # the local scores are incomplete: nothing is chosen
            from parts_cli.learner.retrain import select_later_command

            pick = str(choice) if isinstance(choice, int) else "N"  # the number asked for
            later = select_later_command(run_dir, result.retrain_id, pick)
            raise OperatorStop(
                f"{result.stopped}: {result.folder} keeps the candidates and the local scores "
                "finished, the robot time used is charged to the run; nothing selected, "
                "checkpoints/current unchanged; "
                f"`{later}` selects candidate {pick} later"
            )
        _select(result, choice)


def _parse_select(select: str) -> str | int:
    """`--select`: `prompt`, `best`, or a candidate's number."""
    if select in ("prompt", "best"):
        return select
    if select.isascii() and select.isdigit() and int(select) >= 1:
        return int(select)
    raise InputError(f"--select: {select!r} is neither `prompt`, `best` nor a candidate's number")


def _retrain_id(text: str) -> int:
    """`--from`: a retraining, r<k> (or k)."""
    digits = text[1:] if text.startswith("r") else text
    # the folder's own spelling: r01 names no folder (retrain/ holds r1), so it is refused
    if not (digits.isascii() and digits.isdigit()) or digits.startswith("0"):
        raise InputError(
            f"--from: {text!r} names no retraining",
            [Problem(what="expected r<k>, as under runs/RUN/retrain/", where="--from", hint="e.g. r1")],
        )  # fmt: skip
    return int(digits)


def _select_from(run_dir: Path, retrain_id: int, choice: str | int) -> None:
    """`parts retrain --from r<k>`: a retraining's candidates, and the choice among them."""
    from parts_cli.learner.retrain import check_candidate, check_selectable, settle
    from parts_cli.learner.retrain_record import load_retrain_result

    # as `retrain` does: a choice a killed selection recorded is applied first (else it would
    # be refused as made, and left unapplied)
    settle(run_dir)
    result = load_retrain_result(run_dir, retrain_id)
    check_selectable(result, by_operator=choice != "best")  # refused before its table
    if isinstance(choice, int):
        check_candidate(result, choice)
    console.print(candidate_table(result))
    if result.stopped is not None:
        console.print(f"stopped: {result.stopped}", markup=False)
    _select(result, choice)


def _select(result: Any, choice: str | int) -> None:
    """Select `choice` (`best`, `prompt`, a number) among `result`'s candidates, and say so."""
    from parts_cli.learner.retrain import (
        SELECTION_RULE,
        scored_locally,
        select_candidate,
        select_later_command,
    )

    # what `select_candidate` refuses was checked before the table (`--from`); a retraining just
    # made has nothing to refuse (a stopped one never gets here)
    by_operator = choice != "best"
    console.print(f"rule: {SELECTION_RULE}")
    if result.stopped is not None:
        console.print(
            f"no best: the local evaluation was stopped ({scored_locally(result)})", markup=False
        )
    if choice == "prompt":
        default = None if result.stopped is not None else result.best()
        try:
            index = _ask_candidate(result, default)
        except typer.Abort:  # Ctrl-C at the prompt, or standard input closed
            err_console.print(
                f"\n[yellow]nothing selected: {escape(str(result.folder))} keeps the candidates; "
                f"`{escape(select_later_command(result.run_dir, result.retrain_id))}` selects "
                "candidate N later[/]",
                highlight=False,
            )
            raise KeyboardInterrupt from None
    else:
        index = result.best() if choice == "best" else int(choice)
    path = select_candidate(result, index, by_operator=by_operator)
    console.print(
        f"[green]selected candidate {index}[/] -> {escape(str(path))} (current); `parts train --resume` redeploys it"
    )


def _ask_candidate(result: Any, best: int | None) -> int:
    """The operator's pick; a mistyped answer is asked again, the retraining's work kept."""
    indices = [candidate.index for candidate in result.candidates]
    while True:
        if best is None:  # no default to take by Enter: the scores are partial
            choice = typer.prompt("candidate to redeploy", type=int)
        else:
            choice = typer.prompt("candidate to redeploy", default=best, type=int)
        if choice in indices:
            return int(choice)
        err_console.print(f"no candidate {choice}: one of {', '.join(map(str, indices))}")


def candidate_table(result: object) -> Table:
    from parts_cli.learner.retrain import RetrainResult

    assert isinstance(result, RetrainResult)
    held_out = result.config.holdout > 0
    header = [
        "candidate",
        "updates",
        "bottleneck",
        "held-out critic loss" if held_out else "critic loss (curated attempts)",
        "BC error (successes)",
        "mean Q",
        "local success",
    ]
    rows = []
    for candidate in result.candidates:
        for name, score in candidate.scores.items():
            successes, attempts = candidate.local.get(name, (0, 0))
            local = f"{successes}/{attempts}" if attempts else "-"
            bc = "-" if score["bc_success"] is None else f"{score['bc_success']:.4f}"
            rows.append([
                str(candidate.index), str(candidate.updates), name, f"{score['heldout_critic_loss']:.4f}",
                bc, f"{score['q_mean']:.3f}", local,
            ])  # fmt: skip
    best = "none: stopped" if result.stopped else result.best()
    return fitted_table(f"retrain r{result.retrain_id}: candidates (best = {best})", header, rows)


def register(app: typer.Typer) -> None:
    """Add `parts eval` and `parts retrain` to the `parts` app."""
    app.command("eval")(eval_command)
    app.command("retrain")(retrain_command)
