"""examples/hand_written_residual.py: a timed correction measured on the held-out seeds."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "hand_written_residual.py"
OPEN_ENTRY = ROOT / "examples" / "contracts" / "lego_grasp_open_entry.yaml"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("hand_written_residual", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_the_correction_starts_at_the_row_where_the_nominal_falls_below(example) -> None:
    actor = example.TimedCorrection(action_index=4, row=0, residual_dim=1, below=0.75, u=-1.0)
    nominal = torch.full((2, 6, 5), 0.9)
    nominal[0, 3:, 4] = torch.tensor([0.7, 0.4, 0.3])  # the base starts closing at row 3
    nominal[1, :, 0] = 0.1  # another coordinate low: no effect
    residual = actor(torch.zeros(2, 8), nominal)
    assert residual.shape == (2, 6, 1)
    assert residual[0, :, 0].tolist() == [0.0, 0.0, 0.0, -1.0, -1.0, -1.0]
    assert residual[1].abs().sum().item() == 0.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--coordinate", "right.x", "--value", "-0.5"], "not in lego_grasp_open_entry's mask"),
        (["--coordinate", "right.gripper", "--value", "-0.7"], "exceeds the bound 0.5"),
    ],
)
def test_bad_arguments_exit_2_before_any_episode(example, capsys, args, message) -> None:
    with pytest.raises(SystemExit) as exit_info:
        example.main(["--contract", str(OPEN_ENTRY), "--below", "0.75", *args, "--attempts", "1"])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_a_missing_contract_exits_2(example, capsys, tmp_path) -> None:
    code = example.main(
        ["--contract", str(tmp_path / "none.yaml"), "--coordinate", "right.gripper"]
        + ["--below", "0.75", "--value", "-0.5"]
    )
    assert code == 2
    assert "none.yaml" in capsys.readouterr().err


def test_it_runs_real_attempts_on_the_sim(example, capsys) -> None:
    """The correction really acts: on the same held-out seeds, -0.5 grasps more bricks than
    a zero residual (4/4 against 2/4 when measured; 2 attempts told them apart by one only)."""
    successes = {}
    for value in ("-0.5", "0"):
        code = example.main(
            ["--contract", str(OPEN_ENTRY), "--coordinate", "right.gripper"]
            + ["--below", "0.75", "--value", value, "--attempts", "4"]
        )
        assert code == 0
        line = capsys.readouterr().out.strip()
        ok, attempts = line.split(": ")[-1].split(" = ")[0].split("/")
        assert int(attempts) >= 4 and 0 <= int(ok) <= int(attempts)
        assert "seeds from 900000" in line
        successes[value] = int(ok)
    assert successes["-0.5"] > successes["0"], successes
