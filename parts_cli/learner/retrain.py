"""Success-reweighted retraining and redeployment (paper Sec. III-D), per bottleneck.

online replay D_k (read only) -> curate: D~_k = D_k^+ U Sample_rho(D_k^-)   (seeded)
  -> fresh actor and twin critics (a seed unlike the online networks')
  -> offline TD3+BC on D~_k; a candidate checkpoint every updates / N steps
  -> scores: offline losses on the curated attempts (or a held-out part); optionally local success
     from the task's natural entry states (robot time charged to the run's budget; the
     robot operator's stop ends it after the attempt in progress: the retraining is kept
     with the scores finished, and nothing is selected)
  -> selection (operator prompt, a candidate's number, or `best`: the highest Wilson lower
     bound of local success where scored, then the later candidate); a retraining
     left unselected (the operator's stop, an interrupted prompt) is selected later from its
     record (`retrain_record.load_retrain_result`), while it is still the run's latest step
  -> the choice is recorded in retrain.json (one atomic write: the decision), then applied:
     the chosen candidate becomes `checkpoints/current`, history.json gets a `retrain`
     phase (`apply_selection`; a choice killed before it is applied is finished first by the
     next `parts train --resume` or `parts retrain`, `complete_selections`); the next
     `parts train --resume` learns online from it and from D~_k plus whatever is recorded
     after it (`redeploy_records`)

The run's lock is held throughout (joining the CLI's), so neither runs beside `parts train`.

runs/NAME/retrain/r<k>/curated/<contract>/attempt_*.npz   D~_k (a replay of its own)
                       checkpoints/c<j>/<contract>/...     the candidates
                       retrain.json                        composition, scores, choice
"""

from __future__ import annotations

import copy
import os
import shlex
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from parts_cli.checkpoints import (
    check_owner,
    current_checkpoint,
    free_label,
    load_networks,
    save_checkpoint,
)
from parts_cli.contract.models import Contract, Learner
from parts_cli.errors import InputError, PartsRuntimeError, Problem, damaged_file
from parts_cli.evaluation.stats import wilson_interval
from parts_cli.human import OperatorStop
from parts_cli.learner.curation import (
    CuratedSet,
    check_rho,
    curate,
    read_online_replay,
    write_curated,
)
from parts_cli.learner.networks import make_networks
from parts_cli.learner.td3bc import (
    Networks,
    check_finite,
    critic_loss,
    td3bc_update,
    td_target,
)
from parts_cli.policy.residual import ResidualDims
from parts_cli.replay import AttemptRecord, ReplayBuffer, attempt_files, attempt_id_of
from parts_cli.runs import (
    RUN_FILE_HINT,
    BudgetLedger,
    RunLock,
    append_history,
    read_history,
    read_run_json,
    read_run_model,
    run_contract_names,
)
from parts_cli.writes import fsync_folder, fsync_tree, write_atomic, write_json

SELECTION_RULE = (
    "best = highest 95% Wilson lower bound of local success (where a local evaluation ran), "
    "then the later candidate (more offline updates)"
)


class NoSuccessError(InputError):
    """The run has no successful attempt: there is nothing to retrain on."""


class ScoringStopped(OperatorStop):
    """The robot's operator, or the run's rollout budget, stopped a candidate's local evaluation
    short of its attempts (`LocalScorer`)."""

    def __init__(self, message: str, charged_s: float) -> None:
        super().__init__(message)
        self.charged_s = charged_s  # robot seconds it used before the stop (charged to the run)


class RetrainConfig(BaseModel):
    """Settings of one retraining (recorded in retrain.json)."""

    model_config = ConfigDict(extra="forbid")

    rho: float = Field(ge=0.0, le=1.0, description="Fraction of failed attempts kept in D~_k.")
    candidates: int = Field(
        default=4, ge=1, description="Candidate checkpoints, evenly spaced over training."
    )
    updates: int = Field(
        default=2000, ge=1, description="Offline TD3+BC updates of the fresh networks."
    )
    local_eval: int = Field(
        default=0, ge=0, description="Attempts per bottleneck of local evaluation (0: none)."
    )
    seed: int | None = Field(
        default=None, description="Seeds curation and the fresh networks (default: from the run)."
    )
    holdout: float = Field(
        default=0.0,
        ge=0.0,
        lt=0.5,
        description="Fraction of the curated attempts held out of training to score the "
        "candidates' losses on; 0 (the paper's): every curated attempt trains, and the losses "
        "are on them.",
    )


