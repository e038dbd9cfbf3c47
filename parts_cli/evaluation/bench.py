"""`parts bench lego|cable`: the paper's comparison in one command, at a matched rollout budget.

    for each training seed s (0, 1, ...):
      parts             online for half the budget -> retrain (rho, `best`) -> redeploy: online
                        to the full budget
      parts_no_retrain  the same run forked at the retraining point (identical first half),
                        online to the full budget without retraining (the paired ablation)
      full_task_rl, full_task_rl_masked   the whole budget on full-task episodes
      dsrl              (with --methods ...,dsrl) the whole budget steering the base's noise
      rlt               (with --methods ...,rlt) full-task episodes, RL from the contract's entry
                        to the deadline (one handoff, no handback)
      expo_ft           (with --methods ...,expo_ft) full-task RL that also fine-tunes the base
      evaluation        all of them and the base on the same held-out seeds
    -> bench.json (per seed, mean and spread across seeds), bench.md, bench.png

Every run is a normal run folder under the bench folder, so each can be inspected,
evaluated again or resumed on its own; the training jobs, and how a killed bench picks them up
again, are in `parts_cli.evaluation.bench_training`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from parts_cli.errors import InputError, Problem
from parts_cli.evaluation.episodes import CONSTANT_POLICY, EvalTarget
from parts_cli.evaluation.evaluate import evaluate_targets
from parts_cli.evaluation.report import Evaluation
from parts_cli.evaluation.stats import mean_and_spread
from parts_cli.runs import exclusive, read_run_json
from parts_cli.writes import save_figure, write_atomic, write_json

POLICIES = (
    "base", "parts", "parts_no_retrain", "full_task_rl", "full_task_rl_masked", "dsrl", "rlt",
    "expo_ft",
)  # fmt: skip
# What a new bench trains unless --methods says otherwise; the others are asked for by name.
DEFAULT_METHODS = ("parts", "parts_no_retrain", "full_task_rl", "full_task_rl_masked")


class BenchConfig(BaseModel):
    """Everything that fixes one bench (recorded in bench.json)."""

    model_config = ConfigDict(extra="forbid")

    contract: str = Field(
        default="contracts/lego_grasp.yaml", description="The PARTS contract of the task."
    )
    train_seeds: int = Field(
        default=3, ge=1, description="Training seeds 0 .. N-1 (one of every method each)."
    )
    budget_s: float = Field(
        default=1200.0, gt=0, description="Rollout budget per method (robot seconds)."
    )
    eval_seeds: list[int] = Field(
        default_factory=lambda: list(range(1000, 1020)), description="Evaluation seeds."
    )
    rho: float = Field(
        default=0.2, ge=0.0, le=1.0, description="Retraining's fraction of failures kept."
    )
    retrain_updates: int = Field(
        default=2000, ge=1, description="Offline updates of the retraining."
    )
    candidates: int = Field(
        default=4, ge=1, description="Retraining candidates (selected by the `best` rule)."
    )
    base_policy: str | None = Field(
        default=None, description="Base-policy checkpoint; None: the shipped one."
    )
    constant: list[str] = Field(
        default_factory=list,
        description="COORD=VALUE specs of a fixed residual evaluated beside the base (a "
        "`constant` row: the correction that needs no learning); empty: none.",
    )
    methods: list[str] = Field(
        default_factory=lambda: list(DEFAULT_METHODS), description="Trained methods to run."
    )
    workers: int = Field(
        default=1, ge=1, description="Training and evaluation processes (the same results, sooner)."
    )
    inputs: dict[str, Any] = Field(
        default_factory=dict,
        description="Hashes of the contract and base-policy files when the bench started.",
    )


def bench_inputs(config: BenchConfig) -> dict[str, Any]:
    """What a resumed bench must still find: the contract's and the base policy's file hashes."""
    from parts_cli.evaluation.journal import base_checkpoint_hashes, file_hash

    return {
        "contract": file_hash(Path(config.contract)),
        "base_policy": base_checkpoint_hashes(config.base_policy or "shipped"),
    }


CONFIG_FILE = "bench_config.json"


def recorded_config(folder: Path, workers: int) -> BenchConfig:
    """The settings a bench folder was started with (to resume it), with `workers` anew."""
    path = folder / CONFIG_FILE
    if not path.is_file():
        raise InputError(f"--out: {folder} holds no bench to resume (no {CONFIG_FILE})")
    hint = "start a new bench in another --out"
    data = read_run_json(path, "the bench's configuration", shape=dict, hint=hint)
    try:
        config = BenchConfig.model_validate(data)
    except ValidationError as error:
        problems = [
            Problem(what=item["msg"], where=str(path), field=".".join(map(str, item["loc"])))
            for item in error.errors()
        ]
        raise InputError(f"{path}: not a bench configuration", problems) from None
    if (folder / "bench.json").is_file():
        raise InputError(
            f"--resume: {folder} is a finished bench (bench.json); nothing to continue"
        )
    now = bench_inputs(config)
    changed = [name for name, recorded in config.inputs.items() if now.get(name) != recorded]
    if changed:
        raise InputError(
            f"--resume: the {' and the '.join(changed)} changed since the bench started "
            f"({config.contract}, base policy {config.base_policy or 'shipped'}); "
            "its runs would mix the two, so start a new bench"
        )
    return config.model_copy(update={"workers": workers})


Stage = Callable[[str], None]
SessionFactory = Callable[..., Any]  # open_session's signature (tests pass a fake task's)


def run_bench(
    folder: Path,
    config: BenchConfig,
    stage: Stage = lambda text: None,
    factory: SessionFactory | None = None,
) -> dict[str, Any]:
    """The whole comparison; writes bench.json, bench.md and bench.png into `folder`.

    With `config.workers` > 1 and the sim's own sessions, the training runs go to worker
    processes first (`train_in_workers`), then each seed is evaluated; the figures are the same.
    One process at a time works in `folder`.
    """
    from parts_cli.evaluation.bench_training import bench_seed, train_in_workers
    from parts_cli.evaluation.targets import base_target, constant_target, run_target
    from parts_cli.rollout.dry_run import constant_residuals
    from parts_cli.rollout.session import open_session

    factory = factory or open_session
    # A new bench's contract, its task, the base policy and any constant are checked before its
    # folder is made: bad input leaves nothing behind, and the same command runs once it is fixed.
    new = not (folder / CONFIG_FILE).is_file()
    session = factory([Path(config.contract)], "sim", config.base_policy, 0) if new else None
    residual = None
    if session is not None and config.constant:
        residual = constant_residuals(session, config.constant)
    with exclusive(folder, "running a bench"):  # one process at a time in `folder`
        started = time.perf_counter()
        folder.mkdir(parents=True, exist_ok=True)
        resumed = (folder / CONFIG_FILE).is_file()  # a stopped bench picked up again
        if not resumed:
            config = config.model_copy(update={"inputs": bench_inputs(config)})
        write_json(folder / CONFIG_FILE, config.model_dump())
        per_seed: dict[int, Evaluation] = {}
        timings: dict[str, float] = {}
        untrained: dict[str, Any] = {}  # base and constant: evaluated with the first seed only
        trained: dict[int, dict[str, Path]] = {}
        if config.workers > 1 and factory is open_session:
            train_start = time.perf_counter()
            trained = train_in_workers(folder, config, stage)
            timings["train_all"] = time.perf_counter() - train_start
        for seed in range(config.train_seeds):
            seed_start = time.perf_counter()
            if seed in trained:
                runs = trained[seed]
            else:
                runs = bench_seed(folder, config, seed, stage, factory)
                timings[f"train_s{seed}"] = time.perf_counter() - seed_start
            targets: list[EvalTarget] = []
            for (
                name,
                run_dir,
            ) in (
                runs.items()
            ):  # named by role: a PARTS run whose retraining was skipped is still `parts`
                targets.append(run_target(run_dir, factory))
                targets[-1].name = name
            if not untrained:
                session = session or factory([Path(config.contract)], "sim", config.base_policy, 0)
                targets.insert(0, base_target(session, base_policy=config.base_policy))
                if config.constant:  # checked above, or reopened for a resumed bench
                    residual = residual or constant_residuals(session, config.constant)
                    targets.insert(1, constant_target(session, residual, config.base_policy))
            names = ", ".join(t.name for t in targets)
            stage(f"seed {seed}: evaluating {names} on {len(config.eval_seeds)} seeds")
            eval_start = time.perf_counter()
            evaluation, _ = evaluate_targets(
                targets,
                config.eval_seeds,
                folder / f"eval_s{seed}",
                workers=config.workers,
                resume=True,  # a resumed bench keeps the episodes its evaluation finished
            )
            timings[f"eval_s{seed}"] = time.perf_counter() - eval_start
            if not untrained:
                untrained = {
                    n: p for n, p in evaluation.policies.items() if n in ("base", CONSTANT_POLICY)
                }
            else:  # deterministic on the same seeds: evaluated once, reported with each seed
                evaluation.policies = {**untrained, **evaluation.policies}
            per_seed[seed] = evaluation
        result = aggregate(per_seed, config, timings, time.perf_counter() - started)
        result["resumed"] = resumed  # then wall_s and the timings are of the last invocation only
        write_atomic(folder / "bench.md", render_bench(result).encode())
        plot_bench(folder / "bench.png", result)
        write_json(folder / "bench.json", result)  # last: it marks the bench finished
        return result


def aggregate(
    per_seed: dict[int, Evaluation], config: BenchConfig, timings: dict[str, float], wall_s: float
) -> dict[str, Any]:
    """Mean and spread across training seeds, beside every seed's own figures and intervals."""
    order = (POLICIES[0], CONSTANT_POLICY, *POLICIES[1:])  # the fixed correction beside the base
    names = [name for name in order if all(name in e.policies for e in per_seed.values())]
    stage = bottleneck_stage(config)
    policies: dict[str, Any] = {}
    for name in names:
        progress = [e.policies[name].progress for e in per_seed.values()]
        success = [e.policies[name].full_task_success.value or 0.0 for e in per_seed.values()]
        rates = [r for e in per_seed.values() if (r := _stage_rate(e, name, stage)) is not None]
        policies[name] = {
            "progress_mean_spread": list(mean_and_spread(progress)),
            "full_task_success_mean_spread": list(mean_and_spread(success)),
            "stage_mean_spread": list(mean_and_spread(rates)) if rates else None,
            "per_seed": {str(seed): e.policies[name].to_json() for seed, e in per_seed.items()},
        }
    task = next(iter(per_seed.values())).task
    return {
        "task": task,
        "stage": stage,
        "config": config.model_dump(),
        "train_seeds": list(per_seed),
        "eval_seeds": config.eval_seeds,
        "policies": policies,
        "timings_s": {key: round(value, 1) for key, value in timings.items()},
        "wall_s": round(wall_s, 1),
    }


