"""The held-out learning curve: local success of a run's checkpoints, on the same seeds.

    parts eval --local [--run RUN] [--attempts 40] [--checkpoints all|current|NAME,...]
                       [--constant right.gripper=-0.25]

A run's training attempts carry exploration noise, so their success rate is not the
residual's. This measures the residual each checkpoint holds the way `parts train
--eval-attempts` does at the end (`evaluate_local`: held-out seeds from 900000, restaging
practice, no noise, nothing learned, nothing charged), and the zero residual on the same
seeds as the point at budget 0, so every point is paired with the base's. Checkpoints are
shared out among worker processes, one core each; an evaluation is a function of its seeds
alone, so the number of workers changes nothing but the wall-clock. `--constant` adds a fixed
residual on the same seeds (`ConstantPoint`, not a point of the curve): what a checkpoint has to
beat for its learning to be worth the budget.

    runs/NAME/local_curve.json     {"attempts", "seed_start", "points": [...]}
    runs/NAME/learning_curve.png   the training curve with the held-out curve beside it
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from parts_cli.checkpoints import current_checkpoint, load_actor, read_config
from parts_cli.errors import InputError, Problem, damaged_file
from parts_cli.evaluation.episodes import EvalTarget
from parts_cli.evaluation.parallel import map_in_processes
from parts_cli.evaluation.stats import wilson_interval
from parts_cli.evaluation.targets import (
    SessionFactory,
    is_baseline_dir,
    is_baseline_target,
    run_target,
)
from parts_cli.human import OperatorStop
from parts_cli.replay import AttemptRecord
from parts_cli.rollout.local_eval import HELD_OUT_SEED_BASE, LocalResult, evaluate_local
from parts_cli.rollout.session import Session
from parts_cli.runs import (
    RUN_FILE_HINT,
    read_history,
    read_run_json,
    read_run_model,
    run_contract_names,
)
from parts_cli.writes import write_json

BASE = "base"  # the zero residual's point (budget 0)
_BASELINE_RUN = "a full-task baseline run has no bottleneck attempts to evaluate locally"


@dataclass(frozen=True)
class CheckpointInfo:
    """One point of the curve: a checkpoint folder, or `base` for the zero residual."""

    name: str
    budget_spent_s: float
    attempts: int | None  # training attempts when it was saved (None: not recorded)
    retrained: bool = False  # a retraining's selected candidate (trained offline)


@dataclass
class CurvePoint:
    checkpoint: CheckpointInfo
    results: dict[str, LocalResult]  # per contract

    def to_json(self) -> dict[str, Any]:
        contracts = {}
        for name, result in self.results.items():
            contracts[name] = {
                **result.to_json(),
                "success_rate_ci95": list(wilson_interval(result.successes, result.attempts)),
            }
        return {
            "checkpoint": self.checkpoint.name,
            "budget_spent_s": self.checkpoint.budget_spent_s,
            "attempts_trained": self.checkpoint.attempts,
            "retrained": self.checkpoint.retrained,
            "contracts": contracts,
        }

    @classmethod
    def from_json(cls, point: dict[str, Any]) -> CurvePoint:
        """The point `to_json` wrote (KeyError, TypeError, ValueError where it is not one)."""
        attempts = point.get("attempts_trained")
        checkpoint = CheckpointInfo(
            str(point["checkpoint"]), float(point["budget_spent_s"]),
            None if attempts is None else int(attempts), bool(point.get("retrained", False)),
        )  # fmt: skip
        rows = point["contracts"].items()
        return cls(checkpoint, {str(name): LocalResult.from_json(row) for name, row in rows})


def read_local_curve(run_dir: Path) -> list[CurvePoint]:
    """The held-out curve `local_curve` wrote into the run (none before one ran), so that a
    re-plotted learning_curve.png keeps it. A damaged file is an input error naming it."""
    path = run_dir / "local_curve.json"
    if not path.exists():
        return []
    saved = read_run_json(path, "the run's held-out curve", shape=dict)
    try:
        return [CurvePoint.from_json(point) for point in saved["points"]]
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        found = ValueError(f"missing {error}") if isinstance(error, KeyError) else error
        hint = "delete it (`parts eval --local` writes it again)"
        raise damaged_file(path, found, "the run's held-out curve is damaged", hint) from None


@dataclass
class ConstantPoint:
    """A fixed residual (contract -> coordinate -> value) on the curve's held-out seeds."""

    residual: dict[str, dict[str, float]]
    results: dict[str, LocalResult]  # per contract

    @property
    def label(self) -> str:
        values = [f"{c} {v:+g}" for per in self.residual.values() for c, v in per.items()]
        return "constant " + ", ".join(values)

    def to_json(self) -> dict[str, Any]:
        return {
            "residual": self.residual,
            "contracts": {name: result.to_json() for name, result in self.results.items()},
        }


