"""Fakes for the evaluation, retraining and baseline tests (not a test module).

`ProgressBackend` is the rollout tests' fake grasp task with a ground-truth report: the
episode's progress is 1 when the brick ends up held and lifted, and its one stage
`grasp` counts that; `trained_run` makes a real (short) training run folder on it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from rollout_fakes import CONTRACT, FakeBackend, fake_session

from parts_cli.backends.protocol import Observation, TaskReport
from parts_cli.contract.models import Contract
from parts_cli.learner.online import TrainConfig
from parts_cli.learner.train import start_run
from parts_cli.policy.residual import ResidualActor
from parts_cli.rollout.session import Session


class ProgressBackend(FakeBackend):
    def reset(self, seed: int) -> Observation:
        self.episode_start = self.robot_time()  # completion is timed from the reset, as the sim's
        return super().reset(seed)

    def task_report(self) -> TaskReport:
        held = bool(self.ground_truth("grasp", "right"))
        return TaskReport(
            progress=1.0 if held else 0.0,
            success=held,
            completion_s=self.robot_time() - self.episode_start if held else None,
            stages={"grasp": (int(held), 1)},
        )


def progress_session(
    paths: Any = None,
    backend: Any = None,
    base_policy: Any = None,
    seed: int = 0,
    program_paths: Any = None,
) -> Session:
    """A session factory (the signature of `open_session`) over the fake task with progress."""
    contract = (
        Contract.model_validate(yaml.safe_load(Path(paths[0]).read_text())) if paths else None
    )
    return fake_session(contract, ProgressBackend())


def write_contract(folder: Path, **overrides: Any) -> Path:
    path = folder / "toy_grasp.yaml"
    path.write_text(yaml.safe_dump({**CONTRACT, **overrides}))
    return path


def trained_run(root: Path, name: str = "run1", budget_s: float = 30.0, seed: int = 0) -> Path:
    """A real training run folder on the fake task (a few seconds of wall-clock)."""
    contract = write_contract(root)
    config = TrainConfig(
        contracts=[str(contract)], budget_s=budget_s, seed=seed, checkpoint_every=10
    )
    trainer = start_run(config, root, name, session_factory=progress_session)
    trainer.run()
    return root / name


def constant_actor(actor: ResidualActor, value: float) -> ResidualActor:
    """Make `actor` output `value` everywhere (tanh(bias)), whatever its input."""
    with torch.no_grad():
        actor.head.weight.zero_()
        actor.head.bias.fill_(float(np.arctanh(value)))
    return actor
