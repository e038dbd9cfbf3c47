"""`parts eval --local`: every checkpoint on the same held-out seeds, paired with the base."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from eval_fakes import constant_actor, progress_session, trained_run

from parts_cli.checkpoints import load_networks, save_checkpoint
from parts_cli.contract.models import Learner
from parts_cli.errors import InputError
from parts_cli.evaluation.local_curve import (
    BASE,
    constant_point,
    constant_specs,
    local_curve,
    run_checkpoints,
    select_checkpoints,
)
from parts_cli.learner.train import resume_run
from parts_cli.policy.base import SHIPPED_CHECKPOINT
from parts_cli.rollout.local_eval import evaluate_local
from parts_cli.runs import append_history, read_run_json

ATTEMPTS = 6


def _with_constant_checkpoint(run_dir: Path, label: str, value: float, info: dict) -> None:
    """Add a checkpoint whose actor outputs `value` everywhere."""
    nets, dims = load_networks(run_dir, "toy_grasp", Learner())
    constant_actor(nets.actor, value)
    save_checkpoint(run_dir, label, {"toy_grasp": nets}, {"toy_grasp": dims}, info)


def test_every_checkpoint_in_budget_order_with_the_base_first(tmp_path: Path) -> None:
    run_dir = trained_run(tmp_path, budget_s=30.0)
    points = run_checkpoints(run_dir)
    saved = sorted(p.name for p in (run_dir / "checkpoints").iterdir() if p.is_dir())
    assert points[0].name == BASE and points[0].budget_spent_s == 0.0
    assert sorted(point.name for point in points[1:]) == saved
    budgets = [point.budget_spent_s for point in points]
    assert budgets == sorted(budgets) and budgets[-1] == pytest.approx(
        read_run_json(run_dir / "state.json")["spent_s"]
    )
    # A retraining's checkpoint (no budget of its own) sits after the online one it followed.
    last = points[-1]
    _with_constant_checkpoint(run_dir, "retrain1_c1", 0.0, {"retrain": 1, "candidate": 1})
    append_history(
        run_dir,
        {"kind": "retrain", "checkpoint": "retrain1_c1", "budget_spent_s": last.budget_spent_s},
    )
    points = run_checkpoints(run_dir)
    assert [point.name for point in points[-2:]] == [last.name, "retrain1_c1"]
    assert points[-1].retrained and not any(point.retrained for point in points[:-1])
    assert [p.name for p in select_checkpoints(run_dir, "current")] == [BASE, "retrain1_c1"]
    with pytest.raises(InputError) as error:
        select_checkpoints(run_dir, f"{last.name},ckpt_999999")
    assert "ckpt_999999" in str(error.value.problems[0].what)
    assert last.name in (error.value.problems[0].hint or "")


def test_the_curve_pairs_each_checkpoint_with_the_base_on_the_same_seeds(tmp_path: Path) -> None:
    run_dir = trained_run(tmp_path, budget_s=20.0)
    spent = read_run_json(run_dir / "state.json")["spent_s"]
    # Two checkpoints that behave differently: one opens the gripper (nothing can be held).
    _with_constant_checkpoint(run_dir, "ckpt_opening", 0.9, {"budget_spent_s": spent + 1.0})
    _with_constant_checkpoint(run_dir, "ckpt_closing", -0.3, {"budget_spent_s": spent + 2.0})
    chosen = select_checkpoints(run_dir, "ckpt_opening,ckpt_closing")
    chosen = [run_checkpoints(run_dir)[0], *chosen]
    in_flight = run_dir / "replay" / "toy_grasp" / ".tmp-000999-1.npz"  # a live run's next write
    in_flight.write_bytes(b"partial")
    seen: list[str] = []
    curve = local_curve(
        run_dir, chosen, ATTEMPTS, session_factory=progress_session,
        on_point=lambda point: seen.append(point.checkpoint.name),
    )  # fmt: skip
    assert seen == [BASE, "ckpt_opening", "ckpt_closing"]
    base = evaluate_local(progress_session(), None, ATTEMPTS)["toy_grasp"]
    by_name = {point.checkpoint.name: point.results["toy_grasp"] for point in curve}
    assert by_name[BASE].to_json() == base.to_json()  # the zero residual is the base
    assert by_name["ckpt_opening"].successes == 0 < base.successes  # residuals really switched in
    assert all(result.attempts >= ATTEMPTS for result in by_name.values())
    assert {result.seeds[0] for result in by_name.values()} == {900_000}  # the same held-out seeds

    data = json.loads((run_dir / "local_curve.json").read_text())
    assert data["attempts"] == ATTEMPTS and data["seed_start"] == 900_000
    assert [point["checkpoint"] for point in data["points"]] == seen
    for point in data["points"]:
        assert set(point) == {
            "checkpoint", "budget_spent_s", "attempts_trained", "retrained", "contracts",
        }  # fmt: skip
        row = point["contracts"]["toy_grasp"]
        low, high = row["success_rate_ci95"]
        assert 0.0 <= low <= row["success_rate"] <= high <= 1.0
        assert row["successes"] <= row["attempts"] and row["true_successes"] <= row["attempts"]
    assert (run_dir / "learning_curve.png").stat().st_size > 1000
    assert in_flight.read_bytes() == b"partial"  # read only: nothing of the run's replay touched


def test_cli_refuses_full_task_options_and_unknown_checkpoints(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    run_dir = trained_run(tmp_path, budget_s=10.0)
    runner = CliRunner()
    clash = runner.invoke(app, ["eval", "--local", "--run", str(run_dir), "--video"])
    assert clash.exit_code == 2 and "--video" in clash.output
    unknown = runner.invoke(
        app, ["eval", "--local", "--run", str(run_dir), "--checkpoints", "nope"]
    )
    assert unknown.exit_code == 2 and "nope" in unknown.output
    assert not (run_dir / "local_curve.json").exists()  # nothing written on bad input
    (run_dir / "baseline.json").write_text(json.dumps({"name": "full_task_rl"}))
    baseline = runner.invoke(app, ["eval", "--local", "--run", str(run_dir)])
    assert baseline.exit_code == 2 and "full-task baseline" in baseline.output


def test_a_constant_residual_runs_on_the_curve_seeds_and_bad_specs_are_refused(
    tmp_path: Path,
) -> None:
    run_dir = trained_run(tmp_path, budget_s=10.0)
    with pytest.raises(InputError, match="0.9 is beyond toy_grasp's bound of \\+-0.5"):
        constant_specs(run_dir, ["right.gripper=0.9"], progress_session)
    session, residual = constant_specs(run_dir, ["right.gripper=+0.5"], progress_session)
    assert residual == {"toy_grasp": {"right.gripper": 0.5}}
    held_open = constant_point(session, residual, ATTEMPTS)  # the whole bound: nothing held
    zero = constant_point(session, {"toy_grasp": {"right.gripper": 0.0}}, ATTEMPTS)
    base = evaluate_local(progress_session(), None, ATTEMPTS)["toy_grasp"]
    assert zero.results["toy_grasp"].to_json() == base.to_json()  # the same held-out seeds
    assert held_open.results["toy_grasp"].successes == 0 < base.successes
    assert held_open.label == "constant right.gripper +0.5"
    assert held_open.to_json()["contracts"]["toy_grasp"]["attempts"] >= ATTEMPTS


@pytest.mark.slow
@pytest.mark.skipif(not (SHIPPED_CHECKPOINT / "config.json").exists(), reason="no base policy")
def test_two_workers_give_the_serial_curve_on_the_sim(tmp_path: Path) -> None:
    from parts_cli.learner.online import TrainConfig
    from parts_cli.learner.train import start_run
    from parts_cli.rollout.session import open_session

    torch.set_num_threads(1)
    contract = Path(__file__).resolve().parent.parent / "contracts" / "lego_grasp.yaml"
    config = TrainConfig(contracts=[str(contract)], budget_s=5.0, seed=0)
    trainer = start_run(config, tmp_path, "sim", session_factory=open_session)
    trainer.run()
    run_dir = tmp_path / "sim"
    nets = trainer.networks["lego_grasp"]
    constant_actor(nets.actor, -0.6)
    save_checkpoint(run_dir, "closing", trainer.networks, trainer.dims, {"budget_spent_s": 6.0})
    points = run_checkpoints(run_dir)
    serial = local_curve(run_dir, points, 2, workers=1)
    serial_json = (run_dir / "local_curve.json").read_text()
    parallel = local_curve(run_dir, points, 2, workers=2)
    assert (run_dir / "local_curve.json").read_text() == serial_json
    assert [p.to_json() for p in parallel] == [p.to_json() for p in serial]
    results = {p.checkpoint.name: p.results["lego_grasp"] for p in serial}
    assert results["closing"].to_json() != results[BASE].to_json()  # switched in, in workers too

    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    args = ["eval", "--local", "--run", str(run_dir), "--checkpoints", "current"]
    args += ["--attempts", "2", "--json", str(tmp_path / "local.json")]
    bad = CliRunner().invoke(app, [*args, "--constant", "right.gripper=-0.7"])
    assert bad.exit_code == 2 and "beyond lego_grasp's bound of +-0.5" in bad.output
    good = CliRunner().invoke(app, [*args, "--constant", "right.gripper=-0.25"])
    assert good.exit_code == 0, good.output
    (fixed,) = json.loads((tmp_path / "local.json").read_text())["constants"].values()
    assert fixed["residual"] == {"lego_grasp": {"right.gripper": -0.25}}
    assert fixed["contracts"]["lego_grasp"]["attempts"] >= 2
    assert "constant right.gripper -0.25" in good.output


def test_a_checkpoint_is_never_saved_over_and_an_unchanged_one_not_saved_again(
    tmp_path: Path,
) -> None:
    run_dir = trained_run(tmp_path, budget_s=30.0)
    root = run_dir / "checkpoints"
    current = (root / "current").read_text().strip()
    before = sorted(p.name for p in root.iterdir())
    inode = (root / current).stat().st_ino
    # resuming a run whose budget is spent checkpoints the same networks: nothing new
    resume_run(tmp_path, "run1", None, session_factory=progress_session).run()
    assert sorted(p.name for p in root.iterdir()) == before
    assert (root / current).stat().st_ino == inode  # not written again
    # other networks under a label that exists: a new folder, the saved one untouched
    weights = (root / current / "toy_grasp" / "actor.safetensors").read_bytes()
    _with_constant_checkpoint(run_dir, current, 0.5, {"attempts": 0})
    assert (root / "current").read_text().strip() == f"{current}.2"
    assert (root / current / "toy_grasp" / "actor.safetensors").read_bytes() == weights


def test_a_split_by_group_survives_the_json_and_shows_in_its_own_table() -> None:
    from parts_cli.cli.evaluate import local_group_table
    from parts_cli.evaluation.local_curve import CheckpointInfo, CurvePoint
    from parts_cli.rollout.local_eval import GroupCounts, LocalResult

    split = LocalResult(
        attempts=5,
        successes=3,
        true_successes=3,
        seeds=[900000],
        groups={"2.3 cm": GroupCounts(3, 1, 1), "2.6 cm": GroupCounts(2, 2, 2)},
    )
    again = LocalResult.from_json(json.loads(json.dumps(split.to_json())))
    assert again == split
    old_row = {key: value for key, value in split.to_json().items() if key != "groups"}
    assert LocalResult.from_json(old_row).groups == {}  # files written before the split

    unsplit = CurvePoint(CheckpointInfo(BASE, 0.0, 0), {"lego_grasp": LocalResult(attempts=2)})
    assert local_group_table([unsplit]) is None
    point = CurvePoint(CheckpointInfo("ckpt_000005", 60.0, 5), {"lego_grasp": split})
    table = local_group_table([unsplit, point])
    assert table is not None
    headers = [column.header for column in table.columns]
    assert headers == ["checkpoint", "lego_grasp 2.3 cm", "lego_grasp 2.6 cm"]
    cells = [list(column.cells) for column in table.columns]
    assert cells[1] == ["-", "33% 1/3"] and cells[2] == ["-", "100% 2/2"]
