"""What `parts eval` evaluates: the base once, and each run folder's current residuals.

A run's name in the results follows what it is: a baseline run (its `baseline.json`)
is `full_task_rl`, `full_task_rl_masked`, `dsrl`, `rlt` or `expo_ft` (which deploys the base
policy it fine-tuned, from its checkpoint, and EXPO's choice among its samples by the critic); a PARTS run whose history has a retraining is
`parts`, one without is `parts_no_retrain` (the ablation). Two runs of the same kind get
the run folder's name as a suffix. The base runs with the contracts of the first PARTS
run (or the task's own contracts), passively: a zero residual, attempts counted.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

from parts_cli.checkpoints import check_owner, current_checkpoint, load_actor, load_critic
from parts_cli.contract.models import Contract
from parts_cli.errors import InputError, Problem, damaged_file
from parts_cli.evaluation.episodes import CONSTANT_POLICY, EvalTarget
from parts_cli.evaluation.parallel import TargetRecipe
from parts_cli.learner.backbone import TUNED_BASE, tuned_base_policy
from parts_cli.policy.edit_choice import EditChoice
from parts_cli.rollout.session import RobotLinks, Session, open_session
from parts_cli.runs import (
    RUN_FILE_HINT,
    read_history,
    read_run_json,
    read_run_model,
    run_contract_names,
)

SessionFactory = Callable[..., Session]
BASELINE_FILE = "baseline.json"  # written by parts_cli.baselines into a baseline run's folder
SOURCE_CONTRACT = "source_contract.yaml"  # beside it: the PARTS contract it was built from


def baseline_field(run_dir: Path, key: str) -> object:
    """A field of the run's baseline file (a damaged file, or one without `key`, is named)."""
    path = run_dir / BASELINE_FILE
    recorded = read_run_json(path, "the run's baseline description", shape=dict)
    if key not in recorded:
        raise damaged_file(path, KeyError(key), f"the baseline file has no {key!r}", RUN_FILE_HINT)
    return recorded[key]


def expo_candidates(run_dir: Path) -> int | None:
    """K, the base samples an EXPO-FT run chooses among by Q per query (its baseline.json's
    `candidates`); None for a run made before the choice (its critic does not see A-bar)."""
    path = run_dir / BASELINE_FILE
    recorded = read_run_json(path, "the run's baseline description", shape=dict)
    value = recorded.get("candidates")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        found = ValueError(f"'candidates' is {value!r}, not a positive integer")
        raise damaged_file(path, found, "the baseline file is damaged", RUN_FILE_HINT)
    return value


def is_baseline_dir(run_dir: Path) -> bool:
    """A baseline run's folder (its `baseline.json`)."""
    return (run_dir / BASELINE_FILE).is_file()


def is_baseline_target(target: EvalTarget) -> bool:
    """A baseline run's target (its residual is not a bottleneck's: no passive base, no local)."""
    return target.run_dir is not None and is_baseline_dir(target.run_dir)


def run_kind(run_dir: Path) -> str:
    """parts, parts_no_retrain, or a baseline's name (full_task_rl[_masked], dsrl, rlt, expo_ft)."""
    if is_baseline_dir(run_dir):
        return str(baseline_field(run_dir, "name"))
    history = read_history(run_dir)
    return (
        "parts" if any(phase.get("kind") == "retrain" for phase in history) else "parts_no_retrain"
    )


