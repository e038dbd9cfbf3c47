"""A damaged checkpoint file (truncated weights, a broken config, a torn optimiser state) is an
input error that names the file: exit 2 from the CLI, never a traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from eval_fakes import progress_session, trained_run
from typer.testing import CliRunner

from parts_cli.checkpoints import current_checkpoint, load_actor, load_networks, save_checkpoint
from parts_cli.cli.app import app
from parts_cli.contract.models import Learner
from parts_cli.errors import InputError
from parts_cli.policy.base import SHIPPED_CHECKPOINT, load_base_policy


def _truncate(path: Path, size: int = 100) -> None:
    path.write_bytes(path.read_bytes()[:size])


@pytest.mark.parametrize(
    ("name", "loader"),
    [
        ("actor.safetensors", "actor"),
        ("critic.safetensors", "networks"),
        ("optim.safetensors", "networks"),
        ("optim.json", "networks"),
        ("config.json", "actor"),
    ],
)
def test_a_damaged_residual_checkpoint_is_named(tmp_path: Path, name: str, loader: str) -> None:
    run = trained_run(tmp_path)
    folder = current_checkpoint(run)
    assert folder is not None
    _truncate(folder / "toy_grasp" / name, 20)
    with pytest.raises(InputError, match="a damaged checkpoint file") as caught:
        if loader == "actor":
            load_actor(run, "toy_grasp")
        else:
            load_networks(run, "toy_grasp", Learner())
    assert name in caught.value.message


def test_a_checkpoint_restores_the_optimisers_exactly_and_holds_no_pickle(tmp_path: Path) -> None:
    run = trained_run(tmp_path)
    folder = current_checkpoint(run)
    assert folder is not None
    for path in (folder / "toy_grasp").iterdir():  # a pickle starts with PROTO (0x80), a zip PK
        assert path.read_bytes()[:2] not in (b"\x80\x02", b"\x80\x04", b"PK"), path.name
    first, dims = load_networks(run, "toy_grasp", Learner())
    copy = save_checkpoint(run, "roundtrip", {"toy_grasp": first}, {"toy_grasp": dims}, {})
    again, _ = load_networks(run, "toy_grasp", Learner(), checkpoint=copy)
    for optimiser in ("actor_optim", "critic_optim"):
        saved = getattr(first, optimiser).state_dict()
        restored = getattr(again, optimiser).state_dict()
        assert saved["state"], "the trained run's optimisers have moments"
        assert restored["param_groups"] == saved["param_groups"]
        assert restored["state"].keys() == saved["state"].keys()
        for index, slots in saved["state"].items():
            assert float(slots["step"]) > 0
            for key, value in slots.items():
                assert torch.equal(restored["state"][index][key], value), (optimiser, index, key)


def test_an_older_pickled_optimiser_state_is_refused_by_name(tmp_path: Path) -> None:
    run = trained_run(tmp_path)
    folder = current_checkpoint(run)
    assert folder is not None
    contract = folder / "toy_grasp"
    (contract / "optim.safetensors").unlink()
    (contract / "optim.json").unlink()
    (contract / "optim.pt").write_bytes(b"\x80\x04not loaded")
    with pytest.raises(InputError, match="pickled by an older parts") as caught:
        load_networks(run, "toy_grasp", Learner())
    assert "optim.pt" in caught.value.message
    load_actor(run, "toy_grasp")  # evaluation needs only the actor


def test_damaged_base_weights_exit_2_without_traceback(tmp_path: Path) -> None:
    copy = tmp_path / "base"
    shutil.copytree(SHIPPED_CHECKPOINT, copy)
    _truncate(copy / "weights.safetensors", 1000)
    with pytest.raises(InputError, match="weights are damaged"):
        load_base_policy(copy)
    result = CliRunner().invoke(app, ["base", "info", str(copy)])
    assert result.exit_code == 2
    assert "Traceback" not in result.output and "weights are damaged" in result.output


def test_a_damaged_attempt_file_stops_a_resume_and_is_named(tmp_path: Path) -> None:
    from parts_cli.learner.train import resume_run
    from parts_cli.replay import ReplayStore

    run = trained_run(tmp_path)
    files = sorted((run / "replay" / "toy_grasp").glob("attempt_*.npz"))
    _truncate(files[3], 50)
    with pytest.raises(InputError, match="a damaged attempt file") as caught:
        ReplayStore(run / "replay" / "toy_grasp").load()
    assert files[3].name in caught.value.message
    with pytest.raises(InputError, match=files[3].name):
        resume_run(tmp_path, "run1", None, session_factory=progress_session)
    assert files[3].stat().st_size == 50  # nothing rewritten or dropped


@pytest.mark.parametrize(
    ("field", "value"),
    [("hidden", -1), ("hidden", "abc"), ("hidden", 1.5), ("hidden", None), ("hidden", 0),
     ("feature_dim", True), ("chunk_size", [4]), ("residual_dim", -2)],
)  # fmt: skip
def test_checkpoint_sizes_of_a_wrong_type_or_sign_are_a_damaged_config(
    tmp_path: Path, field: str, value: object
) -> None:
    run = trained_run(tmp_path)
    folder = current_checkpoint(run)
    assert folder is not None
    path = folder / "toy_grasp" / "config.json"
    config = json.loads(path.read_text())
    config["dims"][field] = value
    path.write_text(json.dumps(config))
    for load in (
        lambda: load_actor(run, "toy_grasp"),
        lambda: load_networks(run, "toy_grasp", Learner()),
    ):
        with pytest.raises(InputError, match="a damaged checkpoint file") as caught:
            load()
        assert str(path) in caught.value.message
        assert f"dims.{field}" in caught.value.problems[0].what
