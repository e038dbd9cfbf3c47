"""`parts bench lego` and `parts bench cable`: base, PARTS, PARTS without retraining, both
full-task baselines and, with `--constant`, a fixed correction, on one sim task.

One command per sim task, each with its task's contract as the default; the pipeline is
`parts_cli.evaluation.bench`'s.
"""

# No `from __future__ import annotations` here: the options' help names the command's task, so
# their annotations are evaluated where the command is made, inside `make_bench_command`.
import datetime as dt
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from parts_cli.cli.common import console, handle_errors, on_command_line, resume_hint
from parts_cli.cli.train import MAX_TRAIN_SEED
from parts_cli.errors import InputError

# The options a bench records in bench_config.json: `--resume` takes them from there.
RECORDED = (
    "train_seeds",
    "budget",
    "episodes",
    "seeds",
    "rho",
    "contract",
    "methods",
    "base_policy",
    "constant",
)


# name -> (task, default contract, default fixed correction shown in the help)
BENCHES = {
    "lego": ("lego_sort", "contracts/lego_grasp.yaml", "right.gripper=-0.25"),
    "cable": ("cable_insert", "contracts/cable_insert.yaml", "right.x=0.0025"),
}


def make_bench_command(name: str) -> Any:
    """The `parts bench NAME` command of one sim task."""
    task, default_contract, example = BENCHES[name]

    @handle_errors
    def command(
        ctx: typer.Context,
        train_seeds: Annotated[
            int,
            typer.Option(
                "--train-seeds",
                min=1,
                max=MAX_TRAIN_SEED + 1,  # seeds 0, 1, ...: each a `parts train --seed`
                help="Training seeds (every method once per seed).",
            ),
        ] = 3,
        budget: Annotated[
            str, typer.Option("--budget", help="Rollout budget per method (e.g. 20m).")
        ] = "20m",
        episodes: Annotated[
            int, typer.Option("--episodes", min=1, help="Evaluation episodes per policy.")
        ] = 20,
        seeds: Annotated[
            str | None,
            typer.Option("--seeds", help="Evaluation seeds (range or list); overrides --episodes."),
        ] = None,
        rho: Annotated[
            float, typer.Option("--rho", help="Retraining's fraction of failures kept.")
        ] = 0.2,
        contract: Annotated[
            Path,
            typer.Option(
                "--contract",
                help=f"The PARTS contract (of {task}; default: contracts/ here, else the repo's).",
            ),
        ] = Path(default_contract),
        methods: Annotated[
            str,
            typer.Option(
                "--methods",
                help="Comma-separated trained methods (dsrl, rlt, expo_ft too, when named).",
            ),
        ] = "parts,parts_no_retrain,full_task_rl,full_task_rl_masked",
        base_policy: Annotated[
            str | None,
            typer.Option(
                "--base-policy", help="Base-policy checkpoint (default: the shipped one)."
            ),
        ] = None,
        constant: Annotated[
            list[str] | None,
            typer.Option(
                "--constant",
                help="COORD=VALUE (e.g. " + example + "): also the base with this fixed residual "
                "(a `constant` row, evaluated once: the correction that needs no learning); "
                "repeat per coordinate.",
            ),
        ] = None,
        out: Annotated[
            Path | None,
            typer.Option("--out", help=f"Bench folder (default: runs/bench-{name}-<time>)."),
        ] = None,
        workers: Annotated[
            int | None,
            typer.Option(
                "--workers",
                min=1,
                help="Evaluation processes (same results). Default: one per core, at most 8.",
            ),
        ] = None,
        resume: Annotated[
            bool,
            typer.Option(
                "--resume",
                help="Continue the stopped or killed bench in --out with its recorded settings: "
                "finished runs are kept, the one it was in continues (only --workers may change).",
            ),
        ] = False,
    ) -> None:
        from parts_cli.evaluation.bench import BenchConfig, recorded_config, run_bench
        from parts_cli.evaluation.episodes import parse_seeds
        from parts_cli.evaluation.parallel import default_workers
        from parts_cli.evaluation.targets import default_contract
        from parts_cli.runs import parse_duration

        if resume:
            folder = _resumed_folder(ctx, out)
            config = recorded_config(folder, workers or default_workers())
            _check_task(Path(config.contract), task, f"--out: the bench in {folder}")
        else:
            if not on_command_line(ctx, "contract"):  # the default: here, else the repo's own
                contract = default_contract(contract)
            config = BenchConfig(
                contract=str(contract), train_seeds=train_seeds, budget_s=parse_duration(budget),
                eval_seeds=parse_seeds(seeds, episodes, task), rho=rho,
                methods=_methods(methods, contract, rho, task), base_policy=base_policy,
                constant=list(constant or []), workers=workers or default_workers(),
            )  # fmt: skip
            folder = _new_folder(out, name)
        hint = f"finished runs and episodes are kept: parts bench {name} --resume --out {folder}"
        with console.status("bench") as status, resume_hint(hint):

            def stage(text: str) -> None:
                console.log(text)
                status.update(text)

            result = run_bench(folder, config, stage=stage)
        console.print(_bench_table(name, result, config.train_seeds, len(config.eval_seeds)))
        console.print(
            f"wall-clock {result['wall_s'] / 60:.1f} min{' (resumed)' if result['resumed'] else ''}; "
            f"{folder}/bench.md, bench.png, bench.json"
        )

    return command


