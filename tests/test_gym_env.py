"""The registered Gymnasium env passes Gymnasium's own checker and renders through EGL."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import parts_cli.envs  # noqa: F401  (registers the ids)
from parts_cli.envs import LEGO_SORT_ID


def test_check_env_passes_on_every_registered_env() -> None:
    ids = [env_id for env_id in gym.registry if env_id.startswith("parts/")]
    assert LEGO_SORT_ID in ids
    for env_id in ids:
        env = gym.make(env_id, render_mode="rgb_array")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # any checker warning fails, except:
            # the action Box is in physical units (m, rad, openness) on purpose, not [-1, 1]
            warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
            check_env(env.unwrapped)
        env.close()


def test_steps_and_renders_rgb_array() -> None:
    env = gym.make(LEGO_SORT_ID, render_mode="rgb_array", width=96, height=64)
    obs, info = env.reset(seed=1010)
    assert env.observation_space.contains(obs)
    for _ in range(30):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert np.isfinite(obs["policy_input"]).all() and reward == 0.0 and not terminated
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    assert frame.shape == (64, 96, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_an_unknown_render_mode_is_refused_as_gymnasium_envs_do() -> None:
    import pytest

    from parts_cli.envs import LegoSortEnv

    with pytest.raises(ValueError, match="render_mode 'bogus' is not one of this env's"):
        LegoSortEnv(render_mode="bogus")


def test_any_gymnasium_seed_resets_and_a_render_size_too_large_is_refused_at_once() -> None:
    env = gym.make(LEGO_SORT_ID)
    try:
        first, info = env.reset(seed=2**31 + 5)  # a legal Gymnasium seed beyond the sim's 31 bits
        again, _ = env.reset(seed=2**31 + 5)
        assert np.array_equal(first["policy_input"], again["policy_input"])  # deterministic
        assert 0 <= info["seed"] < 2**31
        other, _ = env.reset(seed=5)  # and not the episode of seed 5 (no wrap-around)
        assert not np.array_equal(first["policy_input"], other["policy_input"])
    finally:
        env.close()
    import pytest

    with pytest.raises(ValueError, match="at most 640x480"):
        gym.make(LEGO_SORT_ID, render_mode="rgb_array", width=1024, height=768)
