"""particle_gym.rllib: the RLlib env creators, and PPO on a local Ray cluster.

The first tests call :class:`~particle_gym.rllib.EnvCreator` the way RLlib's
``SingleAgentEnvRunner.make_env`` does (its ``env_config``, plus ``num_envs`` in
``"vector_entry_point"`` mode) and need no ray. The tests marked ``rllib`` start a local Ray
cluster on 127.0.0.1 with two env runners (skipped when ray[rllib] is not installed).
"""

from __future__ import annotations

import pickle
import subprocess
import sys
import types

import gymnasium as gym
import numba
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from particle_gym import rllib as pg_rllib
from particle_gym.envs import ParticleEnv, ParticleVectorEnv
from particle_gym.rllib import EnvCreator, check_env_runners, default_parallel
from particle_gym.tasks.bounce import ChainBounce
from particle_gym.tasks.reach import ChainReach

REACH = "particle_gym/ChainReach-v0"
BOUNCE = "particle_gym/ChainBounce-v0"
HOLD = "particle_gym/ChainHold-v0"
REACH_MODULE_ID = "particle_gym:" + REACH


# --- the creators, called as RLlib's env runner calls them ------------------------------------


def test_creator_returns_the_native_vector_env_when_asked_for_num_envs():
    env = EnvCreator(REACH)({"n_particles": 3, "num_envs": 5})
    # the native vector env, not a SyncVectorEnv over single envs
    assert type(env) is ParticleVectorEnv and type(env.task) is ChainReach
    assert env.num_envs == 5
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.spec.kwargs["n_particles"] == 3 and env.spec.max_episode_steps == 200
    ref = gym.make_vec(REACH, num_envs=5, vectorization_mode="vector_entry_point", n_particles=3)
    np.testing.assert_array_equal(env.reset(seed=4)[0], ref.reset(seed=4)[0], strict=True)
    actions = np.random.default_rng(0).uniform(-1, 1, env.action_space.shape)
    for a, b in zip(env.step(actions)[:4], ref.step(actions)[:4], strict=True):
        np.testing.assert_array_equal(a, b, strict=True)
    bounce = EnvCreator(BOUNCE)({"num_envs": 2})
    assert type(bounce) is ParticleVectorEnv and type(bounce.task) is ChainBounce


def test_creator_returns_a_single_env_without_num_envs():
    env = EnvCreator(REACH)({"n_particles": 3})  # RLlib's "sync" and "async" modes
    assert isinstance(env.unwrapped, ParticleEnv) and type(env.unwrapped.task) is ChainReach
    assert env.spec.max_episode_steps == 200
    assert env.observation_space.shape == gym.make(REACH, n_particles=3).observation_space.shape
    assert type(EnvCreator(REACH)(None).unwrapped.task) is ChainReach


def fake_ray(mode: str, cpus: float | None):
    """A stand-in for the ``ray`` module as a Ray worker ("worker") or a driver sees it."""
    resources = {} if cpus is None else {"CPU": cpus}
    worker = types.SimpleNamespace(mode=1 if mode == "worker" else 0)
    context = types.SimpleNamespace(worker=worker, get_assigned_resources=lambda: resources)
    return types.SimpleNamespace(WORKER_MODE=1, is_initialized=lambda: True,
                                 get_runtime_context=lambda: context)


@pytest.mark.parametrize("mode, cpus, expected", [
    ("worker", 1.0, False),    # an env runner's default num_cpus_per_env_runner
    ("worker", 0.5, False),
    ("worker", None, False),   # num_cpus_per_env_runner=0: no CPU promised
    ("worker", 2.0, "auto"),
    ("driver", None, "auto"),  # the local env runner lives in the driver
])
def test_parallel_default_follows_the_cpus_ray_assigned(monkeypatch, mode, cpus, expected):
    monkeypatch.setattr(pg_rllib, "available_threads", lambda: 2)
    monkeypatch.setitem(sys.modules, "ray", fake_ray(mode, cpus))
    if mode == "worker":
        assert pg_rllib.ray_worker_cpus() == (0.0 if cpus is None else cpus)
    else:
        assert pg_rllib.ray_worker_cpus() is None
    assert default_parallel() == expected
    # 130 envs make three 64-lane blocks, where "auto" would choose threads
    env = EnvCreator(REACH)({"num_envs": 130})
    assert env.spec.kwargs["parallel"] == expected
    # an explicit choice in env_config wins
    assert EnvCreator(REACH)({"num_envs": 130, "parallel": True}).spec.kwargs["parallel"] is True


