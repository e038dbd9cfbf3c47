"""Training metrics: one JSON line per attempt, TensorBoard scalars, the learning-curve PNG."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from parts_cli.replay import AttemptRecord
from parts_cli.rollout.loop import AttemptSummary
from parts_cli.writes import save_figure, strict_json

if TYPE_CHECKING:
    from parts_cli.evaluation.local_curve import CurvePoint


class MetricsLog:
    """metrics.jsonl (appended, flushed per line) and TensorBoard event files under tb/."""

    def __init__(self, run_dir: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.path = run_dir / "metrics.jsonl"
        torn = self.path.is_file() and self.path.stat().st_size > 0
        if torn:
            with open(self.path, "rb") as existing:
                existing.seek(-1, 2)
                torn = existing.read(1) != b"\n"
        self.handle = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - open for the run
        if torn:  # a line cut by a kill: the next row starts on a line of its own
            self.handle.write("\n")
        self.writer = SummaryWriter(log_dir=str(run_dir / "tb"))

    def attempt(
        self, record: AttemptRecord, summary: AttemptSummary, updates: int, losses: dict[str, float]
    ) -> None:
        row: dict[str, Any] = {
            "attempt": record.attempt_id,
            "contract": record.contract,
            "success": record.success,
            "source": record.source,
            "ground_truth": summary.ground_truth,
            "steps": summary.steps,
            "budget_spent_s": record.meta.get("budget_spent_s"),
            "updates": updates,
            **losses,
        }
        self.handle.write(strict_json(row, str(self.path)) + "\n")
        self.handle.flush()
        step = int(record.meta.get("budget_spent_s", 0.0))  # x axis: budget seconds
        self.writer.add_scalar(f"{record.contract}/success", float(record.success), step)
        for key, value in losses.items():
            self.writer.add_scalar(f"{record.contract}/{key}", value, step)

    def close(self) -> None:
        self.handle.close()
        self.writer.close()


def read_metrics(run_dir: Path) -> list[dict[str, Any]]:
    """Every complete line of metrics.jsonl (a line cut by a kill is skipped)."""
    path = run_dir / "metrics.jsonl"
    rows = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def rolling_success(
    records: list[AttemptRecord], window: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """(budget minutes, success rate over the last `window` attempts) per attempt."""
    spent = np.array([float(r.meta.get("budget_spent_s", 0.0)) / 60.0 for r in records])
    success = np.array([float(r.success) for r in records])
    cumulative = np.concatenate([[0.0], np.cumsum(success)])
    index = np.arange(1, len(records) + 1)
    start = np.maximum(index - window, 0)
    return spent, (cumulative[index] - cumulative[start]) / (index - start)


def terminal_progress(records: list[AttemptRecord]) -> np.ndarray | None:
    """Each attempt's terminal progress score, where every one has it (a full-task baseline's
    episodes); None otherwise."""
    if not records or any("progress" not in record.meta for record in records):
        return None
    return np.array([float(record.meta["progress"]) for record in records])


def plot_learning_curve(
    run_dir: Path,
    records: list[AttemptRecord],
    curve: Sequence[CurvePoint] | None = None,
) -> Path:
    """learning_curve.png: local success against budget spent.

    The training attempts' rolling rate (with exploration noise) and the held-out points, without
    noise, of `parts train --eval-attempts` or `parts eval --local` (95% Wilson intervals); for a
    full-task baseline also each training episode's terminal progress, its reward.
    """
    import matplotlib

    from parts_cli.evaluation.stats import wilson_interval

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4))
    for contract in sorted({record.contract for record in records}):
        mine = [record for record in records if record.contract == contract]
        spent, rate = rolling_success(mine)
        axis.plot(spent, rate, label=f"{contract}: training attempts, with exploration (last 20)")
        progress = terminal_progress(mine)
        if progress is not None:  # a full-task baseline: its reward is each episode's progress
            axis.plot(
                spent, progress, marker=".", linestyle=":",
                label=f"{contract}: terminal progress of each training episode",
            )  # fmt: skip
    curve = curve or []
    for contract in sorted({name for point in curve for name in point.results}):
        points = [point for point in curve if contract in point.results]
        budget = [point.checkpoint.budget_spent_s / 60.0 for point in points]
        results = [point.results[contract] for point in points]
        rate = np.array([result.success_rate for result in results])
        bounds = np.array([wilson_interval(r.successes, r.attempts) for r in results])  # (n, 2)
        line = axis.errorbar(
            budget, rate, yerr=np.abs(bounds.T - rate), marker="o", capsize=3, zorder=3,
            label=f"{contract}: held-out, no noise ({results[0].attempts}+ attempts per point)",
        )  # fmt: skip
        retrained = [i for i, point in enumerate(points) if point.checkpoint.retrained]
        if retrained:
            axis.scatter(
                [budget[i] for i in retrained], rate[retrained], marker="D", s=60, zorder=4,
                color=line.lines[0].get_color(), edgecolors="black",
                label=f"{contract}: retrained candidate (deployed)",
            )  # fmt: skip
    axis.set_xlabel("rollout budget spent (min of robot time)")
    axis.set_ylabel("local success rate (or progress)")
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3)
    if records or curve:  # no attempts yet: an empty plot without a legend
        axis.legend(loc="best", fontsize=8)
    figure.tight_layout()
    return save_figure(figure, run_dir / "learning_curve.png")
