"""particle_gym.sb3: the SB3 VecEnv over the native batch, pinned to SB3's DummyVecEnv.

The reference is SB3's own ``DummyVecEnv`` over single envs ``gym.make(env_id)`` with the same
seeds and actions. The adapter steps one native batch in float64 exactly as the single envs do,
so with ``obs_dtype=float64`` everything (observations, rewards, terminal observations, info
values) must be *bitwise* equal; with the default float32 observations they must equal the
float32 cast of DummyVecEnv's float64 observations exactly (casting is the only difference, so
any tolerance would hide a real mismatch). Rewards are float32 in both.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor, VecNormalize

import particle_gym  # noqa: F401
from particle_gym.sb3 import ChainSB3VecEnv, make_vec_env

REACH = "particle_gym/ChainReach-v0"
BOUNCE = "particle_gym/ChainBounce-v0"


def dummy(env_id, n_envs, max_episode_steps, **kwargs):
    return DummyVecEnv([lambda: gym.make(env_id, max_episode_steps=max_episode_steps, **kwargs)
                        for _ in range(n_envs)])


def assert_infos_equal(ours, ref, obs_dtype):
    assert len(ours) == len(ref)
    for mine, theirs in zip(ours, ref, strict=True):
        assert list(mine) == list(theirs)  # same keys, same order
        for key, value in theirs.items():
            if key == "terminal_observation":
                assert mine[key].dtype == obs_dtype
                np.testing.assert_array_equal(mine[key], value.astype(obs_dtype), strict=True)
            else:
                assert mine[key] == value, key


def run_side_by_side(ours, ref, steps, rng, obs_dtype):
    """Step both with the same random actions; return (#truncations, #terminations)."""
    n_trunc = n_term = 0
    for _ in range(steps):
        actions = rng.uniform(-1.0, 1.0, (ours.num_envs, *ours.action_space.shape))
        actions = actions.astype(np.float32)
        obs, rew, done, info = ours.step(actions)
        obs_ref, rew_ref, done_ref, info_ref = ref.step(actions)
        np.testing.assert_array_equal(obs, obs_ref.astype(obs_dtype), strict=True)
        np.testing.assert_array_equal(rew, rew_ref, strict=True)  # both float32
        np.testing.assert_array_equal(done, done_ref, strict=True)
        assert_infos_equal(info, info_ref, obs_dtype)
        assert ours.reset_infos == ref.reset_infos
        n_trunc += sum(i["TimeLimit.truncated"] for i in info)
        n_term += sum(d and not i["TimeLimit.truncated"] for d, i in zip(done, info, strict=True))
    return n_trunc, n_term


@pytest.mark.parametrize("env_id, obs_dtype, kwargs", [
    # success_radius 0.6 m: random pushes reach it now and then, so episodes also terminate
    (REACH, np.float64, {"success_radius": 0.6}),
    (REACH, np.float32, {"success_radius": 0.6}),
    (BOUNCE, np.float64, {}),
])
def test_matches_dummy_vec_env(env_id, obs_dtype, kwargs):
    n_envs, k = 4, 15
    ours = make_vec_env(env_id, n_envs=n_envs, seed=11, max_episode_steps=k,
                        obs_dtype=obs_dtype, **kwargs)
    ref = dummy(env_id, n_envs, k, **kwargs)
    ref.seed(11)
    obs, obs_ref = ours.reset(), ref.reset()
    assert obs.dtype == obs_dtype
    np.testing.assert_array_equal(obs, obs_ref.astype(obs_dtype), strict=True)
    assert ours.reset_infos == ref.reset_infos
    rng = np.random.default_rng(0)
    n_trunc, n_term = run_side_by_side(ours, ref, 70, rng, obs_dtype)
    # re-seed mid-run, then a reset without seeds (continues each env's stream)
    assert ours.seed(123) == ref.seed(123) == [123, 124, 125, 126]
    np.testing.assert_array_equal(ours.reset(), ref.reset().astype(obs_dtype), strict=True)
    np.testing.assert_array_equal(ours.reset(), ref.reset().astype(obs_dtype), strict=True)
    t, m = run_side_by_side(ours, ref, 40, rng, obs_dtype)
    n_trunc, n_term = n_trunc + t, n_term + m
    # the comparison crossed several time limits, and (for ChainReach) terminations
    assert n_trunc >= 2 * n_envs
    if env_id == REACH:
        assert n_term >= 1
    ours.close()
    ref.close()


def test_time_limit_truncated_is_truncated_and_not_terminated():
    # success_radius 5 m > the box diagonal: every step succeeds and terminates
    env = make_vec_env(REACH, n_envs=3, seed=0, max_episode_steps=1, success_radius=5.0)
    env.reset()
    _, _, done, info = env.step(np.zeros((3, env.action_space.shape[0]), np.float32))
    assert done.all()
    assert [i["TimeLimit.truncated"] for i in info] == [False] * 3  # terminated and truncated
    bounce = make_vec_env(BOUNCE, n_envs=3, seed=0, max_episode_steps=2)  # never terminates
    bounce.reset()
    zeros = np.zeros((3, bounce.action_space.shape[0]), np.float32)
    _, _, done, info = bounce.step(zeros)
    assert not done.any() and "terminal_observation" not in info[0]
    obs, _, done, info = bounce.step(zeros)
    assert done.all() and all(i["TimeLimit.truncated"] for i in info)
    for i in range(3):  # the new episode starts at the same step
        assert not np.array_equal(info[i]["terminal_observation"], obs[i])


def test_one_batch_step_per_step_and_resets_only_for_done_envs():
    # batch.step is the one compiled call for the whole batch (physics + task)
    env = make_vec_env(REACH, n_envs=16, seed=0, max_episode_steps=3)
    env.reset()
    batch = env.vector_env.batch
    steps, reset = [0], []
    step, reset_envs = batch.step, batch.reset_envs

    def counting_step(*args, **kwargs):
        steps[0] += 1
        return step(*args, **kwargs)

    def recording_resets(envs, *args, **kwargs):
        reset.append(list(envs))
        return reset_envs(envs, *args, **kwargs)

    batch.step, batch.reset_envs = counting_step, recording_resets
    zeros = np.zeros((16, env.action_space.shape[0]), np.float32)
    done_envs = []
    for _ in range(7):
        done = env.step(zeros)[2]
        if done.any():
            done_envs.append(np.flatnonzero(done).tolist())
    assert steps[0] == 7
    # the envs that ended, every 3 steps, and only they, each in one call
    assert reset == done_envs == [list(range(16))] * 2


def test_seed_then_reset_reproduces():
    env = make_vec_env(REACH, n_envs=5, max_episode_steps=10)
    actions = np.random.default_rng(1).uniform(-1, 1, (25, 5, env.action_space.shape[0]))

    def rollout(seed):
        assert env.seed(seed) == [seed + i for i in range(5)]
        out = [env.reset()]
        for a in actions:
            obs, rew, done, info = env.step(a.astype(np.float32))
            out += [obs, rew, done]
        return out

    first, again, other = rollout(7), rollout(7), rollout(8)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b, strict=True)
    # seed 8 gives env i the stream env i + 1 had with seed 7
    np.testing.assert_array_equal(other[0][:-1], first[0][1:], strict=True)
    assert not np.array_equal(other[0][-1], first[0][0])
    # the factory's seed is used by the first reset
    np.testing.assert_array_equal(make_vec_env(REACH, n_envs=5, seed=7).reset(), first[0])


