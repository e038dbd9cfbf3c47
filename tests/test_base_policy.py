"""The flow-matching base policy: learning, sampling, noise steering, checkpoints, CLI errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import arm_actions
from parts_cli.cli.app import app
from parts_cli.errors import InputError
from parts_cli.policy.base import (
    SHIPPED_CHECKPOINT,
    FlowBasePolicy,
    bundled_demos,
    load_base_policy,
    save_checkpoint,
    weights_digest,
)
from parts_cli.policy.base_data import DemoEpisode, deliberate_misses, load_demos
from parts_cli.policy.base_model import FlowPolicyConfig, FlowPolicyNet
from parts_cli.policy.base_train import BaseTrainConfig, train_base_policy
from parts_cli.policy.protocol import BasePolicy
from parts_cli.tasks import get_task_spec

SPEC = get_task_spec("lego_sort")
TINY = BaseTrainConfig(
    chunk_size=4,
    execute_steps=2,
    feature_dim=16,
    encoder_hidden=32,
    head_hidden=64,
    flow_steps=4,
    epochs=40,
    batch_size=64,
    learning_rate=3e-3,
    threads=1,
)


def write_synthetic_demos(folder: Path, episodes: int = 3, steps: int = 120) -> Path:
    """Demonstrations in the recorder's format: actions follow the observation."""
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    for index in range(episodes):
        policy_input = rng.normal(size=(steps, 8)).astype(np.float32)
        proprio = rng.normal(scale=0.05, size=(steps, 6)).astype(np.float32)
        actions = np.zeros((steps, 5), dtype=np.float32)
        actions[:, :3] = proprio[:, :3] + 0.02 * policy_input[:, :3]
        actions[:, 4] = (policy_input[:, 3] > 0).astype(np.float32)  # gripper: open or closed
        np.savez(
            folder / f"episode_{index:03d}.npz",
            policy_input=policy_input,
            actions=actions,
            proprio=proprio,
            time=np.arange(steps) / 30.0,
        )
    meta = {
        "task": "lego_sort",
        "action_names": SPEC.action_names(),
        "control_hz": 30.0,
        "seeds": [0, 1, 2],
        "demonstrator": {"imperfect_rate": 0.25, "perturb_rate": 0.3},
        "seed_ranges": {"demos": [0, 999]},
    }
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[FlowBasePolicy, Path, list[float]]:
    root = tmp_path_factory.mktemp("base")
    demos = load_demos(write_synthetic_demos(root / "demos"))
    losses: list[float] = []
    net, config = train_base_policy(
        demos, SPEC, TINY, on_progress=lambda state: losses.append(state.loss)
    )
    checkpoint = save_checkpoint(config, net, root / "checkpoint")
    return FlowBasePolicy(config, net), checkpoint, losses


def observation(policy: FlowBasePolicy, seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        time=0.0,
        proprio=rng.normal(scale=0.05, size=6).astype(np.float32),
        signals={},
        signal_times={},
        policy_input=rng.normal(size=8).astype(np.float32),
    )


def test_flow_matching_loss_falls() -> None:
    torch.manual_seed(0)
    net = FlowPolicyNet(
        FlowPolicyConfig(
            observation_dim=3,
            action_dim=2,
            chunk_size=4,
            feature_dim=8,
            encoder_hidden=32,
            head_hidden=64,
        )
    )
    observations = torch.randn(512, 3)
    chunks = observations[:, None, :2].repeat(1, 4, 1) * 0.5  # (B, C, A), a function of o
    generator = torch.Generator().manual_seed(1)

    def held_out_loss() -> float:
        with torch.no_grad():
            return float(net.flow_loss(observations, chunks, torch.Generator().manual_seed(7))[0])

    before = held_out_loss()
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(300):
        loss, info = net.flow_loss(observations[:128], chunks[:128], generator)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert info["flow_loss"] > 0
    assert held_out_loss() < 0.5 * before


def test_training_on_demonstrations_reduces_loss(
    trained: tuple[FlowBasePolicy, Path, list[float]],
) -> None:
    _, _, losses = trained
    assert losses[-1] < 0.8 * losses[0]


def test_infer_shapes_and_finite(trained: tuple[FlowBasePolicy, Path, list[float]]) -> None:
    policy, _, _ = trained
    assert isinstance(policy, BasePolicy)
    chunk = policy.infer(observation(policy))
    assert chunk.actions.shape == (policy.chunk_size, policy.action_dim) == (4, 5)
    assert chunk.features.shape == (policy.feature_dim,) == (16,)
    assert np.isfinite(chunk.actions).all() and np.isfinite(chunk.features).all()
    assert chunk.actions.dtype == np.float32 and chunk.infer_ms > 0
    low = np.array([c.low for c in SPEC.actions])
    high = np.array([c.high for c in SPEC.actions])
    assert (chunk.actions >= low).all() and (chunk.actions <= high).all()