@dataclass
class Candidate:
    """One scored candidate checkpoint (all bottlenecks)."""

    index: int  # j, from 1
    updates: int  # offline updates when it was taken
    folder: Path  # its checkpoint folder (under the retrain folder once committed)
    # contract -> offline scores (`bc_success` None: no successful held-out transition)
    scores: dict[str, dict[str, float | None]] = field(default_factory=dict)
    local: dict[str, tuple[int, int]] = field(
        default_factory=dict
    )  # contract -> (successes, attempts)

    def local_lower_bound(self) -> float | None:
        """The lowest Wilson lower bound of local success across bottlenecks (None: not scored)."""
        bounds = [wilson_interval(s, n)[0] for s, n in self.local.values() if n > 0]
        return min(bounds) if bounds else None

    def to_json(self) -> dict[str, Any]:
        local = {name: {"successes": s, "attempts": n, "wilson_low": wilson_interval(s, n)[0] if n else None}
                 for name, (s, n) in self.local.items()}  # fmt: skip
        return {"index": self.index, "updates": self.updates, "folder": self.folder.name, "scores": self.scores,
                "local": local}  # fmt: skip


@dataclass
class RetrainResult:
    """A finished retraining, before or after a candidate is selected."""

    run_dir: Path
    retrain_id: int  # k
    folder: Path  # runs/NAME/retrain/r<k>
    config: RetrainConfig
    curated: dict[str, CuratedSet]
    candidates: list[Candidate]
    dims: dict[str, ResidualDims]
    online_last_ids: dict[str, int]
    local_charged_s: float = 0.0
    wall_s: float = 0.0
    selected: int | None = None
    stopped: str | None = None  # the robot's operator stopped the local evaluation: where

    def best(self) -> int:
        """The candidate the stated rule picks (SELECTION_RULE)."""

        # The held-out critic loss is shown, not ranked: on five 10-minute LEGO runs the candidate
        # it ranked first scored 72.5-88.8% held out, the last one 86.2-91.2%; on three cable
        # runs both averaged 53% (docs/learner-experiments.md, "Which retrained candidate").
        def key(candidate: Candidate) -> tuple[float, int]:
            low = candidate.local_lower_bound()
            return (low if low is not None else -1.0, candidate.index)

        return max(self.candidates, key=key).index

    def to_json(self) -> dict[str, Any]:
        stopped = {} if self.stopped is None else {"stopped": self.stopped}
        return {
            "retrain": self.retrain_id,
            "config": self.config.model_dump(),
            "rule": SELECTION_RULE,
            "best": None if self.stopped else self.best(),  # a rule over partial scores is none
            **stopped,
            "selected": self.selected,
            "composition": {name: curated.composition() for name, curated in self.curated.items()},
            "candidates": [candidate.to_json() for candidate in self.candidates],
            "online_last_attempt_ids": self.online_last_ids,
            "local_eval_charged_s": self.local_charged_s,
            "wall_s": round(self.wall_s, 1),
        }


# (networks per bottleneck, attempts) -> ((successes, attempts) per bottleneck, robot seconds charged);
# a stop asked by the robot's operator raises `ScoringStopped` after the attempt in progress
LocalScorer = Callable[[dict[str, Networks], int], tuple[dict[str, tuple[int, int]], float]]


def run_contracts(run_dir: Path) -> list[Contract]:
    """The run's own resolved contracts, in order; an older or foreign folder is bad input."""
    needed = ["config.json", "state.json", "contracts/order.json"]
    missing = [name for name in needed if not (run_dir / name).is_file()]
    if missing or not (run_dir / "replay").is_dir():
        raise InputError(
            f"{run_dir}: not a run folder of this version of parts",
            [Problem(what=f"missing {', '.join(missing) or 'replay/'}", where=str(run_dir),
                     hint="retrain a run made by `parts train` of this version")],
        )  # fmt: skip
    contracts = []
    for name in run_contract_names(run_dir):
        path = run_dir / "contracts" / f"{name}.json"
        contracts.append(read_run_model(path, Contract, "a resolved contract of the run"))
    return contracts


