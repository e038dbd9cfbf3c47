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


def test_rho_of_the_failures_rounds_exact_halves_up() -> None:
    """0.29 of 50 is 14.5 (15 kept) though 0.29 * 50 is 14.499... in floats; likewise 0.35 of 90
    and 0.58 of 25; never more than there are, none of none."""
    halves = {(50, 0.29): 15, (90, 0.35): 32, (25, 0.58): 15}
    assert {case: failures_to_keep(*case) for case in halves} == halves
    assert failures_to_keep(5, 0.1) == 1 and failures_to_keep(3, 1.0) == 3
    assert failures_to_keep(0, 0.5) == 0 and failures_to_keep(7, 0.0) == 0


def test_curation_counts_only_the_attempts_the_learner_can_use() -> None:
    """An attempt with a NaN in its data (which the replay drops) and one a lost link cut short
    are neither curated nor counted among the failures that rho samples."""
    records = [_record(0, True), _record(1, False), _record(2, False), _record(3, False)]
    records[1].rewards[0, 0] = np.nan
    records[2].source = "link"
    curated = curate(records, 1.0, seed=0)
    assert curated.success_ids == [0] and curated.failure_ids_kept == [3]
    assert curated.failures_total == 1
    nan_success = _record(4, True)
    nan_success.states[0, 0] = np.inf
    assert curate([*records, nan_success], 1.0, seed=0).success_ids == [0]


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
    # fresh: the trunk is neither the online actor's nor an untouched copy of it, nor the
    # online actor fine-tuned (10 updates move its weights by ~0.001; a fresh draw by ~0.1)
    assert not torch.equal(first.trunk[0].weight, online.trunk[0].weight)
    assert (first.trunk[0].weight - online.trunk[0].weight).abs().mean().item() > 0.05
    assert all(
        set(c.scores["toy_grasp"]) == {"heldout_critic_loss", "bc_success", "q_mean"}
        for c in result.candidates
    )
    assert result.best() == 3  # nothing scored locally: the candidate with the most updates


def test_best_ranks_local_success_then_the_later_candidate(run_dir: Path, tmp_path: Path) -> None:
    """The stated rule: the highest Wilson lower bound of local success where scored, whatever the
    held-out critic loss says; among equals (or with no local evaluation) the later candidate."""
    from parts_cli.learner.retrain import SELECTION_RULE

    result = retrain(_copy(run_dir, tmp_path), RetrainConfig(rho=0.2, candidates=3, updates=15))
    first, second, third = result.candidates
    first.scores["toy_grasp"]["heldout_critic_loss"] = 0.0  # the lowest loss ranks nothing
    assert result.best() == 3
    first.local, second.local, third.local = {"toy_grasp": (9, 10)}, {"toy_grasp": (18, 20)}, {}
    assert result.best() == 2  # 18/20 has the higher lower bound than 9/10; unscored ranks last
    first.local = {"toy_grasp": (18, 20)}
    assert result.best() == 2  # a tie goes to the later candidate
    assert "later candidate" in SELECTION_RULE and "critic loss" not in SELECTION_RULE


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
    assert "runs/nope: no such run folder" in " ".join(missing.output.split()), missing.output
    spent = runner.invoke(app, ["retrain", "--rho", "0.2", "--run", run.name, "--local-eval", "2"])
    assert spent.exit_code == 2 and "whole rollout budget" in spent.output, spent.output
    assert not (run / "retrain").exists()
    args = ["retrain", "--rho", "0.2", "--run", run.name, "--candidates", "2", "--updates", "10"]
    prompted = runner.invoke(app, args, input="9\n1\n")  # a mistyped choice is asked again
    assert prompted.exit_code == 0, prompted.output
    assert (
        "selected candidate 1" in prompted.output
        and "critic loss (curated attempts)" in prompted.output
    )
    assert "no candidate 9: one of 1, 2" in prompted.output
    history = json.loads((run / "history.json").read_text())
    assert history[-1]["kind"] == "retrain" and history[-1]["selected"] == 1
    again = runner.invoke(app, [*args, "--select", "best"])
    assert again.exit_code == 0 and (run / "retrain" / "r2" / "retrain.json").is_file()


def _stopping_scorer(stop_at: int):  # type: ignore[no-untyped-def]
    """A local scorer whose robot operator stops it during candidate `stop_at`'s evaluation
    (as `RunScorer` raises it): the candidates before keep a score, it and the rest have none."""
    from parts_cli.learner.retrain import ScoringStopped

    calls: list[int] = []

    def scorer(networks, attempts):  # type: ignore[no-untyped-def]
        calls.append(1)
        if len(calls) == stop_at:
            raise ScoringStopped("stopped by the robot's operator after 1 local attempts", 0.5)
        return {name: (1, attempts) for name in networks}, 1.0

    return scorer


