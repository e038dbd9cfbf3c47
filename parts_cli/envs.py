"""Gymnasium environments of the sim tasks: `parts/LegoSort-v0`.

    import gymnasium as gym
    import parts_cli.envs  # registers the ids
    env = gym.make("parts/LegoSort-v0", render_mode="rgb_array")

Action: Box over the task's named coordinates (`right.x, right.y, right.z, right.yaw,
right.gripper`: m, m, m, rad, openness). Observation: Dict with `policy_input` (the
sim base policy's state, layout in `parts_cli.backends.sim.policy_input`) and `proprio`.
Reward: bricks newly sorted this step. Terminated when all are sorted; truncated at the
deadline (150 s = 4500 steps). Without a seed, reset draws one from the training range.
`rgb_array` renders the head camera through MuJoCo's EGL backend.
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from parts_cli.backends.protocol import Observation  # noqa: E402
from parts_cli.backends.sim import SimBackend, SimConfig  # noqa: E402
from parts_cli.backends.sim.seeds import SEED_RANGES  # noqa: E402

LEGO_SORT_ID = "parts/LegoSort-v0"
OBS_BOUND = 10.0  # every entry is a position (m), an angle (rad) or a fraction: far inside this


class LegoSortEnv(gymnasium.Env[dict[str, np.ndarray], np.ndarray]):
    """`lego_sort` as a Gymnasium env over the real MuJoCo scene."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        render_mode: str | None = None,
        brick_size: str = "test",
        evidence: bool = False,
        width: int = 320,
        height: int = 240,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            modes = ", ".join(self.metadata["render_modes"])
            raise ValueError(f"render_mode {render_mode!r} is not one of this env's ({modes})")
        self.backend = SimBackend("lego_sort", SimConfig(brick_size=brick_size, evidence=evidence))  # type: ignore[arg-type]
        self.render_mode = render_mode
        self.size = (width, height)
        actions = self.backend.spec.actions
        self.action_space = spaces.Box(
            low=np.array([c.low for c in actions], dtype=np.float32),
            high=np.array([c.high for c in actions], dtype=np.float32),
            dtype=np.float32,
        )
        obs = self.backend.reset(0)
        assert obs.policy_input is not None
        self.observation_space = spaces.Dict(  # type: ignore[assignment]
            {
                "policy_input": spaces.Box(
                    -OBS_BOUND, OBS_BOUND, obs.policy_input.shape, np.float32
                ),
                "proprio": spaces.Box(-OBS_BOUND, OBS_BOUND, obs.proprio.shape, np.float32),
            }
        )

    def _observation(self, obs: Observation) -> dict[str, np.ndarray]:
        assert obs.policy_input is not None
        return {"policy_input": obs.policy_input, "proprio": obs.proprio}

    def _info(self, obs: Observation) -> dict[str, Any]:
        return {
            "time": obs.time,
            "sorted": int(self.backend.tracker.sorted_now.sum()),
            "seed": self.backend.seed,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        training = SEED_RANGES["training"]
        episode_seed = (
            seed
            if seed is not None
            else int(self.np_random.integers(training.start, training.stop))
        )
        obs = self.backend.reset(episode_seed)
        return self._observation(obs), self._info(obs)

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        before = int(self.backend.tracker.sorted_now.sum())
        obs = self.backend.step(np.asarray(action, dtype=np.float64))
        after = int(self.backend.tracker.sorted_now.sum())
        terminated = self.backend.tracker.completion_s is not None
        truncated = self.backend.data.time >= self.backend.config.deadline_s - 1e-9
        return (
            self._observation(obs),
            float(after - before),
            terminated,
            truncated and not terminated,
            self._info(obs),
        )

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode != "rgb_array":
            return None
        width, height = self.size
        return self.backend.render("head", width, height)

    def close(self) -> None:
        self.backend.close()


def register() -> None:
    """Register the sim tasks' ids with Gymnasium (idempotent)."""
    if LEGO_SORT_ID not in gymnasium.registry:
        gymnasium.register(
            id=LEGO_SORT_ID, entry_point="parts_cli.envs:LegoSortEnv", max_episode_steps=4500
        )


register()