def checked_dims(run_dir: Path, contract: Contract, records: list[AttemptRecord]) -> ResidualDims:
    """The networks' sizes from the run's current checkpoint, checked against the contract and replay."""
    checkpoint = current_checkpoint(run_dir)
    if checkpoint is None or not (checkpoint / contract.name / "config.json").is_file():
        raise InputError(
            f"{run_dir}: no checkpoint of contract {contract.name!r} to take the network sizes from"
        )
    saved = check_owner(checkpoint / contract.name, contract)
    where = str(checkpoint / contract.name / "config.json")
    try:
        dims = ResidualDims.from_json(saved.get("dims"))
    except ValueError as error:
        hint = "retrain from another checkpoint (point checkpoints/current at it)"
        raise damaged_file(where, error, "a damaged checkpoint file", hint) from None
    for record in records:
        shapes = (record.states.shape[1], record.nominal.shape[1:], record.residual.shape[2])
        expected = (dims.state_dim, (dims.chunk_size, dims.action_dim), dims.residual_dim)
        if shapes != expected:
            raise InputError(
                "replay and checkpoint of the run disagree on the networks' sizes",
                [Problem(what=f"attempt {record.attempt_id}: {shapes} vs {expected}", where=where)],
            )
    return dims


def _split(
    curated: CuratedSet, holdout: float, rng: np.random.Generator
) -> tuple[ReplayBuffer, ReplayBuffer]:
    """Training and held-out buffers, stratified by outcome (a class of < 5 attempts is not split)."""
    train, test = ReplayBuffer(), ReplayBuffer()
    for outcome in (True, False):
        records = [record for record in curated.records if record.success == outcome]
        held = max(1, round(holdout * len(records))) if holdout > 0 and len(records) >= 5 else 0
        for rank, index in enumerate(rng.permutation(len(records))):
            (test if rank < held else train).add(records[index])
        if held == 0:  # too few to hold any out: scored on the attempts it trains on
            for record in records:
                test.add(record)
    return train, test


def offline_scores(
    nets: Networks, test: ReplayBuffer, contract: Contract
) -> dict[str, float | None]:
    """Held-out critic loss, BC error to successful residuals, mean Q (no gradients), over
    every held-out transition: each candidate is scored on the same data, so the rule that
    ranks them by it compares networks, not resamples. The BC error is None where no held-out
    transition succeeded (null in retrain.json, as a rate of no trials is)."""
    batch = test.everything()
    with torch.no_grad():
        zero_noise = torch.zeros_like(batch.residual)
        target = td_target(
            batch, nets.actor_target, nets.critic_target, contract.learner.gamma, zero_noise
        )
        loss, info = critic_loss(nets.critic, batch, target)
        predicted = nets.actor(batch.state, batch.nominal)
        positive = batch.success > 0.5
        errors = ((predicted - batch.residual) ** 2).sum(dim=(1, 2))
        bc = float(errors[positive].mean()) if bool(positive.any()) else None
    return {"heldout_critic_loss": float(loss), "bc_success": bc, "q_mean": info["q1"]}


def candidate_marks(config: RetrainConfig) -> list[int]:
    """The offline updates at which candidates are taken, evenly spaced (fewer candidates than
    asked where there are fewer updates than candidates): candidate j is the j-th mark."""
    return sorted(
        {
            max(1, round(config.updates * (j + 1) / config.candidates))
            for j in range(config.candidates)
        }
    )


def offline_learner(contract: Contract) -> Learner:
    """The contract's learner as offline retraining runs it: BC toward every success, never
    Q-filtered. Offline, the filter drops the BC term wherever the fresh critic rates the actor's
    own chunk above the data's, and off the data that critic is most wrong: with the filter on,
    the Quick start's retrained candidate scored 0/80 held-out attempts (the online phase
    rescued it)."""
    return contract.learner.model_copy(update={"bc_q_filter": False})


