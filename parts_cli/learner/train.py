"""Starting and resuming a training run folder (what `parts train` calls).

new run:  runs/NAME/ with config.json, contracts/ (YAML + resolved JSON), programs/,
          state.json (budget ledger), robot_config.yaml (a copy of --robot-config's file),
          then an online phase
--resume: the same folder; its own copies of the contracts, programs and robot configuration;
          every recorded attempt and the current checkpoint reloaded; the budget total kept, or
          set anew (never below what is spent)
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from pathlib import Path

from parts_cli.errors import InputError, Problem
from parts_cli.learner.curation import read_online_replay
from parts_cli.learner.online import OnlineTrainer, TrainConfig, robot_config_option
from parts_cli.learner.retrain import complete_selections
from parts_cli.rollout.session import Session, open_session
from parts_cli.runs import (
    BUDGET_TOLERANCE_S,
    RUN_ROBOT_CONFIG,
    BudgetLedger,
    RunLock,
    check_new_run,
    create_run,
    finish_set_up,
    read_run_model,
    resolve_run,
    run_contract_names,
)
from parts_cli.writes import write_atomic, write_json

SessionFactory = Callable[..., Session]


def start_run(
    config: TrainConfig,
    runs_root: Path,
    name: str | None,
    session_factory: SessionFactory = open_session,
    extra_files: Mapping[str, object] | None = None,
) -> OnlineTrainer:
    """A new run folder and its trainer (nothing is written before the inputs are checked). The
    trainer holds the run's lock from the folder's making (see `OnlineTrainer.run`).
    `extra_files` (name -> text, or JSON) are written with the rest, before config.json."""
    name = check_new_run(runs_root, name)
    robot_config = _read_robot_config(config)  # the bytes the session's guard is built from
    session = session_factory(
        [Path(p) for p in config.contracts],
        config.backend,
        config.base_policy,
        config.seed,
        **robot_config_option(config),
    )
    if robot_config is not None and _read_robot_config(config) != robot_config:
        session.backend.close()
        raise InputError(
            f"--robot-config {config.robot_config}: the file changed while the run was starting",
            [Problem(what="edited meanwhile", where="--robot-config", hint="start the run again")],
        )
    files = dict(extra_files or {})
    if robot_config is not None:  # the run's own copy: resume and evaluation apply it
        files[RUN_ROBOT_CONFIG] = robot_config
    run_dir = create_run(runs_root, name)
    lock = RunLock(run_dir, "training", join=True)
    try:
        ledger = _set_up(run_dir, config, session, files)
        return OnlineTrainer(run_dir, config, session, ledger, lock)
    except BaseException:
        lock.release()
        raise


def _read_robot_config(config: TrainConfig) -> bytes | None:
    """The --robot-config file's bytes (None without one, or where it cannot be read: the
    session's loader then says why)."""
    if config.robot_config is None:
        return None
    try:
        return Path(config.robot_config).read_bytes()
    except OSError:
        return None


def _set_up(
    run_dir: Path, config: TrainConfig, session: Session, extra_files: Mapping[str, object]
) -> BudgetLedger:
    """The new run's contracts, programs, ledger, extra files and, last, config.json (a folder
    without it, killed while being set up, is not a run)."""
    for path, contract in zip(config.contracts, session.contracts, strict=True):
        (run_dir / "contracts").mkdir(exist_ok=True)
        shutil.copyfile(path, run_dir / "contracts" / f"{contract.name}.yaml")
        write_json(
            run_dir / "contracts" / f"{contract.name}.json", contract.model_dump(mode="json")
        )
    write_json(
        run_dir / "contracts" / "order.json", [contract.name for contract in session.contracts]
    )
    copy_to = getattr(session.programs, "copy_to", None)
    if copy_to is not None:
        copy_to(run_dir)
    ledger = BudgetLedger(run_dir / "state.json", config.budget_s)
    ledger.save()
    for file_name, content in extra_files.items():
        if isinstance(content, str | bytes):  # as it is (a YAML file), anything else as JSON
            write_atomic(run_dir / file_name, content)
        else:
            write_json(run_dir / file_name, content)
    write_json(run_dir / "config.json", config.model_dump(mode="json"))
    finish_set_up(run_dir)
    return ledger


def resume_run(
    runs_root: Path,
    run: str | None,
    budget_s: float | None,
    session_factory: SessionFactory = open_session,
) -> OnlineTrainer:
    """The trainer of an existing run, continuing where it stopped (or was killed).

    The run's lock is taken first, before anything is read, cleaned or rewritten: a second
    process in the folder is refused having touched nothing. The trainer keeps it.
    """
    run_dir = resolve_run(runs_root, run)
    lock = RunLock(run_dir, "training", join=True)
    try:
        complete_selections(run_dir)  # a retraining's choice recorded, then killed: applied
        return _resumed(run_dir, budget_s, session_factory, lock)
    except BaseException:
        lock.release()
        raise