def test_set_options():
    env = make_vec_env(REACH, n_envs=3, seed=0)
    target = np.array([0.3, 1.2])
    env.set_options({"target": target})
    obs = env.reset()
    np.testing.assert_array_equal(obs[:, 16:18], np.tile(target, (3, 1)).astype(np.float32))
    env.set_options([{"target": target}, {}, {}])
    with pytest.raises(ValueError, match="same options"):
        env.reset()


def test_spaces_and_dtypes():
    env = make_vec_env(REACH, n_envs=4, seed=0, max_episode_steps=5)
    obs = env.reset()
    assert env.observation_space.dtype == np.float32 and obs.shape == (4, 20)
    assert env.action_space == gym.make(REACH).action_space
    for _ in range(6):
        obs, rew, done, info = env.step(np.ones((4, 8), np.float32))
        assert obs.dtype == np.float32 and rew.dtype == np.float32 and done.dtype == np.bool_
        assert all(env.observation_space.contains(o) for o in obs)


def test_attr_and_method_access():
    env = make_vec_env(REACH, n_envs=4, seed=0, max_episode_steps=7, n_particles=3)
    env.reset()
    assert env.get_attr("render_mode") == [None] * 4
    assert env.get_attr("max_episode_steps", indices=[1, 3]) == [7, 7]
    assert [p.n_particles for p in env.get_attr("params")] == [3] * 4
    assert env.get_attr("observation_space", 2) == [env.observation_space]
    assert env.has_attr("params") and not env.has_attr("no_such_attribute")
    x, v = env.env_method("get_state", indices=2)[0]
    np.testing.assert_array_equal(x, env.vector_env.batch.system.x[2])
    env.env_method("set_state", x + 0.01, -v, indices=[2])
    x2, v2 = env.env_method("get_state", indices=[2])[0]
    np.testing.assert_array_equal(x2, x + 0.01)
    np.testing.assert_array_equal(v2, -v)
    with pytest.raises(AttributeError, match="method_name"):
        env.env_method("reset")
    env.set_attr("max_episode_steps", 9)
    assert env.get_attr("max_episode_steps") == [9] * 4
    with pytest.raises(ValueError, match="indices"):
        env.set_attr("max_episode_steps", 5, indices=[0])
    assert env.env_is_wrapped(Monitor) == [False] * 4
    # through SB3 wrappers
    wrapped = VecNormalize(VecMonitor(env))
    assert wrapped.get_attr("max_episode_steps", 0) == [9]
    assert wrapped.env_method("get_state", indices=0)[0][0].shape == (3, 2)


