"""A process that has stepped a threaded vector env can fork, and its children can step envs.

Users fork workers after using the package (``multiprocessing`` with the ``fork`` start method,
the default on Linux before Python 3.14; SB3's ``SubprocVecEnv(start_method="fork")``). A
threading layer such as GNU OpenMP does not survive that: a forked child that runs a parallel
kernel is killed by SIGTERM without an exception, and a child of that child hangs. The package's
threads are Python threads, which a child starts afresh. Each scenario runs in a fresh
interpreter that steps a ``parallel=True`` vector env, forks, and reports how the child ended
and whether its observations equal those of a serial env. About a second per scenario with the
kernels cached; a hung child costs its timeout (20 s for a grandchild).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import hashlib, json, multiprocessing as mp, sys
    import gymnasium as gym
    import numpy as np
    import particle_gym  # noqa: F401

    ID, N = "particle_gym/ChainReach-v0", 256

    def rollout(envs):
        envs.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(5):
            obs, *_ = envs.step(rng.uniform(-1, 1, envs.action_space.shape).astype(np.float32))
        return hashlib.sha256(obs.tobytes()).hexdigest()

    def child(scenario, queue, inherited):
        if scenario == "grandchild":  # the child forks again; its child steps a threaded env
            outcome = run_forked("parallel", None, timeout=20)
            queue.put(f"grandchild {outcome}")
            return
        envs = inherited if scenario == "inherited" else gym.make_vec(
            ID, num_envs=N, parallel=(scenario == "parallel"))
        queue.put(rollout(envs))

    def run_forked(scenario, inherited, timeout=45):
        ctx = mp.get_context("fork")
        queue = ctx.Queue()
        proc = ctx.Process(target=child, args=(scenario, queue, inherited))
        proc.start()
        proc.join(timeout)  # a hung child is killed (a grandchild first, by its parent)
        if proc.is_alive():
            proc.kill()
            proc.join()
            return "hung"
        return f"exit {proc.exitcode}: " + (queue.get(timeout=5) if proc.exitcode == 0 else "")

    scenario = sys.argv[1]
    reference = rollout(gym.make_vec(ID, num_envs=N, parallel=False))
    threaded = gym.make_vec(ID, num_envs=N, parallel=True)
    assert rollout(threaded) == reference
    outcome = run_forked(scenario, threaded)
    print(json.dumps({"outcome": outcome, "reference": reference,
                      "parent_after": rollout(threaded)}))
""")


def run_scenario(scenario: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", SCRIPT, scenario], capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1]) | {"stderr": proc.stderr}


@pytest.mark.parametrize("scenario", ["serial", "parallel", "inherited"])
def test_forked_child_steps_envs(scenario):
    """The child makes a parallel=False / parallel=True env, or steps the parent's threaded
    env, and ends normally with the serial env's observations; the parent is unaffected."""
    r = run_scenario(scenario)
    assert r["outcome"] == f"exit 0: {r['reference']}", r["stderr"]
    assert r["parent_after"] == r["reference"]


def test_forked_grandchild_steps_a_threaded_env():
    """A child of the forked child (fork at depth two) steps a parallel=True env."""
    r = run_scenario("grandchild")
    assert r["outcome"] == f"exit 0: grandchild exit 0: {r['reference']}", r["stderr"]