def train_candidates(
    curated: dict[str, CuratedSet],
    contracts: dict[str, Contract],
    dims: dict[str, ResidualDims],
    config: RetrainConfig,
    seed: int,
    folder: Path,
) -> list[Candidate]:
    """Fresh networks per bottleneck trained offline; a scored checkpoint every updates / N."""
    generator = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    splits = {name: _split(curated[name], config.holdout, rng) for name in curated}
    nets = {
        name: make_networks(dims[name], contracts[name].learner, seed=seed + 7) for name in curated
    }
    candidates, done = [], 0
    for index, mark in enumerate(candidate_marks(config), start=1):
        for name, (train, _) in splits.items():
            learner = offline_learner(contracts[name])
            for _ in range(mark - done):
                losses = td3bc_update(
                    nets[name], train.sample(learner.batch_size, generator), learner, generator
                )
                check_finite(losses, nets[name], name)
        done = mark
        candidate = Candidate(
            index=index, updates=mark, folder=folder / "checkpoints" / f"c{index}"
        )
        for name, (_, test) in splits.items():
            candidate.scores[name] = offline_scores(nets[name], test, contracts[name])
        info = {
            "retrain_candidate": index,
            "offline_updates": mark,
            "task": contracts[next(iter(nets))].task,
        }
        save_checkpoint(folder, f"c{index}", nets, {n: dims[n] for n in nets}, info)
        candidates.append(candidate)
    return candidates


def retrain_ids(run_dir: Path) -> list[int]:
    """The run's committed retrainings (`retrain/r<k>`), in order."""
    return sorted(int(p.name[1:]) for p in (run_dir / "retrain").glob("r*") if p.name[1:].isdigit())


def _next_retrain_id(run_dir: Path) -> int:
    return max(retrain_ids(run_dir), default=0) + 1


def retrain(
    run_dir: Path,
    config: RetrainConfig,
    local_scorer: LocalScorer | None = None,
    on_stage: Callable[[str], None] = lambda text: None,
) -> RetrainResult:
    """Curate, train and score candidates into a new `retrain/r<k>`; nothing else changes (but
    an earlier retraining's choice that a kill left recorded and unapplied is completed first)."""
    check_rho(config.rho)
    check_retrainable(run_dir)
    with RunLock(run_dir, "retraining", join=True):
        settle(run_dir)
        return _retrain(run_dir, config, local_scorer, on_stage)


def settle(run_dir: Path) -> None:
    """What killed writers left, cleared under the run's lock before a retraining or a late
    selection: staged `.tmp-*` files go (the lock keeps out every live writer but `eval
    --local`, whose files this leaves alone), and a choice recorded but not applied is applied."""
    from parts_cli.learner.train import remove_partial_writes

    remove_partial_writes(run_dir)
    complete_selections(run_dir)


def check_retrainable(run_dir: Path) -> None:
    """An EXPO-FT run's residual edits the base it fine-tuned beside it: a retrained residual
    alone would be deployed on a base it was not trained with."""
    from parts_cli.evaluation.targets import BASELINE_FILE, baseline_field
    from parts_cli.learner.backbone import BACKBONE_DIR

    expo = (run_dir / BASELINE_FILE).is_file() and baseline_field(run_dir, "kind") == "expo-ft"
    if expo or (run_dir / BACKBONE_DIR).is_dir():
        raise InputError(
            f"{run_dir}: an EXPO-FT run fine-tunes its base policy with its residual; "
            "retraining is PARTS's step, not the baseline's (`parts train --resume` continues it)"
        )


