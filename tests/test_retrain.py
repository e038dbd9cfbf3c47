"""`parts retrain`: curation, fresh networks, candidates, selection, redeploy, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from eval_fakes import progress_session, trained_run

from parts_cli.checkpoints import current_checkpoint, load_actor
from parts_cli.errors import InputError
from parts_cli.learner.curation import curate, failures_to_keep, read_online_replay
from parts_cli.learner.retrain import RetrainConfig, redeploy_records, retrain, select_candidate
from parts_cli.learner.train import resume_run
from parts_cli.replay import AttemptRecord


def _record(attempt_id: int, success: bool) -> AttemptRecord:
    zeros = np.zeros((1, 4), np.float32)
    return AttemptRecord(
        contract="k", states=zeros, nominal=np.zeros((1, 2, 5), np.float32), residual=np.zeros((1, 2, 1), np.float32),
        rewards=np.zeros((1, 2), np.float32), steps=np.ones(1, np.int32), done=np.ones(1, np.float32),
        next_states=zeros, next_nominal=np.zeros((1, 2, 5), np.float32), success=success, source="verifier",
        attempt_id=attempt_id,
    )  # fmt: skip


@pytest.mark.parametrize("rho", [0.0, 0.2, 0.5, 1.0])
def test_curation_keeps_every_success_and_round_rho_failures(rho: float) -> None:
    records = [_record(i, i % 4 == 0) for i in range(43)]  # 11 successes, 32 failures
    curated = curate(records, rho, seed=5)
    kept = {r.attempt_id for r in curated.records}
    assert {r.attempt_id for r in records if r.success} <= kept
    assert len(curated.failure_ids_kept) == failures_to_keep(32, rho) == round(rho * 32)
    assert len(kept) == 11 + round(rho * 32)
    assert curated.failure_ids_kept == sorted(kept - set(curated.success_ids))
    again = curate(records, rho, seed=5)
    assert again.failure_ids_kept == curated.failure_ids_kept  # seeded
    if 0 < rho < 1:
        assert curate(records, rho, seed=6).failure_ids_kept != curated.failure_ids_kept


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    return trained_run(tmp_path_factory.mktemp("runs"), budget_s=25.0)


def _copy(run_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "runs" / run_dir.name
    shutil.copytree(run_dir, target, symlinks=True)
    return target


def _tree(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_retrain_candidates_are_fresh_and_the_online_replay_is_untouched(
    run_dir: Path, tmp_path: Path
) -> None:
    run = _copy(run_dir, tmp_path)
    replay_before = _tree(run / "replay")
    online = load_actor(run, "toy_grasp")
    result = retrain(run, RetrainConfig(rho=0.25, updates=30, candidates=3))
    assert _tree(run / "replay") == replay_before
    assert [c.updates for c in result.candidates] == [10, 20, 30]
    record = json.loads((result.folder / "retrain.json").read_text())
    composition = record["composition"]["toy_grasp"]
    online_records = read_online_replay(run / "replay" / "toy_grasp")
    assert composition["successes"] == sum(r.success for r in online_records)
    assert composition["failures_kept"] == round(0.25 * sum(not r.success for r in online_records))
    assert (
        len(list((result.folder / "curated" / "toy_grasp").glob("attempt_*.npz")))
        == composition["attempts"]
    )
    first = load_actor(run, "toy_grasp", result.candidates[0].folder)
    # fresh: the trunk is neither the online actor's nor an untouched copy of it
    assert not torch.equal(first.trunk[0].weight, online.trunk[0].weight)
    assert all(
        set(c.scores["toy_grasp"]) == {"heldout_critic_loss", "bc_success", "q_mean"}
        for c in result.candidates
    )
    assert result.best() in {1, 2, 3}


def test_a_retraining_clears_what_killed_writers_left_staged(run_dir: Path, tmp_path: Path) -> None:
    """A kill -9 inside a retraining or a checkpoint write leaves a `.tmp-*` folder; the next
    retraining (holding the run's lock) removes them, and leaves `eval --local`'s own alone."""
    run = _copy(run_dir, tmp_path)
    stale = [run / "retrain" / ".tmp-r7-999999", run / "checkpoints" / ".tmp-ckpt_000009-x"]
    for folder in stale:
        folder.mkdir(parents=True)
        (folder / "half_written.npz").write_bytes(b"PK")
    local_curve = run / ".tmp-local_curve.json-abc"  # a live `parts eval --local` may own it
    local_curve.write_text("{")
    result = retrain(run, RetrainConfig(rho=0.25, updates=10, candidates=1))
    assert not any(folder.exists() for folder in stale)
    assert local_curve.exists()
    assert result.folder.is_dir() and not list(run.rglob(".tmp-r*"))


def test_candidates_are_scored_on_the_same_held_out_transitions(run_dir: Path) -> None:
    """The held-out score is over every held-out transition, not a fresh resample per call:
    the same networks score the same, so `best` compares candidates, not draws."""
    from parts_cli.learner.networks import make_networks
    from parts_cli.learner.retrain import offline_scores
    from parts_cli.policy.residual import ResidualDims
    from parts_cli.replay import ReplayBuffer
    from parts_cli.runs import read_run_json

    records = read_online_replay(run_dir / "replay" / "toy_grasp")
    test = ReplayBuffer()
    for record in records:
        test.add(record)
    assert test.everything().state.shape[0] == test.transitions
    contract = progress_session().contracts[0]
    dims = ResidualDims.from_json(
        read_run_json(current_checkpoint(run_dir) / "toy_grasp" / "config.json", "c")["dims"]  # type: ignore[operator]
    )
    nets = make_networks(dims, contract.learner, seed=3)
    assert offline_scores(nets, test, contract) == offline_scores(nets, test, contract)


def test_selected_checkpoint_round_trips_and_redeploys(run_dir: Path, tmp_path: Path) -> None:
    run = _copy(run_dir, tmp_path)
    result = retrain(run, RetrainConfig(rho=0.0, updates=20, candidates=2))
    path = select_candidate(result, 2)
    assert current_checkpoint(run) == path
    selected = load_actor(run, "toy_grasp")
    candidate = load_actor(run, "toy_grasp", result.candidates[1].folder)
    assert all(
        torch.equal(a, b)
        for a, b in zip(
            selected.state_dict().values(), candidate.state_dict().values(), strict=True
        )
    )
    history = json.loads((run / "history.json").read_text())
    assert [phase["kind"] for phase in history] == ["online", "retrain"]
    assert history[-1]["selected"] == 2 and history[-1]["rho"] == 0.0
    curated_ids = sorted(
        r.meta["online_attempt_id"] for r in redeploy_records(run, "toy_grasp") or []
    )
    successes = [
        r.attempt_id for r in read_online_replay(run / "replay" / "toy_grasp") if r.success
    ]
    assert curated_ids == successes  # rho = 0: exactly the successes
    trainer = resume_run(run.parent, run.name, budget_s=35.0, session_factory=progress_session)
    assert len(trainer.buffers["toy_grasp"].attempts) == len(
        successes
    )  # starts from the curated replay
    redeployed = trainer.networks["toy_grasp"].actor.state_dict()
    assert all(
        torch.equal(a, b)
        for a, b in zip(redeployed.values(), selected.state_dict().values(), strict=True)
    )
    trainer.run()
    history = json.loads((run / "history.json").read_text())
    assert [phase["kind"] for phase in history] == ["online", "retrain", "online"]
    later = redeploy_records(run, "toy_grasp") or []
    assert len(later) > len(successes)  # the new online attempts join the curated set


def test_bad_input_is_refused_and_nothing_is_overwritten(run_dir: Path, tmp_path: Path) -> None:
    run = _copy(run_dir, tmp_path)
    before = _tree(run)
    with pytest.raises(InputError, match="rho"):
        retrain(
            run,
            RetrainConfig.model_construct(
                rho=1.5, candidates=2, updates=5, local_eval=0, seed=None, holdout=0.15
            ),
        )
    # a checkpoint of another contract
    config = current_checkpoint(run) / "toy_grasp" / "config.json"  # type: ignore[operator]
    original = config.read_bytes()
    config.write_text(json.dumps({**json.loads(original), "contract": "other"}))
    with pytest.raises(InputError, match="another contract"):
        retrain(run, RetrainConfig(rho=0.2, updates=5, candidates=1))
    config.write_bytes(original)
    # an older run format
    (run / "contracts" / "order.json").rename(run / "order.json.bak")
    with pytest.raises(InputError, match="not a run folder"):
        retrain(run, RetrainConfig(rho=0.2, updates=5, candidates=1))
    (run / "order.json.bak").rename(run / "contracts" / "order.json")
    assert _tree(run) == before
    assert not (run / "retrain").exists() or not any((run / "retrain").iterdir())


def test_a_run_without_successes_is_refused(run_dir: Path, tmp_path: Path) -> None:
    run = _copy(run_dir, tmp_path)
    for path in (run / "replay" / "toy_grasp").glob("attempt_*.npz"):
        with np.load(path) as data:
            arrays = {key: data[key] for key in data.files}
        meta = json.loads(str(arrays["meta"]))
        arrays["meta"] = np.array(json.dumps({**meta, "success": False}))
        np.savez(path, **arrays)
    with pytest.raises(InputError, match="no successful attempt"):
        retrain(run, RetrainConfig(rho=0.2, updates=5, candidates=1))
    assert not (run / "retrain").exists() or not any((run / "retrain").iterdir())


def test_cli_retrain_best_and_bad_rho(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    run = _copy(run_dir, tmp_path)
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    bad = runner.invoke(app, ["retrain", "--rho", "1.5", "--run", run.name, "--select", "best"])
    assert bad.exit_code == 2 and "rho" in bad.output and not (run / "retrain").exists()
    missing = runner.invoke(app, ["retrain", "--rho", "0.2", "--run", "nope", "--select", "best"])
    assert missing.exit_code == 2
    spent = runner.invoke(app, ["retrain", "--rho", "0.2", "--run", run.name, "--local-eval", "2"])
    assert spent.exit_code == 2 and "whole rollout budget" in spent.output, spent.output
    assert not (run / "retrain").exists()
    args = ["retrain", "--rho", "0.2", "--run", run.name, "--candidates", "2", "--updates", "10"]
    prompted = runner.invoke(app, args, input="9\n1\n")  # a mistyped choice is asked again
    assert prompted.exit_code == 0, prompted.output
    assert "selected candidate 1" in prompted.output and "held-out critic loss" in prompted.output
    assert "no candidate 9: one of 1, 2" in prompted.output
    history = json.loads((run / "history.json").read_text())
    assert history[-1]["kind"] == "retrain" and history[-1]["selected"] == 1
    again = runner.invoke(app, [*args, "--select", "best"])
    assert again.exit_code == 0 and (run / "retrain" / "r2" / "retrain.json").is_file()