def constant_specs(
    run_dir: Path, specs: list[str], session_factory: SessionFactory | None = None
) -> tuple[Session, dict[str, dict[str, float]]]:
    """The run's session and its contracts' fixed residual for `COORD=VALUE` specs
    (InputError before any episode for a spec no contract accepts)."""
    from parts_cli.rollout.dry_run import constant_residuals

    session = run_target(run_dir, session_factory).session
    return session, constant_residuals(session, specs)


def constant_point(
    session: Session, residual: dict[str, dict[str, float]], attempts: int
) -> ConstantPoint:
    """Held-out local success of the fixed residual, on the seeds every checkpoint gets."""
    from parts_cli.rollout.dry_run import constant_actors

    actors = constant_actors(session, residual)
    return ConstantPoint(residual, evaluate_local(session, actors, attempts))


def run_checkpoints(run_dir: Path) -> list[CheckpointInfo]:
    """The base point, then every complete checkpoint of the run in budget order."""
    names = run_contract_names(run_dir)
    retrained = _retrained_checkpoints(run_dir)
    points = []
    for folder in sorted((run_dir / "checkpoints").glob("*")):
        if folder.name.startswith(".") or not folder.is_dir():
            continue  # `current`, a half-written `.tmp-*`; a complete one has its config
        config = read_config(folder / names[0])
        try:
            if folder.name in retrained:  # trained offline on the replay of the attempts before it
                budget, attempts = retrained[folder.name]
            else:
                budget, attempts = float(config.get("budget_spent_s", 0.0)), config.get("attempts")
        except (TypeError, ValueError) as error:
            hint = "evaluate the other checkpoints by name"
            path = folder / names[0] / "config.json"
            raise damaged_file(path, error, "a damaged checkpoint file", hint) from None
        points.append(CheckpointInfo(folder.name, budget, attempts, folder.name in retrained))
    # In budget order; at one budget, a retraining comes after the online checkpoint it followed.
    points.sort(key=lambda p: (p.budget_spent_s, p.attempts or 0, p.retrained))
    return [CheckpointInfo(BASE, 0.0, 0), *points]


def _retrained_checkpoints(run_dir: Path) -> dict[str, tuple[float, int | None]]:
    """Checkpoint -> (budget, attempts) of each retraining's selected candidate in history.json."""
    retrained: dict[str, tuple[float, int | None]] = {}
    attempts_so_far: int | None = None
    try:
        for phase in read_history(run_dir):
            if phase.get("kind") == "online":
                attempts_so_far = phase.get("attempts", attempts_so_far)
            elif phase.get("kind") == "retrain" and "checkpoint" in phase:
                budget = float(phase.get("budget_spent_s", 0.0))
                retrained[str(phase["checkpoint"])] = (budget, attempts_so_far)
    except (TypeError, ValueError) as error:
        path = run_dir / "history.json"
        raise damaged_file(path, error, "the run's history is damaged", RUN_FILE_HINT) from None
    return retrained


def select_checkpoints(run_dir: Path, spec: str) -> list[CheckpointInfo]:
    """`all`, `current` (the base and the current checkpoint) or a comma-separated list; the
    run's files are read and checked here, before any episode or write."""
    from parts_cli.learner.online import TrainConfig

    read_run_model(run_dir / "config.json", TrainConfig)
    if is_baseline_dir(run_dir):
        raise InputError(f"{run_dir}: {_BASELINE_RUN}")
    available = run_checkpoints(run_dir)
    if spec == "all":
        return available
    by_name = {point.name: point for point in available}
    if spec == "current":
        current = current_checkpoint(run_dir)
        if current is None:
            raise InputError(f"{run_dir}: no checkpoint to evaluate (train it first)")
        return [by_name[BASE], by_name[current.name]]
    wanted = [name.strip() for name in spec.split(",") if name.strip()]
    unknown = [name for name in wanted if name not in by_name]
    if unknown or not wanted:
        raise InputError(
            "--checkpoints: no such checkpoint",
            [
                Problem(
                    what=", ".join(unknown) or "(empty)",
                    where=str(run_dir / "checkpoints"),
                    hint=f"known: all, current, {', '.join(by_name)}",
                )
            ],
        )
    return [point for point in available if point.name in wanted]