def _retrain(
    run_dir: Path,
    config: RetrainConfig,
    local_scorer: LocalScorer | None,
    on_stage: Callable[[str], None],
) -> RetrainResult:
    from parts_cli.learner.online import TrainConfig

    started = time.perf_counter()
    contracts = run_contracts(run_dir)
    train_config = read_run_model(run_dir / "config.json", TrainConfig)
    run_phases(run_dir)  # history.json and state.json checked before anything is written
    torch.set_num_threads(train_config.torch_threads)  # 2 shared cores: more threads only contend
    records = {c.name: read_online_replay(run_dir / "replay" / c.name) for c in contracts}
    if not any(record.success for rows in records.values() for record in rows):
        total = sum(len(rows) for rows in records.values())
        raise NoSuccessError(
            f"{run_dir}: no successful attempt to retrain on",
            [Problem(what=f"{total} recorded attempts, none successful", where=str(run_dir / "replay"),
                     hint="train longer first (`parts train --resume`)")],
        )  # fmt: skip
    usable = [c for c in contracts if any(r.success for r in records[c.name])]
    dims = {c.name: checked_dims(run_dir, c, records[c.name]) for c in usable}
    retrain_id = _next_retrain_id(run_dir)
    seed = config.seed if config.seed is not None else 1000 * train_config.seed + retrain_id
    # each bottleneck's draw seeded by its place among the run's contracts, so one's sample does
    # not change when another gets its first success
    place = {c.name: index for index, c in enumerate(contracts)}
    curated = {c.name: curate(records[c.name], config.rho, seed + place[c.name]) for c in usable}
    final = run_dir / "retrain" / f"r{retrain_id}"
    temp = run_dir / "retrain" / f".tmp-r{retrain_id}-{os.getpid()}"
    shutil.rmtree(temp, ignore_errors=True)
    try:
        for name, curated_set in curated.items():
            write_curated(temp / "curated" / name, curated_set)
        on_stage(
            f"training fresh networks offline ({config.updates} updates, {config.candidates} candidates)"
        )
        candidates = train_candidates(
            curated, {c.name: c for c in usable}, dims, config, seed, temp
        )
        result = RetrainResult(
            run_dir, retrain_id, final, config, curated, candidates, dims,
            online_last_ids={n: max((r.attempt_id for r in rows), default=-1) for n, rows in records.items()},
        )  # fmt: skip
        if local_scorer is not None and config.local_eval > 0:
            _score_locally(result, _by_name(usable), temp, local_scorer, on_stage)
        result.wall_s = time.perf_counter() - started
        _check_staged(temp, curated, candidates)
        write_json(temp / "retrain.json", result.to_json())
        fsync_tree(temp)  # durable before history can name it
        os.replace(temp, final)
        fsync_folder(final.parent)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    for candidate in candidates:
        candidate.folder = final / "checkpoints" / candidate.folder.name
    return result


def _score_locally(
    result: RetrainResult,
    contracts: dict[str, Contract],
    temp: Path,
    local_scorer: LocalScorer,
    on_stage: Callable[[str], None],
) -> None:
    """Each candidate's local success in turn. The robot operator's stop, or the run's budget
    running out, ends it after the attempt in progress: the candidates scored keep their
    scores, the one under way and the rest have none, and `result.stopped` says where (every
    robot second is still charged)."""
    for candidate in result.candidates:
        on_stage(f"local evaluation of candidate {candidate.index}")
        nets = {
            n: load_networks(temp, n, c.learner, candidate.folder)[0] for n, c in contracts.items()
        }
        try:
            candidate.local, charged = local_scorer(nets, result.config.local_eval)
        except ScoringStopped as stop:
            result.local_charged_s += stop.charged_s
            total = len(result.candidates)
            result.stopped = f"{stop.message} of candidate {candidate.index} of {total}"
            return
        result.local_charged_s += charged


def _check_staged(temp: Path, curated: dict[str, CuratedSet], candidates: list[Candidate]) -> None:
    """Every curated attempt and candidate is in the staging folder before it is renamed into
    place: one emptied under the retraining fails it, never commits a `retrain/r<k>` in part."""
    missing = [
        f"curated/{name}"
        for name, curated_set in curated.items()
        if len(attempt_files(temp / "curated" / name)) != len(curated_set.records)
    ]
    missing += [
        f"checkpoints/{candidate.folder.name}/{name}"
        for candidate in candidates
        for name in curated
        if not (candidate.folder / name / "config.json").is_file()
    ]
    if missing:
        raise PartsRuntimeError(
            f"{temp}: {', '.join(missing)} went missing while retraining; nothing was committed"
        )


def _by_name(contracts: list[Contract]) -> dict[str, Contract]:
    return {contract.name: contract for contract in contracts}


