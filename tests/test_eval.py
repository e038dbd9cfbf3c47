"""`parts eval`: residuals really switched in, paired with the base, every field reported."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from eval_fakes import constant_actor, progress_session, trained_run

from parts_cli.checkpoints import load_actor
from parts_cli.errors import InputError
from parts_cli.evaluation.episodes import EvalTarget, parse_seeds, run_target
from parts_cli.evaluation.evaluate import evaluate_targets
from parts_cli.evaluation.journal import fingerprint
from parts_cli.evaluation.report import Evaluation, failure_rows
from parts_cli.evaluation.summary import EpisodeOutcome, PolicySummary
from parts_cli.evaluation.targets import run_target as target_of_run
from parts_cli.evaluation.targets import task_contract_paths
from parts_cli.policy.residual import ResidualActor

SEEDS = [1000, 1001, 1002, 1003, 1004, 1005]


def _target(name: str, actors: dict[str, ResidualActor] | None) -> EvalTarget:
    return EvalTarget(name, progress_session(), actors)


def _actor(value: float | None) -> dict[str, ResidualActor]:
    session = progress_session()
    actor = ResidualActor(session.residual_dims(session.contracts[0]))
    return {"toy_grasp": actor if value is None else constant_actor(actor, value)}


def test_zero_residual_equals_base_and_fixed_residual_differs() -> None:
    base = run_target(_target("base", None), SEEDS)
    zero = run_target(_target("parts", _actor(None)), SEEDS)  # untrained actor: exactly zero
    fixed = run_target(_target("parts", _actor(0.9)), SEEDS)  # opens the gripper: nothing held
    assert zero.to_json() == base.to_json()

    def episodes(summary: PolicySummary) -> list[dict[str, object]]:
        return [{k: v for k, v in e.to_json().items() if k != "wall_s"} for e in summary.episodes]

    assert episodes(zero) == episodes(base)
    assert base.bottlenecks()["toy_grasp"].trials >= len(SEEDS)
    assert fixed.to_json() != base.to_json()
    assert (
        fixed.bottlenecks()["toy_grasp"].successes == 0 < base.bottlenecks()["toy_grasp"].successes
    )


def test_json_and_report_contain_every_field(tmp_path: Path) -> None:
    targets = [_target("base", None), _target("parts", _actor(-0.3))]
    evaluation, paths = evaluate_targets(
        targets, SEEDS[:3], tmp_path / "eval", json_path=tmp_path / "out.json"
    )
    data = json.loads((tmp_path / "out.json").read_text())
    assert data == json.loads(paths["json"].read_text())
    assert set(data) == {"task", "episodes", "seeds", "policies"}
    assert (
        data["episodes"] == 3
        and data["seeds"] == SEEDS[:3]
        and set(data["policies"]) == {"base", "parts"}
    )
    for policy in data["policies"].values():
        assert set(policy) == {
            "full_task_success", "full_task_success_ci95", "progress", "progress_ci95",
            "per_stage", "mean_completion_s", "mean_completion_s_ci95", "bottlenecks",
        }  # fmt: skip
        assert set(policy["per_stage"]) == {"grasp", "grasp_ci95"}
        assert set(policy["bottlenecks"]["toy_grasp"]) == {
            "attempts",
            "success_rate",
            "success_rate_ci95",
        }
        for key in ("full_task_success", "progress"):
            low, high = policy[f"{key}_ci95"]
            assert 0.0 <= low <= policy[key] <= high <= 1.0
    # the figures are the episodes' own, aggregated
    episodes = json.loads(paths["episodes"].read_text())["policies"]
    assert set(episodes) == {"base", "parts"}
    for name, policy in data["policies"].items():
        runs = episodes[name]
        assert [e["seed"] for e in runs] == SEEDS[:3]
        assert policy["full_task_success"] == pytest.approx(np.mean([e["success"] for e in runs]))
        assert policy["progress"] == pytest.approx(np.mean([e["progress"] for e in runs]))
        successes = sum(e["stages"]["grasp"][0] for e in runs)
        trials = sum(e["stages"]["grasp"][1] for e in runs)
        assert trials > 0 and policy["per_stage"]["grasp"] == pytest.approx(successes / trials)
        attempts = [a for e in runs for a in e["attempts"] if a[0] == "toy_grasp"]
        assert attempts and policy["bottlenecks"]["toy_grasp"]["attempts"] == len(attempts)
    report = paths["report"].read_text()
    for text in (
        "progress",
        "full-task success",
        "mean completion",
        "stage grasp",
        "bottleneck toy_grasp",
        "results.png",
    ):
        assert text in report
    assert paths["chart"].stat().st_size > 1000


class Stopped(Exception):
    pass


def test_a_damaged_journal_line_is_run_again_never_misread(tmp_path: Path) -> None:
    """Whole lines with the right fingerprint but a wrong shape (a success written "false",
    stages as a list) are not taken: their episodes run again, and the figures are the
    uninterrupted ones."""
    straight, _ = evaluate_targets([_target("base", None)], SEEDS[:3], tmp_path / "straight")
    folder = tmp_path / "eval"
    evaluate_targets([_target("base", None)], SEEDS[:3], folder)
    journal = folder / "journal" / "base.jsonl"
    lines = [json.loads(line) for line in journal.read_text().splitlines()]
    lines[0]["outcome"]["success"] = "false"
    lines[1]["outcome"]["stages"] = []
    journal.write_text("".join(json.dumps(line) + "\n" for line in lines))
    ran: list[int] = []
    resumed, _ = evaluate_targets(
        [_target("base", None)], SEEDS[:3], folder, on_episode=lambda n, s, o: ran.append(s),
        resume=True,
    )  # fmt: skip
    assert sorted(ran) == sorted([lines[0]["seed"], lines[1]["seed"]])
    assert resumed.to_json() == straight.to_json()


def test_a_stopped_evaluation_resumes_from_its_journal(tmp_path: Path) -> None:
    closing = _actor(-0.3)  # the same weights in every evaluation below

    def targets() -> list[EvalTarget]:
        return [_target("base", None), _target("parts", closing)]

    straight, _ = evaluate_targets(targets(), SEEDS[:4], tmp_path / "straight")
    ran: list[tuple[str, int]] = []

    def stop_after_five(name: str, seed: int, outcome: object) -> None:
        ran.append((name, seed))
        if len(ran) == 5:
            raise Stopped

    folder = tmp_path / "eval"
    with pytest.raises(Stopped):
        evaluate_targets(targets(), SEEDS[:4], folder, on_episode=stop_after_five)
    journal = folder / "journal" / "base.jsonl"
    with open(journal, "a") as stream:  # a line torn by a kill -9
        stream.write('{"fingerprint": "')
    before = list(ran)
    resumed, _ = evaluate_targets(
        targets(), SEEDS[:4], folder, on_episode=lambda n, s, o: ran.append((n, s)), resume=True
    )
    assert resumed.to_json() == straight.to_json()
    assert resumed.reused_episodes == 5 and len(ran) - len(before) == 3  # 8 episodes in all
    assert "5 episodes taken from the journal" in (folder / "report.md").read_text()
    assert not set(before) & set(ran[len(before) :])  # nothing run twice
    # other weights for `parts`: its recorded episodes are not taken, the base's are
    ran.clear()
    other = [_target("base", None), _target("parts", _actor(0.9))]
    changed, _ = evaluate_targets(
        other, SEEDS[:4], folder, on_episode=lambda n, s, o: ran.append((n, s)), resume=True
    )
    assert sorted(ran) == [("parts", seed) for seed in SEEDS[:4]]
    assert changed.policies["parts"].to_json() != straight.policies["parts"].to_json()
    # a served base policy cannot be fingerprinted: its episodes always run again
    served = _target("base", None)
    served.base_policy = "ws://127.0.0.1:8000"
    assert fingerprint(served, None) is None and fingerprint(targets()[0], None) is not None
    # without --resume the journal starts afresh
    ran.clear()
    evaluate_targets(targets(), SEEDS[:2], folder, on_episode=lambda n, s, o: ran.append((n, s)))
    assert len(ran) == 4
    assert len(journal.read_text().splitlines()) == 2


def test_the_summary_aggregates_hand_made_outcomes() -> None:
    episodes = [
        EpisodeOutcome(1, 1.0, True, 12.0, {"grasp": (1, 1)}, [("toy_grasp", True, True)]),
        EpisodeOutcome(
            2, 0.25, False, None, {"grasp": (1, 3)},
            [("toy_grasp", False, False), ("toy_grasp", True, None), ("toy_grasp", True, False)],
        ),
        EpisodeOutcome(3, 0.0, False, None, {"grasp": (0, 1)}, [("other", True, True)]),
    ]  # fmt: skip
    summary = PolicySummary(episodes, ["toy_grasp"])
    data = summary.to_json()
    assert data["full_task_success"] == pytest.approx(1 / 3)
    assert data["progress"] == pytest.approx(1.25 / 3)  # 0.4167
    assert data["per_stage"]["grasp"] == pytest.approx(2 / 5)  # pooled, not a mean of rates
    assert data["mean_completion_s"] == 12.0
    # ground truth where known, else the label; another contract's attempts are not counted
    toy = data["bottlenecks"]["toy_grasp"]
    assert toy["attempts"] == 4 and toy["success_rate"] == pytest.approx(2 / 4)
    assert summary.verifier_agreement()["toy_grasp"].trials == 3
    assert summary.verifier_agreement()["toy_grasp"].successes == 2


def test_mean_completion_only_over_successes_and_null_without() -> None:
    def episode(seed: int, success: bool, completion: float | None) -> EpisodeOutcome:
        return EpisodeOutcome(
            seed, float(success), success, completion, {"grasp": (int(success), 1)}, []
        )

    summary = PolicySummary(
        [episode(1, True, 10.0), episode(2, False, None), episode(3, True, 20.0)], []
    )
    assert summary.mean_completion_s == 15.0
    low, high = summary.to_json()["mean_completion_s_ci95"]
    assert 10.0 <= low < 15.0 < high <= 20.0  # the bootstrap over the two successes
    failed = PolicySummary([episode(1, False, None)], []).to_json()
    assert failed["mean_completion_s"] is None and failed["mean_completion_s_ci95"] is None


def test_stage_groups_pool_over_episodes_and_survive_the_episode_json() -> None:
    def episode(seed: int, small: tuple[int, int], large: tuple[int, int]) -> EpisodeOutcome:
        grasp = (small[0] + large[0], small[1] + large[1])
        groups = {"grasp": {"2.3 cm": small, "2.6 cm": large}}
        return EpisodeOutcome(seed, 0.5, False, None, {"grasp": grasp}, [], stage_groups=groups)

    episodes = [episode(1, (1, 4), (3, 4)), episode(2, (0, 3), (2, 2))]
    pooled = PolicySummary(episodes, []).stage_groups()["grasp"]
    assert (pooled["2.3 cm"].successes, pooled["2.3 cm"].trials) == (1, 7)
    assert (pooled["2.6 cm"].successes, pooled["2.6 cm"].trials) == (5, 6)
    assert [EpisodeOutcome.from_json(e.to_json()) for e in episodes] == episodes
    legacy = {k: v for k, v in episodes[0].to_json().items() if k != "stage_groups"}
    assert EpisodeOutcome.from_json(legacy).stage_groups == {}  # episodes.json of older runs


def test_failure_causes_pool_over_episodes_and_survive_the_episode_json() -> None:
    def episode(seed: int, causes: dict[str, int]) -> EpisodeOutcome:
        failed = sum(causes.values())
        return EpisodeOutcome(
            seed, 0.5, False, None, {"grasp": (2, 2 + failed)}, [], failures={"grasp": causes}
        )

    episodes = [
        episode(1, {"missed": 1, "slipped": 0, "released": 3}),
        episode(2, {"missed": 0, "slipped": 2, "released": 1}),
    ]
    summary = PolicySummary(episodes, [])
    assert summary.failures() == {"grasp": {"missed": 1, "slipped": 2, "released": 4}}
    assert "failures" not in summary.to_json()  # the evaluation JSON's fields are the issue's
    assert [EpisodeOutcome.from_json(e.to_json()) for e in episodes] == episodes
    legacy = {k: v for k, v in episodes[0].to_json().items() if k != "failures"}
    assert EpisodeOutcome.from_json(legacy).failures == {}  # episodes.json of older runs
    for bad in ({"grasp": {"released": -1}}, {"grasp": {"released": True}}, {"grasp": [1]}):
        with pytest.raises(ValueError, match="failures"):
            EpisodeOutcome.from_json({**episodes[0].to_json(), "failures": bad})
    evaluation = Evaluation("lego_sort", [1, 2], {"base": summary})
    header, rows = failure_rows(evaluation)
    assert header == ["policy", "grasp missed", "grasp slipped", "grasp released"]
    assert rows == [["base", "1 (14%)", "2 (29%)", "4 (57%)"]]
    assert failure_rows(Evaluation("x", [1], {"base": PolicySummary([episode(1, {})], [])})) == (
        [],
        [],
    )


def test_a_constant_target_is_the_base_with_a_fixed_residual() -> None:
    from parts_cli.evaluation.targets import constant_target

    def fixed(value: float) -> PolicySummary:
        target = constant_target(progress_session(), {"toy_grasp": {"right.gripper": value}})
        assert target.name == "constant" and f"right.gripper {value:+g}" in target.notes[0]
        return run_target(target, SEEDS[:3])

    base = run_target(_target("base", None), SEEDS[:3])

    def episodes(summary: PolicySummary) -> list[dict[str, object]]:
        return [{k: v for k, v in e.to_json().items() if k != "wall_s"} for e in summary.episodes]

    assert episodes(fixed(0.0)) == episodes(base)  # a zero constant is the base
    held_open = fixed(0.5)  # the whole bound, opening: nothing is ever held
    assert (
        held_open.bottlenecks()["toy_grasp"].successes
        == 0
        < base.bottlenecks()["toy_grasp"].successes
    )


def test_constant_policy_is_planned_after_the_base_on_the_sim() -> None:
    from parts_cli.evaluation.parallel import build_target
    from parts_cli.evaluation.plan import plan_evaluation
    from parts_cli.policy.base import SHIPPED_CHECKPOINT

    if not (SHIPPED_CHECKPOINT / "config.json").is_file():
        pytest.skip("no shipped base policy yet")
    repo = Path(__file__).resolve().parent.parent
    contract = [repo / "contracts" / "lego_grasp.yaml"]

    def plan(*constants: str):  # type: ignore[no-untyped-def]
        return plan_evaluation(
            repo / "runs", [], 2, None, True, "lego_sort", contract, "sim", None, None, constants
        )

    base, fixed = plan("right.gripper=-0.25").targets
    assert (base.name, fixed.name) == ("base", "constant") and base.actors is None
    assert fixed.recipe is not None and fixed.recipe.constants == (
        ("lego_grasp", "right.gripper", -0.25),
    )
    rebuilt = build_target(fixed.recipe)  # what a worker process evaluates
    assert rebuilt.name == "constant" and rebuilt.actors is not None
    with pytest.raises(InputError, match="right.x is in no contract's action mask"):
        plan("right.x=0.1")


def test_an_offset_target_shifts_the_base_everywhere_and_a_zero_offset_is_the_base() -> None:
    from parts_cli.evaluation.targets import offset_target

    def shifted(value: float) -> PolicySummary:
        target = offset_target(progress_session(), {"right.gripper": value})
        assert target.name == "offset" and f"right.gripper {value:+g}" in target.notes[0]
        return run_target(target, SEEDS[:3])

    def episodes(summary: PolicySummary) -> list[dict[str, object]]:
        return [{k: v for k, v in e.to_json().items() if k != "wall_s"} for e in summary.episodes]

    base = run_target(_target("base", None), SEEDS[:3])
    assert episodes(shifted(0.0)) == episodes(base)
    held_open = shifted(0.9)  # the gripper never closes enough: nothing is ever held
    assert (
        held_open.bottlenecks()["toy_grasp"].successes
        == 0
        < base.bottlenecks()["toy_grasp"].successes
    )


def test_offset_policy_shifts_every_row_within_the_action_space_on_the_sim() -> None:
    from parts_cli.evaluation.parallel import build_target
    from parts_cli.evaluation.plan import plan_evaluation
    from parts_cli.policy.base import SHIPPED_CHECKPOINT
    from parts_cli.policy.offset import OffsetPolicy

    if not (SHIPPED_CHECKPOINT / "config.json").is_file():
        pytest.skip("no shipped base policy yet")
    repo = Path(__file__).resolve().parent.parent
    contract = [repo / "contracts" / "lego_grasp.yaml"]

    def plan(*offsets: str):  # type: ignore[no-untyped-def]
        return plan_evaluation(
            repo / "runs", [], 2, None, True, "lego_sort", contract, "sim", None, None, (), offsets
        )

    base, shifted = plan("right.gripper=-0.25", "right.z=0.01").targets
    assert (base.name, shifted.name) == ("base", "offset") and shifted.actors is None
    assert shifted.recipe is not None
    assert shifted.recipe.offsets == (("right.gripper", -0.25), ("right.z", 0.01))
    rebuilt = build_target(shifted.recipe)  # what a worker process evaluates
    assert rebuilt.name == "offset" and isinstance(rebuilt.session.base_policy, OffsetPolicy)
    assert rebuilt.notes == shifted.notes
    assert base.session.base_policy is not shifted.session.base_policy

    # The real base on a real observation, with the same initial noise: every row shifted,
    # then clipped into the coordinate's range.
    spec = base.session.spec
    obs = base.session.backend.reset(1000)
    inner, policy = base.session.base_policy, shifted.session.base_policy
    noise = np.random.default_rng(0).normal(size=(inner.chunk_size, inner.action_dim))
    nominal = inner.infer(obs, noise.astype(np.float32)).actions
    moved = policy.infer(obs, noise.astype(np.float32)).actions
    g, z = spec.action_index("right.gripper"), spec.action_index("right.z")
    low, high = spec.coordinate("right.gripper").low, spec.coordinate("right.gripper").high
    assert np.allclose(moved[:, g], np.clip(nominal[:, g] - 0.25, low, high), atol=1e-6)
    assert np.allclose(moved[:, z], nominal[:, z] + 0.01, atol=1e-6)
    others = [i for i in range(inner.action_dim) if i not in (g, z)]
    assert np.array_equal(moved[:, others], nominal[:, others])

    for bad, needle in [
        ("right.wrist=0.1", "lego_sort has no action coordinate right.wrist"),
        ("right.gripper=1.5", "as wide as right.gripper's whole range"),
        ("right.gripper=nan", "nan is not a finite number"),
        ("right.gripper", "expected COORDINATE=VALUE"),
    ]:
        with pytest.raises(InputError, match=needle):
            plan(bad)


def test_offset_policy_keeps_a_nan_for_the_guard() -> None:
    from parts_cli.backends.protocol import Observation
    from parts_cli.policy.offset import OffsetPolicy
    from parts_cli.policy.protocol import BaseChunk

    session = progress_session()
    spec = session.spec

    class Broken:
        chunk_size, execute_steps, feature_dim, action_dim = 2, 1, 3, len(spec.actions)

        def reset(self) -> None: ...

        def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
            actions = np.zeros((2, self.action_dim), dtype=np.float32)
            actions[1, 0] = np.nan
            return BaseChunk(actions=actions, features=np.zeros(3, dtype=np.float32))

    policy = OffsetPolicy(Broken(), spec, {spec.action_names()[0]: 0.01})
    actions = policy.infer(session.backend.reset(0)).actions
    assert np.isnan(actions[1, 0]) and np.isfinite(actions[0]).all()


def test_trained_run_is_evaluated_with_its_checkpoint(tmp_path: Path) -> None:
    run_dir = trained_run(tmp_path, budget_s=10.0)
    target = target_of_run(run_dir, progress_session)
    assert target.name == "parts_no_retrain" and target.checkpoint is not None
    expected = load_actor(run_dir, "toy_grasp").state_dict()
    loaded = target.actors["toy_grasp"].state_dict() if target.actors else {}
    assert all((loaded[key] == value).all() for key, value in expected.items())


def test_seed_parsing() -> None:
    assert parse_seeds("1000-1003", 20, "lego_sort") == [1000, 1001, 1002, 1003]
    assert parse_seeds("1000,1005", 20, "lego_sort") == [1000, 1005]
    assert parse_seeds(None, 3, "lego_sort") == [1000, 1001, 1002]
    for bad in ("5-9", "abc", "1003-1000", "1000,1000", "2000"):
        with pytest.raises(InputError):
            parse_seeds(bad, 20, "lego_sort")


def test_base_only_names_an_unknown_task_before_looking_for_its_contracts(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown task 'lego_srt' \\(did you mean lego_sort"):
        task_contract_paths("lego_srt")
    with pytest.raises(InputError, match="no contract of task 'lego_sort'"):
        task_contract_paths("lego_sort", [tmp_path])
    assert [path.name for path in task_contract_paths("lego_sort")] == ["lego_grasp.yaml"]


def test_base_only_contracts_are_the_current_folders_else_the_repos(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A folder without contracts of the task gets the repo's; a project's own come first."""
    from parts_cli.evaluation import targets

    monkeypatch.chdir(tmp_path)
    shipped = targets.SHIPPED_CONTRACTS / "lego_grasp.yaml"
    assert task_contract_paths("lego_sort") == [shipped]
    (tmp_path / "contracts").mkdir()
    (tmp_path / "contracts" / "cable.yaml").write_text(
        (shipped.parent / "cable_insert.yaml").read_text()
    )
    assert task_contract_paths("lego_sort") == [shipped]  # none of lego_sort's here
    (tmp_path / "contracts" / "mine.yaml").write_text(shipped.read_text())
    assert task_contract_paths("lego_sort") == [Path("contracts/mine.yaml")]


