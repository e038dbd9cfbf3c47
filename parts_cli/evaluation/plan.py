"""From `parts eval`'s arguments to what is evaluated, on which seeds, written where."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from parts_cli.errors import InputError, Problem
from parts_cli.evaluation.episodes import EvalTarget, parse_seeds
from parts_cli.evaluation.targets import (
    base_target,
    baseline_base_session,
    is_baseline_target,
    run_base_policy,
    run_target,
    task_contract_paths,
    unique_names,
)
from parts_cli.rollout.session import RobotLinks, open_session
from parts_cli.runs import resolve_run


@dataclass
class EvalPlan:
    targets: list[EvalTarget]  # the base first
    seeds: list[int]
    folder: Path
    links: RobotLinks = field(default_factory=RobotLinks)  # the targets' robots, shared in turn

    def close(self) -> None:
        """Close the targets' robots, each once (the end of the command)."""
        self.links.close()


def plan_evaluation(
    runs_root: Path,
    runs: Sequence[str],
    episodes: int,
    seeds: str | None,
    base_only: bool,
    task: str | None,
    contracts: Sequence[Path],
    backend: str,
    base_policy: str | None,
    out: Path | None,
    constants: Sequence[str] = (),
    offsets: Sequence[str] = (),
    robot_config: Path | None = None,
) -> EvalPlan:
    """Check every argument first (nothing runs or is written on bad input).

    `constants` (`COORD=VALUE`): also the base with that fixed residual, named `constant`,
    right after the base: the correction that needs no learning, on the same seeds.
    `offsets` (`COORD=VALUE`): also the base with its actions offset at every step, named
    `offset` (`policy.offset`), after it. `robot_config`: the limits a --base-only
    `module:Class` robot runs with (a run's robot runs with the one it was trained with).
    The targets' robots are opened once each (`RobotLinks`): the caller closes them with
    `EvalPlan.close()`; bad input closes the ones opened before it was found.
    """
    if base_only:
        if runs:
            raise InputError(
                "--base-only evaluates no run",
                [Problem(what="drop --run, or drop --base-only", where="--run")],
            )
        if task is None and not contracts:
            raise InputError(
                "--base-only needs --task (e.g. --task lego_sort)",
                [Problem(what="no task", where="--task")],
            )
    links = RobotLinks()  # runs trained on one robot (served, or in-process) share it
    try:
        if base_only:
            paths = list(contracts) or task_contract_paths(str(task))
            session = open_session(
                paths, backend, base_policy, 0, robot_config=robot_config, links=links
            )
            if task is not None and session.spec.name != task:
                raise InputError(
                    f"--contract: the contracts are of task {session.spec.name!r}, not {task!r}"
                )
            seed_list = parse_seeds(seeds, episodes, session.spec.name)
            folder = out or runs_root / f"eval-base-{session.spec.name}"
            base = base_target(session, base_policy=base_policy)
            fixed = [*_constant(base, constants), *_offset(base, offsets)]
            return EvalPlan([base, *fixed], seed_list, folder, links)
        targets, seed_list, folder = _run_targets(runs_root, runs, episodes, seeds, out, links)
        base = _runs_base(targets, links)
        fixed = [*_constant(base, constants), *_offset(base, offsets)]
        return EvalPlan([base, *fixed, *targets], seed_list, folder, links)
    except BaseException:
        links.close()
        raise


def _run_targets(
    runs_root: Path,
    runs: Sequence[str],
    episodes: int,
    seeds: str | None,
    out: Path | None,
    links: RobotLinks,
) -> tuple[list[EvalTarget], list[int], Path]:
    """Each run's target (its robot from `links`), the seeds, and the output folder."""
    run_dirs = (
        [resolve_run(runs_root, name) for name in runs] if runs else [resolve_run(runs_root, None)]
    )
    if len({d.resolve() for d in run_dirs}) != len(run_dirs):
        raise InputError("--run: a run is given twice")
    targets = [run_target(run_dir, links=links) for run_dir in run_dirs]
    tasks = sorted({target.session.spec.name for target in targets})
    if len(tasks) != 1:
        raise InputError(
            f"--run: the runs belong to several tasks ({', '.join(tasks)}); compare one task's runs"
        )
    seed_list = parse_seeds(seeds, episodes, tasks[0])
    unique_names(targets)
    return targets, seed_list, out or run_dirs[0] / "eval"


def _runs_base(targets: list[EvalTarget], links: RobotLinks) -> EvalTarget:
    """The base the runs are compared with: on the first PARTS run's session, passively."""
    parts_runs = [t for t in targets if not is_baseline_target(t)]
    if parts_runs:
        return base_target(
            parts_runs[0].session,
            [f"contracts of {parts_runs[0].name} run passively: zero residual"],
            parts_runs[0].base_policy,
        )
    # the base the runs started from (EXPO-FT's target runs the base it fine-tuned)
    run_dir = targets[0].run_dir
    assert run_dir is not None
    session = baseline_base_session(run_dir, targets[0].session.spec.name, links)
    return base_target(session, base_policy=run_base_policy(run_dir))


def _constant(base: EvalTarget, constants: Sequence[str]) -> list[EvalTarget]:
    """The `constant` target on the base's contracts, or none without `--constant`."""
    if not constants:
        return []
    from parts_cli.evaluation.targets import constant_target
    from parts_cli.rollout.dry_run import constant_residuals

    residual = constant_residuals(base.session, list(constants))
    return [constant_target(base.session, residual, _policy_option(base))]


def _offset(base: EvalTarget, offsets: Sequence[str]) -> list[EvalTarget]:
    """The `offset` target on the base's session, or none without `--offset`."""
    if not offsets:
        return []
    from parts_cli.evaluation.targets import offset_target
    from parts_cli.policy.offset import parse_offsets

    values = parse_offsets(base.session.spec, offsets)
    return [offset_target(base.session, values, _policy_option(base))]


def _policy_option(target: EvalTarget) -> str | None:
    """The --base-policy a target ran with (None: the shipped one)."""
    return None if target.base_policy == "shipped" else target.base_policy