def select_candidate(result: RetrainResult, index: int, *, by_operator: bool = False) -> Path:
    """Make candidate `index` the run's current checkpoint and record the retrain phase.

    One decision, rolled forward: the choice, with the checkpoint it becomes and the phase it
    adds, is written into retrain.json first (atomically); `apply_selection` then does the rest,
    each step where not yet done. Killed before the choice is written, the run is as it was;
    after, the next `parts train --resume` or `parts retrain` finishes it before anything else.

    Refused: a retraining already selected; one the run has moved on from (`_moved_on`); and,
    unless the operator chose the candidate (`by_operator`: by number or at the prompt), one
    whose local evaluation the robot's operator stopped (`best` over partial scores).
    """
    check_candidate(result, index)
    run_dir = result.run_dir
    with RunLock(run_dir, "retraining", join=True):
        complete_selections(run_dir)
        recorded = check_selectable(result, by_operator=by_operator)
        stopped = recorded.get("stopped") or result.stopped
        _, spent_s = run_phases(run_dir)  # read and checked before anything is written
        current = current_checkpoint(run_dir)
        label = free_label(run_dir, f"retrain{result.retrain_id}_c{index}")
        best = None if stopped else result.best()  # a rule over partial scores is none
        phase = {
            "kind": "retrain", "retrain": result.retrain_id, "rho": result.config.rho,
            "selected": index, "best": best, "rule": SELECTION_RULE, "checkpoint": label,
            "curated_replay": f"retrain/r{result.retrain_id}/curated",
            "online_last_attempt_ids": result.online_last_ids,
            "composition": {n: {k: v for k, v in c.composition().items() if not k.endswith("_ids")} for n, c in result.curated.items()},
            "budget_spent_s": spent_s, "local_eval_charged_s": result.local_charged_s,
            "wall_s": round(result.wall_s, 1), "ended": time.time(),
        }  # fmt: skip
        if stopped:
            phase["stopped"] = stopped
        carried_from = None if current is None else current.name
        selection = {"checkpoint": label, "candidate": index, "carried_from": carried_from,
                     "phase": phase}  # fmt: skip
        _selected_networks(run_dir, result.folder, {**recorded, "selection": selection})  # checked
        result.selected = index
        # the record as written (scores, composition), with the choice: one atomic write
        chosen = {**recorded, "selected": index, "selection": selection}
        write_json(result.folder / "retrain.json", chosen)
        return apply_selection(run_dir, result.folder)


def check_candidate(result: RetrainResult, index: int) -> None:
    """Candidate `index` is one of `result`'s (bad input otherwise)."""
    if index not in [candidate.index for candidate in result.candidates]:
        known = ", ".join(str(c.index) for c in result.candidates)
        raise InputError(
            f"candidate {index} does not exist",
            [Problem(what=f"choose one of {known}", where="selection")],
        )


def check_selectable(result: RetrainResult, *, by_operator: bool) -> dict[str, Any]:
    """Refuse what `select_candidate` refuses (before an operator is asked anything); the
    retraining's record as it is on disk."""
    run_dir = result.run_dir
    recorded = read_retrain_record(result.folder)
    if recorded.get("selection") is not None:
        selection = recorded["selection"]
        label = selection.get("checkpoint") if isinstance(selection, dict) else None
        raise InputError(
            f"{result.folder}: candidate {recorded.get('selected')} of this retraining is "
            f"already selected (checkpoints/{label}); a retraining is selected once: retrain "
            f"again (`parts retrain --run {run_option(run_dir)} --rho RHO`) to choose anew"
        )  # fmt: skip
    stopped = recorded.get("stopped") or result.stopped
    if stopped and not by_operator:
        raise InputError(
            f"{result.folder}: its local evaluation was stopped ({stopped}), so `best` over "
            f"its partial local scores means nothing ({scored_locally(result)})",
            [Problem(what="choose a candidate yourself", where="--select",
                     hint=f"`{select_later_command(run_dir, result.retrain_id)}` with N one of "
                          f"{', '.join(str(c.index) for c in result.candidates)}, or "
                          "`--select prompt`")],
        )  # fmt: skip
    moved_on = _moved_on(run_dir, result)
    if moved_on is not None:
        raise InputError(
            f"{result.folder}: the run has moved on since this retraining ({moved_on}): its "
            "candidates never learned from what came after, and history.json would place "
            "it after the phases it preceded; retrain again to choose from the run as it is "
            f"(`parts retrain --run {run_option(run_dir)} --rho RHO`)"
        )
    return recorded


