"""Starting and resuming a training run folder (what `parts train` calls).

new run:  runs/NAME/ with config.json, contracts/ (YAML + resolved JSON), programs/,
          state.json (budget ledger), then an online phase
--resume: the same folder; its own copies of the contracts and programs; every recorded
          attempt and the current checkpoint reloaded; the budget total kept, or set anew
          (never below what is spent)
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from parts_cli.errors import InputError, Problem
from parts_cli.learner.online import OnlineTrainer, TrainConfig
from parts_cli.replay import ReplayStore
from parts_cli.rollout.session import Session, open_session
from parts_cli.runs import (
    BudgetLedger,
    check_new_run,
    create_run,
    read_run_model,
    resolve_run,
    run_contract_names,
)
from parts_cli.writes import write_json

SessionFactory = Callable[..., Session]


def start_run(
    config: TrainConfig,
    runs_root: Path,
    name: str | None,
    session_factory: SessionFactory = open_session,
) -> OnlineTrainer:
    """A new run folder and its trainer (nothing is written before the inputs are checked)."""
    name = check_new_run(runs_root, name)
    session = session_factory(
        [Path(p) for p in config.contracts], config.backend, config.base_policy, config.seed
    )
    run_dir = create_run(runs_root, name)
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
    # config.json last: a folder without it (killed while being set up) is not a run.
    write_json(run_dir / "config.json", config.model_dump(mode="json"))
    return OnlineTrainer(run_dir, config, session, ledger)


def resume_run(
    runs_root: Path,
    run: str | None,
    budget_s: float | None,
    session_factory: SessionFactory = open_session,
) -> OnlineTrainer:
    """The trainer of an existing run, continuing where it stopped (or was killed)."""
    run_dir = resolve_run(runs_root, run)
    # Every file of the run read and checked before anything is written into it.
    config = read_run_model(run_dir / "config.json", TrainConfig)
    names = run_contract_names(run_dir)
    contract_files = [run_dir / "contracts" / f"{name}.yaml" for name in names]
    ledger = BudgetLedger.load(run_dir / "state.json")
    ledger.spent_s = budget_spent(run_dir)
    if budget_s is not None:
        if budget_s < ledger.spent_s:
            problem = Problem(
                what=f"{budget_s:g} s is less than the {ledger.spent_s:.1f} s already spent",
                where="--budget",
                hint=f"give at least {ledger.spent_s / 60:.1f}m",
            )
            raise InputError("the new budget is below what the run has spent", [problem])
        ledger.total_s = budget_s
        config = config.model_copy(update={"budget_s": budget_s})
    session = session_factory(
        contract_files,
        config.backend,
        config.base_policy,
        config.seed,
        program_paths=[run_dir / "programs" / f"{name}.yaml" for name in names],
    )
    # Built first: it reads and checks every attempt, the history and the current checkpoint (a
    # damaged one is refused, never replaced by fresh networks), so bad input changes nothing.
    trainer = OnlineTrainer(run_dir, config, session, ledger)
    if budget_s is not None:
        write_json(run_dir / "config.json", config.model_dump(mode="json"))
    ledger.save()
    _remove_partial_writes(run_dir)
    return trainer


def budget_spent(run_dir: Path) -> float:
    """The rollout budget a run has spent: its ledger's figure, or the one recorded with its last
    attempt where a kill -9 left the ledger behind."""
    names = run_contract_names(run_dir)
    spent = BudgetLedger.load(run_dir / "state.json").spent_s
    for name in names:
        for record in ReplayStore(run_dir / "replay" / name).load():
            spent = max(spent, float(record.meta.get("budget_spent_s", 0.0)))
    return spent


def _remove_partial_writes(run_dir: Path) -> None:
    """Drop what a kill -9 left half-written anywhere in the run folder (checkpoints, state.json,
    history, a retraining): every atomic writer stages into a `.tmp-*` sibling first."""
    for temp in sorted(run_dir.rglob(".tmp-*"), reverse=True):
        shutil.rmtree(temp, ignore_errors=True) if temp.is_dir() else temp.unlink(missing_ok=True)
