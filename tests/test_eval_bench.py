"""`bench lego|cable`'s pipeline on the fake task: every method trained, evaluated, aggregated."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from eval_fakes import progress_session, write_contract
from rollout_fakes import SPEC

from parts_cli import baselines
from parts_cli.evaluation.bench import (
    DEFAULT_METHODS,
    POLICIES,
    BenchConfig,
    bench_inputs,
    run_bench,
)
from parts_cli.tasks import TASKS


def _toy_bench(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, train_seeds: int) -> BenchConfig:
    """A bench of the fake task: small budgets, a quick baseline learner, three episodes."""
    torch.set_num_threads(1)
    monkeypatch.setitem(TASKS, "toy_grasp", lambda: SPEC)
    monkeypatch.setattr(
        baselines, "BASELINE_LEARNER", {"updates_per_attempt": 4, "warmup_attempts": 1}
    )
    contract = write_contract(tmp_path)
    return BenchConfig(
        contract=str(contract), train_seeds=train_seeds, budget_s=20.0,
        eval_seeds=[1000, 1001, 1002], retrain_updates=20, candidates=2,
    )  # fmt: skip


@pytest.mark.slow
def test_bench_trains_evaluates_and_aggregates(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _toy_bench(tmp_path, monkeypatch, train_seeds=2)
    assert config.methods == list(DEFAULT_METHODS) and "dsrl" not in config.methods
    # DSRL too, by name (RLT cannot take the toy task's recurring grasp: tests/test_baselines.py;
    # EXPO-FT fine-tunes a flow base policy, which the toy task has not: tests/test_train_sim.py)
    toy = [m for m in POLICIES if m not in ("rlt", "expo_ft")]
    config = config.model_copy(update={"methods": toy[1:]})
    stages: list[str] = []
    result = run_bench(tmp_path / "bench", config, stages.append, factory=progress_session)
    assert list(result["policies"]) == toy
    assert result["stage"] == "grasp"  # the contract's subtask, a stage of the task's report
    for name, policy in result["policies"].items():
        assert set(policy["per_seed"]) == {"0", "1"}
        rates = [policy["per_seed"][s]["per_stage"]["grasp"] for s in ("0", "1")]
        assert policy["stage_mean_spread"][0] == pytest.approx(sum(rates) / 2), name
        mean, spread = policy["progress_mean_spread"]
        values = [policy["per_seed"][s]["progress"] for s in ("0", "1")]
        assert mean == pytest.approx(sum(values) / 2) and spread >= 0.0, name
    assert (
        result["policies"]["base"]["progress_mean_spread"][1] == 0.0
    )  # the same base, the same seeds
    folder = tmp_path / "bench"
    for path in (
        "bench.json",
        "bench.md",
        "bench.png",
        "eval_s0/evaluation.json",
        "eval_s1/report.md",
    ):
        assert (folder / path).is_file(), path
    history = json.loads((folder / "parts_s0" / "history.json").read_text())
    assert [phase["kind"] for phase in history] == ["online", "retrain", "online"]
    ablation = json.loads((folder / "parts_no_retrain_s0" / "history.json").read_text())
    assert [phase["kind"] for phase in ablation] == ["online", "online"]
    assert history[0]["attempts"] == ablation[0]["attempts"]  # forked at the retraining point
    evaluated = json.loads((folder / "eval_s0" / "evaluation.json").read_text())["policies"]
    for baseline in ("full_task_rl", "full_task_rl_masked", "dsrl"):  # no synthetic bottleneck
        assert evaluated[baseline]["bottlenecks"] == {}, baseline
    assert set(evaluated["parts"]["bottlenecks"]) == {"toy_grasp"}
    for baseline in ("full_task_rl_s1", "dsrl_s1"):
        state = json.loads((folder / baseline / "state.json").read_text())
        assert state["spent_s"] == pytest.approx(20.0, abs=0.1)  # the same budget as PARTS
    assert "| parts |" in (folder / "bench.md").read_text()


@pytest.mark.slow
def test_a_bench_with_a_constant_reports_it_beside_the_base_and_refuses_a_bad_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from parts_cli.errors import InputError
    from parts_cli.evaluation.evaluate import evaluate_targets
    from parts_cli.evaluation.targets import constant_target

    config = _toy_bench(tmp_path, monkeypatch, train_seeds=2)
    refused = config.model_copy(update={"constant": ["right.gripper=0.9"]})  # over the bound
    with pytest.raises(InputError, match="beyond toy_grasp's bound"):
        run_bench(tmp_path / "refused", refused, factory=progress_session)
    assert not (tmp_path / "refused").exists()  # nothing written for bad input

    config = config.model_copy(update={"constant": ["right.gripper=-0.2"], "methods": ["parts"]})
    result = run_bench(tmp_path / "bench", config, factory=progress_session)
    assert list(result["policies"]) == ["base", "constant", "parts"]
    fixed = result["policies"]["constant"]
    assert fixed["per_seed"]["0"] == fixed["per_seed"]["1"]  # evaluated once, like the base
    assert fixed["progress_mean_spread"][1] == 0.0
    # the same figures as the fixed residual evaluated alone on the bench's seeds
    alone = constant_target(progress_session(), {"toy_grasp": {"right.gripper": -0.2}})
    evaluation, _ = evaluate_targets([alone], config.eval_seeds, tmp_path / "alone")
    assert fixed["per_seed"]["0"] == evaluation.policies["constant"].to_json()
    assert "| constant |" in (tmp_path / "bench" / "bench.md").read_text()


def test_bench_lego_cli_refuses_bad_input(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    runner = CliRunner()
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "bench.json").write_text("{}")
    new = str(tmp_path / "new")
    for args, fragment in (
        (["--rho", "2"], "--rho: 2.0 is outside [0, 1]"),
        # not a method of a recurring bottleneck (the LEGO grasp)
        (["--methods", "rlt"], "lego_grasp recurs"),
        (["--methods", "ppo"], "--methods: unknown ppo"),
        (["--seeds", "5"], "outside the evaluation range 1000..1999"),
        (["--out", str(taken)], "exists and is not empty"),
        (["--budget", "0m"], "is not a positive duration"),
        (["--constant", "right.gripper=9", "--out", new], "beyond lego_grasp's bound"),
        (["--constant", "right.x=0.01", "--out", new], "in no contract's action mask"),
    ):
        result = runner.invoke(app, ["bench", "lego", *args])
        assert result.exit_code == 2, (args, result.output)
        assert fragment in " ".join(result.output.split()), (args, result.output)
    assert (taken / "bench.json").read_text() == "{}"
    assert not (tmp_path / "new").exists()


class Killed(Exception):
    """Stands in for the bench process dying at one of its stages."""


def _kill_at(fragment: str, stages: list[str]) -> Callable[[str], None]:
    def stage(text: str) -> None:
        stages.append(text)
        if fragment in text:
            raise Killed(text)

    return stage


def _attempts(run_dir: Path) -> int:
    return len(list((run_dir / "replay").rglob("attempt_*.npz")))


@pytest.mark.slow
def test_a_bench_killed_between_its_steps_resumes_to_the_same_figures(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _toy_bench(tmp_path, monkeypatch, train_seeds=1)
    straight = run_bench(tmp_path / "straight", config, lambda text: None, progress_session)

    folder = tmp_path / "killed"
    stages: list[str] = []
    # killed after PARTS' first online phase and its fork, before the retraining
    with pytest.raises(Killed):
        run_bench(folder, config, _kill_at("parts, retraining", stages), progress_session)
    first_phase = _attempts(folder / "parts_s0")
    assert first_phase > 0 and _attempts(folder / "parts_no_retrain_s0") == first_phase
    # killed again after PARTS, its ablation and the first baseline, before the masked one
    with pytest.raises(Killed):
        run_bench(folder, config, _kill_at("full_task_rl_masked", stages), progress_session)
    trained = {name: _attempts(folder / f"{name}_s0") for name in POLICIES[1:4]}
    # a half-made setup of the masked baseline (baseline.json, no config.json yet) is started
    # again
    (folder / "full_task_rl_masked_s0").mkdir()
    (folder / "full_task_rl_masked_s0" / "baseline.json").write_text("{}")
    result = run_bench(folder, config, stages.append, progress_session)

    assert result["resumed"] and not straight["resumed"]
    assert "(of the invocation that resumed it)" in (folder / "bench.md").read_text()
    assert list(result["policies"]) == ["base", *DEFAULT_METHODS]
    for name in result["policies"]:
        assert result["policies"][name]["per_seed"] == straight["policies"][name]["per_seed"], name
    for name, attempts in trained.items():
        assert _attempts(folder / f"{name}_s0") == attempts, name  # kept, none lost or added
        assert _attempts(tmp_path / "straight" / f"{name}_s0") == attempts, name
    history = json.loads((folder / "parts_s0" / "history.json").read_text())
    assert [phase["kind"] for phase in history] == ["online", "retrain", "online"]
    ablation = json.loads((folder / "parts_no_retrain_s0" / "history.json").read_text())
    assert [phase["kind"] for phase in ablation] == ["online", "online"]
    assert not list(folder.glob(".fork-*"))


def test_bench_lego_resume_takes_the_recorded_settings(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    runner = CliRunner()
    empty = tmp_path / "empty"
    empty.mkdir()
    for args, fragment in (
        (["--resume"], "--resume: name the bench folder"),
        (["--resume", "--out", str(empty)], "holds no bench to resume"),
        (
            ["--resume", "--out", str(empty), "--budget", "5m", "--rho", "0.5"],
            "drop --budget, --rho",
        ),
    ):
        result = runner.invoke(app, ["bench", "lego", *args])
        assert result.exit_code == 2, (args, result.output)
        assert fragment in " ".join(result.output.split()), (args, result.output)
    (empty / "bench_config.json").write_text('{"budget_s": -1}')
    result = runner.invoke(app, ["bench", "lego", "--resume", "--out", str(empty)])
    assert result.exit_code == 2 and "not a bench configuration" in result.output
    assert list(empty.iterdir()) == [empty / "bench_config.json"]

    # the contract edited since the bench started: its runs would mix two contracts
    contract = write_contract(tmp_path)
    config = BenchConfig(contract=str(contract))
    recorded = config.model_copy(update={"inputs": bench_inputs(config)})
    (empty / "bench_config.json").write_text(recorded.model_dump_json())
    contract.write_text(contract.read_text() + "# edited\n")
    result = runner.invoke(app, ["bench", "lego", "--resume", "--out", str(empty)])
    assert result.exit_code == 2 and "the contract changed" in " ".join(result.output.split())
    # a finished bench has nothing to continue (its bench.json is kept as it is)
    (empty / "bench.json").write_text("{}")
    result = runner.invoke(app, ["bench", "lego", "--resume", "--out", str(empty)])
    assert result.exit_code == 2 and "is a finished bench" in " ".join(result.output.split())
    assert (empty / "bench.json").read_text() == "{}"


def test_each_bench_runs_its_own_task_only(tmp_path: Path) -> None:
    """`bench cable` refuses LEGO's contract and `bench lego` the cable's, new or resumed, and
    names the bench that runs it; nothing is written."""
    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    runner = CliRunner()
    for bench, contract, other in (
        ("cable", "contracts/lego_grasp.yaml", "lego"),
        ("lego", "contracts/cable_insert.yaml", "cable"),
    ):
        out = tmp_path / f"new-{bench}"
        result = runner.invoke(app, ["bench", bench, "--contract", contract, "--out", str(out)])
        assert result.exit_code == 2, result.output
        assert f"that is `parts bench {other}`" in " ".join(result.output.split())
        assert not out.exists()
    # a recorded LEGO bench is not continued by `bench cable`
    folder = tmp_path / "lego-bench"
    folder.mkdir()
    config = BenchConfig(contract="contracts/lego_grasp.yaml")
    recorded = config.model_copy(update={"inputs": bench_inputs(config)})
    (folder / "bench_config.json").write_text(recorded.model_dump_json())
    result = runner.invoke(app, ["bench", "cable", "--resume", "--out", str(folder)])
    assert result.exit_code == 2, result.output
    assert "runs lego_sort, and this bench runs cable_insert" in " ".join(result.output.split())
    assert list(folder.iterdir()) == [folder / "bench_config.json"]


def test_bench_lego_from_another_folder_runs_the_repos_contract(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without --contract, a folder with no `contracts/` of its own gets the repo's contract:
    the RLT refusal below needs it loaded (it reads that the LEGO grasp recurs)."""
    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["bench", "lego", "--methods", "rlt"])
    assert result.exit_code == 2
    assert "lego_grasp recurs" in " ".join(result.output.split())
    assert not (tmp_path / "runs").exists()