def test_noise_steers_the_chunk(trained: tuple[FlowBasePolicy, Path, list[float]]) -> None:
    policy, _, _ = trained
    obs = observation(policy)
    noise = np.random.default_rng(3).standard_normal((4, 5)).astype(np.float32)
    first, again = policy.infer(obs, noise), policy.infer(obs, noise.copy())
    other = policy.infer(obs, -noise)
    np.testing.assert_array_equal(first.actions, again.actions)
    np.testing.assert_array_equal(first.features, other.features)  # z depends on o only
    assert np.abs(first.actions - other.actions).max() > 1e-4
    with pytest.raises(InputError):
        policy.infer(obs, np.zeros((3, 5), dtype=np.float32))


def test_checkpoint_round_trip_without_pickle(
    trained: tuple[FlowBasePolicy, Path, list[float]],
) -> None:
    policy, checkpoint, _ = trained
    assert sorted(p.name for p in checkpoint.iterdir()) == ["config.json", "weights.safetensors"]
    assert load_file(str(checkpoint / "weights.safetensors"))  # plain tensors, no pickle
    config = json.loads((checkpoint / "config.json").read_text())
    assert (
        config["network"]["chunk_size"] == 4
        and config["execute_steps"] == 2
        and config["control_hz"] == 30.0
    )
    # how its demonstrations were made travels with the checkpoint (to reproduce it from there)
    assert config["training"]["demonstrator"] == {"imperfect_rate": 0.25, "perturb_rate": 0.3}
    assert config["training"]["demo_seed_ranges"] == {"demos": [0, 999]}
    loaded = load_base_policy(checkpoint, SPEC)
    obs, noise = observation(policy, 5), np.ones((4, 5), dtype=np.float32)
    np.testing.assert_allclose(
        loaded.infer(obs, noise).actions, policy.infer(obs, noise).actions, atol=1e-6
    )


def test_mismatched_action_space_is_rejected(
    trained: tuple[FlowBasePolicy, Path, list[float]], tmp_path: Path
) -> None:
    _, checkpoint, _ = trained
    bimanual = SPEC.model_copy(
        update={"arms": ("left", "right"), "actions": arm_actions("left") + arm_actions("right")}
    )
    with pytest.raises(InputError, match="action space"):
        load_base_policy(checkpoint, bimanual)
    renamed = tmp_path / "renamed"
    shutil.copytree(checkpoint, renamed)
    config = json.loads((renamed / "config.json").read_text())
    config["action_names"][-1] = "right.grip"
    (renamed / "config.json").write_text(json.dumps(config))
    result = CliRunner().invoke(app, ["base", "info", str(renamed), "--task", "lego_sort"])
    assert result.exit_code == 2
    assert "action space" in result.output and "Traceback" not in result.output


def test_the_shipped_base_is_fitted_to_the_bundled_demonstrations() -> None:
    """`parts base train --demos bundled` trains the shipped base's recipe on its data: the
    normalisation fitted to the bundled demonstrations equals the shipped one to the last bit,
    and the checkpoint's record names them and the trainer's defaults (one step is trained)."""
    shipped = load_base_policy().config
    demos = load_demos(bundled_demos("lego_sort"))
    _, fitted = train_base_policy(demos, SPEC, BaseTrainConfig(), should_stop=lambda: True)
    for field in ("observation_mean", "observation_std", "action_scale", "action_mean"):
        assert getattr(fitted, field) == getattr(shipped, field), field
    assert fitted.action_std == shipped.action_std and fitted.network == shipped.network
    record = shipped.training
    assert record["demos"] == "bundled" and record["recipe"] == BaseTrainConfig().model_dump()
    assert (record["demo_episodes"], record["demo_steps"]) == (len(demos.episodes), demos.steps)
    assert record["demo_seeds"] == demos.meta["seeds"] == list(range(60))
    assert record["demonstrator"] == demos.meta["demonstrator"]
    assert record["total_steps"] == record["steps"] == fitted.training["total_steps"]


def test_bundled_demonstrations_exist_only_for_lego_sort(tmp_path: Path) -> None:
    out = tmp_path / "ckpt"
    result = CliRunner().invoke(
        app, ["base", "train", "--demos", "bundled", "--task", "cable_insert", "--out", str(out)]
    )
    assert (
        result.exit_code == 2 and "no demonstrations ship for task 'cable_insert'" in result.output
    )
    assert "parts base demos --task cable_insert" in result.output and not out.exists()


