"""The curated dataset of success-reweighted retraining (paper Sec. III-D).

    D~_k = D_k^+  U  Sample_rho(D_k^-)

Every successful attempt of bottleneck k is kept; of the failed ones a uniformly sampled
fraction rho (round(rho * |D_k^-|) attempts, without replacement, seeded) is kept as
negatives. The online replay is only read: the curated set is written as a new replay
folder whose attempts remember the id they had online (`meta["online_attempt_id"]`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from parts_cli.errors import InputError, Problem
from parts_cli.replay import AttemptRecord, ReplayStore, attempt_files, read_attempt


@dataclass
class CuratedSet:
    """D~_k of one bottleneck, and how it was drawn."""

    contract: str
    rho: float  # fraction of failed attempts kept
    seed: int  # seeds the failure sample
    records: list[AttemptRecord]  # successes and sampled failures, in online order
    success_ids: list[int]
    failure_ids_kept: list[int]
    failures_total: int

    def composition(self) -> dict[str, Any]:
        """What the run folder records about D~_k."""
        return {
            "contract": self.contract,
            "rho": self.rho,
            "seed": self.seed,
            "successes": len(self.success_ids),
            "failures_total": self.failures_total,
            "failures_kept": len(self.failure_ids_kept),
            "attempts": len(self.records),
            "transitions": sum(record.transitions for record in self.records),
            "success_ids": self.success_ids,
            "failure_ids_kept": self.failure_ids_kept,
        }


def check_rho(rho: float) -> float:
    if not 0.0 <= rho <= 1.0 or rho != rho:
        raise InputError(
            "--rho must lie in [0, 1]",
            [
                Problem(
                    what=f"{rho!r} is outside [0, 1]",
                    where="--rho",
                    hint="the paper uses values such as 0.2",
                )
            ],
        )
    return float(rho)


def failures_to_keep(failures: int, rho: float) -> int:
    """round(rho * failures), rounding halves up, never more than there are: on the decimal
    `rho` as written (0.29 of 50 is 14.5, kept as 15, where 0.29 * 50 in floats is 14.499...)."""
    return min(failures, int(Fraction(repr(float(rho))) * failures + Fraction(1, 2)))


def curate(records: Sequence[AttemptRecord], rho: float, seed: int) -> CuratedSet:
    """All successes plus a seeded uniform sample of round(rho * |failures|) failures."""
    check_rho(rho)
    contracts = {record.contract for record in records}
    if len(contracts) > 1:
        raise ValueError(f"curate: attempts of several contracts {sorted(contracts)}")
    # what the learner can use: an attempt a robot fault cut short is no failure of the
    # residual's, and one with a NaN in its data is dropped by the replay (neither learned from)
    usable = [record for record in records if record.learnable]
    successes = [record for record in usable if record.success]
    failures = [record for record in usable if not record.success]
    keep = failures_to_keep(len(failures), rho)
    rng = np.random.default_rng(seed)
    chosen = set(rng.choice(len(failures), size=keep, replace=False).tolist()) if keep else set()
    kept_failures = [record for index, record in enumerate(failures) if index in chosen]
    kept = sorted(successes + kept_failures, key=lambda record: record.attempt_id)
    return CuratedSet(
        contract=next(iter(contracts), ""),
        rho=rho,
        seed=seed,
        records=kept,
        success_ids=[record.attempt_id for record in successes],
        failure_ids_kept=sorted(record.attempt_id for record in kept_failures),
        failures_total=len(failures),
    )


def read_online_replay(folder: Path) -> list[AttemptRecord]:
    """Every complete attempt of an online replay folder, read only (temporary files are left)."""
    return [read_attempt(path) for path in attempt_files(folder)]


def read_run_replay(run_dir: Path, contracts: Sequence[str]) -> list[AttemptRecord]:
    """Every online attempt of a run's bottlenecks, read only, in budget order (all phases)."""
    records = [r for name in contracts for r in read_online_replay(run_dir / "replay" / name)]
    return sorted(records, key=lambda record: float(record.meta.get("budget_spent_s", 0.0)))


def write_curated(folder: Path, curated: CuratedSet) -> Path:
    """Write D~_k as a replay folder of its own (new ids; the online id kept in meta)."""
    store = ReplayStore(folder)
    for record in curated.records:
        meta = {**record.meta, "online_attempt_id": record.attempt_id}
        store.write(dataclasses.replace(record, meta=meta))
    return folder
