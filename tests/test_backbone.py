"""EXPO-FT's backbone: the base policy's own network fine-tuned toward the edit policy's chunks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from eval_fakes import constant_actor, progress_session
from rollout_fakes import SPEC, make_contract

from parts_cli.backends.protocol import Observation
from parts_cli.baselines import baseline_contract, with_baseline_programs
from parts_cli.errors import InputError
from parts_cli.learner.backbone import (
    BackboneSettings,
    BackboneTuner,
    QueryLog,
    load_backbone_data,
    read_backbone_file,
    tuned_base_policy,
    write_backbone_file,
)
from parts_cli.policy.base import BasePolicyConfig, FlowBasePolicy
from parts_cli.policy.base_model import FlowPolicyConfig, FlowPolicyNet
from parts_cli.policy.residual import ResidualActor, ResidualDims
from parts_cli.replay import AttemptRecord
from parts_cli.rollout.composition import ActionLayout

CHUNK, ACTIONS, INPUTS = 4, 2, 3


def tiny_policy(seed: int = 0) -> FlowBasePolicy:
    """A real flow-matching base policy, small, with an identity normalisation."""
    torch.manual_seed(seed)
    network = FlowPolicyConfig(
        observation_dim=INPUTS, action_dim=ACTIONS, chunk_size=CHUNK, feature_dim=8,
        encoder_hidden=16, head_hidden=32, time_embedding=8, flow_steps=4,
    )  # fmt: skip
    config = BasePolicyConfig(
        task="lego_sort", action_names=["right.x", "right.gripper"], action_low=[-5.0, -5.0],
        action_high=[5.0, 5.0], control_hz=30.0, execute_steps=2, policy_input_dim=INPUTS,
        proprio_dim=1, input_indices=[0, 1, 2], use_proprio=False, relative_axes=[],
        observation_mean=[0.0] * INPUTS, observation_std=[1.0] * INPUTS, action_scale=[0.0, 0.0],
        action_mean=[0.0, 0.0], action_std=[1.0, 1.0], network=network,
    )  # fmt: skip
    return FlowBasePolicy(config, FlowPolicyNet(network))


def edit_layout() -> ActionLayout:
    """The edit acts on coordinate 0 only, up to 1.0 either way."""
    return ActionLayout(
        mask_index=np.array([0]), bounds=np.array([1.0]), clip_low=np.array([-5.0]),
        clip_high=np.array([5.0]), smoothing=0.0, action_dim=ACTIONS,
    )  # fmt: skip


def edit_actor(value: float) -> ResidualActor:
    dims = ResidualDims(feature_dim=2, proprio_dim=0, chunk_size=CHUNK, action_dim=ACTIONS,
                        residual_dim=1, hidden=16)  # fmt: skip
    return constant_actor(ResidualActor(dims), value)


def recorded_queries(count: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Queries whose nominal chunk is zero everywhere (what the base ran before the edit)."""
    return {
        "inputs": rng.normal(size=(count, INPUTS)).astype(np.float32),
        "offsets": np.zeros((count, ACTIONS), dtype=np.float32),
        "states": rng.normal(size=(count, 2)).astype(np.float32),
        "nominal": np.zeros((count, CHUNK, ACTIONS), dtype=np.float32),
    }


def observation(rng: np.random.Generator) -> Observation:
    return Observation(time=0.0, proprio=np.zeros(1, np.float32), signals={}, signal_times={},
                       policy_input=rng.normal(size=INPUTS).astype(np.float32))  # fmt: skip


def record_of(nominal: np.ndarray) -> AttemptRecord:
    """An attempt of len(nominal) chunks with these nominal chunks (the rest zero)."""
    n = len(nominal)
    return AttemptRecord(
        contract="expo_ft", states=np.zeros((n, 2), np.float32), nominal=nominal,
        residual=np.zeros((n, CHUNK, 1), np.float32), rewards=np.zeros((n, CHUNK), np.float32),
        steps=np.full(n, 2, np.int32), done=np.eye(1, n, n - 1, dtype=np.float32)[0],
        next_states=np.zeros((n, 2), np.float32), next_nominal=nominal, success=False,
        source="verifier",
    )  # fmt: skip


def mean_chunk(policy: FlowBasePolicy, inputs: np.ndarray, draws: int = 64) -> np.ndarray:
    """The base's chunk averaged over its own noise, on normalised inputs (B, O')."""
    observation = torch.from_numpy(np.repeat(inputs, draws, axis=0))
    noise = torch.randn(
        len(observation), CHUNK, ACTIONS, generator=torch.Generator().manual_seed(1)
    )
    with torch.no_grad():
        chunk, _ = policy.net.sample(observation, noise)
    return chunk.numpy().reshape(len(inputs), draws, CHUNK, ACTIONS).mean(axis=(0, 1, 2))


