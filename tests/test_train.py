"""`parts train` / `parts dry-run`: the run folder, stopping, resuming, budgets, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from rollout_fakes import (
    CONTRACT,
    fake_session,
    fake_session_factory,
    make_contract,
    write_contract,
)
from typer.testing import CliRunner

from parts_cli.checkpoints import current_checkpoint, load_actor
from parts_cli.cli.app import app
from parts_cli.errors import InputError
from parts_cli.learner.metrics import read_metrics
from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import resume_run, start_run
from parts_cli.replay import ReplayStore
from parts_cli.rollout.dry_run import constant_residuals, dry_run
from parts_cli.runs import parse_duration

torch.set_num_threads(1)
runner = CliRunner()


def new_run(tmp_path: Path, budget_s: float = 8.0):  # type: ignore[no-untyped-def]
    config = TrainConfig(
        contracts=[str(write_contract(tmp_path))], budget_s=budget_s, checkpoint_every=3
    )
    return start_run(config, tmp_path / "runs", "r1", fake_session_factory)


def test_a_run_folder_describes_itself(tmp_path: Path) -> None:
    trainer = new_run(tmp_path)
    status = trainer.run()
    run = tmp_path / "runs" / "r1"
    assert status.end_reason == "budget" and status.attempts > 3 and status.updates > 0
    assert (tmp_path / "runs" / "latest").resolve() == run.resolve()
    assert TrainConfig.model_validate_json((run / "config.json").read_text()).budget_s == 8.0
    assert (run / "contracts" / "toy_grasp.yaml").exists() and (
        run / "contracts" / "toy_grasp.json"
    ).exists()
    assert len(ReplayStore(run / "replay" / "toy_grasp")) == status.attempts
    assert len(read_metrics(run)) == status.attempts
    assert list((run / "tb").glob("events.out.tfevents.*"))
    assert (run / "learning_curve.png").stat().st_size > 1000
    checkpoint = current_checkpoint(run)
    assert (
        checkpoint is not None
        and json.loads((checkpoint / "toy_grasp" / "config.json").read_text())["attempts"]
        == status.attempts
    )
    assert load_actor(run, "toy_grasp").dims.chunk_size == 4
    state = json.loads((run / "state.json").read_text())
    assert state["total_s"] == 8.0 and state["spent_s"] == pytest.approx(8.0, abs=1e-6)
    [phase] = json.loads((run / "history.json").read_text())
    assert phase["kind"] == "online" and phase["attempts"] == status.attempts


def test_stop_request_ends_after_the_current_attempt_with_everything_saved(tmp_path: Path) -> None:
    trainer = new_run(tmp_path, budget_s=60.0)
    trainer.stop_requested = lambda: trainer.status.attempts >= 4
    status = trainer.run()
    run = tmp_path / "runs" / "r1"
    assert status.end_reason == "stopped" and status.attempts == 4
    assert len(ReplayStore(run / "replay" / "toy_grasp")) == 4
    assert json.loads((run / "history.json").read_text())[-1]["end_reason"] == "stopped"
    # resume keeps the total budget and continues numbering the attempts
    resumed = resume_run(tmp_path / "runs", None, None, fake_session_factory)
    assert resumed.ledger.total_s == 60.0 and resumed.ledger.spent_s == pytest.approx(
        status.budget_spent_s
    )
    assert resumed.status.attempts == 4
    resumed.stop_requested = lambda: resumed.status.attempts >= 6
    assert resumed.run().attempts == 6
    assert [r.attempt_id for r in ReplayStore(run / "replay" / "toy_grasp").load()] == list(
        range(6)
    )
    assert [p["id"] for p in json.loads((run / "history.json").read_text())] == [1, 2]


def test_resume_removes_what_a_kill_left_half_written(tmp_path: Path) -> None:
    new_run(tmp_path, budget_s=4.0).run()
    run = tmp_path / "runs" / "r1"
    state = (run / "state.json").read_text()
    stale = [
        run / ".tmp-state.json-k9",
        run / ".tmp-history.json-k9",
        run / "checkpoints" / ".tmp-c-1",
    ]
    stale[0].write_text('{"total_s": 1')  # a torn write of state.json
    stale[1].write_text("[")
    stale[2].mkdir()
    (stale[2] / "actor.safetensors").write_bytes(b"\0")
    trainer = resume_run(tmp_path / "runs", "r1", None, fake_session_factory)
    assert not any(path.exists() for path in stale) and not list(run.rglob(".tmp-*"))
    assert json.loads((run / "state.json").read_text()) == json.loads(state)
    assert trainer.ledger.total_s == 4.0


def test_resume_after_a_kill_before_the_ledger_was_saved_reruns_no_episode(
    tmp_path: Path,
) -> None:
    """Killed between an attempt's replay file and the ledger's save: the budget and the episode
    count come back from the recorded attempts, so the next episode is a new seed."""
    new_run(tmp_path, budget_s=4.0).run()
    run = tmp_path / "runs" / "r1"
    records = ReplayStore(run / "replay" / "toy_grasp").load()
    seeds = {record.meta["episode_seed"] for record in records}
    (run / "state.json").write_text(json.dumps({"total_s": 4.0, "spent_s": 0.0, "episodes": 0}))
    trainer = resume_run(tmp_path / "runs", "r1", 8.0, fake_session_factory)
    assert trainer.ledger.spent_s == pytest.approx(records[-1].meta["budget_spent_s"])
    trainer.run()
    later = ReplayStore(run / "replay" / "toy_grasp").load()[len(records) :]
    assert later and not seeds & {record.meta["episode_seed"] for record in later}


def test_resume_with_a_new_budget_sets_the_total(tmp_path: Path) -> None:
    new_run(tmp_path, budget_s=4.0).run()
    trainer = resume_run(tmp_path / "runs", "r1", 10.0, fake_session_factory)
    assert trainer.ledger.total_s == 10.0
    trainer.run()
    state = json.loads((tmp_path / "runs" / "r1" / "state.json").read_text())
    assert state["spent_s"] == pytest.approx(10.0, abs=1e-6)


def test_resume_with_the_budget_already_spent_is_not_refused_for_a_rounding(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from parts_cli.learner import train

    new_run(tmp_path, budget_s=4.0).run()
    # on the sim a sum of step times overshoots a 45 s budget by 1e-11 s
    monkeypatch.setattr(train, "recorded_ledger", lambda run_dir, seed: (4.0 + 1e-11, 1))
    trainer = resume_run(tmp_path / "runs", "r1", 4.0, fake_session_factory)
    assert trainer.ledger.exhausted
    with pytest.raises(InputError, match="below what the run has spent"):
        resume_run(tmp_path / "runs", "r1", 3.9, fake_session_factory)


def test_cli_rejects_bad_input_with_exit_2(tmp_path: Path) -> None:
    new_run(tmp_path, budget_s=4.0).run()
    runs = str(tmp_path / "runs")
    below = runner.invoke(app, ["train", "--resume", "r1", "--runs-dir", runs, "--budget", "2s"])
    assert below.exit_code == 2 and "--budget" in below.output and "already spent" in below.output
    assert json.loads((tmp_path / "runs" / "r1" / "state.json").read_text())["total_s"] == 4.0
    bare = runner.invoke(app, ["train"])
    assert bare.exit_code == 2
    assert "give at least one contract file" in " ".join(bare.output.split()), bare.output
    bad = runner.invoke(app, ["train", "--contract", "c.yaml", "--budget", "soon"])
    assert bad.exit_code == 2 and "--budget" in bad.output
    taken = runner.invoke(app, ["train", "--contract", "c.yaml", "--run", "r1", "--runs-dir", runs])
    assert taken.exit_code == 2 and "exists" in taken.output
    both = runner.invoke(app, ["train", "--resume", "--contract", "c.yaml", "--runs-dir", runs])
    assert both.exit_code == 2
    assert "drop --contract/--baseline" in " ".join(both.output.split()), both.output
    missing = runner.invoke(app, ["train", "--resume", "--runs-dir", str(tmp_path / "none")])
    assert missing.exit_code == 2 and "Traceback" not in missing.output
    assert "no run yet" in " ".join(missing.output.split()), missing.output
    # a resumed run keeps its own settings: flags that would change them are refused, not ignored
    for flag, value in (("--seed", "3"), ("--backend", "remote://1.2.3.4:5"), ("--seed", "0")):
        ignored = runner.invoke(app, ["train", "--resume", "r1", "--runs-dir", runs, flag, value])
        assert ignored.exit_code == 2 and f"drop {flag}" in ignored.output, ignored.output
    # `--resume --run NAME` is the run NAME (not runs/latest), and two names are refused
    two = runner.invoke(app, ["train", "--resume", "r1", "--run", "r2", "--runs-dir", runs])
    assert two.exit_code == 2 and "two runs" in two.output
    named = runner.invoke(app, ["train", "--resume", "--run", "nosuch", "--runs-dir", runs])
    assert named.exit_code == 2 and "nosuch" in named.output
    twice = runner.invoke(app, ["train", "-c", "c.yaml", "-c", "./c.yaml", "--runs-dir", runs])
    assert twice.exit_code == 2 and "given twice" in twice.output, twice.output


def test_durations() -> None:
    assert parse_duration("20m") == 1200.0 and parse_duration("90s") == 90.0
    assert parse_duration("1.5h") == 5400.0 and parse_duration("45") == 45.0


def test_dry_run_compares_the_verifier_with_ground_truth() -> None:
    report = dry_run(fake_session(), episodes=2, max_episode_s=6.0)
    matrix = report.confusion["toy_grasp"]
    assert matrix.true_positive > 0 and matrix.true_negative > 0
    assert matrix.false_positive == 0 and matrix.false_negative == 0
    assert len(report.episodes) == 2 and report.episodes[0].events[0].kind == "entry"
    never = dry_run(
        fake_session(make_contract(entry={"when": "ee.z >= 50 cm"})), episodes=1, max_episode_s=2.0
    )
    assert any("never fired" in flag for flag in never.flags)
    json.dumps(report.to_json())


def test_dry_run_tells_a_motion_budget_cut_from_a_verifier_miss() -> None:
    # A persistence longer than the motion budget: every held brick runs out of budget first.
    slow = make_contract(success={**CONTRACT["success"], "hold_s": 5.0})
    report = dry_run(fake_session(slow), episodes=2, max_episode_s=6.0)
    matrix = report.confusion["toy_grasp"]
    assert matrix.false_negative > 0 and matrix.missed_at_budget == matrix.false_negative
    assert any("ended by the motion budget while the ground truth held" in f for f in report.flags)
    assert (
        dry_run(fake_session(), episodes=2, max_episode_s=6.0)
        .confusion["toy_grasp"]
        .missed_at_budget
        == 0
    )


def test_dry_run_measures_what_exploration_noise_alone_costs() -> None:
    plain = dry_run(fake_session(), episodes=3, max_episode_s=6.0, exploration=True)
    assert plain.explored is not None and plain.clean["toy_grasp"].successes > 0
    # No noise: the second pass is the first one, attempt for attempt.
    silent = make_contract(learner={**CONTRACT["learner"], "exploration_noise": 0.0})
    same = dry_run(fake_session(silent), episodes=3, max_episode_s=6.0, exploration=True)
    assert same.explored is not None
    assert vars(same.explored["toy_grasp"]) == vars(same.clean["toy_grasp"])
    assert not any("exploration noise" in flag for flag in same.flags)
    # A fresh draw per chunk as wide as the action range: one positive draw while the brick
    # is held opens the gripper out of its holding band.
    loud = make_contract(
        learner={**CONTRACT["learner"], "exploration_noise": 3.0, "exploration_correlation_s": 0.0}
    )
    noisy = dry_run(fake_session(loud), episodes=3, max_episode_s=6.0, exploration=True)
    assert noisy.explored is not None
    clean, explored = noisy.clean["toy_grasp"], noisy.explored["toy_grasp"]
    assert clean.rate is not None and explored.rate is not None
    assert explored.rate < clean.rate / 2
    assert any("exploration noise alone (sigma 3" in flag for flag in noisy.flags)
    assert json.loads(json.dumps(noisy.to_json()))["local_success_with_exploration"]["toy_grasp"]
    # Without the option nothing extra runs or is flagged.
    assert dry_run(fake_session(loud), episodes=1, max_episode_s=6.0).explored is None


def test_dry_run_measures_a_constant_residual_against_the_zero_one() -> None:
    session = fake_session()
    # A constant of zero is the zero residual: the extra pass repeats the first, attempt for attempt.
    zero = dry_run(
        session, 3, max_episode_s=6.0, constants=constant_residuals(session, ["right.gripper=0"])
    )
    assert zero.constant is not None and zero.clean["toy_grasp"].successes > 0
    assert vars(zero.constant["toy_grasp"]) == vars(zero.clean["toy_grasp"])
    # The gripper held open by the whole bound: nothing is ever grasped.
    opened_spec = constant_residuals(session, ["right.gripper=+0.5"])
    assert opened_spec == {"toy_grasp": {"right.gripper": 0.5}}
    opened = dry_run(fake_session(), 3, max_episode_s=6.0, constants=opened_spec)
    assert opened.constant is not None
    assert opened.constant["toy_grasp"].successes == 0 < opened.clean["toy_grasp"].successes
    data = json.loads(json.dumps(opened.to_json()))
    assert data["constant_residual"] == {"toy_grasp": {"right.gripper": 0.5}}
    assert data["local_success_with_constant"]["toy_grasp"]["attempts"] > 0
    assert dry_run(fake_session(), 1, max_episode_s=6.0).constant is None
    for spec, message in (
        ("right.gripper", "expected COORDINATE=VALUE"),
        ("right.gripper=closed", "expected COORDINATE=VALUE"),
        ("right.gripper=nan", "nan is not a finite number"),
        ("right.yaw=0.1", "right.yaw is in no contract's action mask .toy_grasp: right.gripper."),
        ("right.gripper=-0.6", "-0.6 is beyond toy_grasp's bound of \\+-0.5 on right.gripper"),
    ):
        with pytest.raises(InputError, match=message):
            constant_residuals(session, [spec])


def test_dry_run_cli_rejects_a_constant_beyond_the_bound() -> None:
    result = runner.invoke(
        app, ["dry-run", "-c", "contracts/lego_grasp.yaml", "--constant", "right.gripper=-0.7"]
    )
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "--constant right.gripper=-0.7: -0.7 is beyond lego_grasp's bound" in result.output


def test_baseline_flag_rejects_an_unknown_kind_and_several_contracts(tmp_path: Path) -> None:
    runner = CliRunner()
    unknown = runner.invoke(
        app,
        [
            "train",
            "--baseline",
            "nope",
            "-c",
            "contracts/lego_grasp.yaml",
            "--runs-dir",
            str(tmp_path),
        ],
    )
    assert unknown.exit_code == 2
    assert "--baseline 'nope'" in unknown.output
    two = runner.invoke(
        app,
        ["train", "--baseline", "full-task", "-c", "contracts/lego_grasp.yaml", "-c",
         "contracts/lego_grasp.yaml", "--runs-dir", str(tmp_path)],
    )  # fmt: skip
    assert two.exit_code == 2
    assert "give exactly one --contract" in " ".join(two.output.split()), two.output
    recurring = runner.invoke(
        app,
        ["train", "--baseline", "rlt", "-c", "contracts/lego_grasp.yaml", "--runs-dir",
         str(tmp_path)],
    )  # fmt: skip
    assert recurring.exit_code == 2 and "Traceback" not in recurring.output
    assert "lego_grasprecurs" in "".join(recurring.output.split())  # rich folds long lines
    held_out = runner.invoke(
        app,
        ["train", "--baseline", "expo-ft", "-c", "contracts/lego_grasp.yaml", "--runs-dir",
         str(tmp_path), "--eval-attempts", "4"],
    )  # fmt: skip
    assert held_out.exit_code == 2 and "Traceback" not in held_out.output
    assert "parts eval --run" in " ".join(held_out.output.split())
    assert not any(tmp_path.iterdir())  # nothing written for bad input


def test_a_resumed_run_replots_its_held_out_curve(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from eval_fakes import progress_session, trained_run

    from parts_cli.evaluation.local_curve import local_curve, run_checkpoints
    from parts_cli.learner import online

    run = trained_run(tmp_path, budget_s=15.0)
    saved = local_curve(run, run_checkpoints(run), 4, session_factory=progress_session)
    plotted = []
    replot = online.plot_learning_curve

    def spy(run_dir: Path, records: list, curve: list | None = None) -> Path:
        plotted.append(curve)
        return replot(run_dir, records, curve=curve)

    monkeypatch.setattr(online, "plot_learning_curve", spy)
    resume_run(run.parent, run.name, 25.0, progress_session).run()

    def points(curve: list | None) -> list:
        return [
            (p.checkpoint.name, p.checkpoint.budget_spent_s, p.checkpoint.retrained,
             {name: (r.successes, r.attempts, r.seeds) for name, r in p.results.items()})
            for p in curve or []
        ]  # fmt: skip

    assert len(saved) >= 2 and points(plotted[-1]) == points(saved)  # the PNG keeps it


def test_a_damaged_held_out_curve_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    from eval_fakes import progress_session, trained_run

    run = trained_run(tmp_path, budget_s=8.0)
    (run / "local_curve.json").write_text('{"points": [{"checkpoint": "base"}]}')
    before = (run / "state.json").read_bytes(), (run / "config.json").read_bytes()
    with pytest.raises(InputError, match="local_curve.json"):
        resume_run(run.parent, run.name, 20.0, progress_session)
    assert ((run / "state.json").read_bytes(), (run / "config.json").read_bytes()) == before


def test_resume_leaves_the_temporaries_of_processes_it_does_not_lock_out(tmp_path: Path) -> None:
    new_run(tmp_path, budget_s=4.0).run()
    run = tmp_path / "runs" / "r1"
    (run / "eval").mkdir()
    (run / "eval" / ".lock").touch()  # `parts eval` holds a lock of its own there
    live = [run / "eval" / ".tmp-report.md-ab12", run / ".tmp-local_curve.json-cd34"]
    for path in live:  # being written by a `parts eval` (--local) beside the run
        path.write_text("partial")
    resume_run(tmp_path / "runs", "r1", None, fake_session_factory)
    assert all(path.exists() for path in live)


def test_a_log_file_gets_the_final_table_once_with_the_whole_budget(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import io

    from rich.console import Console

    import parts_cli.cli.train as train_cli

    log = io.StringIO()
    monkeypatch.setattr(train_cli, "console", Console(file=log, force_terminal=False, width=100))
    trainer = new_run(tmp_path, budget_s=8.0)
    status = train_cli.run_trainer(trainer, quiet=False)
    trainer.lock.release()
    spent = json.loads((tmp_path / "runs" / "r1" / "state.json").read_text())["spent_s"]
    assert status.budget_spent_s == pytest.approx(spent)  # not the time at the last attempt
    text = log.getvalue()
    assert text.count("parts train") == 1 and text.endswith("\n")
    assert f"{train_cli._minutes(spent)} used / 0:08" in text


def test_a_metrics_line_cut_by_a_kill_costs_only_itself(tmp_path: Path) -> None:
    """The resumed run's first row starts on a line of its own, so it is read back."""
    new_run(tmp_path, budget_s=4.0).run()
    run = tmp_path / "runs" / "r1"
    before = read_metrics(run)
    with open(run / "metrics.jsonl", "a") as stream:
        stream.write('{"attempt": 99, "contr')  # torn by a kill -9
    trainer = resume_run(tmp_path / "runs", "r1", 8.0, fake_session_factory)
    trainer.run()
    after = read_metrics(run)
    assert len(after) == trainer.status.attempts and after[: len(before)] == before
    assert any("actor_loss" in row for row in after)  # the actor's losses are logged too