def test_get_images_without_render_mode_warns():
    env = make_vec_env(REACH, n_envs=2)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.get_images() == [None, None]


def test_rgb_array_frames():
    pytest.importorskip("particle_gym.envs.rendering")
    env = make_vec_env(REACH, n_envs=3, seed=0, render_mode="rgb_array")
    env.reset()
    assert env.render_mode == "rgb_array"
    frames = env.get_images()
    assert len(frames) == 3
    assert all(f.dtype == np.uint8 and f.ndim == 3 and f.shape[2] == 3 for f in frames)
    tiled = env.render()
    assert tiled.shape[2] == 3 and tiled.size >= sum(f.size for f in frames)


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_envs"):
        make_vec_env(n_envs=0)
    with pytest.raises(ValueError, match="obs_dtype"):
        make_vec_env(obs_dtype=np.int32)
    with pytest.raises(ValueError, match="seed"):
        make_vec_env(seed=-1)
    with pytest.raises(ValueError, match="max_episode_steps"):
        make_vec_env(max_episode_steps=0)
    with pytest.raises(ValueError, match="n_particel"):
        make_vec_env(n_particel=3)
    next_step = gym.make_vec(REACH, num_envs=2)
    with pytest.raises(ValueError, match="SAME_STEP"):
        ChainSB3VecEnv(next_step)


def test_ppo_learns_under_vec_monitor_and_vec_normalize():
    env = VecNormalize(VecMonitor(make_vec_env(REACH, n_envs=4, seed=0, max_episode_steps=20)))
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=2, seed=0, device="cpu",
                policy_kwargs={"net_arch": [32, 32]})
    model.learn(512)
    assert model.num_timesteps == 512
    assert len(model.ep_info_buffer) >= 4 * 512 // (4 * 20) - 4  # VecMonitor saw the episodes
    assert env.obs_rms.count > 512
    mean, _ = evaluate_policy(model, env, n_eval_episodes=4, warn=False)
    assert np.isfinite(mean)


def test_sac_runs():
    env = VecMonitor(make_vec_env(REACH, n_envs=2, seed=0, max_episode_steps=25))
    model = SAC("MlpPolicy", env, learning_starts=100, batch_size=32, seed=0, device="cpu",
                policy_kwargs={"net_arch": [32, 32]})
    model.learn(300)
    assert model.num_timesteps == 300
    assert model.replay_buffer.observations.dtype == np.float32
    assert len(model.ep_info_buffer) >= 10


