"""Gymnasium environments of the sim tasks: `parts/LegoSort-v0`, `parts/CableInsert-v0`.

    import gymnasium as gym
    import parts_cli.envs  # registers the ids
    env = gym.make("parts/LegoSort-v0", render_mode="rgb_array")

Action: Box over the task's named coordinates (`right.x, right.y, right.z, right.yaw,
right.gripper`: m, m, m, rad, openness). Observation: Dict with `policy_input` (the
sim base policy's state) and `proprio`. Without a seed, reset draws one from the training
range. `rgb_array` renders the head camera through MuJoCo's EGL backend.

`parts/LegoSort-v0`: policy input laid out in `parts_cli.backends.sim.policy_input`; `brick_size`
picks the bricks. Reward: the change this step in the number of bricks resting in their right
bin (+1 for a brick sorted, -1 for a sorted one lifted out again). Terminated when all are sorted;
truncated at the deadline (150 s = 4500 steps).

`parts/CableInsert-v0`: policy input in `parts_cli.backends.sim.cable.POLICY_FIELDS` order;
`router` picks the destination router (`demo`: the port at its case's centre, `test`: shifted).
Reward: the task report's progress gained this step (halves: unplug, insert).
Terminated when the task report says success (connector seated and let go); truncated at the
deadline (60 s = 1800 steps).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from parts_cli.backends.protocol import Observation  # noqa: E402
from parts_cli.backends.sim import SimBackend, SimConfig  # noqa: E402
from parts_cli.backends.sim.seeds import SEED_RANGES  # noqa: E402

LEGO_SORT_ID = "parts/LegoSort-v0"
CABLE_INSERT_ID = "parts/CableInsert-v0"
OBS_BOUND = 10.0  # every entry is a position (m), an angle (rad) or a fraction: far inside this


class _SimTaskEnv(gymnasium.Env[dict[str, np.ndarray], np.ndarray]):
    """What the sim tasks' envs share: spaces, seeding, stepping, rendering. A task's env says
    how its score is counted (`_score`, whose gain per step is the reward), when it is done
    (`_done`) and what `info` carries (`_info`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self, make_backend: Callable[[], Any], render_mode: str | None, width: int, height: int
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            modes = ", ".join(self.metadata["render_modes"])
            raise ValueError(f"render_mode {render_mode!r} is not one of this env's ({modes})")
        self.backend = make_backend()
        most = self.backend.render_limit  # the scene's offscreen framebuffer
        if not (0 < width <= most[0] and 0 < height <= most[1]):
            raise ValueError(
                f"render size {width}x{height}: the scene renders at most {most[0]}x{most[1]}"
            )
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

    def _score(self) -> float:
        raise NotImplementedError

    def _done(self) -> bool:
        raise NotImplementedError

    def _info(self, obs: Observation) -> dict[str, Any]:
        raise NotImplementedError

    def _observation(self, obs: Observation) -> dict[str, np.ndarray]:
        assert obs.policy_input is not None
        return {"policy_input": obs.policy_input, "proprio": obs.proprio}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        training = SEED_RANGES["training"]
        if seed is None:
            episode_seed = int(self.np_random.integers(training.start, training.stop))
        elif 0 <= seed < 2**31:  # the sim's own seeds
            episode_seed = seed
        else:  # any other Gymnasium seed, hashed into 31 bits (not wrapped: 2**31 + 5 is not 5)
            episode_seed = int(np.random.SeedSequence(seed).generate_state(1)[0]) >> 1
        obs = self.backend.reset(episode_seed)
        return self._observation(obs), self._info(obs)

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        before = self._score()
        obs = self.backend.step(np.asarray(action, dtype=np.float64))
        after = self._score()
        terminated = self._done()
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


class LegoSortEnv(_SimTaskEnv):
    """`lego_sort` as a Gymnasium env over the real MuJoCo scene."""

    def __init__(
        self,
        render_mode: str | None = None,
        brick_size: str = "test",
        evidence: bool = False,
        width: int = 320,
        height: int = 240,
    ) -> None:
        def make() -> SimBackend:
            config = SimConfig(brick_size=brick_size, evidence=evidence)  # type: ignore[arg-type]
            return SimBackend("lego_sort", config)

        super().__init__(make, render_mode, width, height)

    def _score(self) -> float:
        return int(self.backend.tracker.sorted_now.sum())

    def _done(self) -> bool:
        return self.backend.tracker.completion_s is not None

    def _info(self, obs: Observation) -> dict[str, Any]:
        return {
            "time": obs.time,
            "sorted": int(self.backend.tracker.sorted_now.sum()),
            "seed": self.backend.seed,
        }


class CableInsertEnv(_SimTaskEnv):
    """`cable_insert` as a Gymnasium env over the real MuJoCo scene."""

    def __init__(
        self,
        render_mode: str | None = None,
        router: str = "test",
        evidence: bool = False,
        width: int = 320,
        height: int = 240,
    ) -> None:
        from parts_cli.backends.sim.cable import CableConfig, CableSimBackend

        def make() -> CableSimBackend:
            config = CableConfig(router=router, evidence=evidence)  # type: ignore[arg-type]
            return CableSimBackend("cable_insert", config)

        super().__init__(make, render_mode, width, height)

    def _score(self) -> float:
        return self.backend.task_report().progress

    def _done(self) -> bool:
        return bool(self.backend.task_report().success)

    def _info(self, obs: Observation) -> dict[str, Any]:
        report = self.backend.task_report()
        return {
            "time": obs.time,
            "progress": report.progress,
            "stages": dict(report.stages),
            "seed": self.backend.seed,
        }


def register() -> None:
    """Register the sim tasks' ids with Gymnasium (idempotent)."""
    if LEGO_SORT_ID not in gymnasium.registry:
        gymnasium.register(
            id=LEGO_SORT_ID, entry_point="parts_cli.envs:LegoSortEnv", max_episode_steps=4500
        )
    if CABLE_INSERT_ID not in gymnasium.registry:
        gymnasium.register(
            id=CABLE_INSERT_ID, entry_point="parts_cli.envs:CableInsertEnv", max_episode_steps=1800
        )


register()