def scored_locally(result: RetrainResult) -> str:
    """Which candidates have a local score, which have none (a stopped local evaluation)."""
    scored = [c.index for c in result.candidates if any(n for _, n in c.local.values())]
    unscored = [c.index for c in result.candidates if c.index not in scored]
    if not scored:
        return f"none of its {len(result.candidates)} candidates was scored locally"
    listed = ", ".join(map(str, scored))
    rest = ", ".join(map(str, unscored)) or "none"
    return f"scored locally: candidate {listed}; not: {rest}"


def run_option(run_dir: Path) -> str:
    """How `--run` names `run_dir` from here: its name under runs/, else its path."""
    try:
        under_runs = run_dir.parent.resolve() == Path("runs").resolve()
    except OSError:
        under_runs = False
    return shlex.quote(run_dir.name if under_runs else str(run_dir))


def select_later_command(run_dir: Path, retrain_id: int, select: str = "N") -> str:
    """The command that selects among retraining `retrain_id`'s candidates without retraining."""
    return f"parts retrain --run {run_option(run_dir)} --from r{retrain_id} --select {select}"


def _moved_on(run_dir: Path, result: RetrainResult) -> str | None:
    """What the run did after this retraining, None if nothing: a later retraining, or online
    attempts recorded after its curation (`parts train --resume`). Selecting it then would roll
    the run's policy back past them, and put its `retrain` phase after phases it preceded (the
    budget and attempts history.json gives it, `redeploy_records`' latest phase) in history."""
    later = [k for k in retrain_ids(run_dir) if k > result.retrain_id]
    if later:
        return f"retraining r{later[-1]} came after it"
    for name, last in result.online_last_ids.items():
        ids = [attempt_id_of(path) for path in attempt_files(run_dir / "replay" / name)]
        newer = sum(1 for attempt_id in ids if attempt_id > last)
        if newer:
            return f"{newer} online attempt{'s' if newer > 1 else ''} of {name} recorded after it"
    return None


def apply_selection(run_dir: Path, folder: Path) -> Path:
    """Carry out the choice recorded in `folder`/retrain.json: the candidate (with the networks
    of bottlenecks not retrained) saved as a checkpoint of the run, `current` pointed at it, the
    `retrain` phase added to history.json last. Each step only where not yet done, so it can
    run again after a kill -9 at any point of it; a choice already applied changes nothing."""
    record = read_retrain_record(folder)
    history = read_history(run_dir)
    try:
        selection = record["selection"]
        label, retrain_id = str(selection["checkpoint"]), int(record["retrain"])
        phase = dict(selection["phase"])
    except (KeyError, TypeError, ValueError) as error:
        path = folder / "retrain.json"
        raise damaged_file(path, error, "a retraining's record is damaged", RUN_FILE_HINT) from None
    target = run_dir / "checkpoints" / label
    if any(p.get("kind") == "retrain" and p.get("retrain") == retrain_id for p in history):
        return target
    if not target.is_dir():  # a kill inside it leaves a `.tmp-*` folder only
        networks, dims = _selected_networks(run_dir, folder, record)
        info = {"retrain": retrain_id, "candidate": selection["candidate"],
                "task": run_contracts(run_dir)[0].task,
                # what the candidate learned from: the curated replay, drawn up to these ids
                "learned_through": dict(phase.get("online_last_attempt_ids", {}))}  # fmt: skip
        save_checkpoint(run_dir, label, networks, dims, info)
    current = current_checkpoint(run_dir)
    if current is None or current.name != label:  # killed between the folder and `current`
        write_atomic(run_dir / "checkpoints" / "current", (label + "\n").encode())
    append_history(run_dir, {"id": len(history) + 1, **phase})
    return target