def test_import_requires_sb3_with_a_clear_message(monkeypatch):
    monkeypatch.delitem(sys.modules, "particle_gym.sb3")
    for name in [m for m in sys.modules if m.startswith("stable_baselines3")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # import now fails
    with pytest.raises(ImportError, match=r"particle-gym\[train\]"):
        importlib.import_module("particle_gym.sb3")


def test_package_import_does_not_import_sb3():
    code = "import sys, particle_gym; print('stable_baselines3' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --- SB3's own VecEnv classes over single envs (vec_env_cls) ----------------------------------

ROLLOUT_STEPS = 7


def rollout(venv, seed_actions=0):
    """reset, then ROLLOUT_STEPS random steps: [obs, (obs, rewards, dones, terminal obs), ...]."""
    rng = np.random.default_rng(seed_actions)
    out = [venv.reset()]
    for _ in range(ROLLOUT_STEPS):
        actions = rng.uniform(-1, 1, (venv.num_envs, *venv.action_space.shape))
        obs, rew, done, info = venv.step(actions.astype(np.float32))
        terminal = np.stack([i.get("terminal_observation", np.full_like(obs[0], np.nan))
                             for i in info])
        out += [obs, rew.astype(np.float32), done, terminal]
    return out


def assert_rollouts_equal(ours, ref):
    assert len(ours) == len(ref)
    for a, b in zip(ours, ref, strict=True):
        np.testing.assert_array_equal(a, b, strict=True)


@pytest.mark.parametrize("obs_dtype", [np.float32, np.float64])
def test_dummy_vec_env_cls_matches_the_native_batch(obs_dtype):
    # 4-step episodes: the 7 steps cross a time limit, so terminal observations are compared too
    kwargs = dict(n_envs=3, seed=5, max_episode_steps=4, obs_dtype=obs_dtype, n_particles=3)
    venv = make_vec_env(REACH, vec_env_cls=DummyVecEnv, **kwargs)
    assert type(venv) is DummyVecEnv
    assert venv.observation_space == make_vec_env(REACH, **kwargs).observation_space
    assert venv.get_attr("spec")[0].id == "particle_gym/ChainReach-v0"
    assert_rollouts_equal(rollout(venv), rollout(make_vec_env(REACH, **kwargs)))


def test_vec_env_cls_bad_arguments_raise_in_the_calling_process():
    with pytest.raises(ValueError, match="vec_env_cls"):
        make_vec_env(REACH, n_envs=2, vec_env_cls=list)
    with pytest.raises(ValueError, match="vec_env_cls"):
        make_vec_env(REACH, n_envs=2, vec_env_cls=DummyVecEnv([lambda: gym.make(REACH)]))
    with pytest.raises(ValueError, match="start_method"):
        make_vec_env(REACH, n_envs=2, vec_env_cls=DummyVecEnv, start_method="spawn")
    with pytest.raises(ValueError, match="start_method"):
        make_vec_env(REACH, n_envs=2, start_method="spawn")
    with pytest.raises(ValueError, match="start_method"):
        make_vec_env(REACH, n_envs=2, vec_env_cls=SubprocVecEnv, start_method="threads")
    # an env argument is checked here, before any worker starts
    with pytest.raises(ValueError, match="n_particel"):
        make_vec_env(REACH, n_envs=2, vec_env_cls=SubprocVecEnv, n_particel=3)


# A training script that imports particle_gym only under ``if __name__ == "__main__":``. A spawn
# or forkserver worker re-imports it without running that block, so the ids are not registered
# in the workers unless they import the package themselves.
SCRIPT = """
import sys

if __name__ == "__main__":
    import numpy as np
    from stable_baselines3.common.vec_env import SubprocVecEnv

    import particle_gym  # noqa: F401
    from particle_gym.sb3 import make_vec_env

    start_method, which, out, tests_dir = sys.argv[1:5]
    sys.path.insert(0, tests_dir)
    from test_sb3 import rollout

    if which == "ours":
        venv = make_vec_env("particle_gym/ChainReach-v0", n_envs=2, seed=5, max_episode_steps=4,
                            n_particles=3, vec_env_cls=SubprocVecEnv, start_method=start_method)
    else:  # SB3's own make_vec_env, as a user would call it
        from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

        venv = sb3_make_vec_env("particle_gym/ChainReach-v0", n_envs=2, seed=5,
                                vec_env_cls=SubprocVecEnv,
                                vec_env_kwargs={"start_method": start_method})
    assert type(venv) is SubprocVecEnv
    frames = rollout(venv)
    venv.close()
    np.savez(out, *frames)
"""


def run_script(tmp_path, start_method, which):
    script = tmp_path / "train_like.py"
    script.write_text(SCRIPT)
    out = tmp_path / f"{start_method}_{which}.npz"
    tests_dir = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run([sys.executable, str(script), start_method, which, str(out), tests_dir],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    return proc, out


@pytest.mark.slow
@pytest.mark.parametrize("start_method", ["spawn", "forkserver"])
def test_subproc_vec_env_with_any_start_method_and_import_placement(tmp_path, start_method):
    if start_method not in multiprocessing.get_all_start_methods():
        pytest.skip(f"{start_method} is not available on this platform")
    proc, out = run_script(tmp_path, start_method, "ours")
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as data:
        frames = [data[f"arr_{i}"] for i in range(len(data.files))]
    # the workers' rollout equals the native batch's in this process
    native = make_vec_env(REACH, n_envs=2, seed=5, max_episode_steps=4, n_particles=3)
    assert_rollouts_equal(frames, rollout(native))


@pytest.mark.slow
def test_sb3_own_make_vec_env_fails_in_spawn_workers(tmp_path):
    # the failure the test above guards against, under the same script: the workers do not
    # know the id, the main process only sees the connection drop
    proc, _ = run_script(tmp_path, "spawn", "sb3")
    assert proc.returncode != 0
    assert "NamespaceNotFound" in proc.stderr
