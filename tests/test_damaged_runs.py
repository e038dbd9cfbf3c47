"""A damaged file in a run folder (or another input folder) is an input error naming the file:
exit 2 from the CLI, no traceback, and nothing written before it is found."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from eval_fakes import progress_session, trained_run
from typer.testing import CliRunner

from parts_cli.checkpoints import current_checkpoint
from parts_cli.cli.app import app
from parts_cli.errors import InputError
from parts_cli.evaluation.episodes import EvalTarget
from parts_cli.evaluation.evaluate import evaluate_targets
from parts_cli.evaluation.local_curve import local_curve, select_checkpoints
from parts_cli.learner.retrain import RetrainConfig, retrain, select_candidate
from parts_cli.learner.train import resume_run
from parts_cli.policy.base import SHIPPED_CHECKPOINT
from parts_cli.writes import check_output

runner = CliRunner()
NOT_UTF8 = b"\xff\xfe{\n"


@pytest.fixture
def run(trained: Path, tmp_path: Path) -> Path:
    """A fresh copy of the trained run, as tmp_path/run1."""
    copy = tmp_path / trained.name
    shutil.copytree(trained, copy, symlinks=True)
    return copy


def _tree(folder: Path) -> dict[str, bytes]:
    return {
        str(path.relative_to(folder)): path.read_bytes() if path.is_file() else b"<dir>"
        for path in sorted(folder.rglob("*"))
    }


def _damage(run: Path, how: str) -> str:
    """Damage one file of `run`; the path (relative to the run) the error must name."""
    checkpoint = current_checkpoint(run)
    assert checkpoint is not None
    damages = {
        "config-garbage": ("config.json", b"nope\n"),
        "config-not-utf8": ("config.json", NOT_UTF8),
        "config-types": ("config.json", b'{"contracts": 5, "seed": "x"}'),
        "config-list": ("config.json", b"[]"),
        "state-garbage": ("state.json", b"xx\n"),
        "state-keys": ("state.json", b'{"total_s": 1}'),
        "history-garbage": ("history.json", b"[\n"),
        "history-shape": ("history.json", b"[1, 2]"),
        "order-garbage": ("contracts/order.json", NOT_UTF8),
        "current-empty": ("checkpoints/current", b""),
        "current-dangling": ("checkpoints/current", b"ckpt_999999\n"),
        "current-escapes": ("checkpoints/current", b"../../etc\n"),
    }
    if how in damages:
        name, data = damages[how]
        (run / name).write_bytes(data)
        return name
    missing = {
        "state-missing": run / "state.json",
        "order-missing": run / "contracts" / "order.json",
        "checkpoint-config-missing": checkpoint / "toy_grasp" / "config.json",
    }[how]
    missing.unlink()
    return str(missing.relative_to(run))


def _assert_clean_exit_2(output: str, exit_code: int, named: str) -> None:
    assert exit_code == 2, output
    assert "Traceback" not in output
    assert "".join(named.split()) in "".join(output.split())  # rich may fold a path anywhere


@pytest.mark.parametrize(
    "how",
    ["config-garbage", "config-not-utf8", "config-types", "history-garbage", "current-empty",
     "current-dangling", "checkpoint-config-missing", "order-garbage"],
)  # fmt: skip
def test_eval_local_names_the_damaged_file(run: Path, how: str) -> None:
    named = _damage(run, how)
    before = _tree(run)
    args = ["eval", "--local", "--run", str(run), "--attempts", "1", "--checkpoints", "current"]
    result = runner.invoke(app, [*args, "--workers", "1"])
    _assert_clean_exit_2(result.output, result.exit_code, str(run / named))
    assert _tree(run) == before  # no local_curve.json, nothing else


def test_a_config_of_wrong_types_gives_one_problem_per_field(run: Path) -> None:
    _damage(run, "config-types")
    with pytest.raises(InputError, match="config.json") as caught:
        select_checkpoints(run, "current")
    assert sorted(problem.field for problem in caught.value.problems) == ["contracts", "seed"]
    assert all(problem.where == str(run / "config.json") for problem in caught.value.problems)


@pytest.mark.parametrize(
    "how",
    ["config-garbage", "config-list", "config-types", "state-garbage", "state-keys",
     "state-missing", "history-garbage", "history-shape", "order-missing", "current-empty",
     "current-dangling", "current-escapes"],
)  # fmt: skip
def test_resume_refuses_a_damaged_run_and_writes_nothing(run: Path, how: str) -> None:
    named = _damage(run, how)
    before = _tree(run)
    with pytest.raises(InputError) as caught:
        resume_run(run.parent, run.name, 60.0, session_factory=progress_session)
    assert str(run / named) in caught.value.message
    assert _tree(run) == before  # no new checkpoint, `current` not repointed


def test_resume_refuses_a_current_checkpoint_without_the_contract(run: Path) -> None:
    (run / "checkpoints" / "ckpt_hollow").mkdir()
    (run / "checkpoints" / "current").write_text("ckpt_hollow\n")
    before = _tree(run)
    with pytest.raises(InputError, match="no checkpoint of contract 'toy_grasp'"):
        resume_run(run.parent, run.name, None, session_factory=progress_session)
    assert _tree(run) == before


def test_resume_refuses_a_checkpoint_of_another_contract_or_task(run: Path) -> None:
    """As `parts eval` and `parts retrain` do: exit 2, nothing written, nothing trained."""
    checkpoint = run / "checkpoints" / (run / "checkpoints" / "current").read_text().strip()
    config = checkpoint / "toy_grasp" / "config.json"
    saved = json.loads(config.read_text())
    for forged in ({"contract": "cable_insert"}, {"task": "cable_insert"}):
        config.write_text(json.dumps({**saved, **forged}))
        before = _tree(run)
        with pytest.raises(InputError, match="belongs to another contract or task"):
            resume_run(run.parent, run.name, 60.0, session_factory=progress_session)
        assert _tree(run) == before


def test_resume_of_a_run_without_any_checkpoint_starts_its_networks(run: Path) -> None:
    shutil.rmtree(run / "checkpoints")  # killed before its first checkpoint: no `current` at all
    trainer = resume_run(run.parent, run.name, None, session_factory=progress_session)
    assert trainer.networks["toy_grasp"].updates == 0


@pytest.mark.parametrize("how", ["history-garbage", "state-garbage", "config-types"])
def test_retrain_checks_the_run_before_writing(run: Path, how: str) -> None:
    named = _damage(run, how)
    before = _tree(run)
    with pytest.raises(InputError) as caught:
        retrain(run, RetrainConfig(rho=0.2, updates=1, candidates=1))
    assert str(run / named) in caught.value.message
    assert _tree(run) == before  # no retrain/r1, `current` unchanged


def test_selecting_a_candidate_checks_history_and_state_before_writing(run: Path) -> None:
    result = retrain(run, RetrainConfig(rho=0.2, updates=1, candidates=1))
    (run / "state.json").write_bytes(b"xx\n")  # damaged between the retraining and the choice
    before = _tree(run)
    with pytest.raises(InputError, match="state.json"):
        select_candidate(result, 1)
    assert _tree(run) == before  # no new checkpoint, `current` not switched


def test_the_local_curve_reads_the_replay_before_writing(run: Path) -> None:
    attempt = sorted((run / "replay" / "toy_grasp").glob("attempt_*.npz"))[0]
    attempt.write_bytes(b"")
    before = _tree(run)
    points = select_checkpoints(run, "current")
    with pytest.raises(InputError, match=attempt.name):
        local_curve(run, points, 1, session_factory=progress_session)
    assert _tree(run) == before and not (run / "local_curve.json").exists()


def test_a_journal_line_that_is_not_text_is_named_and_a_torn_last_one_skipped(
    tmp_path: Path,
) -> None:
    def targets() -> list[EvalTarget]:
        return [EvalTarget("base", progress_session(), None)]

    folder = tmp_path / "eval"
    evaluate_targets(targets(), [1000, 1001], folder)
    journal = folder / "journal" / "base.jsonl"
    good = journal.read_bytes()
    journal.write_bytes(good + b"\xff\xfe torn")  # torn by a kill: skipped, as any torn line
    resumed, _ = evaluate_targets(targets(), [1000, 1001], folder, resume=True)
    assert resumed.reused_episodes == 2
    journal.write_bytes(NOT_UTF8 + good)
    before = _tree(folder)
    with pytest.raises(InputError, match="base.jsonl:1") as caught:
        evaluate_targets(targets(), [1000, 1001], folder, resume=True)
    assert str(journal) in caught.value.message
    assert _tree(folder) == before


def _demo_folder(tmp_path: Path) -> Path:
    """A demonstration folder in `parts base demos`' format (two short episodes)."""
    from parts_cli.demos import ARRAYS, FORMAT

    folder = tmp_path / "demos"
    folder.mkdir()
    arrays = {name: np.zeros((5, 2), np.float32) for name in ARRAYS}
    arrays["time"] = np.arange(5, dtype=np.float32)
    records = []
    for index in range(2):
        name = f"episode_{index:04d}.npz"
        np.savez(folder / name, **arrays)
        records.append({"file": name, "seed": index})
    meta = {"format": FORMAT, "episodes": records, "action_names": ["a", "b"]}
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