def complete_selections(run_dir: Path) -> None:
    """Apply every retraining's choice that is recorded but was not applied (a kill -9 between
    the two): before anything else reads the run's checkpoint or history."""
    for folder in pending_selections(run_dir):
        apply_selection(run_dir, folder)


def pending_selections(run_dir: Path) -> list[Path]:
    """The retraining folders whose choice is recorded but not yet applied, oldest first."""
    applied = {p.get("retrain") for p in read_history(run_dir) if p.get("kind") == "retrain"}
    folders = [p for p in (run_dir / "retrain").glob("r*") if p.name[1:].isdigit()]
    return [
        folder
        for folder in sorted(folders, key=lambda p: int(p.name[1:]))
        if int(folder.name[1:]) not in applied
        and (folder / "retrain.json").is_file()
        and read_retrain_record(folder).get("selection") is not None
    ]


def complete_selections_if_free(run_dir: Path, what: str) -> list[Path]:
    """For a reader of the run (`parts eval`): apply the choices a killed retraining recorded,
    under the run's lock, so that it evaluates what was chosen. Where another process holds
    the run (a retraining applying them now, a training that did at its start), nothing is
    touched. The folders whose choice this applied."""
    if not pending_selections(run_dir):
        return []
    try:
        lock = RunLock(run_dir, what, join=True)
    except InputError:  # busy: its holder completes them
        return []
    with lock:
        pending = pending_selections(run_dir)  # again, now that nobody else can apply them
        for folder in pending:
            apply_selection(run_dir, folder)
    return pending


def read_retrain_record(folder: Path) -> dict[str, Any]:
    """A retraining's retrain.json as a mapping (a missing or malformed one is refused by name)."""
    record: dict[str, Any] = read_run_json(
        folder / "retrain.json", "a retraining's record", shape=dict
    )
    return record


def _selected_networks(
    run_dir: Path, folder: Path, record: dict[str, Any]
) -> tuple[dict[str, Networks], dict[str, ResidualDims]]:
    """The chosen candidate's networks for the retrained bottlenecks, the checkpoint current at
    the choice's for the others (read and checked: a damaged one is refused by name)."""
    contracts = _by_name(run_contracts(run_dir))
    selection = record["selection"]
    try:
        candidate = folder / "checkpoints" / f"c{int(selection['candidate'])}"
        retrained = set(record["composition"])
        carried_from = selection["carried_from"]
    except (KeyError, TypeError, ValueError) as error:
        path = folder / "retrain.json"
        raise damaged_file(path, error, "a retraining's record is damaged", RUN_FILE_HINT) from None
    networks, dims = {}, {}
    for name, contract in contracts.items():
        if name in retrained:
            networks[name], dims[name] = load_networks(folder, name, contract.learner, candidate)
        elif carried_from is not None:  # not retrained (no success): its current networks
            source = run_dir / "checkpoints" / str(carried_from)
            networks[name], dims[name] = load_networks(run_dir, name, contract.learner, source)
    return networks, dims


def run_phases(run_dir: Path) -> tuple[list[dict[str, Any]], float]:
    """The run's history and the budget it has spent (history.json, state.json), both checked."""
    return read_history(run_dir), BudgetLedger.load(run_dir / "state.json").spent_s


def redeploy_records(run_dir: Path, contract: str) -> list[AttemptRecord] | None:
    """The replay a resumed online phase starts from after a retraining, None before any.

    D~_k of the latest retrain phase, then every online attempt recorded after it
    (ids above the last id curation saw). The online replay folder itself is untouched.
    """
    retrains = [phase for phase in read_history(run_dir) if phase.get("kind") == "retrain"]
    if not retrains:
        return None
    phase = retrains[-1]
    try:
        curated_folder = run_dir / str(phase["curated_replay"]) / contract
        last = int(phase["online_last_attempt_ids"].get(contract, -1))
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        path = run_dir / "history.json"
        raise damaged_file(path, error, "the run's history is damaged", RUN_FILE_HINT) from None
    if not curated_folder.is_dir():
        return None  # this bottleneck was not retrained: its whole replay
    later = [r for r in read_online_replay(run_dir / "replay" / contract) if r.attempt_id > last]
    curated = read_online_replay(curated_folder)
    return [copy.copy(record) for record in curated] + later