def local_curve(
    run_dir: Path,
    checkpoints: Sequence[CheckpointInfo],
    attempts: int,
    workers: int = 1,
    session_factory: SessionFactory | None = None,
    on_point: Callable[[CurvePoint], None] | None = None,
    target: EvalTarget | None = None,
) -> list[CurvePoint]:
    """Each checkpoint's held-out local success (in `checkpoints` order); written and plotted.
    `target`: the run's, already opened (default: `run_target` opens it).

    A stop asked by the robot's operator ends it at the next safe point (`evaluate_local`):
    the points finished are written and plotted as the curve, the one in progress dropped,
    and `OperatorStop` says so."""
    from parts_cli.learner.curation import read_run_replay

    if target is None:  # checks the run folder and its checkpoints
        target = run_target(run_dir, session_factory)
    if is_baseline_target(target):
        raise InputError(f"{run_dir}: {_BASELINE_RUN}")
    # Everything read and checked before any episode, so that nothing is written on bad input.
    # Read only: a run still training may be writing its next attempt's temporary file.
    records = read_run_replay(run_dir, [contract.name for contract in target.session.contracts])
    for point in checkpoints:
        if point.name != BASE:
            for contract in target.session.contracts:
                load_actor(run_dir, contract.name, run_dir / "checkpoints" / point.name)
    if workers > 1 and target.recipe is not None and len(checkpoints) > 1:
        results = _in_workers(run_dir, checkpoints, attempts, workers, on_point)
    else:
        results = []
        for point in checkpoints:
            try:
                evaluated = _evaluate(target.session, run_dir, point, attempts)
            except OperatorStop as stop:
                kept = f"{len(results)} of {len(checkpoints)} points finished"
                if results:
                    _save(run_dir, attempts, results, records)
                    kept += f", written to {run_dir / 'local_curve.json'}"
                raise OperatorStop(f"{stop.message} at {point.name}: {kept}") from None
            curve_point = CurvePoint(point, evaluated)
            if on_point is not None:
                on_point(curve_point)
            results.append(curve_point)
    _save(run_dir, attempts, results, records)
    return results


def _save(
    run_dir: Path, attempts: int, results: list[CurvePoint], records: list[AttemptRecord]
) -> None:
    """local_curve.json and the learning-curve chart with the held-out curve beside it."""
    from parts_cli.learner.metrics import plot_learning_curve

    write_json(
        run_dir / "local_curve.json",
        {
            "attempts": attempts,
            "seed_start": HELD_OUT_SEED_BASE,
            "points": [point.to_json() for point in results],
        },
    )
    plot_learning_curve(run_dir, records, curve=results)


def _evaluate(
    session: Session, run_dir: Path, point: CheckpointInfo, attempts: int
) -> dict[str, LocalResult]:
    if point.name == BASE:
        return evaluate_local(session, None, attempts)
    folder = run_dir / "checkpoints" / point.name
    actors = {
        contract.name: load_actor(run_dir, contract.name, folder).eval()
        for contract in session.contracts
    }
    return evaluate_local(session, actors, attempts)


def _in_workers(
    run_dir: Path,
    checkpoints: Sequence[CheckpointInfo],
    attempts: int,
    workers: int,
    on_point: Callable[[CurvePoint], None] | None,
) -> list[CurvePoint]:
    def point_of(index: int, rows: dict[str, dict[str, Any]]) -> CurvePoint:
        results = {name: LocalResult.from_json(row) for name, row in rows.items()}
        return CurvePoint(checkpoints[index], results)

    def finished(index: int, rows: dict[str, dict[str, Any]]) -> None:
        if on_point is not None:
            on_point(point_of(index, rows))

    jobs = [(str(run_dir.resolve()), point, attempts) for point in checkpoints]
    rows = map_in_processes(_worker_point, jobs, workers, finished, "a local-evaluation")
    return [point_of(index, row) for index, row in enumerate(rows)]


_SESSIONS: dict[str, Session] = {}  # per worker process: the run's session, built once


def _worker_point(run_dir: str, point: CheckpointInfo, attempts: int) -> dict[str, Any]:
    if run_dir not in _SESSIONS:
        _SESSIONS[run_dir] = run_target(Path(run_dir)).session
    results = _evaluate(_SESSIONS[run_dir], Path(run_dir), point, attempts)
    return {name: result.to_json() for name, result in results.items()}
