"""Per-bottleneck replay: attempt files round-trip, half-written files are discarded, sampling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from parts_cli.errors import InputError, PartsRuntimeError
from parts_cli.replay import AttemptRecord, ReplayBuffer, ReplayStore


def record(n: int = 3, success: bool = True, seed: int = 0) -> AttemptRecord:
    rng = np.random.default_rng(seed)
    rewards = np.zeros((n, 4), dtype=np.float32)
    if success:
        rewards[-1, 1] = 1.0
    done = np.zeros(n, dtype=np.float32)
    done[-1] = 1.0
    states = rng.normal(size=(n, 6)).astype(np.float32)
    nominal = rng.normal(size=(n, 4, 5)).astype(np.float32)
    return AttemptRecord(
        contract="grasp",
        states=states,
        nominal=nominal,
        residual=rng.uniform(-1, 1, size=(n, 4, 1)).astype(np.float32),
        rewards=rewards,
        steps=np.full(n, 2, dtype=np.int32),
        done=done,
        next_states=np.concatenate([states[1:], states[-1:]]),
        next_nominal=np.concatenate([nominal[1:], nominal[-1:]]),
        success=success,
        source="verifier",
        meta={"episode_seed": seed, "budget_spent_s": 1.5},
    )


def test_attempts_round_trip_in_order(tmp_path: Path) -> None:
    store = ReplayStore(tmp_path / "grasp")
    originals = [record(3, True, 0), record(5, False, 1)]
    assert [store.write(r) for r in originals] == [0, 1]
    loaded = ReplayStore(tmp_path / "grasp").load()
    assert [r.attempt_id for r in loaded] == [0, 1]
    for original, copy in zip(originals, loaded, strict=True):
        for name in (
            "states", "nominal", "residual", "rewards", "steps", "done", "next_states",
            "next_nominal",
        ):  # fmt: skip
            assert np.array_equal(getattr(original, name), getattr(copy, name)), name
            assert getattr(copy, name).dtype == getattr(original, name).dtype, name
        assert (copy.contract, copy.success, copy.source, copy.meta) == (
            original.contract,
            original.success,
            original.source,
            original.meta,
        )
    assert loaded[0].local_reward == 1.0 and loaded[1].local_reward == 0.0


def test_a_half_written_attempt_is_discarded_and_numbering_continues(tmp_path: Path) -> None:
    store = ReplayStore(tmp_path)
    store.write(record())
    (tmp_path / ".tmp-000001-999.npz").write_bytes(
        b"PK\x03\x04 truncated"
    )  # a write cut by kill -9
    reopened = ReplayStore(tmp_path)
    assert len(reopened.load()) == 1
    assert not list(tmp_path.glob(".tmp-*"))
    assert reopened.write(record()) == 1


def test_buffer_samples_whole_transitions_with_their_attempt_outcome() -> None:
    buffer = ReplayBuffer()
    buffer.add(record(3, True, 0))
    buffer.add(record(2, False, 1))
    assert buffer.transitions == 5 and buffer.successes() == 1
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    assert batch.state.shape == (64, 6) and batch.nominal.shape == (64, 4, 5)
    assert batch.residual.shape == (64, 4, 1) and batch.rewards.shape == (64, 4)
    # Rows of the successful attempt have success 1; a reward only sits on a terminal row.
    rewarded = batch.rewards.sum(dim=1) > 0
    assert torch.all(batch.done[rewarded] == 1) and torch.all(batch.success[rewarded] == 1)
    assert set(batch.success.tolist()) == {0.0, 1.0}


def test_an_attempt_with_non_finite_data_is_kept_out_of_learning() -> None:
    buffer = ReplayBuffer()
    poisoned = record(3, False, 1)
    poisoned.residual[1, 2, 0] = np.nan  # e.g. the actor fed a NaN feature from a served base
    assert buffer.add(record(3, True, 0)) and not buffer.add(poisoned)
    assert buffer.left_out == 1 and len(buffer.attempts) == 1
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    assert all(torch.isfinite(t.float()).all() for t in vars(batch).values())


def test_files_not_named_like_attempts_are_ignored_and_kept(tmp_path: Path) -> None:
    store = ReplayStore(tmp_path)
    store.write(record())
    stray = ["attempt_old.npz", "attempt_12.npz", "attempt_0000003.npz", "attempt_000001a.npz"]
    for name in stray:
        (tmp_path / name).write_bytes(b"someone else's")
    reopened = ReplayStore(tmp_path)
    assert [r.attempt_id for r in reopened.load()] == [0] and len(reopened) == 1
    assert reopened.write(record()) == 1
    assert all((tmp_path / name).read_bytes() == b"someone else's" for name in stray)


def test_an_attempt_file_that_declares_a_giant_array_is_damaged_not_a_memory_error(
    tmp_path: Path,
) -> None:
    import zipfile

    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (10000000, 10000000), }"
    header = header.ljust(118) + "\n"
    member = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode()
    path = tmp_path / "attempt_000001.npz"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("states.npy", member)  # the first array read
    with pytest.raises(InputError, match="damaged"):
        ReplayStore(tmp_path).load()


def test_an_attempt_cut_short_by_a_lost_link_is_kept_but_never_learned_from(
    tmp_path: Path,
) -> None:
    """A robot fault ends the attempt as a failure (never a success) with source `link`: it
    says nothing of the residual, so neither the online learner nor retraining's curation
    takes it, and it is not counted among the attempts with non-finite data."""
    from parts_cli.learner.curation import curate

    store = ReplayStore(tmp_path / "grasp")
    cut = record(4, False, 2)
    cut.source = "link"
    for attempt in (record(3, True, 0), record(5, False, 1), cut):
        store.write(attempt)
    loaded = ReplayStore(tmp_path / "grasp").load()
    assert [r.source for r in loaded] == ["verifier", "verifier", "link"]  # nothing lost
    buffer = ReplayBuffer()
    added = [buffer.add(r) for r in loaded]
    assert added == [True, True, False] and buffer.left_out == 0
    curated = curate(loaded, rho=1.0, seed=0)
    assert [r.attempt_id for r in curated.records] == [loaded[0].attempt_id, loaded[1].attempt_id]
    assert curated.failures_total == 1


def test_an_attempt_whose_meta_is_not_finite_is_refused_and_nothing_is_written(
    tmp_path: Path,
) -> None:
    """The meta is strict JSON inside the attempt file: a NaN there is an error naming the file
    and the field, before any file is made; the next attempt takes the same id."""
    store = ReplayStore(tmp_path / "grasp")
    bad = record()
    bad.meta["budget_spent_s"] = float("nan")
    with pytest.raises(PartsRuntimeError) as refused:
        store.write(bad)
    assert refused.value.message == (
        f"{tmp_path / 'grasp' / 'attempt_000000.npz'}: budget_spent_s is nan, which strict JSON "
        "cannot hold; nothing was written"
    )
    assert list((tmp_path / "grasp").iterdir()) == []
    assert store.write(record()) == 0