def test_the_base_learns_the_edit_policy_s_chunks_and_nothing_else() -> None:
    """Fine-tuned toward a +0.5 edit on coordinate 0, the base's own chunks move there; the
    unedited coordinate stays at the nominal 0."""
    torch.set_num_threads(1)
    policy = tiny_policy()
    settings = BackboneSettings(updates_per_attempt=400, batch_size=64, learning_rate=3e-3)
    tuner = BackboneTuner(policy, edit_actor(0.5), edit_layout(), settings, seed=0)
    rng = np.random.default_rng(0)
    tuner.add(recorded_queries(256, rng))
    held_out = rng.normal(size=(8, INPUTS)).astype(np.float32)
    before = mean_chunk(policy, held_out)
    for _ in range(3):
        info = tuner.learn()
    after = mean_chunk(policy, held_out)
    assert tuner.updates == 1200 and info["backbone_flow_loss"] < 0.5
    assert abs(after[0] - 0.5) < 0.1 and abs(after[1]) < 0.1
    assert abs(before[0] - 0.5) > 0.2  # it was not there before


def test_the_exploration_noise_of_the_replay_is_not_imitated() -> None:
    """Targets are the actor's own edit: a zero actor keeps the base at its nominal chunks."""
    policy = tiny_policy()
    tuner = BackboneTuner(policy, edit_actor(0.0), edit_layout(), BackboneSettings(), seed=0)
    queries = recorded_queries(16, np.random.default_rng(0))
    batch = {name: torch.from_numpy(array) for name, array in queries.items()}
    assert torch.allclose(tuner.targets(batch), torch.zeros(16, CHUNK, ACTIONS), atol=1e-6)
    tuner.actor = edit_actor(0.9)  # bounded by the layout: +0.9 x 1.0 on coordinate 0 only
    targets = tuner.targets(batch)
    assert torch.allclose(targets[..., 0], torch.full((16, CHUNK), 0.9), atol=1e-5)
    assert torch.equal(targets[..., 1], torch.zeros(16, CHUNK))


def test_a_checkpoint_holds_the_tuned_base_and_its_optimiser(tmp_path: Path) -> None:
    policy = tiny_policy()
    settings = BackboneSettings(updates_per_attempt=5)
    tuner = BackboneTuner(policy, edit_actor(0.5), edit_layout(), settings, seed=0)
    tuner.add(recorded_queries(32, np.random.default_rng(0)))
    tuner.learn()
    tuner.save_into(tmp_path)
    fresh = tiny_policy(seed=1)  # other weights: everything must come from the checkpoint
    again = BackboneTuner(fresh, edit_actor(0.5), edit_layout(), settings, seed=0)
    again.load_from(tmp_path)
    for key, value in policy.net.state_dict().items():
        assert torch.equal(fresh.net.state_dict()[key], value)
    assert again.updates == 5
    saved, restored = tuner.optimiser.state_dict(), again.optimiser.state_dict()
    assert saved["state"], "the tuned base's optimiser has moments"
    # the groups go through JSON, which writes Adam's betas tuple as a list
    assert json.loads(json.dumps(restored["param_groups"])) == json.loads(
        json.dumps(saved["param_groups"])
    )
    assert restored["state"].keys() == saved["state"].keys()
    for index, slots in saved["state"].items():
        assert float(slots["step"]) > 0
        for key, value in slots.items():
            assert torch.equal(restored["state"][index][key], value), (index, key)
    deployed = tuned_base_policy(tmp_path, None, seed=0)  # what `parts eval` deploys
    assert deployed is not None and deployed.config.training["fine_tuned"]["updates"] == 5
    for key, value in policy.net.state_dict().items():
        assert torch.equal(deployed.net.state_dict()[key], value)
    assert tuned_base_policy(tmp_path / "elsewhere", None, seed=0) is None


def test_query_log_finds_the_attempt_s_queries_in_order() -> None:
    policy = tiny_policy()
    log = QueryLog(policy)
    rng = np.random.default_rng(0)
    for _ in range(5):
        log.infer(observation(rng))
    nominal = np.stack([query.actions for query in log.queries[2:]])
    record = record_of(nominal)
    found = log.matching(record)
    assert found is not None and [q.inputs.tolist() for q in found] == [
        q.inputs.tolist() for q in log.queries[2:]
    ]
    record.nominal = record.nominal + 1.0
    assert log.matching(record) is None
    assert log.execute_steps == 2 and log.chunk_size == CHUNK  # the base's own sizes