def _methods(methods: str, contract: Path, rho: float, task: str) -> list[str]:
    """The trained methods of a new bench, with its contract and rho checked."""
    from parts_cli.evaluation.bench import POLICIES
    from parts_cli.learner.curation import check_rho

    check_rho(rho)
    chosen = [name.strip() for name in methods.split(",") if name.strip()]
    if not chosen:
        raise InputError(f"--methods: no method given (known: {', '.join(POLICIES[1:])})")
    unknown = [name for name in chosen if name not in POLICIES[1:]]
    if unknown:
        raise InputError(
            f"--methods: unknown {', '.join(unknown)} (known: {', '.join(POLICIES[1:])})"
        )
    twice = sorted({name for name in chosen if chosen.count(name) > 1})
    if twice:
        raise InputError(f"--methods: {', '.join(twice)} named more than once")
    if contract.is_dir():
        raise InputError(f"--contract: {contract} is a folder; give one contract file")
    if not contract.is_file():
        raise InputError(f"--contract: {contract} does not exist")
    _check_task(contract, task, f"--contract: {contract}")
    if "rlt" in chosen:  # refused now, not after the other methods have trained
        from parts_cli.baselines import check_single_handoff
        from parts_cli.contract.load import load_contract

        check_single_handoff(load_contract(contract))
    return chosen


def _check_task(contract: Path, task: str, what: str) -> None:
    """A bench command runs its own task's contracts only."""
    from parts_cli.contract.load import load_contract

    given = load_contract(contract).task
    if given != task:
        others = [name for name, spec in BENCHES.items() if spec[0] == given]
        hint = f" (that is `parts bench {others[0]}`)" if others else ""
        raise InputError(f"{what} runs {given}, and this bench runs {task}{hint}")


def _new_folder(out: Path | None, name: str) -> Path:
    """A new bench's folder: --out, or one named by the time; never one with something in it."""
    from parts_cli.writes import check_output

    folder = out or Path("runs") / f"bench-{name}-{dt.datetime.now():%Y%m%d-%H%M%S}"
    check_output(folder, "--out", folder=True)
    if folder.exists() and any(folder.iterdir()):
        raise InputError(
            f"--out: {folder} exists and is not empty (nothing overwritten; "
            f"continue a stopped bench with --resume --out {folder})"
        )
    return folder


def _resumed_folder(ctx: typer.Context, out: Path | None) -> Path:
    """The folder --resume continues; the settings it recorded are not given again."""
    if out is None:
        raise InputError("--resume: name the bench folder to continue with --out")
    given = [name for name in RECORDED if on_command_line(ctx, name)]
    if given:
        flags = ", ".join("--" + name.replace("_", "-") for name in given)
        raise InputError(f"--resume continues with the settings the bench recorded; drop {flags}")
    return out


def _bench_table(name: str, result: dict[str, Any], train_seeds: int, episodes: int) -> Table:
    table = Table(
        title=f"bench {name}: {train_seeds} training seed(s), {episodes} episodes, mean +- spread"
    )
    for column in ("policy", "progress", "full-task success", f"{result['stage']} stage"):
        table.add_column(column)
    for policy_name, policy in result["policies"].items():
        stage = policy["stage_mean_spread"]
        table.add_row(
            policy_name,
            "{:.3f} +- {:.3f}".format(*policy["progress_mean_spread"]),
            "{:.2f} +- {:.2f}".format(*policy["full_task_success_mean_spread"]),
            "n/a" if stage is None else "{:.2f} +- {:.2f}".format(*stage),
        )
    return table


def register_benches(bench_app: typer.Typer) -> None:
    """Add `lego` and `cable` to the `parts bench` group."""
    for name, (task, _, _) in BENCHES.items():
        bench_app.command(
            name,
            help=f"The paper's comparison on {task} at a matched rollout budget; "
            "table, figure, bench.json.",
        )(make_bench_command(name))