def test_base_info_prints_the_weights_digest() -> None:
    result = CliRunner().invoke(app, ["base", "info"])
    assert result.exit_code == 0 and weights_digest(SHIPPED_CHECKPOINT)[:16] in result.output
    assert weights_digest(SHIPPED_CHECKPOINT).startswith("e46f52214d6c21c1")


def test_train_rejects_missing_or_malformed_demos(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "ckpt"
    missing = runner.invoke(
        app, ["base", "train", "--demos", str(tmp_path / "nope"), "--out", str(out)]
    )
    assert missing.exit_code == 2 and "does not exist" in missing.output
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "meta.json").write_text(json.dumps({"action_names": SPEC.action_names()}))
    none = runner.invoke(app, ["base", "train", "--demos", str(empty), "--out", str(out)])
    assert none.exit_code == 2 and "no .npz episode files" in " ".join(none.output.split())
    bad = write_synthetic_demos(tmp_path / "bad", episodes=1)
    np.savez(bad / "episode_000.npz", actions=np.zeros((5, 5)))  # no policy_input / proprio
    result = runner.invoke(app, ["base", "train", "--demos", str(bad), "--out", str(out)])
    assert result.exit_code == 2 and "policy_input" in result.output
    assert not out.exists() and list(tmp_path.glob(".ckpt*")) == []
    # another task's demonstrations, a rate that is not a number, E > C: refused before a step
    for index, (change, expected) in enumerate(
        (
            ({"task": "cable_insert"}, "demonstrations of task 'cable_insert', not 'lego_sort'"),
            ({"control_hz": "fast"}, "control_hz is 'fast', not a rate in Hz"),
            ({"control_hz": 10.0}, "demonstrations at 10 Hz, and lego_sort runs at 30 Hz"),
        )
    ):
        demos = write_synthetic_demos(tmp_path / f"changed{index}", episodes=1)
        meta = json.loads((demos / "meta.json").read_text())
        (demos / "meta.json").write_text(json.dumps({**meta, **change}))
        refused = runner.invoke(app, ["base", "train", "--demos", str(demos), "--out", str(out)])
        assert refused.exit_code == 2 and expected in refused.output, refused.output
        assert "steps" not in refused.output and not out.exists()
    long = runner.invoke(
        app, ["base", "train", "--demos", str(bad), "--out", str(out), "--execute-steps", "40"]
    )
    assert long.exit_code == 2 and "execute_steps E=40 exceeds chunk_size C=16" in long.output
    endless = runner.invoke(
        app, ["base", "train", "--demos", str(bad), "--out", str(out), "--epochs", "inf"]
    )
    assert endless.exit_code == 2 and "--epochs" in endless.output, endless.output


def test_training_reads_the_episodes_meta_json_lists_and_nothing_else(tmp_path: Path) -> None:
    demos = write_synthetic_demos(tmp_path / "demos", episodes=3)
    meta = json.loads((demos / "meta.json").read_text())
    listed = {**meta, "episodes": [{"file": "episode_002.npz"}, {"file": "episode_000.npz"}]}
    (demos / "meta.json").write_text(json.dumps(listed))
    (demos / "episode_001.npz").rename(tmp_path / "aside.npz")
    demo_set = load_demos(demos)
    assert [episode.name for episode in demo_set.episodes] == ["episode_002", "episode_000"]
    # an episode the list leaves out, one it names that is gone, a name that leaves the folder
    (tmp_path / "aside.npz").rename(demos / "episode_001.npz")
    runner = CliRunner()
    out = tmp_path / "ckpt"
    for episodes, expected in (
        (listed["episodes"], "episode_001.npz: not listed in meta.json"),
        (
            [*listed["episodes"], {"file": "episode_001.npz"}, {"file": "episode_009.npz"}],
            "episode_009.npz: listed in meta.json but missing",
        ),
        ([{"file": "../aside.npz"}], "`episodes` is not a list of {file: NAME.npz} records"),
    ):
        (demos / "meta.json").write_text(json.dumps({**meta, "episodes": episodes}))
        refused = runner.invoke(app, ["base", "train", "--demos", str(demos), "--out", str(out)])
        assert refused.exit_code == 2 and expected in refused.output, refused.output
        assert not out.exists()