def bottleneck_stage(config: BenchConfig) -> str:
    """The task stage of the contract's subtask (lego_sort: grasp, cable_insert: insert): the
    bench's third column, beside progress and full-task success."""
    from parts_cli.contract.load import load_contract

    return load_contract(Path(config.contract)).subtask


def _stage_rate(evaluation: Evaluation, name: str, stage: str) -> float | None:
    rate = evaluation.policies[name].stages().get(stage)
    return rate.value if rate is not None else None


def render_bench(result: dict[str, Any]) -> str:
    """bench.md: mean +- spread across training seeds, and each seed's progress with its interval."""
    seeds = result["train_seeds"]
    lines = [
        f"# Bench: {result['task']}",
        "",
        f"{len(seeds)} training seed(s) {seeds}; {len(result['eval_seeds'])} evaluation episodes per policy "
        f"(seeds {result['eval_seeds'][0]}-{result['eval_seeds'][-1]}); rollout budget "
        f"{result['config']['budget_s'] / 60:.1f} min per method; wall-clock {result['wall_s'] / 60:.1f} min"
        + (" (of the invocation that resumed it)." if result.get("resumed") else "."),
        "Mean +- standard deviation across training seeds; per seed: progress [95% bootstrap CI].",
        "",
        f"| policy | progress | full-task success | {result['stage']} stage | "
        + " | ".join(f"seed {s}" for s in seeds)
        + " |",
        "|---|---|---|---|" + "---|" * len(seeds),
    ]
    for name, policy in result["policies"].items():
        progress, success = policy["progress_mean_spread"], policy["full_task_success_mean_spread"]
        rate = policy["stage_mean_spread"]
        cells = [f"{progress[0]:.3f} +- {progress[1]:.3f}", f"{success[0]:.2f} +- {success[1]:.2f}"]
        cells.append("n/a" if rate is None else f"{rate[0]:.2f} +- {rate[1]:.2f}")
        for seed in seeds:
            entry = policy["per_seed"][str(seed)]
            low, high = entry["progress_ci95"]
            cells.append(f"{entry['progress']:.3f} [{low:.3f}, {high:.3f}]")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "![bench](bench.png)",
        "",
        "Timings (s): " + ", ".join(f"{k} {v}" for k, v in result["timings_s"].items()),
    ]
    return "\n".join(lines) + "\n"