def test_backbone_files_are_whole_and_read_back_by_attempt(tmp_path: Path) -> None:
    arrays = recorded_queries(7, np.random.default_rng(0))
    for attempt in (0, 1, 3):
        write_backbone_file(tmp_path / "backbone" / "expo_ft", attempt, arrays)
    assert np.array_equal(
        read_backbone_file(tmp_path / "backbone" / "expo_ft" / "attempt_000001.npz")["inputs"],
        arrays["inputs"],
    )
    assert len(load_backbone_data(tmp_path, "expo_ft", {0, 3})) == 2  # only the replay's ids
    torn = tmp_path / "backbone" / "expo_ft" / "attempt_000003.npz"
    torn.write_bytes(torn.read_bytes()[:100])
    with pytest.raises(InputError, match="damaged backbone file"):
        load_backbone_data(tmp_path, "expo_ft", {3})


def test_expo_ft_refuses_a_base_it_cannot_fine_tune() -> None:
    """A served (or any non-flow) base policy has no weights here to update: exit 2."""
    contract = baseline_contract("expo-ft", make_contract(), SPEC)
    assert contract.name == "expo_ft" and contract.action.mask == SPEC.action_names()
    session = progress_session()
    session.contracts = [contract]
    with pytest.raises(InputError, match="local flow-matching checkpoint"):
        with_baseline_programs(session)


def test_an_expo_ft_run_is_not_retrained(tmp_path: Path) -> None:
    """Its residual edits the base it fine-tuned: retraining the residual alone is refused."""
    from parts_cli.learner.retrain import RetrainConfig, retrain

    (tmp_path / "backbone" / "expo_ft").mkdir(parents=True)
    with pytest.raises(InputError, match="EXPO-FT run"):
        retrain(tmp_path, RetrainConfig(rho=0.2))
    assert sorted(path.name for path in tmp_path.iterdir()) == ["backbone"]  # nothing written


def test_a_backbone_file_left_by_a_kill_is_replaced_by_the_next_attempt_s(tmp_path: Path) -> None:
    """The backbone file is written before the replay file, under that file's id: a kill between
    the two leaves a backbone file with no attempt, which the next recorded attempt overwrites."""
    from parts_cli.learner.backbone import BackboneStore
    from parts_cli.replay import ReplayStore

    policy = tiny_policy()
    log = QueryLog(policy)
    rng = np.random.default_rng(0)
    for _ in range(3):
        log.infer(observation(rng))
    nominal = np.stack([query.actions for query in log.queries])
    stale = recorded_queries(5, rng)  # what the killed attempt wrote before its replay file
    write_backbone_file(tmp_path / "backbone" / "expo_ft", 0, stale)
    tuner = BackboneTuner(policy, edit_actor(0.0), edit_layout(), BackboneSettings(), seed=0)
    store = BackboneStore(ReplayStore(tmp_path / "replay" / "expo_ft"), log, tuner)
    record = record_of(nominal)
    assert store.write(record) == 0
    ((_, arrays),) = load_backbone_data(tmp_path, "expo_ft", {0})
    assert np.array_equal(arrays["nominal"], nominal)  # the attempt's own queries, not the stale
    assert tuner.pairs == 3 and store.unmatched == 0
    # an attempt whose queries were not logged leaves no file a kill left under its id
    write_backbone_file(tmp_path / "backbone" / "expo_ft", 1, stale)
    unlogged = record_of(nominal + 1.0)
    assert store.write(unlogged) == 1 and store.unmatched == 1
    assert load_backbone_data(tmp_path, "expo_ft", {0, 1})[-1][0].name == "attempt_000000.npz"


def test_backbone_data_of_other_widths_and_a_checkpoint_without_its_base_are_named(
    tmp_path: Path,
) -> None:
    """Files that are whole but not this run's (another base or residual) are refused by name,
    never fed to the network; an EXPO-FT checkpoint without its tuned base is not silently
    replaced by the untuned one."""
    policy = tiny_policy()
    tuner = BackboneTuner(policy, edit_actor(0.0), edit_layout(), BackboneSettings(), seed=0)
    arrays = recorded_queries(4, np.random.default_rng(0))
    arrays["inputs"] = np.zeros((4, INPUTS + 2), np.float32)
    path = tmp_path / "attempt_000000.npz"
    with pytest.raises(InputError, match="attempt_000000.npz") as error:
        tuner.add(arrays, path)
    assert "another base policy or residual" in error.value.message
    assert tuner.pairs == 0
    checkpoint = tmp_path / "ckpt_000001"
    checkpoint.mkdir()
    with pytest.raises(InputError, match="without its fine-tuned base policy"):
        tuner.load_from(checkpoint)
    assert tuned_base_policy(checkpoint, None, 0) is None  # a PARTS checkpoint has none
    with pytest.raises(InputError, match="without its fine-tuned base policy"):
        tuned_base_policy(checkpoint, None, 0, required=True)  # what `parts eval` asks of EXPO-FT