def test_metadata_that_lies_about_its_episodes_is_refused(tmp_path: Path) -> None:
    """A layout that names fewer (or other) columns than the episodes have would train a
    policy on the wrong inputs; an episode listed twice would count twice; widths that are not
    numbers would poison the checkpoint; JSON nested past the parser: all exit 2."""
    demos = write_synthetic_demos(tmp_path / "demos", episodes=2)
    meta = json.loads((demos / "meta.json").read_text())
    runner = CliRunner()
    out = tmp_path / "ckpt"
    two = [{"file": "episode_000.npz"}, {"file": "episode_001.npz"}]
    for change, expected in (
        ({"policy_input_layout": ["a", "b", "c"]}, "names 3 columns, the episodes have 8"),
        ({"policy_input_layout": "abc"}, "policy_input_layout: not a list of names"),
        ({"proprio_layout": [1, 2, 3, 4, 5, 6]}, "proprio_layout: not a list of names"),
        ({"brick_widths": ["big"]}, "brick_widths: not a list of widths in metres"),
        ({"episodes": [two[0], two[0], two[1]]}, "listed twice in meta.json"),
        ({"action_names": "right.x"}, "metadata lacks `action_names`"),
    ):
        (demos / "meta.json").write_text(json.dumps({**meta, **change}))
        refused = runner.invoke(app, ["base", "train", "--demos", str(demos), "--out", str(out)])
        assert refused.exit_code == 2 and expected in refused.output, refused.output
        assert "Traceback" not in refused.output and not out.exists()
    (demos / "meta.json").write_text("[" * 100_000 + "]" * 100_000)
    refused = runner.invoke(app, ["base", "train", "--demos", str(demos), "--out", str(out)])
    assert refused.exit_code == 2 and "unreadable metadata" in refused.output
    (demos / "meta.json").write_text(json.dumps(meta))
    np.savez(demos / "episode_000.npz", policy_input=np.zeros(()), actions=np.zeros(()),
             proprio=np.zeros(()), time=np.zeros(()))  # fmt: skip
    refused = runner.invoke(app, ["base", "train", "--demos", str(demos), "--out", str(out)])
    assert refused.exit_code == 2 and "malformed episode" in refused.output, refused.output


def test_the_cable_demonstrator_refuses_the_lego_demonstrators_options(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app,
        ["base", "demos", "--out", str(tmp_path / "d"), "--task", "cable_insert",
         "--notice-distance", "0.1", "--episodes", "1"],
    )  # fmt: skip
    assert result.exit_code == 2 and "--notice-distance: options of the LEGO" in result.output
    assert not (tmp_path / "d").exists()


def test_deliberate_misaligned_approaches_are_not_imitated() -> None:
    layout = [
        "right.ee.x",
        "right.ee.y",
        "right.target.dx",
        "right.target.dy",
        "right.target.valid",
    ]
    meta = {
        "policy_input_layout": layout,
        "phase_names": ["hover", "descend", "close", "lift"],
        "action_names": SPEC.action_names(),
    }
    policy_input = np.array([[0.0, 0.0, 0.1, 0.0, 1.0]] * 4, dtype=np.float32)  # target at x = 0.1
    actions = np.zeros((4, 5), dtype=np.float32)
    actions[:, 0] = [0.1, 0.13, 0.13, 0.13]  # aims: on target, then 3 cm off
    phase = np.array([0, 0, 3, 1])  # the off-target aim at step 2 is a lift, not an approach
    episode = DemoEpisode("e", policy_input, actions, np.zeros((4, 6), np.float32), phase)
    assert deliberate_misses(episode, meta).tolist() == [False, True, False, True]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {
        str(path.relative_to(folder)): path.read_bytes() if path.is_file() else b"<dir>"
        for path in sorted(folder.rglob("*"))
    }


def _no_training(monkeypatch: pytest.MonkeyPatch) -> None:
    """The refusal comes before the demonstrations are read or a step is trained."""

    def spent(*args: object, **kwargs: object) -> None:
        raise AssertionError("training time spent before --out was checked")

    monkeypatch.setattr("parts_cli.policy.base_data.load_demos", spent)
    monkeypatch.setattr("parts_cli.policy.base_train.train_base_policy", spent)


@pytest.mark.parametrize("flags", [[], ["--overwrite"]])
def test_train_never_replaces_a_folder_that_is_not_a_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flags: list[str]
) -> None:
    precious = tmp_path / "precious"
    (precious / "sub").mkdir(parents=True)
    (precious / "notes.txt").write_text("mine")
    (precious / "sub" / "data.csv").write_text("1,2\n")
    before = _snapshot(precious)
    _no_training(monkeypatch)
    result = CliRunner().invoke(
        app, ["base", "train", "--demos", str(tmp_path), "--out", str(precious), *flags]
    )
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert f"{precious}: exists and is not a base-policy checkpoint" in result.output
    assert "notes.txt, sub" in result.output
    assert _snapshot(precious) == before and sorted(tmp_path.iterdir()) == [precious]


