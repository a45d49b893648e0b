"""The ``particle_gym:<id>`` form (Gymnasium's ``module:id``) in processes that never imported
the package: a CleanRL-style script, Gymnasium's spawn-started ``AsyncVectorEnv`` workers.

Each check runs in a fresh interpreter, which asserts first that ``particle_gym`` is not imported
yet, so the id resolves only because ``gym.make`` imports the module named before the colon.
"""

from __future__ import annotations

import subprocess
import sys

FRESH_PROCESS = """
import sys

import gymnasium as gym
import numpy as np

assert "particle_gym" not in sys.modules
ENV_ID = "particle_gym:particle_gym/ChainReach-v0"

env = gym.make(ENV_ID)
single_obs, _ = env.reset(seed=3)
print("make", type(env.unwrapped).__name__, type(env.unwrapped.task).__name__)

native = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode="vector_entry_point")
print("make_vec", type(native).__name__, type(native.task).__name__)
native_obs, _ = native.reset(seed=3)
np.testing.assert_array_equal(native_obs[0], single_obs)


def make_env(env_id, gamma=0.99):
    # CleanRL's ppo_continuous_action.py wrapper stack, written for Gymnasium 1.x
    def thunk():
        env = gym.make(env_id)
        env = gym.wrappers.FlattenObservation(env)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env)
        env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -10, 10),
                                                env.observation_space)
        env = gym.wrappers.NormalizeReward(env, gamma=gamma)
        env = gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -10, 10))
        return env
    return thunk


envs = gym.vector.SyncVectorEnv([make_env(ENV_ID) for _ in range(2)],
                                autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
envs.reset(seed=1)
envs.action_space.seed(1)
episodes = 0
for _ in range(201):  # past the 200-step time limit
    _, _, terminated, truncated, infos = envs.step(envs.action_space.sample())
    if "final_info" in infos:
        episodes += int(infos["final_info"]["_episode"].sum())
print("cleanrl-style episodes", episodes)

if len(sys.argv) > 1 and sys.argv[1] == "async":
    workers = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="async",
                           vector_kwargs={"context": "spawn"})
    async_obs, _ = workers.reset(seed=3)
    np.testing.assert_array_equal(async_obs, native_obs[:2])
    workers.close()
    print("async spawn", type(workers).__name__)
"""


def run_fresh(*args):
    return subprocess.run([sys.executable, "-c", FRESH_PROCESS, *args], capture_output=True,
                          text=True, timeout=300)


def test_module_id_in_a_script_that_never_imports_the_package():
    proc = run_fresh()
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[:2] == ["make ParticleEnv ChainReach", "make_vec ParticleVectorEnv ChainReach"]
    # both envs crossed the time limit (or ended sooner) at least once
    assert lines[2].startswith("cleanrl-style episodes ") and int(lines[2].split()[-1]) >= 2


def test_module_id_in_spawned_async_vector_env_workers():
    proc = run_fresh("async")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "async spawn AsyncVectorEnv"


def test_plain_id_fails_in_such_a_script():
    # what the module form avoids: the plain id is unknown until the package is imported
    code = "import gymnasium as gym; gym.make('particle_gym/ChainReach-v0')"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode != 0
    assert "NamespaceNotFound" in proc.stderr