def _cli(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    monkeypatch.chdir(tmp_path)  # `parts retrain` finds runs/ here
    runner = CliRunner()

    def invoke(*args: str, input: str | None = None):  # type: ignore[no-untyped-def]
        result = runner.invoke(app, ["retrain", *args], input=input)
        return result, " ".join(result.output.split())  # rich's wrapping undone

    return invoke


def test_a_stopped_retraining_is_selected_later_by_number_not_by_best(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The operator's stop during --local-eval leaves r1 unselected: `--from r1 --select best`
    is refused (the local scores are partial), `--select 2` makes candidate 2 current with its
    retrain phase, and a resumed run redeploys it from the curated replay; a second selection
    of r1 is refused."""
    from parts_cli.runs import read_history

    run = _copy(run_dir, tmp_path)
    config = RetrainConfig(rho=0.5, candidates=3, updates=15, local_eval=2)
    result = retrain(run, config, _stopping_scorer(stop_at=2))
    assert result.stopped is not None and result.selected is None
    history, current, record = read_history(run), current_checkpoint(run), _tree(result.folder)
    with pytest.raises(InputError, match="partial local scores"):
        select_candidate(result, result.best())  # the rule is refused in the library too
    invoke = _cli(tmp_path, monkeypatch)

    best, output = invoke("--run", run.name, "--from", "r1", "--select", "best")
    assert best.exit_code == 2, best.output
    assert "partial local scores" in output and "Traceback" not in output
    assert "scored locally: candidate 1; not: 2, 3" in output
    assert f"parts retrain --run {run.name} --from r1 --select N" in output
    assert read_history(run) == history and current_checkpoint(run) == current
    assert _tree(result.folder) == record  # nothing written

    chosen, output = invoke("--run", run.name, "--from", "r1", "--select", "2")
    assert chosen.exit_code == 0, chosen.output
    assert "selected candidate 2" in output and "stopped: stopped by the robot" in output
    assert current_checkpoint(run) == run / "checkpoints" / "retrain1_c2"
    phases = read_history(run)
    assert [phase["kind"] for phase in phases] == ["online", "retrain"]
    assert phases[-1]["selected"] == 2 and phases[-1]["best"] is None
    assert "candidate 2 of 3" in phases[-1]["stopped"]
    saved = json.loads((result.folder / "retrain.json").read_text())
    assert saved["selected"] == 2 and saved["stopped"] == result.stopped
    assert saved["candidates"] == json.loads(record["retrain.json"])["candidates"]  # kept as is
    selected = load_actor(run, "toy_grasp").state_dict()
    candidate = load_actor(run, "toy_grasp", result.folder / "checkpoints" / "c2").state_dict()
    assert all(torch.equal(selected[k], candidate[k]) for k in candidate)
    curated = len(list((result.folder / "curated" / "toy_grasp").glob("attempt_*.npz")))
    trainer = resume_run(run.parent, run.name, budget_s=30.0, session_factory=progress_session)
    assert len(trainer.buffers["toy_grasp"].attempts) == curated  # redeployed from D~_1
    trainer.run()
    assert [phase["kind"] for phase in read_history(run)] == ["online", "retrain", "online"]

    again, output = invoke("--run", run.name, "--from", "r1", "--select", "1")
    assert again.exit_code == 2, again.output
    assert "candidate 2 of this retraining is already selected" in output
    assert "checkpoints/retrain1_c2" in output and "--rho RHO`) to choose anew" in output
    assert len(read_history(run)) == 3 and (run / "retrain" / "r1" / "retrain.json").is_file()


def test_an_interrupted_prompt_is_answered_later_with_from(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Standard input closed at the prompt (as a Ctrl-C there): exit 130, the retraining kept
    unselected, the command that selects later printed; it then selects at a prompt, and a
    number works in the retraining's own command too."""
    run = _copy(run_dir, tmp_path)
    invoke = _cli(tmp_path, monkeypatch)
    args = ["--rho", "0.2", "--run", run.name, "--candidates", "2", "--updates", "10"]
    cut, output = invoke(*args, input="")
    assert cut.exit_code == 130, cut.output
    later = f"`parts retrain --run {run.name} --from r1 --select N` selects candidate N later"
    assert later in output
    assert "Traceback" not in output and "selected candidate" not in output
    record = json.loads((run / "retrain" / "r1" / "retrain.json").read_text())
    assert record["selected"] is None and "selection" not in record
    assert [phase["kind"] for phase in json.loads((run / "history.json").read_text())] == ["online"]

    asked, output = invoke("--run", run.name, "--from", "r1", input="2\n")  # --select prompt
    assert asked.exit_code == 0, asked.output
    assert "critic loss (curated attempts)" in output and "selected candidate 2" in output
    assert current_checkpoint(run) == run / "checkpoints" / "retrain1_c2"

    numbered, output = invoke(*args, "--select", "1")
    assert numbered.exit_code == 0, numbered.output
    assert current_checkpoint(run) == run / "checkpoints" / "retrain2_c1"
    history = json.loads((run / "history.json").read_text())
    assert [(p["kind"], p.get("retrain"), p.get("selected")) for p in history] == [
        ("online", None, None), ("retrain", 1, 2), ("retrain", 2, 1)
    ]  # fmt: skip


def test_from_applies_a_choice_a_kill_left_recorded_before_refusing_it_as_made(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`--from r1 --select N` killed after its choice is recorded, before it is applied (a
    half-written checkpoint left staged): the next `--from r1` applies that choice first, as
    `parts retrain` and `parts train --resume` do, then refuses a second one; not the refusal
    alone, which left the run on its old checkpoint with the choice unapplied."""
    import parts_cli.learner.retrain as retrain_module
    from parts_cli.runs import read_history

    run = _copy(run_dir, tmp_path)
    result = retrain(run, RetrainConfig(rho=0.2, candidates=2, updates=10))
    staged = run / "checkpoints" / ".tmp-retrain1_c2-999999"

    def killed(run_dir: Path, folder: Path) -> Path:  # kill -9 inside the checkpoint's write
        staged.mkdir()
        (staged / "half_written.safetensors").write_bytes(b"\0")
        raise KeyboardInterrupt

    with monkeypatch.context() as patched:
        patched.setattr(retrain_module, "apply_selection", killed)
        with pytest.raises(KeyboardInterrupt):
            select_candidate(result, 2, by_operator=True)
    assert json.loads((result.folder / "retrain.json").read_text())["selection"] is not None
    before = current_checkpoint(run)
    assert before is not None and before.name != "retrain1_c2"
    assert [phase["kind"] for phase in read_history(run)] == ["online"]

    again, output = _cli(tmp_path, monkeypatch)("--run", run.name, "--from", "r1", "--select", "1")
    assert again.exit_code == 2, again.output
    assert "candidate 2 of this retraining is already selected" in output
    assert current_checkpoint(run) == run / "checkpoints" / "retrain1_c2"  # applied, once
    assert [(p["kind"], p.get("selected")) for p in read_history(run)] == [
        ("online", None), ("retrain", 2)
    ]  # fmt: skip
    assert not staged.exists()


def test_a_retraining_the_run_has_moved_on_from_is_not_selected(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An unselected r1 after which the run retrained again (r2), or after which online
    attempts were recorded (`parts train --resume`): refused, saying what came after."""
    from parts_cli.runs import read_history

    run = _copy(run_dir, tmp_path)
    invoke = _cli(tmp_path, monkeypatch)
    retrain(run, RetrainConfig(rho=0.2, candidates=1, updates=5))
    retrain(run, RetrainConfig(rho=0.2, candidates=1, updates=5))
    current = current_checkpoint(run)
    older, output = invoke("--run", run.name, "--from", "r1", "--select", "1")
    assert older.exit_code == 2, older.output
    assert "the run has moved on since this retraining (retraining r2 came after it)" in output
    assert current_checkpoint(run) == current and len(read_history(run)) == 1

    trainer = resume_run(run.parent, run.name, budget_s=30.0, session_factory=progress_session)
    trainer.run()  # online attempts after r2's curation
    latest, output = invoke("--run", run.name, "--from", "r2", "--select", "1")
    assert latest.exit_code == 2, latest.output
    assert "online attempt" in output and "of toy_grasp recorded after it" in output
    assert [phase["kind"] for phase in read_history(run)] == ["online", "online"]


def test_retrain_select_flags_and_records_are_checked(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Bad combinations and a damaged or missing record: exit 2, no traceback, nothing made."""
    run = _copy(run_dir, tmp_path)
    invoke = _cli(tmp_path, monkeypatch)
    base = ["--run", run.name]
    cases = {
        ("--from", "r1", "--rho", "0.2"): "--rho sets up a new retraining (drop it)",
        ("--from", "r1", "--candidates", "3", "--seed", "1"): "--candidates, --seed set up",
        ("--from", "r1", "--updates", "9", "--local-eval", "1"): "--updates, --local-eval set",
        ("--select", "best",): "--rho is required to retrain (or --from r<k>",
        ("--from", "x1"): "--from: 'x1' names no retraining",
        ("--from", "r\u00b2"): "--from: 'r\u00b2' names no retraining",  # a digit int() refuses
        ("--from", "r01"): "--from: 'r01' names no retraining",  # retrain/ holds r1, not r01
        ("--from", "r0"): "--from: 'r0' names no retraining",
        ("--from", "r1", "--select", "\u00b2"): "neither `prompt`, `best` nor a candidate's number",
        ("--rho", "0.2", "--select", "\u00b9"): "neither `prompt`, `best` nor a candidate's number",
        ("--from", "r1", "--select", "first"): "neither `prompt`, `best` nor a candidate's number",
        ("--rho", "0.2", "--candidates", "2", "--select", "3"): "there will be no candidate 3",
        ("--rho", "0.2", "--updates", "1", "--select", "2"): "a number from 1 to 1",
        ("--from", "r1", "--select", "1"): "no such retraining",
    }  # fmt: skip
    for args, message in cases.items():
        refused, output = invoke(*base, *args)
        assert refused.exit_code == 2, (args, refused.output)
        assert message in output and "Traceback" not in output, (args, output)
    assert not (run / "retrain").exists()

    current = current_checkpoint(run)
    result = retrain(run, RetrainConfig(rho=0.2, candidates=2, updates=10))
    path, named = result.folder / "retrain.json", f"runs/{run.name}/retrain/r1/retrain.json"
    unknown, output = invoke(*base, "--from", "r1", "--select", "3")
    assert unknown.exit_code == 2 and "candidate 3 does not exist" in output
    assert "critic loss" not in output  # refused before the candidates' table
    original = path.read_bytes()
    path.write_text(json.dumps({**json.loads(original), "candidates": "lost"}))
    damaged, output = invoke(*base, "--from", "r1", "--select", "1")
    assert damaged.exit_code == 2, damaged.output
    assert f"{named}: a retraining's record is damaged" in output and "Traceback" not in output
    path.unlink()
    missing, output = invoke(*base, "--from", "r1", "--select", "1")
    assert missing.exit_code == 2 and f"{named}: a retraining's record is missing" in output
    path.write_bytes(original)
    shutil.rmtree(result.folder / "curated" / "toy_grasp")
    torn, output = invoke(*base, "--from", "r1", "--select", "1")
    assert torn.exit_code == 2 and "curated/toy_grasp holds 0 attempts" in output, output
    assert current_checkpoint(run) == current
    assert len(json.loads((run / "history.json").read_text())) == 1  # nothing selected


def test_a_record_lacking_what_the_selection_rests_on_is_refused(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A hand-edited retrain.json that still parses but lacks what a late selection rests on:
    no curation (the run's current networks would have been deployed as candidate 1's), no
    last online attempt seen (a redeploy would replay every attempt after D~_1 again), a
    candidate's held-out loss (the table shows it), numbers that repeat. Exit 2 naming the
    file and why, nothing written."""
    run = _copy(run_dir, tmp_path)
    invoke = _cli(tmp_path, monkeypatch)
    result = retrain(run, RetrainConfig(rho=0.2, candidates=2, updates=10))
    path = result.folder / "retrain.json"
    written = path.read_bytes()
    original = json.loads(written)
    first, second = original["candidates"]
    cases = {
        "it records no retrained bottleneck": [{"composition": {}}, {"composition": []}],
        "online_last_attempt_ids lacks toy_grasp": [{"online_last_attempt_ids": {}}],
        "candidate 1 has no held-out loss of toy_grasp": [{"candidates": [{**first, "scores": {}}, second]}],
        "candidate 2 has no mean Q of toy_grasp": [{"candidates": [first, {**second, "scores": {"toy_grasp": {
            k: v for k, v in second["scores"]["toy_grasp"].items() if k != "q_mean"}}}]}],
        "its candidates' numbers repeat (1, 1)": [{"candidates": [first, first]}],
        "not where the evaluation stopped": [{"stopped": ""}, {"stopped": 0}, {"stopped": []}],
    }  # fmt: skip
    before = _tree(run)
    for reason, edits in cases.items():
        for edit in edits:
            path.write_text(json.dumps({**original, **edit}, indent=2))
            edited = _tree(run)
            refused, output = invoke("--run", run.name, "--from", "r1", "--select", "best")
            assert refused.exit_code == 2, (edit, refused.output)
            assert (
                f"runs/{run.name}/retrain/r1/retrain.json: a retraining's record is damaged"
                in output
            )
            assert reason in output and "Traceback" not in output, (edit, output)
            assert _tree(run) == edited  # nothing written
    path.write_bytes(written)
    assert _tree(run) == before
    chosen, output = invoke("--run", run.name, "--from", "r1", "--select", "best")
    assert chosen.exit_code == 0, chosen.output  # the record as written selects


def test_offline_retraining_clones_every_success_even_where_online_learning_filters() -> None:
    """`bc_q_filter` is an online setting: offline, the BC term is what keeps the fresh actor on
    the data, so retraining runs the contract's learner with it off and everything else kept."""
    from parts_cli.contract.load import load_contract
    from parts_cli.learner.retrain import offline_learner

    contract = load_contract(Path(__file__).parent.parent / "contracts" / "lego_grasp.yaml")
    assert contract.learner.bc_q_filter is True
    offline = offline_learner(contract)
    assert offline.bc_q_filter is False
    assert offline.model_dump() == {**contract.learner.model_dump(), "bc_q_filter": False}


def test_every_curated_attempt_trains_the_candidates_unless_a_holdout_is_asked_for() -> None:
    """The paper trains the fresh networks on the whole D~_k: with the default holdout 0 no
    success is kept out of training (they are the scarce ones); `--holdout F` keeps a
    stratified fraction out to score the candidates' losses on."""
    from parts_cli.learner.retrain import _split

    records = [_record(i, i % 4 == 0) for i in range(43)]
    curated = curate(records, 1.0, seed=5)
    assert RetrainConfig(rho=1.0).holdout == 0.0
    train, scored = _split(curated, 0.0, np.random.default_rng(0))
    assert {r.attempt_id for r in train.attempts} == {r.attempt_id for r in records}
    assert {r.attempt_id for r in scored.attempts} == {r.attempt_id for r in records}
    train, held = _split(curated, 0.15, np.random.default_rng(0))
    assert train.successes() == 11 - 2 and held.successes() == 2  # round(0.15 * 11)
    assert not {r.attempt_id for r in train.attempts} & {r.attempt_id for r in held.attempts}


def test_a_held_out_set_without_a_success_has_no_bc_error_rather_than_nan() -> None:
    """The BC error is toward successful residuals: with none held out it is None (null in
    retrain.json, which strict JSON allows), never a NaN that would refuse the record."""
    from rollout_fakes import make_contract

    from parts_cli.learner.networks import make_networks
    from parts_cli.learner.retrain import offline_scores
    from parts_cli.policy.residual import ResidualDims
    from parts_cli.replay import ReplayBuffer
    from parts_cli.writes import strict_json

    contract = make_contract()
    dims = ResidualDims(
        feature_dim=3, proprio_dim=1, chunk_size=2, action_dim=5, residual_dim=1, hidden=8
    )
    test = ReplayBuffer()
    assert test.add(_record(0, success=False)) and test.add(_record(1, success=False))
    scores = offline_scores(make_networks(dims, contract.learner, seed=0), test, contract)
    assert scores["bc_success"] is None
    assert json.loads(strict_json(scores))["bc_success"] is None
    test.add(_record(2, success=True))
    scores = offline_scores(make_networks(dims, contract.learner, seed=0), test, contract)
    assert isinstance(scores["bc_success"], float) and scores["bc_success"] >= 0.0


def test_a_budget_that_runs_out_during_local_scoring_stops_it_rather_than_scoring_in_part() -> None:
    """Short of its attempts when the run's budget is spent, a candidate's local evaluation is a
    stop (so `best` is refused over partial scores), charging what ran; with budget to spare it
    returns its counts."""
    from rollout_fakes import Budget, fake_session

    from parts_cli.evaluation.local import natural_entry_success
    from parts_cli.learner.retrain import ScoringStopped

    session = fake_session()
    counts, charged = natural_entry_success(session, {}, attempts=2, budget=Budget(1e6))
    assert sum(attempts for _, attempts in counts.values()) >= 2 and charged > 0
    budget = Budget(1.0)
    with pytest.raises(ScoringStopped, match="the run's rollout budget ran out after ") as stop:
        natural_entry_success(session, {}, attempts=1000, budget=budget)
    assert stop.value.charged_s == pytest.approx(budget.spent) and budget.exhausted