def run_target(
    run_dir: Path,
    session_factory: SessionFactory | None = None,
    checkpoint: Path | None = None,
    links: RobotLinks | None = None,
) -> EvalTarget:
    """The run's own contracts, programs and base policy, with the residual actors of
    `checkpoint` (default: the one `checkpoints/current` names now); a served robot already
    linked in `links` (another target's) is shared.

    Its recipe names that checkpoint folder, so that workers load exactly what this target
    reports and fingerprints, even when training moves `current` on meanwhile.
    """
    from parts_cli.learner.online import TrainConfig, robot_config_option

    for needed in ("config.json", "contracts/order.json"):
        if not (run_dir / needed).is_file():
            raise InputError(f"{run_dir}: not a run folder of this version (no {needed})")
    config = read_run_model(run_dir / "config.json", TrainConfig)
    names = run_contract_names(run_dir)
    if checkpoint is None:  # what a killed retraining chose is what this run deploys
        from parts_cli.learner.retrain import complete_selections_if_free

        complete_selections_if_free(run_dir, "parts eval completing a retraining's choice")
        checkpoint = current_checkpoint(run_dir)
    if checkpoint is None:
        raise InputError(
            f"{run_dir}: no checkpoint to evaluate",
            [
                Problem(
                    what="checkpoints/current is missing", where=str(run_dir), hint="train it first"
                )
            ],
        )
    factory: SessionFactory = session_factory or open_session
    if is_baseline_dir(run_dir):  # the whole-episode programs, not generated ones
        factory = _with_baseline_programs(factory)
    options: dict[str, object] = {**robot_config_option(config, run_dir)}
    if links is not None:
        options["links"] = links
    session = factory(
        [run_dir / "contracts" / f"{name}.yaml" for name in names],
        config.backend,
        config.base_policy,
        config.seed,
        program_paths=[run_dir / "programs" / f"{name}.yaml" for name in names],
        **options,
    )
    _check_checkpoint(checkpoint, session.contracts)
    actors = {name: load_actor(run_dir, name, checkpoint) for name in names}
    base_policy = config.base_policy or "shipped"
    kind = run_kind(run_dir)
    tuned = tuned_base_policy(checkpoint, session.spec, config.seed, required=kind == "expo_ft")
    notes = []
    if tuned is not None:  # EXPO-FT deploys the base it fine-tuned with its residual
        session = dataclasses.replace(session, base_policy=tuned)
        base_policy = str(checkpoint / TUNED_BASE)
    candidates = expo_candidates(run_dir) if kind == "expo_ft" else None
    if candidates is not None:  # and chooses among its samples by the critic, as it trained
        (name,) = names
        critic = load_critic(run_dir, name, checkpoint)
        choice = EditChoice(session.base_policy, actors[name], critic, candidates, config.seed)
        session = dataclasses.replace(session, base_policy=choice)
        notes.append(f"EXPO's choice by Q among {candidates} edited samples of the base")
    rebuildable = session_factory in (None, open_session) and config.backend == "sim"
    return EvalTarget(
        kind,
        session,
        actors,
        run_dir,
        checkpoint.name,
        base_policy,
        notes=notes,
        recipe=_run_recipe(run_dir, checkpoint) if rebuildable else None,
    )


def run_base_policy(run_dir: Path) -> str | None:
    """The base-policy checkpoint a run started from (None: the shipped one)."""
    from parts_cli.learner.online import TrainConfig

    return read_run_model(run_dir / "config.json", TrainConfig).base_policy


def baseline_base_session(run_dir: Path, task: str, links: RobotLinks | None = None) -> Session:
    """The base a baseline run is compared with: the policy it started from, on its backend
    (shared from `links` where linked already), running its source contract passively (a run
    without a copy of it: the task's contracts)."""
    from parts_cli.learner.online import TrainConfig, robot_config_option

    config = read_run_model(run_dir / "config.json", TrainConfig)
    source = run_dir / SOURCE_CONTRACT
    paths = [source] if source.is_file() else task_contract_paths(task)
    robot_config = robot_config_option(config, run_dir).get("robot_config")
    return open_session(
        paths, config.backend, config.base_policy, 0, robot_config=robot_config, links=links
    )


def _run_recipe(run_dir: Path, checkpoint: Path) -> TargetRecipe:
    """The run folder and the exact checkpoint folder resolved here, never `current` again."""
    return TargetRecipe(run_dir=str(run_dir.resolve()), checkpoint=str(checkpoint.resolve()))


def _with_baseline_programs(factory: SessionFactory) -> SessionFactory:
    from parts_cli.baselines import with_baseline_programs

    def build(*args: object, **kwargs: object) -> Session:
        kwargs.pop("program_paths", None)
        return with_baseline_programs(factory(*args, **kwargs))

    return build


def _check_checkpoint(checkpoint: Path, contracts: Sequence[Contract]) -> None:
    """Every contract's checkpoint must be that contract's, of that task."""
    for contract in contracts:
        folder = checkpoint / contract.name
        if not (folder / "config.json").is_file():
            raise InputError(f"{checkpoint}: no checkpoint of contract {contract.name!r}")
        check_owner(folder, contract)


def unique_names(targets: list[EvalTarget]) -> None:
    """Where runs have the same kind, suffix each with the fewest trailing parts of its folder's
    path that tell them apart (`parts_s0`, else `benchA_parts_s0`), in place: two results
    under one name would share a journal and overwrite each other in the report."""
    kinds = [target.name for target in targets]
    for kind in set(kinds):
        group = [t for t in targets if t.name == kind and t.run_dir is not None]
        if len(group) < 2:
            continue
        paths = [t.run_dir.resolve().parts for t in group if t.run_dir is not None]
        for depth in range(1, max(len(parts) for parts in paths) + 1):
            names = [f"{kind}_{'_'.join(parts[-depth:])}" for parts in paths]
            if len(set(names)) == len(names):
                break
        for target, name in zip(group, names, strict=True):
            target.name = name
    names = [target.name for target in targets]
    clash = sorted({name for name in names if names.count(name) > 1})
    if clash:
        raise InputError(f"--run: two results would be named {clash[0]!r}; give each run once")