def test_parallel_default_without_ray_follows_the_threads(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # ray not imported: no Ray worker
    assert pg_rllib.ray_worker_cpus() is None
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 1)
    assert pg_rllib.available_threads() == 1
    assert default_parallel() is False
    monkeypatch.setattr(pg_rllib, "available_threads", lambda: 2)
    assert default_parallel() == "auto"


def test_creator_bad_arguments():
    with pytest.raises(ValueError, match="env_id"):
        EnvCreator("CartPole-v1")
    with pytest.raises(ValueError, match="autoreset_mode"):
        EnvCreator(REACH)({"num_envs": 2, "autoreset_mode": "SameStep"})
    with pytest.raises(ValueError, match="autoreset_mode"):
        EnvCreator(REACH)({"num_envs": 2, "autoreset_mode": AutoresetMode.SAME_STEP})
    with pytest.raises(ValueError, match="n_particel"):
        EnvCreator(REACH)({"num_envs": 2, "n_particel": 3})
    with pytest.raises(ValueError, match="n_particel"):
        EnvCreator(REACH)({"n_particel": 3})
    with pytest.raises(ValueError, match="autoreset_mode"):
        EnvCreator(REACH)({"num_envs": 2, "autoreset_mode": "next"})
    for mode in ("NextStep", AutoresetMode.NEXT_STEP):
        assert EnvCreator(REACH)({"num_envs": 2, "autoreset_mode": mode}).num_envs == 2


def test_creator_pickles_by_reference():
    data = pickle.dumps(EnvCreator(REACH))
    assert b"particle_gym.rllib" in data  # a runner unpickling it imports the package
    assert pickle.loads(data) == EnvCreator(REACH)


def test_importing_the_module_does_not_import_ray():
    code = "import sys, particle_gym, particle_gym.rllib; print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_register_without_ray_names_the_extra(monkeypatch):
    for name in ("ray", "ray.tune", "ray.tune.registry"):
        monkeypatch.setitem(sys.modules, name, None)  # import now fails
    with pytest.raises(ImportError, match=r"particle-gym\[rllib\]"):
        pg_rllib.register_rllib_envs()
    with pytest.raises(ValueError, match="env_id"):
        pg_rllib.register_rllib_envs(["particle_gym/NoSuchEnv-v0"])


def fake_algo(configured: int, healthy: int):
    group = types.SimpleNamespace(num_healthy_remote_env_runners=lambda: healthy)
    return types.SimpleNamespace(config=types.SimpleNamespace(num_env_runners=configured),
                                 env_runner_group=group)


def test_check_env_runners():
    assert check_env_runners(fake_algo(2, 2)) == 2
    assert check_env_runners(fake_algo(0, 0)) == 0  # sampling in the driver
    with pytest.raises(RuntimeError, match="1 of 2 env runners are healthy"):
        check_env_runners(fake_algo(2, 1))


# --- PPO on a local Ray cluster ---------------------------------------------------------------

