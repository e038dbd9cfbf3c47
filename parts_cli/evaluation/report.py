"""The evaluation's outputs: the JSON (format fixed by the sim issue), report.md, the PNG chart.

    eval/evaluation.json   {"task", "episodes", "seeds", "policies": {NAME: {...}}}
    eval/episodes.json     every episode of every policy (seed, progress, stages, attempts)
    eval/report.md         the tables, with 95% intervals, and what was evaluated
    eval/results.png       light bar: progress, dark bar: full-task success, with intervals;
                           lower panel: per-stage and per-bottleneck success

Every file is written atomically (temporary name, then `os.replace`).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from parts_cli.evaluation.summary import PolicySummary, Rate
from parts_cli.writes import save_figure, write_atomic, write_json


@dataclass
class Evaluation:
    """Every evaluated policy on the same seeds."""

    task: str
    seeds: list[int]
    policies: dict[str, PolicySummary]
    sources: dict[str, dict[str, Any]] = field(
        default_factory=dict
    )  # name -> run, checkpoint, notes
    wall_s: float = 0.0
    reused_episodes: int = 0  # taken from the journal of a stopped evaluation (`--resume`)

    def to_json(self) -> dict[str, Any]:
        """The evaluation JSON: exactly the fields later commands and checks rely on."""
        return {
            "task": self.task,
            "episodes": len(self.seeds),
            "seeds": list(self.seeds),
            "policies": {name: summary.to_json() for name, summary in self.policies.items()},
        }

    def episodes_json(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "seeds": list(self.seeds),
            "sources": self.sources,
            "wall_s": round(self.wall_s, 1),
            "reused_episodes": self.reused_episodes,
            "policies": {
                name: [e.to_json() for e in s.episodes] for name, s in self.policies.items()
            },
        }


def write_outputs(
    folder: Path, evaluation: Evaluation, videos: list[Path] | None = None
) -> dict[str, Path]:
    """evaluation.json, episodes.json, results.png and report.md under `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": folder / "evaluation.json",
        "episodes": folder / "episodes.json",
        "chart": folder / "results.png",
        "report": folder / "report.md",
    }
    write_json(paths["json"], evaluation.to_json())
    write_json(paths["episodes"], evaluation.episodes_json())
    plot_results(paths["chart"], evaluation)
    write_atomic(
        paths["report"], render_report(evaluation, paths["chart"].name, videos or []).encode()
    )
    return paths


def fmt_rate(rate: float | None, ci: list[float] | None = None) -> str:
    """0.55 [0.34, 0.74] -> '55% [34, 74]'; None -> 'n/a'."""
    if rate is None:
        return "n/a"
    text = f"{100 * rate:.0f}%"
    return text if ci is None else f"{text} [{100 * ci[0]:.0f}-{100 * ci[1]:.0f}]"


def fmt_counted(rate: Rate) -> str:
    return f"{rate.successes}/{rate.trials} {fmt_rate(rate.value, rate.ci95)}"


def summary_rows(evaluation: Evaluation) -> tuple[list[str], list[list[str]]]:
    """Header and one row per policy: the figures every table (rich, markdown) shows."""
    first = next(iter(evaluation.policies.values()))
    stages = list(first.stages())
    contracts = list(first.contracts)
    header = ["policy", "progress [95% CI]", "full-task success", "mean completion (s) [95% CI]"]
    header += [f"stage {stage}" for stage in stages] + [f"bottleneck {name}" for name in contracts]
    rows = []
    for name, summary in evaluation.policies.items():
        low, high = summary.progress_ci95
        completion = summary.mean_completion_s
        row = [
            name,
            f"{summary.progress:.3f} [{low:.2f}-{high:.2f}]",
            fmt_counted(summary.full_task_success),
        ]
        interval = summary.mean_completion_s_ci95
        row.append(
            "n/a"
            if completion is None or interval is None
            else f"{completion:.1f} [{interval[0]:.1f}-{interval[1]:.1f}]"
        )
        stage_rates = summary.stages()
        row += [fmt_counted(stage_rates.get(stage, Rate(0, 0))) for stage in stages]
        bottlenecks = summary.bottlenecks()
        row += [fmt_counted(bottlenecks.get(contract, Rate(0, 0))) for contract in contracts]
        rows.append(row)
    return header, rows


def _split_rows(
    evaluation: Evaluation,
    split: Callable[[PolicySummary], Mapping[str, Mapping[str, Any]]],
    cell: Callable[[Mapping[str, Any], str], str],
) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a per-stage split (stage -> key -> value), one (stage, key) column per
    key in the order the policies first report them; no columns when no policy reports one."""
    splits = {name: split(summary) for name, summary in evaluation.policies.items()}
    columns: list[tuple[str, str]] = []
    for stages in splits.values():
        for stage, keys in stages.items():
            columns += [(stage, key) for key in keys if (stage, key) not in columns]
    if not columns:
        return [], []
    header = ["policy"] + [f"{stage} {key}" for stage, key in columns]
    rows = [
        [name] + [cell(stages.get(stage, {}), key) for stage, key in columns]
        for name, stages in splits.items()
    ]
    return header, rows


def group_rows(evaluation: Evaluation) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the stages split by group (the sim: grasp per brick size); no
    columns when the backend reports no groups."""
    return _split_rows(
        evaluation,
        PolicySummary.stage_groups,
        lambda rates, group: fmt_counted(rates.get(group, Rate(0, 0))),
    )


def failure_rows(evaluation: Evaluation) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the stages' failures by cause (the sim: a grasp missed, slipped or
    released), each as a count and a share of that stage's failures; none if no backend tells."""

    def share(causes: Mapping[str, Any], cause: str) -> str:
        n, total = causes.get(cause, 0), sum(causes.values())
        return f"{n} ({100 * n / total:.0f}%)" if total else "0"

    return _split_rows(evaluation, PolicySummary.failures, share)


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A header and its rows as markdown table lines."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def render_report(evaluation: Evaluation, chart_name: str, videos: list[Path]) -> str:
    """report.md: what was evaluated, on which seeds, and the table with intervals."""
    header, rows = summary_rows(evaluation)
    reused = (
        f"; {evaluation.reused_episodes} episodes taken from the journal of a stopped evaluation"
        if evaluation.reused_episodes
        else ""
    )
    lines = [
        f"# Evaluation: {evaluation.task}",
        "",
        f"{len(evaluation.seeds)} full-task episodes per policy on seeds {_seed_text(evaluation.seeds)}, "
        f"written {dt.datetime.now().isoformat(timespec='seconds')} ({evaluation.wall_s / 60:.1f} min wall-clock{reused}).",
        "Every policy ran on the same seeds. Progress: mean per-episode score with a 95% bootstrap interval; "
        "rates: 95% Wilson intervals. Stages are measured from the backend's ground truth as the task "
        "defines them (trials pooled over episodes). Bottleneck success is ground truth at the "
        "verdict where known. Mean completion time is over successful episodes only.",
        "",
        *_markdown_table(header, rows),
    ]
    group_header, group_table = group_rows(evaluation)
    if group_header:
        lines += [
            "",
            "A stage's trials split by group (ground truth; the sim: grasp per brick size):",
            "",
        ]
        lines += _markdown_table(group_header, group_table)
    failure_header, failure_table = failure_rows(evaluation)
    if failure_header:
        lines += [
            "",
            "Failed trials by cause (ground truth, with each cause's share of the stage's failures; "
            "the sim's grasps: *missed* never held between both pads, *slipped* lost while the "
            "fingers were still commanded onto the brick, *released* lost after the policy had "
            "opened them to within 1.5 mm of the brick's width):",
            "",
        ]
        lines += _markdown_table(failure_header, failure_table)
    lines += ["", f"![results]({chart_name})", "", "## What was evaluated", ""]
    for name, source in evaluation.sources.items():
        details = ", ".join(f"{key}: {value}" for key, value in source.items() if key != "notes")
        lines.append(f"- **{name}**: {details or 'no run'}")
        lines += [f"  - {note}" for note in source.get("notes", [])]
    agreement = _agreement_lines(evaluation)
    if agreement:
        lines += [
            "",
            "## Verifier agreement with ground truth (evaluation attempts)",
            "",
            *agreement,
        ]
    if videos:
        lines += ["", "## Videos (head and wrist cameras)", ""]
        lines += [f"- [{path.name}](videos/{path.name})" for path in videos]
    return "\n".join(lines) + "\n"


def _agreement_lines(evaluation: Evaluation) -> list[str]:
    lines = []
    for name, summary in evaluation.policies.items():
        for contract, rate in summary.verifier_agreement().items():
            if rate.trials:
                lines.append(f"- {name} / {contract}: {fmt_counted(rate)}")
    return lines


def _seed_text(seeds: list[int]) -> str:
    if seeds and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(str(seed) for seed in seeds)


def plot_results(path: Path, evaluation: Evaluation) -> Path:
    """The paper's results figure: progress (light) and full-task success (dark) per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(evaluation.policies)
    summaries = list(evaluation.policies.values())
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(max(6.0, 1.6 * len(names) + 2), 7))
    x = np.arange(len(names))
    progress = [s.progress for s in summaries]
    progress_err = _errors(progress, [s.progress_ci95 for s in summaries])
    success = [s.full_task_success.value or 0.0 for s in summaries]
    success_err = _errors(success, [s.full_task_success.ci95 for s in summaries])
    top.bar(x - 0.2, progress, 0.4, yerr=progress_err, color="#9ecae1", capsize=3, label="progress")
    top.bar(
        x + 0.2,
        success,
        0.4,
        yerr=success_err,
        color="#08519c",
        capsize=3,
        label="full-task success",
    )
    for index, value in enumerate(progress):
        top.text(index - 0.2, value + 0.02, f"{value:.2f}", ha="center", fontsize=8)
    top.set_xticks(x, names)
    top.set_ylim(0, 1.1)
    top.set_title(f"{evaluation.task}: {len(evaluation.seeds)} episodes per policy (95% CI)")
    top.legend(fontsize=8, loc="upper left")
    _stage_panel(bottom, names, summaries)
    figure.tight_layout()
    return save_figure(figure, path)


def _stage_panel(axis: Any, names: list[str], summaries: list[PolicySummary]) -> None:
    """Per-stage and per-bottleneck success of every policy, grouped by measure."""
    import numpy as np

    measures: list[tuple[str, list[Rate]]] = []
    for stage in summaries[0].stages():
        measures.append((stage, [s.stages().get(stage, Rate(0, 0)) for s in summaries]))
    for contract in summaries[0].contracts:
        measures.append((contract, [s.bottlenecks().get(contract, Rate(0, 0)) for s in summaries]))
    width = 0.8 / max(len(names), 1)
    x = np.arange(len(measures))
    for index, name in enumerate(names):
        values = [rates[index].value or 0.0 for _, rates in measures]
        # no trials (n/a): no bar and no interval
        intervals = [
            rates[index].ci95 if rates[index].trials else [0.0, 0.0] for _, rates in measures
        ]
        errors = _errors(values, intervals)
        axis.bar(
            x + (index - (len(names) - 1) / 2) * width,
            values,
            width,
            yerr=errors,
            capsize=2,
            label=name,
        )
    axis.set_xticks(x, [label for label, _ in measures], fontsize=8)
    axis.set_ylim(0, 1.1)
    axis.set_ylabel("success rate")
    axis.set_title("per-stage (ground truth) and per-bottleneck success", fontsize=9)
    axis.legend(fontsize=7, ncol=min(len(names), 5), loc="upper left")


def _errors(values: list[float], intervals: list[list[float]]) -> list[list[float]]:
    low = [max(value - ci[0], 0.0) for value, ci in zip(values, intervals, strict=True)]
    high = [max(ci[1] - value, 0.0) for value, ci in zip(values, intervals, strict=True)]
    return [low, high]