def test_cli_base_only_without_any_contract_of_the_task_names_the_folders(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from parts_cli.cli.app import app
    from parts_cli.evaluation import targets

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(targets, "SHIPPED_CONTRACTS", tmp_path / "shipped")
    result = CliRunner().invoke(app, ["eval", "--base-only", "--task", "lego_sort"])
    assert result.exit_code == 2
    # rich folds a long path wherever the line ends: compare without any whitespace
    assert "".join(result.output.split()) == "".join(
        f"error: no contract of task 'lego_sort' in contracts/ or {tmp_path}/shipped/: "
        "--base-only counts the bottleneck attempts of the task's contracts "
        "(pass --contract FILE)".split()
    )


@pytest.mark.slow
def test_cli_base_only_from_another_folder_runs_the_repos_contracts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`parts eval --base-only` outside the repo: its contracts, the grasp attempts counted."""
    from typer.testing import CliRunner

    from parts_cli.cli.app import app
    from parts_cli.policy.base import SHIPPED_CHECKPOINT

    if not (SHIPPED_CHECKPOINT / "config.json").is_file():
        pytest.skip("no shipped base policy yet")
    monkeypatch.chdir(tmp_path)
    args = ["eval", "--base-only", "--task", "lego_sort", "--seeds", "1000", "--workers", "1"]
    result = CliRunner().invoke(app, [*args, "--json", "base.json"])
    assert result.exit_code == 0, result.output
    base = json.loads((tmp_path / "base.json").read_text())["policies"]["base"]
    bottlenecks = base["bottlenecks"]
    assert list(bottlenecks) == ["lego_grasp"] and bottlenecks["lego_grasp"]["attempts"] > 0


def _frames_and_codec(path: Path) -> tuple[int, str]:
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return sum(1 for _ in container.decode(stream)), stream.codec_context.name


def _write_clip(path: Path, frames: int = 10):
    import numpy as np

    from parts_cli.evaluation.video import VideoWriter

    writer = VideoWriter(path, 63, 32)  # an odd width: rounded up for yuv420p
    for index in range(frames):
        writer.write(np.full((32, 64, 3), index * 20, dtype=np.uint8))
    return writer


def test_video_writer_writes_an_h264_mp4_that_browsers_play(tmp_path: Path) -> None:
    import cv2

    writer = _write_clip(tmp_path / "clip.mp4")
    assert writer.codec == "h264"
    path = writer.close()
    assert _frames_and_codec(path) == (10, "h264")
    head = path.read_bytes()
    assert head.index(b"moov") < head.index(b"mdat")  # faststart: playable while it streams
    capture = cv2.VideoCapture(str(path))  # and OpenCV reads it back too
    assert capture.read()[0]
    capture.release()
    assert not list(tmp_path.glob(".tmp-*"))


def test_video_writer_falls_back_to_mp4v_without_an_h264_encoder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from parts_cli.evaluation import video

    monkeypatch.setattr(video, "h264_available", lambda: False)
    writer = _write_clip(tmp_path / "clip.mp4")
    assert writer.codec == "mp4v"
    assert _frames_and_codec(writer.close()) == (10, "mpeg4")


def test_an_abandoned_video_leaves_no_file(tmp_path: Path) -> None:
    _write_clip(tmp_path / "clip.mp4", frames=3).abandon()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_cli_base_only_on_the_sim(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from parts_cli.cli.app import app
    from parts_cli.policy.base import SHIPPED_CHECKPOINT

    if not (SHIPPED_CHECKPOINT / "config.json").is_file():
        pytest.skip("no shipped base policy yet")
    repo = Path(__file__).resolve().parent.parent
    out = tmp_path / "base.json"
    args = ["eval", "--base-only", "--task", "lego_sort", "--seeds", "1000", "--json", str(out)]
    args += [
        "--contract",
        str(repo / "contracts" / "lego_grasp.yaml"),
        "--out",
        str(tmp_path / "eval"),
        "--video",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert (
        data["task"] == "lego_sort"
        and data["seeds"] == [1000]
        and list(data["policies"]) == ["base"]
    )
    base = data["policies"]["base"]
    assert set(base["per_stage"]) >= {"approach", "grasp", "transport", "place"}
    assert base["bottlenecks"]["lego_grasp"]["attempts"] > 0
    # the grasp trials split by brick size: every attempt in exactly one size, both test sizes
    (episode,) = json.loads((tmp_path / "eval" / "episodes.json").read_text())["policies"]["base"]
    by_size = episode["stage_groups"]["grasp"]
    assert set(by_size) == {"2.6 cm", "2.3 cm"}
    assert [sum(c[i] for c in by_size.values()) for i in (0, 1)] == episode["stages"]["grasp"]
    assert "grasp 2.3 cm" in (tmp_path / "eval" / "report.md").read_text()
    assert "grasp 2.6 cm" in result.output
    # every failed grasp has one cause (episodes.json; the evaluation JSON keeps the fields)
    ok, trials = episode["stages"]["grasp"]
    assert set(episode["failures"]["grasp"]) == {"missed", "slipped", "released"}
    assert sum(episode["failures"]["grasp"].values()) == trials - ok
    assert "failures" not in base
    assert "grasp released" in result.output and "grasp slipped" in result.output
    assert (
        "| grasp missed | grasp slipped | grasp released |"
        in (tmp_path / "eval" / "report.md").read_text()
    )
    film = tmp_path / "eval" / "videos" / "base_seed1000.mp4"
    # rich folds a long path wherever the line ends: compare without any whitespace
    assert f"videos:{film.parent}(1MP4,H.264)" in "".join(result.output.split())
    assert film.stat().st_size > 10_000
    import av

    with av.open(str(film)) as container:  # the episode at 15 frames/s, head and wrist
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and (stream.width, stream.height) == (480, 240)
        assert stream.frames > 15 * 30
    bad = CliRunner().invoke(app, ["eval", "--base-only", "--task", "lego_sort", "--seeds", "5"])
    assert bad.exit_code == 2 and "evaluation range" in bad.output


def test_runs_of_one_kind_in_folders_of_one_name_get_names_that_tell_them_apart(
    tmp_path: Path,
) -> None:
    """Two benches' `parts_s0` evaluated together: each result keeps its own name (and so its
    own journal and row), suffixed with as much of its path as tells them apart."""
    from parts_cli.evaluation.episodes import EvalTarget
    from parts_cli.evaluation.targets import unique_names

    def target(name: str, folder: Path | None) -> EvalTarget:
        return EvalTarget(name, None, None, run_dir=folder)  # type: ignore[arg-type]

    targets = [
        target("base", None),
        target("parts", tmp_path / "benchA" / "parts_s0"),
        target("parts", tmp_path / "benchB" / "parts_s0"),
        target("parts", tmp_path / "benchB" / "parts_s1"),
        target("full_task_rl", tmp_path / "benchA" / "full_task_rl_s0"),
    ]
    unique_names(targets)
    assert [t.name for t in targets] == [
        "base",
        "parts_benchA_parts_s0",
        "parts_benchB_parts_s0",
        "parts_benchB_parts_s1",
        "full_task_rl",
    ]