def test_train_replaces_a_checkpoint_only_with_overwrite(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "ckpt"
    shutil.copytree(SHIPPED_CHECKPOINT, out)
    before = _snapshot(out)
    demos = write_synthetic_demos(tmp_path / "demos", episodes=1, steps=40)
    train = ["base", "train", "--demos", str(demos), "--out", str(out), "--epochs", "0.01"]
    with monkeypatch.context() as patch:
        _no_training(patch)
        refused = CliRunner().invoke(app, train)
    assert refused.exit_code == 2 and "Traceback" not in refused.output, refused.output
    assert f"{out}: holds a base-policy checkpoint" in refused.output
    assert "pass --overwrite to replace it" in refused.output
    assert _snapshot(out) == before
    replaced = CliRunner().invoke(app, [*train, "--overwrite"])
    assert replaced.exit_code == 0, replaced.output
    assert _snapshot(out) != before and sorted(p.name for p in out.iterdir()) == [
        "config.json",
        "weights.safetensors",
    ]


def test_save_checkpoint_refuses_a_folder_that_is_not_a_checkpoint(tmp_path: Path) -> None:
    policy = load_base_policy()
    out = tmp_path / "precious"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="is not a base-policy checkpoint"):
        save_checkpoint(policy.config, policy.net, out)
    assert _snapshot(out) == {"notes.txt": b"mine"} and sorted(tmp_path.iterdir()) == [out]


def test_ctrl_c_stops_training_and_saves_the_checkpoint(tmp_path: Path) -> None:
    """A real `parts base train` sent SIGINT mid-training: it stops after the current step, saves
    the network trained so far (config.json says how far and why) and exits 0, as `parts train`."""
    import os
    import signal
    import subprocess
    import sys
    import time

    demos = write_synthetic_demos(tmp_path / "demos", episodes=1, steps=60)
    out = tmp_path / "ckpt"
    command = [sys.executable, "-m", "parts_cli", "base", "train", "--demos", str(demos)]
    command += ["--out", str(out), "--epochs", "1000000"]  # hours of steps: only Ctrl-C ends it
    child = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert child.stdout is not None
        line = child.stdout.readline()  # printed once the demos are read, just before training
        assert "episodes" in line, line
        time.sleep(2.0)
        child.send_signal(signal.SIGINT)
        output = line + child.communicate(timeout=60)[0]
    finally:
        child.kill()
    assert child.returncode == 0, output
    training = json.loads((out / "config.json").read_text())["training"]
    assert training["stopped_early"] == "interrupted"
    assert 0 < training["steps"] < training["total_steps"]
    assert f"stopped by Ctrl-C after {training['steps']} of {training['total_steps']}" in output
    assert f"saved{out.resolve()}" in "".join(output.split())  # rich may fold the path anywhere
    load_base_policy(out)  # a complete checkpoint
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt", "demos"]  # no staging left


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("action_low", [0.0], "action_low has 1 entries, not 5"),
        ("input_indices", [*range(15), 999], "input_indices must lie in"),
        ("observation_mean", [0.0, 0.0], "must have one entry per input"),
        ("input_indices", list(range(15)), "must have one entry per input"),
        ("relative_axes", [[0, 99]], "relative_axes pair an action and a proprio entry"),
        ("control_hz", float("nan"), "control_hz"),
        ("action_low", [float("nan")] * 5, "action_low"),
        ("network", {"time_embedding": 5}, "multiple of 2"),
        ("network", {"flow_steps": 10**9}, "less than or equal to 1000"),
        ("network", {"encoder_hidden": 10**10}, "less than or equal to 8192"),
    ],
)
def test_a_config_whose_sizes_disagree_is_refused_as_it_loads(
    tmp_path: Path, field: str, value: object, message: str
) -> None:
    """Never broadcast (a one-value action_low floors every coordinate) nor an IndexError at
    the first query: exit 2 naming the file."""
    damaged = tmp_path / "damaged"
    shutil.copytree(SHIPPED_CHECKPOINT, damaged)
    config = json.loads((damaged / "config.json").read_text())
    config[field] = {**config[field], **value} if isinstance(value, dict) else value
    (damaged / "config.json").write_text(json.dumps(config))  # NaN as JSON's NaN literal
    with pytest.raises(InputError, match="configuration is damaged") as caught:
        load_base_policy(damaged)
    assert message in " ".join(problem.render() for problem in caught.value.problems)