def plot_bench(path: Path, result: dict[str, Any]) -> Path:
    """Progress (light) and full-task success (dark) per policy: mean across training seeds with their
    spread as error bars; with a single training seed, its per-episode 95% intervals instead."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(result["policies"])
    policies = [result["policies"][name] for name in names]
    x = np.arange(len(names))
    figure, axis = plt.subplots(figsize=(max(6.0, 1.5 * len(names) + 2), 4))
    seeds = result["train_seeds"]

    def bars(field: str) -> tuple[np.ndarray, np.ndarray]:
        """Heights and (2, n) error bars below/above them."""
        means = np.array([p[f"{field}_mean_spread"][0] for p in policies])
        if len(seeds) == 1:
            ci = np.array([p["per_seed"][str(seeds[0])][f"{field}_ci95"] for p in policies])
            return means, np.clip(np.stack([means - ci[:, 0], ci[:, 1] - means]), 0.0, None)
        spread = np.array([p[f"{field}_mean_spread"][1] for p in policies])
        return means, np.stack([spread, spread])

    progress, progress_err = bars("progress")
    success, success_err = bars("full_task_success")
    axis.bar(
        x - 0.2, progress, 0.4, yerr=progress_err, color="#9ecae1", capsize=3, label="progress"
    )
    axis.bar(
        x + 0.2,
        success,
        0.4,
        yerr=success_err,
        color="#08519c",
        capsize=3,
        label="full-task success",
    )
    for index, mean in enumerate(progress):
        axis.text(index - 0.32, mean + 0.02, f"{mean:.2f}", ha="center", fontsize=8)
    axis.set_xticks(x, names)
    axis.set_ylim(0, 1.1)
    bars_are = "95% CI" if len(seeds) == 1 else "spread across seeds"
    axis.set_title(  # two lines: one would overflow a figure of two or three policies
        f"{result['task']}: {len(result['eval_seeds'])} episodes x {len(seeds)} training seed(s)\n"
        f"matched budget (bars: {bars_are})",
        fontsize=10,
    )
    axis.legend(fontsize=8, loc="upper left")
    figure.tight_layout()
    return save_figure(figure, path)
