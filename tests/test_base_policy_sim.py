"""The shipped base policy drives the real MuJoCo lego_sort scene."""

from __future__ import annotations

import numpy as np

from parts_cli.backends.sim import SimBackend, SimConfig
from parts_cli.policy.base import SHIPPED_CHECKPOINT, load_base_policy
from parts_cli.policy.protocol import BasePolicy
from parts_cli.tasks import get_task_spec


def test_shipped_checkpoint_runs_in_the_sim() -> None:
    spec = get_task_spec("lego_sort")
    policy = load_base_policy(spec=spec)
    assert isinstance(policy, BasePolicy)
    config = policy.config
    assert config.task == "lego_sort" and config.action_names == spec.action_names()
    assert config.control_hz == spec.control_hz and 1 <= policy.execute_steps <= policy.chunk_size
    assert config.training["demo_brick_size"] == "demo"  # the shift: trained on the large bricks
    assert (SHIPPED_CHECKPOINT / "weights.safetensors").stat().st_size < 8 * 2**20

    backend = SimBackend("lego_sort", SimConfig.model_validate({"evidence": False}))
    try:
        observation = backend.reset(1000)
        start = observation.proprio[:3].copy()
        for _ in range(6):  # six queries, E steps each
            chunk = policy.infer(observation)
            assert chunk.actions.shape == (policy.chunk_size, len(spec.actions))
            assert chunk.features.shape == (policy.feature_dim,)
            assert np.isfinite(chunk.actions).all() and np.isfinite(chunk.features).all()
            for action in chunk.actions[: policy.execute_steps]:
                observation = backend.step(action)
        assert backend.robot_time() > 6 * policy.execute_steps / spec.control_hz - 1e-6
        # the policy heads for its first brick: the hand has moved
        assert np.linalg.norm(observation.proprio[:3] - start) > 0.01
    finally:
        backend.close()
