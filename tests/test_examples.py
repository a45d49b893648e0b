"""The examples of the README and docs/tasks.md: a scene of one's own with a stock task, and a
task of one's own; each passes Gymnasium's and Stable-Baselines3's env checkers and trains."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
import own_scene  # noqa: E402
import own_task  # noqa: E402


def test_own_scene_is_at_most_twenty_lines():
    import inspect

    lines = [x for x in inspect.getsource(own_scene.rope_on_a_slope).splitlines()
             if x.strip() and not x.strip().startswith("#")]
    assert len(lines) + 1 <= 20  # plus the one line that makes the env


@pytest.mark.parametrize("make", [own_scene.make_env, lambda: gym.make("examples/Lift-v0")],
                         ids=["own_scene", "own_task"])
def test_examples_pass_both_env_checkers(make):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(make().unwrapped, skip_render_check=True)
        sb3_check_env(make(), warn=True)


def test_own_scene_keeps_its_particles_where_the_builder_put_them():
    env = own_scene.make_env(reset_noise_scale=0.0)
    obs, _ = env.reset(seed=0)
    x, _ = env.unwrapped.get_state()
    np.testing.assert_allclose(x, env.unwrapped.batch.scene.model.initial_position)


def test_own_task_has_its_documented_arguments_and_info():
    env = gym.make("examples/Lift-v0", lift_height=0.5)
    assert env.unwrapped.params.lift_height == 0.5
    assert "lift_height" in own_task.Lift.__doc__ and "| ctrl_cost_weight" in own_task.Lift.__doc__
    env.reset(seed=0)
    *_, info = env.step(np.ones(env.action_space.shape))
    assert set(info) == {"height", "is_success", "energy", "n_contacts", "n_impacts", "n_resting",
                         "n_fixes", "diverged"}
    envs = gym.make_vec("examples/Lift-v0", num_envs=3)
    envs.reset(seed=0)
    *_, infos = envs.step(np.ones(envs.action_space.shape))
    assert infos["height"].shape == (3,)


@pytest.mark.slow
@pytest.mark.parametrize("make", [own_scene.make_env, lambda: gym.make("examples/Lift-v0")],
                         ids=["own_scene", "own_task"])
def test_examples_train_a_few_hundred_ppo_steps(make):
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", make(), n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=384)
    assert model.num_timesteps >= 384