ENVS_PER_RUNNER = 16
TRAIN_BATCH = 512


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray instance bound to 127.0.0.1, 2 CPUs, no dashboard, no usage reports."""
    with pytest.MonkeyPatch.context() as mp:
        # On Linux Ray binds to the address of the default route's interface; with its
        # single-machine switch it takes the loopback address. Both must be set before ray is
        # imported and while it starts (its processes inherit them).
        mp.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        mp.setenv("RAY_USAGE_STATS_ENABLED", "0")
        fresh = "ray" not in sys.modules
        ray = pytest.importorskip("ray")
        pytest.importorskip("ray.rllib")
        from ray._private import ray_constants

        if not fresh and ray_constants.ENABLE_RAY_CLUSTER:
            pytest.fail("ray was imported before this fixture could bind it to 127.0.0.1")
        # load (or compile) the kernels once here, so the two runners read the numba cache
        # instead of compiling side by side
        warm = gym.make_vec(REACH, num_envs=ENVS_PER_RUNNER,
                            vectorization_mode="vector_entry_point")
        warm.reset(seed=0)
        warm.step(warm.action_space.sample())
        ray.init(num_cpus=2, include_dashboard=False)
        try:
            assert ray.util.get_node_ip_address() == "127.0.0.1"
            yield ray
        finally:
            ray.shutdown()


def small_ppo(env: str, mode: str = "vector_entry_point", env_config: dict | None = None):
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    return (PPOConfig()
            .environment(env, env_config=env_config or {})
            .env_runners(num_env_runners=2, num_envs_per_env_runner=ENVS_PER_RUNNER,
                         gym_env_vectorize_mode=mode)
            .training(train_batch_size_per_learner=TRAIN_BATCH, minibatch_size=256, num_epochs=1)
            .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=[32, 32]))
            .debugging(seed=0))


def runner_envs(algo):
    """(env class, num_envs, default_parallel()) in each remote env runner."""
    return algo.env_runner_group.foreach_env_runner(
        lambda runner: (type(runner.env.unwrapped.task).__name__, runner.env.num_envs,
                        default_parallel()),
        local_env_runner=False)


@pytest.mark.rllib
@pytest.mark.slow
def test_ppo_two_iterations_on_the_native_vector_env(ray_cluster):
    # the documented one-line config: no registration, the runners import the package
    algo = small_ppo(REACH_MODULE_ID).build_algo()
    try:
        assert check_env_runners(algo) == 2
        # each runner steps one native batch; a 1-CPU runner defaults to no numba threads
        assert runner_envs(algo) == [("ChainReach", ENVS_PER_RUNNER, False)] * 2
        for _ in range(2):
            result = algo.train()
        sampled = result["env_runners"]["num_env_steps_sampled_lifetime"]
        # each iteration samples its batch, overshooting by less than a vector step per runner
        assert 2 * TRAIN_BATCH <= sampled <= 2 * (TRAIN_BATCH + 2 * ENVS_PER_RUNNER)
        assert check_env_runners(algo) == 2
    finally:
        algo.stop()


@pytest.mark.rllib
@pytest.mark.slow
def test_registered_creator_serves_the_plain_id(ray_cluster):
    assert pg_rllib.register_rllib_envs() == [BOUNCE, HOLD, REACH]
    algo = small_ppo(REACH, env_config={"n_particles": 3}).build_algo()
    try:
        assert check_env_runners(algo) == 2
        assert runner_envs(algo) == [("ChainReach", ENVS_PER_RUNNER, False)] * 2
        obs_dims = algo.env_runner_group.foreach_env_runner(
            lambda runner: runner.env.single_observation_space.shape, local_env_runner=False)
        assert obs_dims == [gym.make(REACH, n_particles=3).observation_space.shape] * 2
    finally:
        algo.stop()


@pytest.mark.rllib
@pytest.mark.slow
def test_a_runner_that_cannot_build_its_env_is_reported(ray_cluster):
    from ray.tune.registry import register_env

    make = EnvCreator(REACH)

    def fails_in_runner_2(config):  # a node without the package, in miniature
        if config.worker_index == 2:
            raise ModuleNotFoundError("No module named 'particle_gym' (simulated)")
        return make(config)

    register_env("particle_gym_test/FailsInRunner2", fails_in_runner_2)
    algo = small_ppo("particle_gym_test/FailsInRunner2", mode="sync").build_algo()
    try:
        # RLlib took runner 2 out of service and would train on with runner 1
        assert algo.env_runner_group.num_healthy_remote_env_runners() == 1
        with pytest.raises(RuntimeError, match="1 of 2 env runners are healthy"):
            check_env_runners(algo)
    finally:
        algo.stop()