@pytest.mark.parametrize("how", ["truncated", "empty", "meta-not-utf8"])
def test_a_damaged_demonstration_is_named(tmp_path: Path, how: str) -> None:
    from parts_cli.demos import read_demos
    from parts_cli.policy.base_data import load_demos

    folder = _demo_folder(tmp_path)
    episode = folder / "episode_0001.npz"
    if how == "truncated":
        episode.write_bytes(episode.read_bytes()[:100])
    elif how == "empty":
        episode.write_bytes(b"")
    else:
        episode = folder / "meta.json"
        episode.write_bytes(NOT_UTF8)
    for read in (load_demos, read_demos):
        with pytest.raises(InputError) as caught:
            read(folder)
        assert str(episode) in caught.value.message
    out = tmp_path / "base"
    result = runner.invoke(
        app, ["base", "train", "--demos", str(folder), "--out", str(out), "--epochs", "0.01"]
    )  # an empty file once printed only `Aborted.` (click took numpy's EOFError for Ctrl-D)
    _assert_clean_exit_2(result.output, result.exit_code, str(episode))
    assert not out.exists()


def _damaged_base(tmp_path: Path) -> Path:
    base = tmp_path / "base"
    shutil.copytree(SHIPPED_CHECKPOINT, base)
    (base / "weights.safetensors").write_bytes(b"")
    return base


