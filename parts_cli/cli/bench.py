"""`parts bench ...`: performance figures (a benchmark, not a timed test)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from parts_cli.cli.common import console, counted, handle_errors
from parts_cli.errors import InputError
from parts_cli.writes import check_output, write_output

bench_app = typer.Typer(
    help="Benchmarks: the sim and runtime speed, the scripted task, the whole PARTS comparison.",
    no_args_is_help=True,
)


@bench_app.command("sim")
@handle_errors
def bench_sim(
    steps: int = typer.Option(
        1500, "--steps", min=30, max=1_000_000, help="Control steps of the benchmark trajectory."
    ),
    repeats: int = typer.Option(
        3, "--repeats", min=1, max=100, help="Timed repeats; the best one is reported."
    ),
    json_path: Path | None = typer.Option(
        None, "--json", help="Also write the figures to this JSON file."
    ),
    episodes: int = typer.Option(
        1,
        "--episodes",
        min=0,
        max=1000,
        help="Full-task episodes timing the PARTS runtime (0: none).",
    ),
    task: str = typer.Option("lego_sort", "--task", help="The sim task whose scene is timed."),
) -> None:
    """Bare mj_step rate, env control steps/s, their ratio, wrist-evidence cost per frame, the
    PARTS runtime's own time per control step and the base policy's per chunk."""
    from parts_cli.backends.sim import SIM_TASKS
    from parts_cli.backends.sim.bench import measure_sim
    from parts_cli.rollout.overhead import measure_runtime_overhead
    from parts_cli.tasks import get_task_spec

    get_task_spec(task)  # an unknown task, with suggestions
    if task not in SIM_TASKS:
        raise InputError(f"--task: {task} has no sim scene (sim tasks: {', '.join(SIM_TASKS)})")

    if json_path is not None:
        check_output(json_path, "--json")
    result = measure_sim(steps=steps, repeats=repeats, task=task)
    with console.status(f"timing the PARTS runtime over {episodes} full-task episode(s)"):
        overhead = (
            measure_runtime_overhead(list(range(1000, 1000 + episodes)), task) if episodes else None
        )
    table = Table(title=f"bench sim: {task}, {steps} steps, best of {repeats}")
    table.add_column("measure")
    table.add_column("value", justify="right")
    rows = [
        ("bare mj_step (physics steps/s)", f"{result.physics_steps_per_s:,.0f}"),
        (
            "bare mj_step (control steps/s, 16 substeps)",
            f"{result.physics_control_steps_per_s:,.0f}",
        ),
        ("env control steps/s, no rendering", f"{result.env_steps_per_s:,.0f}"),
        ("env / bare physics ratio", f"{result.env_to_physics_ratio:.2f}"),
        ("backend overhead per control step", f"{result.overhead_us_per_step:,.0f} us"),
        ("wrist evidence per frame (render + OpenCV)", f"{result.evidence_ms_per_frame:.2f} ms"),
        ("wrist render alone per frame", f"{result.render_ms_per_frame:.2f} ms"),
        ("env control steps/s, evidence at 10 Hz", f"{result.env_steps_per_s_with_evidence:,.0f}"),
    ]
    if overhead is not None:
        rows += [
            (
                f"PARTS runtime per control step ({counted(overhead.episodes, 'episode')}, "
                f"{counted(overhead.attempts, 'attempt')})",
                f"{overhead.runtime_us_per_step:,.0f} us",
            ),
            ("base-policy inference per chunk", f"{overhead.base_ms_per_chunk:.2f} ms"),
        ]
    for name, value in rows:
        table.add_row(name, value)
    console.print(table)
    if json_path is not None:
        figures: dict[str, object] = dict(result.to_json())
        if overhead is not None:
            figures["runtime"] = overhead.to_json()
        write_output(json_path, figures)


@bench_app.command("scripted")
@handle_errors
def bench_scripted(
    episodes: int = typer.Option(10, "--episodes", help="Full-task episodes per configuration."),
    first_seed: int = typer.Option(1000, "--first-seed", help="First evaluation seed."),
    offset: list[float] = typer.Option(
        [-0.2],
        "--offset",
        help="Closing correction (openness) added to the shifted closure, a row each; repeat "
        "for a sweep of constant corrections.",
    ),
    pad_compliance: float | None = typer.Option(
        None,
        "--pad-compliance",
        help="Sprung-hinge stiffness (N m/rad) of each finger pad (fingertips that tilt under a "
        "squeeze); default: the sim's rigid pads.",
    ),
) -> None:
    """Calibration: scripted runs with the shifted closure, the correct one, and closing corrections."""
    from parts_cli.backends.sim.calibration import STAGES, scripted_rates
    from parts_cli.backends.sim.config import GripperConfig
    from parts_cli.backends.sim.seeds import check_seeds

    if not 1 <= episodes <= 1000:
        raise InputError(f"--episodes: {episodes} is not in 1..1000")
    if len(set(offset)) != len(offset):
        raise InputError("--offset: a value is given twice")
    for value in offset:
        if not -0.5 <= value <= 0.5:
            raise InputError(f"--offset: {value} is outside the residual's bound of 0.5")
    if pad_compliance is not None and not 0.0 < pad_compliance <= 100.0:
        raise InputError(f"--pad-compliance: {pad_compliance} N m/rad is not in (0, 100]")
    seeds = check_seeds(
        list(range(first_seed, first_seed + episodes)), "evaluation", "--first-seed"
    )
    gripper = GripperConfig(pad_compliance=pad_compliance)
    pads = "rigid pads" if pad_compliance is None else f"pads on {pad_compliance:g} N m/rad hinges"
    # shifted: closing computed for the demo brick; correct: for the real (test) brick;
    # then the shifted closure plus each `offset` of openness while closing and lifting
    runs = [("shifted", "demo", 0.0), ("correct", "true", 0.0)]
    runs += [(f"shifted{value:+.2f}", "demo", value) for value in offset]
    results = []
    with console.status("scripted episodes") as status:
        for label, closure, closing_offset in runs:
            status.update(f"{label}: {len(seeds)} scripted episodes")
            rates = scripted_rates(
                seeds, closure=closure, closing_offset=closing_offset, gripper=gripper
            )
            results.append((label, rates))
    groups = list(dict.fromkeys(g for _, rates in results for g in rates.grasp_groups))
    table = Table(title=f"scripted lego_sort on test bricks ({pads}), seeds {seeds[0]}-{seeds[-1]}")
    table.add_column("closing", no_wrap=True)
    for column in (*STAGES, *(f"grasp {g}" for g in groups), "progress"):
        table.add_column(column, justify="right", min_width=6, overflow="fold")

    def cell(pair: list[int]) -> str:
        successes, trials = pair
        return f"{successes / trials:.2f} {successes}/{trials}" if trials else "-"

    for label, rates in results:
        table.add_row(
            label,
            *(cell(rates.stage_counts[stage]) for stage in STAGES),
            *(cell(rates.grasp_groups.get(g, [0, 0])) for g in groups),
            f"{rates.mean_progress():.3f}",
        )
    console.print(table)


def register(app: typer.Typer) -> None:
    """Add `parts bench` to the `parts` app."""
    from parts_cli.cli.bench_compare import register_benches  # `parts bench lego`, `cable`

    register_benches(bench_app)
    app.add_typer(bench_app, name="bench")