def _resumed(
    run_dir: Path, budget_s: float | None, session_factory: SessionFactory, lock: RunLock
) -> OnlineTrainer:
    # Every file of the run read and checked before anything is written into it.
    config = read_run_model(run_dir / "config.json", TrainConfig)
    names = run_contract_names(run_dir)
    contract_files = [run_dir / "contracts" / f"{name}.yaml" for name in names]
    ledger = BudgetLedger.load(run_dir / "state.json")
    ledger.spent_s, ledger.episodes = recorded_ledger(run_dir, config.seed)
    if budget_s is not None:
        if budget_s < ledger.spent_s - BUDGET_TOLERANCE_S:  # "45s" on a spent 45 s: no refusal
            problem = Problem(
                what=f"{budget_s:g} s is less than the {ledger.spent_s:.1f} s already spent",
                where="--budget",
                hint=f"give at least {ledger.spent_s / 60:.1f}m",
            )
            raise InputError("the new budget is below what the run has spent", [problem])
        ledger.total_s = budget_s
    recorded_total_s = config.budget_s
    # state.json's total is the one a resume charges against; config.json follows it, also where
    # a kill -9 came between the two writes below (the new total in one file only)
    config = config.model_copy(update={"budget_s": ledger.total_s})
    session = session_factory(
        contract_files,
        config.backend,
        config.base_policy,
        config.seed,
        program_paths=[run_dir / "programs" / f"{name}.yaml" for name in names],
        **robot_config_option(config, run_dir),
    )
    # Built first: it reads and checks every attempt, the history and the current checkpoint (a
    # damaged one is refused, never replaced by fresh networks), so bad input changes nothing.
    trainer = OnlineTrainer(run_dir, config, session, ledger, lock)
    ledger.save()  # first: from here on a new total counts, whatever comes of config.json
    if config.budget_s != recorded_total_s:
        write_json(run_dir / "config.json", config.model_dump(mode="json"))
    remove_partial_writes(run_dir)
    return trainer


def budget_spent(run_dir: Path) -> float:
    """The rollout budget a run has spent (see `recorded_ledger`)."""
    return recorded_ledger(run_dir, 0)[0]


def recorded_ledger(run_dir: Path, seed: int) -> tuple[float, int]:
    """The rollout budget a run of training seed `seed` has spent and the training episodes it
    has begun: its ledger's figures, or those recorded with its last attempt where a kill -9
    left the ledger behind (so that no budget is spent twice and no episode seed runs twice)."""
    from parts_cli.learner.online import EPISODE_SEED_BASE

    names = run_contract_names(run_dir)
    ledger = BudgetLedger.load(run_dir / "state.json")
    spent, episodes = ledger.spent_s, ledger.episodes
    first_seed = EPISODE_SEED_BASE + 10_000 * seed
    for name in names:  # read only: a live process's next attempt may be in flight
        for record in read_online_replay(run_dir / "replay" / name):
            spent = max(spent, float(record.meta.get("budget_spent_s", 0.0)))
            episode = int(record.meta.get("episode_seed", first_seed - 1)) - first_seed
            if 0 <= episode < 10_000:
                episodes = max(episodes, episode + 1)
    return spent, episodes


def remove_partial_writes(run_dir: Path) -> None:
    """Drop what a kill -9 left half-written in the run folder (checkpoints, state.json,
    history, a retraining): every atomic writer stages into a `.tmp-*` sibling first."""
    for temp in sorted(run_dir.rglob(".tmp-*"), reverse=True):
        if _written_elsewhere(run_dir, temp):
            continue
        shutil.rmtree(temp, ignore_errors=True) if temp.is_dir() else temp.unlink(missing_ok=True)


# Written beside a live run without its lock (`parts eval --local` only reads the run).
_UNLOCKED_WRITES = (".tmp-local_curve.json-", ".tmp-learning_curve.png-")


def _written_elsewhere(run_dir: Path, temp: Path) -> bool:
    """Whether `temp` may belong to a live process the run's lock does not keep out: `parts eval
    --local`'s files, or anything in a folder with a lock of its own (`eval/`)."""
    if temp.parent == run_dir and temp.name.startswith(_UNLOCKED_WRITES):
        return True
    inner = list(temp.relative_to(run_dir).parents)[:-1]  # eval/journal, eval (not the run)
    return any((run_dir / folder / ".lock").exists() for folder in inner)
