"""A retraining read back from its record (retrain/r<k>/retrain.json and its curated replay), so
that `parts retrain --from r<k>` can select among its candidates later."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from parts_cli.checkpoints import read_config
from parts_cli.errors import InputError, Problem, damaged_file
from parts_cli.learner.curation import CuratedSet, read_online_replay
from parts_cli.learner.retrain import (
    Candidate,
    RetrainConfig,
    RetrainResult,
    read_retrain_record,
    retrain_ids,
)
from parts_cli.policy.residual import ResidualDims
from parts_cli.runs import RUN_FILE_HINT

# The offline scores `retrain` records per candidate and bottleneck, as the errors name them.
OFFLINE_SCORES = {
    "heldout_critic_loss": "held-out loss",
    "bc_success": "BC error",
    "q_mean": "mean Q",
}


def load_retrain_result(run_dir: Path, retrain_id: int) -> RetrainResult:
    """Retraining `retrain_id` of the run as `retrain` returned it, from its record
    (retrain/r<k>/retrain.json) and its curated replay: to select among its candidates later.
    A retraining that is not there is bad input; a damaged record or curated set is refused
    by name."""
    folder = run_dir / "retrain" / f"r{retrain_id}"
    if not folder.is_dir():
        known = ", ".join(f"r{k}" for k in retrain_ids(run_dir))
        hint = (
            f"one of {known}" if known else "the run has none: `parts retrain --rho RHO` makes one"
        )
        raise InputError(
            f"{folder}: no such retraining", [Problem(what=f"no r{retrain_id}", where="--from", hint=hint)]
        )  # fmt: skip
    record = read_retrain_record(folder)
    path = folder / "retrain.json"
    try:
        if int(record["retrain"]) != retrain_id:
            raise ValueError(f"it records retraining {record['retrain']!r}, not {retrain_id}")
        config = RetrainConfig.model_validate(record["config"])
        candidates = [_recorded_candidate(folder, entry) for entry in record["candidates"]]
        if not candidates:
            raise ValueError("it lists no candidate")
        composition = dict(record["composition"])
        online = {str(n): int(last) for n, last in dict(record["online_last_attempt_ids"]).items()}
        _check_recorded(composition, online, candidates)
        stopped = record.get("stopped")
        if stopped is not None and not (isinstance(stopped, str) and stopped.strip()):
            raise ValueError(f"its `stopped` is {stopped!r}, not where the evaluation stopped")
        selected = record.get("selected")
        result = RetrainResult(
            run_dir, retrain_id, folder, config, {}, candidates, {}, online,
            local_charged_s=float(record["local_eval_charged_s"]), wall_s=float(record["wall_s"]),
            selected=None if selected is None else int(selected),
            stopped=stopped,
        )  # fmt: skip
        recorded_curation = {str(name): dict(entry) for name, entry in composition.items()}
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise damaged_file(path, error, "a retraining's record is damaged", RUN_FILE_HINT) from None
    for name, entry in recorded_curation.items():
        result.curated[name] = _recorded_curation(folder, name, entry, path)
        saved = read_config(result.candidates[0].folder / name)  # a missing one is refused
        try:
            result.dims[name] = ResidualDims.from_json(saved.get("dims"))
        except ValueError as error:
            where = result.candidates[0].folder / name / "config.json"
            hint = "retrain again (`parts retrain --rho RHO`)"
            raise damaged_file(where, error, "a damaged checkpoint file", hint) from None
    return result


def _check_recorded(
    composition: dict[str, Any], online: dict[str, int], candidates: list[Candidate]
) -> None:
    """What the selection rests on, present for every retrained bottleneck: its curation (else
    the run's current networks would be deployed as the candidate's), the last online attempt
    it saw (else a redeploy replays every attempt after D~_k again), each candidate's offline
    scores (the operator's table shows them)."""
    if not composition:
        raise ValueError("it records no retrained bottleneck")
    unseen = [name for name in composition if name not in online]
    if unseen:
        raise ValueError(f"online_last_attempt_ids lacks {', '.join(unseen)}")
    indices = [candidate.index for candidate in candidates]
    if len(set(indices)) != len(indices):
        raise ValueError(f"its candidates' numbers repeat ({', '.join(map(str, indices))})")
    for candidate in candidates:
        for key, what in OFFLINE_SCORES.items():
            unscored = [n for n in composition if key not in candidate.scores.get(n, {})]
            if unscored:
                raise ValueError(
                    f"candidate {candidate.index} has no {what} of {', '.join(unscored)}"
                )


def _recorded_candidate(folder: Path, entry: Any) -> Candidate:
    local = {
        str(n): (int(v["successes"]), int(v["attempts"])) for n, v in dict(entry["local"]).items()
    }
    scores = {
        str(n): {str(k): _score(v) for k, v in dict(s).items()}
        for n, s in dict(entry["scores"]).items()
    }
    name = str(entry["folder"])
    if name != f"c{int(entry['index'])}":
        raise ValueError(f"candidate {entry['index']!r} is in folder {name!r}")
    return Candidate(int(entry["index"]), int(entry["updates"]), folder / "checkpoints" / name, scores, local)  # fmt: skip


def _score(value: Any) -> float | None:
    """An offline score as recorded: null, or a NaN an older version wrote, is None."""
    score = None if value is None else float(value)
    return score if score is not None and math.isfinite(score) else None


def _recorded_curation(folder: Path, name: str, entry: dict[str, Any], path: Path) -> CuratedSet:
    """D~_k of `name` as curation drew it: its records from curated/<name>, how they were drawn
    from the record (the two must agree)."""
    records = read_online_replay(folder / "curated" / name)
    try:
        curated = CuratedSet(
            contract=name, rho=float(entry["rho"]), seed=int(entry["seed"]), records=records,
            success_ids=[int(i) for i in entry["success_ids"]],
            failure_ids_kept=[int(i) for i in entry["failure_ids_kept"]],
            failures_total=int(entry["failures_total"]),
        )  # fmt: skip
        if len(records) != int(entry["attempts"]):
            raise ValueError(
                f"curated/{name} holds {len(records)} attempts, the record {entry['attempts']}"
            )
    except (KeyError, TypeError, ValueError) as error:
        raise damaged_file(path, error, "a retraining's record is damaged", RUN_FILE_HINT) from None
    return curated
