"""exolift/Lift-v0 as the Gymnasium ecosystem uses it: rendering, RecordVideo, SB3."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import exolift.experiments.envs as envs  # noqa: E402

SHORT = {"max_episode_s": 0.3, "payloads_kg": (10.0,)}


def test_registered_episode_length_is_the_default_episode():
    env = gym.make(envs.ENV_ID, payloads_kg=(10.0,))
    assert env.spec.max_episode_steps == envs.DEFAULT_EPISODE_STEPS
    env.reset(seed=0)
    base = env.unwrapped.baseline_action
    n, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(base())
        n += 1
        assert not terminated
    assert n == envs.DEFAULT_EPISODE_STEPS
    env.close()


@pytest.mark.parametrize("mode", ["rgb_array", "depth_array"])
def test_check_env_with_rendering(mode):
    env = gym.make(envs.ENV_ID, render_mode=mode, render_size=(64, 48), **SHORT)
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=1)
    env.step(env.unwrapped.baseline_action())
    frame = env.render()
    if mode == "rgb_array":
        assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 1
    else:
        assert frame.shape == (48, 64) and frame.dtype == np.float32
        assert np.all(np.isfinite(frame)) and 0.0 < float(np.median(frame)) < 10.0
    env.close()


def test_unknown_render_mode_is_a_value_error():
    from exolift.experiments.envs.lift import LiftEnv

    with pytest.raises(ValueError, match="render_mode 'ansi' is not supported"):
        gym.make(envs.ENV_ID, render_mode="ansi")
    with pytest.raises(ValueError, match="render_mode 'human' is not supported"):
        LiftEnv(render_mode="human")


def test_record_video_writes_an_episode(tmp_path):
    pytest.importorskip("moviepy")
    env = gym.make(envs.ENV_ID, render_mode="rgb_array", render_size=(64, 48), **SHORT)
    env = gym.wrappers.RecordVideo(env, str(tmp_path), episode_trigger=lambda e: True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.unwrapped.baseline_action())
        done = terminated or truncated
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_stable_baselines3_make_vec_env_and_ppo():
    sb3 = pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    venv = make_vec_env(envs.ENV_ID, n_envs=1, seed=0, env_kwargs=SHORT)
    model = sb3.PPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, seed=0, verbose=0)
    # a logger with no outputs: SB3's default one makes an empty folder under /tmp per learn()
    model.set_logger(sb3.common.logger.Logger(None, []))
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    obs = venv.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert venv.action_space.contains(action[0])
    venv.close()
