"""`--robot-config` for a robot driven in-process (`--backend module:Class`), and the
operator's keys read for it (issue 6): the same last guard as `parts robot serve` puts in
front of a served robot, on the real MuJoCo sim."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from eval_fakes import progress_session
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.cli.common import watch_operator_keys
from parts_cli.evaluation.episodes import EvalTarget, run_target
from parts_cli.human import OperatorStop
from parts_cli.policy.base import SHIPPED_CHECKPOINT
from parts_cli.runs import read_history
from parts_cli.safety import GuardedBackend

ROOT = Path(__file__).resolve().parent.parent
CONTRACT = ROOT / "contracts" / "lego_grasp.yaml"
runner = CliRunner()

DRIVER = '''
import numpy as np

from parts_cli.backends.sim import SimBackend

CLOSED = []
SENT = []


class Robot(SimBackend):
    """The sim as a robot's driver: it records every command it is sent."""

    def __init__(self, task):
        super().__init__(task)

    def step(self, action):
        SENT.append(np.array(action, dtype=np.float64))
        return super().step(action)

    def close(self):
        CLOSED.append(True)
        super().close()


class NarrowGripper(Robot):
    """A robot whose gripper opens half as far as the sim's."""

    def __init__(self, task):
        super().__init__(task)
        actions = [
            a.model_copy(update={"high": 0.5}) if a.name == "right.gripper" else a
            for a in self.spec.actions
        ]
        self.spec = self.spec.model_copy(update={"actions": actions})


BUILT = []
OPEN = []


class OnlyOne(Robot):
    """A robot whose driver allows one instance at a time, as a real arm's may."""

    def __init__(self, task):
        if OPEN:
            raise RuntimeError("the arm is driven by another instance already")
        super().__init__(task)
        BUILT.append(self)
        OPEN.append(self)

    def close(self):
        if self in OPEN:
            OPEN.remove(self)
        super().close()