# The contracts that ship with the repo (a source checkout or an editable install), for a
# `parts eval --base-only` or `parts bench` run from a folder whose own `contracts/` has none
SHIPPED_CONTRACTS = Path(__file__).resolve().parents[2] / "contracts"


def task_contract_paths(task: str, folders: Sequence[Path] | None = None) -> list[Path]:
    """The task's contracts: every `*.yaml` whose `task` is `task` in the first of `folders`
    that has any; by default `contracts/` of the current folder (a user's project), else the
    repo's own (`SHIPPED_CONTRACTS`)."""
    from parts_cli.tasks import get_task_spec

    get_task_spec(task)  # an unknown task is named as such, not as a task without contracts
    folders = folders or [Path("contracts"), SHIPPED_CONTRACTS]
    for folder in folders:
        paths = [path for path in sorted(folder.glob("*.yaml")) if _contract_task(path) == task]
        if paths:
            return paths
    searched = " or ".join(f"{folder}/" for folder in folders)
    raise InputError(
        f"no contract of task {task!r} in {searched}: --base-only counts the bottleneck "
        "attempts of the task's contracts (pass --contract FILE)"
    )


def default_contract(path: Path) -> Path:
    """A command's default contract `contracts/NAME.yaml`: the current folder's where it has
    one (a user's project), else the repo's own (`SHIPPED_CONTRACTS`), else `path` as given (so
    that the missing file is named as the user would look for it)."""
    shipped = SHIPPED_CONTRACTS / path.name
    return path if path.exists() or not shipped.exists() else shipped


def _contract_task(path: Path) -> object:
    """The `task` of a contract file (None where it is unreadable or not a contract)."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return None
    return data.get("task") if isinstance(data, dict) else None


def constant_target(
    session: Session, residual: dict[str, dict[str, float]], base_policy: str | None = None
) -> EvalTarget:
    """The base with a fixed residual (contract -> coordinate -> value, from
    `rollout.dry_run.constant_residuals`) switched in at every entry: no learning, no budget."""
    from parts_cli.rollout.dry_run import constant_actors

    values = [(c, coord, float(v)) for c, per in residual.items() for coord, v in per.items()]
    spec = ", ".join(f"{contract} {coord} {value:+g}" for contract, coord, value in values)
    return EvalTarget(
        CONSTANT_POLICY,
        session,
        constant_actors(session, residual),
        notes=[f"a fixed residual, no learning: {spec}"],
        base_policy=base_policy or "shipped",
        recipe=_session_recipe(session, base_policy, tuple(values)),
    )


def offset_target(
    session: Session, offsets: dict[str, float], base_policy: str | None = None
) -> EvalTarget:
    """The base with fixed `offsets` on its actions at every step (`policy.offset`), the
    contracts passive: the correction that ignores what the policy is doing."""
    from parts_cli.policy.offset import OFFSET_POLICY, OffsetPolicy, describe_offsets

    shifted = dataclasses.replace(
        session, base_policy=OffsetPolicy(session.base_policy, session.spec, offsets)
    )
    recipe = _session_recipe(session, base_policy)
    return EvalTarget(
        OFFSET_POLICY,
        shifted,
        None,
        notes=[f"the base's actions offset at every step: {describe_offsets(offsets)}"],
        base_policy=base_policy or "shipped",
        recipe=None
        if recipe is None
        else dataclasses.replace(recipe, offsets=tuple(offsets.items())),
    )


def base_target(
    session: Session, notes: list[str] | None = None, base_policy: str | None = None
) -> EvalTarget:
    notes = notes or ["contracts run passively: zero residual"]
    recipe = _session_recipe(session, base_policy)
    return EvalTarget(
        "base", session, None, notes=notes, base_policy=base_policy or "shipped", recipe=recipe
    )


def _session_recipe(
    session: Session, base_policy: str | None, constants: tuple[tuple[str, str, float], ...] = ()
) -> TargetRecipe | None:
    """How a worker reopens this sim session (None for other backends: serial only)."""
    opened = session.opened_with
    if opened is None or opened.backend != "sim":
        return None
    return TargetRecipe(session=opened, base_policy=base_policy, constants=constants)