@pytest.mark.parametrize("how", ["bad-contract", "other-task", "damaged-base"])
def test_a_bench_with_bad_input_leaves_no_folder_behind(tmp_path: Path, how: str) -> None:
    contract = {"other-task": "contracts/cable_insert.yaml"}.get(how, "contracts/lego_grasp.yaml")
    args = ["bench", "lego", "--budget", "1s", "--episodes", "1", "--train-seeds", "1"]
    if how == "bad-contract":
        contract = str(tmp_path / "bad.yaml")
        Path(contract).write_text("name: [\n")
    if how == "damaged-base":
        args += ["--base-policy", str(_damaged_base(tmp_path))]
    expected = {
        "bad-contract": "not valid YAML",
        "other-task": "runs cable_insert, and this bench runs lego_sort",
        "damaged-base": "weights are damaged or do not fit the config",
    }[how]
    out = tmp_path / "bench"
    for _ in range(2):  # the same command again: not refused as "exists and is not empty"
        result = runner.invoke(app, [*args, "--contract", contract, "--out", str(out)])
        assert result.exit_code == 2, result.output
        assert "Traceback" not in result.output and "not empty" not in result.output
        assert expected in " ".join(result.output.split()), result.output
        assert not out.exists()


def test_an_output_where_nothing_can_be_created_is_refused_up_front(tmp_path: Path) -> None:
    assert check_output(tmp_path / "x.json", "--json") == tmp_path / "x.json"
    assert list(tmp_path.iterdir()) == []  # the probe file is gone
    if not Path("/proc/self").is_dir():
        pytest.skip("no /proc here")
    with pytest.raises(InputError, match="--json: /proc is not writable"):
        check_output(Path("/proc/x.json"), "--json")
    args = ["dry-run", "--contract", "contracts/lego_grasp.yaml", "--episodes", "1"]
    result = runner.invoke(app, [*args, "--json", "/proc/x.json"])
    _assert_clean_exit_2(result.output, result.exit_code, "--json: /proc is not writable")


def test_eval_of_a_run_with_a_mistyped_config_names_the_field(tmp_path: Path) -> None:
    from parts_cli.evaluation.targets import run_target

    run_dir = trained_run(tmp_path, budget_s=5.0)
    config = json.loads((run_dir / "config.json").read_text())
    config["budget_s"] = "lots"
    (run_dir / "config.json").write_text(json.dumps(config))
    with pytest.raises(InputError) as error:
        run_target(run_dir)
    assert "config.json" in error.value.message
    assert any(problem.field == "budget_s" for problem in error.value.problems)


def test_stray_files_in_the_replay_are_not_attempts_and_are_left_alone(run: Path) -> None:
    from parts_cli.learner.curation import read_run_replay

    replay = run / "replay" / "toy_grasp"
    ours = sorted(replay.glob("attempt_*.npz"))
    recorded = [record.attempt_id for record in read_run_replay(run, ["toy_grasp"])]
    stray = {"attempt_old.npz": b"not ours", "attempt_7.npz": b"", "attempt_0000001.npz": b"x"}
    for name, data in stray.items():
        (replay / name).write_bytes(data)
    assert [r.attempt_id for r in read_run_replay(run, ["toy_grasp"])] == recorded
    trainer = resume_run(run.parent, run.name, 40.0, session_factory=progress_session)
    trainer.run()
    assert {name: (replay / name).read_bytes() for name in stray} == stray  # not ours: untouched
    added = sorted(set(replay.glob("attempt_*.npz")) - set(ours) - {replay / n for n in stray})
    assert added and added[0].name == f"attempt_{len(ours):06d}.npz"  # numbering goes on