'''


@pytest.fixture
def driver(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    (tmp_path / "lab_driver.py").write_text(DRIVER)
    monkeypatch.syspath_prepend(str(tmp_path))
    import lab_driver

    for recorded in (lab_driver.CLOSED, lab_driver.SENT, lab_driver.BUILT, lab_driver.OPEN):
        recorded.clear()
    return lab_driver


def box_config(tmp_path: Path, text: str = "") -> Path:
    path = tmp_path / "robot.yaml"
    path.write_text(
        text
        or "name: lab\nsafety:\n  workspace: {right.z: [0.12, 0.5]}\n"
        "  max_step_change: {right.x: 0.004}\n"
    )
    return path


needs_checkpoint = pytest.mark.skipif(
    not (SHIPPED_CHECKPOINT / "config.json").is_file(), reason="no base-policy checkpoint"
)


@needs_checkpoint
def test_train_runs_an_in_process_robot_inside_the_robot_configs_limits(
    driver, tmp_path: Path
) -> None:
    """Every command the driver receives lies in the workspace box and within the step limit
    (the base policy alone would go lower, to the bricks); the run records the file."""
    config = box_config(tmp_path)
    args = ["train", "--contract", str(CONTRACT), "--backend", "lab_driver:Robot"]
    args += ["--robot-config", str(config), "--budget", "4s", "--runs-dir", str(tmp_path / "runs")]
    result = runner.invoke(app, [*args, "--run", "r", "--quiet"])
    assert result.exit_code == 0, result.output
    sent = np.array(driver.SENT)
    z, x = sent[:, 2], sent[:, 0]
    assert len(sent) > 50 and z.min() >= 0.12 - 1e-6 and z.max() <= 0.5 + 1e-6
    steps = np.abs(np.diff(x))
    assert steps.max() <= 0.004 + 1e-6  # every command, not only most of them
    recorded = json.loads((tmp_path / "runs" / "r" / "config.json").read_text())
    assert recorded["robot_config"] == str(config.resolve())


def test_a_robot_config_that_does_not_fit_the_drivers_catalogue_is_exit_2(
    driver, tmp_path: Path
) -> None:
    """Checked against the driver's own catalogue, as `parts robot serve` does: a box outside
    its gripper's range is exit 2 naming the file, the driver closed, no run folder made."""
    config = box_config(tmp_path, "safety:\n  workspace: {right.gripper: [0.8, 1.0]}\n")
    for command in (
        ["train", "--contract", str(CONTRACT), "--runs-dir", str(tmp_path / "runs")],
        ["eval", "--base-only", "--task", "lego_sort", "--out", str(tmp_path / "eval")],
        ["dry-run", "--contract", str(CONTRACT)],
    ):
        driver.CLOSED.clear()
        args = [*command, "--backend", "lab_driver:NarrowGripper", "--robot-config", str(config)]
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (command, result.output)
        assert "Traceback" not in result.output
        assert "outside the coordinate's range [0, 0.5]" in result.output
        assert str(config) in result.output.replace("\n", "")
        assert driver.CLOSED == [True]
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("safety:\n  workspace: {right.zz: [0, 1]}\n", "unknown action coordinate 'right.zz'"),
        ("safety:\n  workspace: {right.z: [0, 1]}\n  workspace: {}\n", "duplicate"),
        ("safety: [\n", "robot.yaml"),
    ],
)
def test_bad_robot_configs_are_one_line_errors(driver, tmp_path: Path, text, expected) -> None:
    config = box_config(tmp_path, text)
    args = ["train", "--contract", str(CONTRACT), "--backend", "lab_driver:Robot"]
    result = runner.invoke(app, [*args, "--robot-config", str(config), "--runs-dir", str(tmp_path)])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and expected in result.output


def test_a_robot_config_for_the_sim_or_a_served_robot_is_refused(tmp_path: Path) -> None:
    config = box_config(tmp_path)
    for backend in ("sim", "remote://127.0.0.1:9"):
        args = ["train", "--contract", str(CONTRACT), "--backend", backend]
        result = runner.invoke(
            app, [*args, "--robot-config", str(config), "--runs-dir", str(tmp_path)]
        )
        assert result.exit_code == 2, result.output
        assert "guards a robot driven in-process" in result.output
    result = runner.invoke(app, ["eval", "--robot-config", str(config)])
    assert result.exit_code == 2 and "goes with --base-only" in result.output.replace("\n", " ")
    result = runner.invoke(app, ["train", "--resume", "--robot-config", str(config)])
    assert result.exit_code == 2 and "drop --robot-config" in result.output


def test_eval_base_only_runs_the_in_process_robot_behind_the_config(driver, tmp_path) -> None:
    from parts_cli.evaluation.plan import plan_evaluation

    config = box_config(tmp_path)
    plan = plan_evaluation(
        tmp_path, [], 1, None, True, "lego_sort", [], "lab_driver:Robot", None,
        tmp_path / "eval", robot_config=config,
    )  # fmt: skip
    (target,) = plan.targets
    robot = target.session.backend
    assert isinstance(robot, GuardedBackend) and robot.guard.box("right.z") == (0.12, 0.5)
    target.session.backend.close()


def test_the_operators_keys_pause_stop_and_estop_an_in_process_robot(driver) -> None:
    """The keys as `parts train` reads them for an in-process robot: lines on a pipe."""
    from parts_cli.serve import resolve_backend

    robot = resolve_backend("lab_driver:Robot", "lego_sort")
    assert isinstance(robot, GuardedBackend)
    robot.reset(0)
    command = robot.hold_command()
    assert command is not None
    read, write = os.pipe()
    with os.fdopen(read) as stream, os.fdopen(write, "w") as keys_in:
        assert watch_operator_keys([robot], stream) is not None
        keys_in.write("p\n")
        keys_in.flush()
        deadline = time.monotonic() + 5
        while not robot.pause.paused:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        sent = len(driver.SENT)
        stepping = threading.Thread(target=lambda: robot.step(command), daemon=True)
        stepping.start()
        time.sleep(0.5)
        assert stepping.is_alive() and len(driver.SENT) == sent  # held: nothing sent
        keys_in.write("p\n")
        keys_in.flush()
        stepping.join(5)
        assert not stepping.is_alive() and len(driver.SENT) == sent + 1
        keys_in.write("e\ns\n")
        keys_in.flush()
        while not robot.stop_requested:
            assert time.monotonic() < deadline + 5
            time.sleep(0.01)
        assert robot.guard.stopped_by == {"operator"}
    robot.close()


def test_the_operators_stop_ends_train_cleanly_exit_0(driver, tmp_path: Path) -> None:
    """`s` + Enter on `parts train`'s standard input: the run stops at its first safe point,
    saved (exit 0, `stopped`), like a first Ctrl-C."""
    args = ["train", "--contract", str(CONTRACT), "--backend", "lab_driver:Robot"]
    args += ["--budget", "60s", "--runs-dir", str(tmp_path / "runs"), "--run", "r", "--quiet"]
    result = runner.invoke(app, args, input="s\n")
    assert result.exit_code == 0, result.output
    assert "stopped" in result.output
    assert read_history(tmp_path / "runs" / "r")[-1]["end_reason"] == "stopped"


def test_an_operator_stop_ends_an_evaluation_between_episodes() -> None:
    """Evaluation stops between episodes: the one finished is handed over (journaled)."""
    session = progress_session()
    done: list[int] = []

    def finished(name: str, seed: int, outcome: object) -> None:
        done.append(seed)
        session.backend.stop_requested = True  # type: ignore[attr-defined]

    with pytest.raises(OperatorStop, match="robot's operator"):
        run_target(EvalTarget("base", session, None), [1000, 1001], finished, max_episode_s=2.0)
    assert done == [1000]


def test_a_drivers_own_terminal_operator_reads_through_the_key_reader() -> None:
    """An in-process driver whose operator answers at the terminal (`TerminalHuman()`, which
    reads `input()`): the keys and the answers share one reader of standard input, so a key
    is a command and any other line reaches the operator's prompt."""
    import io

    from rich.console import Console

    from parts_cli.backends.sim.backend import SimBackend
    from parts_cli.backends.sim.config import SimConfig
    from parts_cli.cli.common import watch_operator_keys
    from parts_cli.human import TerminalHuman
    from parts_cli.safety import GuardedBackend

    driver = SimBackend("lego_sort", SimConfig(evidence=False))
    driver.human = TerminalHuman(console=Console(file=io.StringIO()))  # type: ignore[assignment]
    robot = GuardedBackend(driver)
    try:
        keys = watch_operator_keys([robot], io.StringIO("p\ny\n"))
        assert keys is not None
        assert driver.human.restore_scene("grasp", "a brick fell") is True  # type: ignore[union-attr]
        assert robot.pause.paused  # `p` was a command, `y` the answer
    finally:
        driver.close()


@needs_checkpoint
def test_eval_of_several_runs_shares_one_in_process_driver(
    driver, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`parts eval --run a --run b`, and `--local` over both, on a driver that refuses a second
    instance (as a real arm's may): one driver serves the base and both runs in turn, and is
    closed once at the end."""
    from parts_cli.learner.online import TrainConfig
    from parts_cli.learner.train import start_run

    runs = tmp_path / "runs"
    for name in ("a", "b"):
        config = TrainConfig(contracts=[str(CONTRACT)], backend="lab_driver:OnlyOne", budget_s=2.0)
        trainer = start_run(config, runs, name)
        trainer.run()
        trainer.session.backend.close()  # as the end of its process would
    assert driver.OPEN == [] and len(driver.BUILT) == 2
    monkeypatch.chdir(tmp_path)  # `parts eval` finds runs/ here
    commands = {
        "full-task": ["eval", "--run", "a", "--run", "b", "--episodes", "1"],
        "local": ["eval", "--local", "--run", "a", "--run", "b", "--attempts", "1"],
    }
    for kind, args in commands.items():
        driver.BUILT.clear()
        driver.CLOSED.clear()
        result = runner.invoke(
            app, [*args, "--checkpoints", "current"] if kind == "local" else args
        )
        assert result.exit_code == 0, (kind, result.output)
        assert "Traceback" not in result.output
        assert len(driver.BUILT) == 1, kind  # one driver for every target
        assert driver.CLOSED == [True] and driver.OPEN == [], kind  # closed once, at the end
    assert (runs / "a" / "local_curve.json").is_file() and (
        runs / "b" / "local_curve.json"
    ).is_file()


def test_a_robot_shared_by_several_targets_reads_each_key_once(driver) -> None:
    """The base and a run share one robot: `p` pauses it once (twice would be no pause)."""
    import io

    from parts_cli.serve import resolve_backend

    robot = resolve_backend("lab_driver:Robot", "lego_sort")
    try:
        keys = watch_operator_keys([robot, robot], io.StringIO("p\n"))
        assert keys is not None
        keys._thread.join(timeout=60)  # it ends at the input's end: the bound only guards a hang
        assert robot.pause.paused
    finally:
        robot.close()


def test_train_and_dry_run_close_their_in_process_robot(driver, tmp_path: Path) -> None:
    """A command that opened a driver closes it at its end (a real arm's driver releases the
    hardware there), not only when the process exits: the next command in the same process
    can open it again."""
    train = ["train", "--contract", str(CONTRACT), "--backend", "lab_driver:OnlyOne"]
    train += ["--budget", "2s", "--runs-dir", str(tmp_path / "runs"), "--run", "r", "--quiet"]
    dry = ["dry-run", "--contract", str(CONTRACT), "--backend", "lab_driver:OnlyOne"]
    dry += ["--episodes", "1", "--episode-seconds", "2"]
    for args in (train, dry):
        driver.CLOSED.clear()
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        assert driver.OPEN == [] and driver.CLOSED == [True], args[0]
