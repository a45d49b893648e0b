"""``python -m particle_gym.compile``: the warm-up command fills the cache a later process loads.

The subprocess tests give each process an empty ``NUMBA_CACHE_DIR`` of its own, so they compile
cold (about ten seconds each).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from particle_gym.compile import combinations, main
from particle_gym.physics.lanes import LANE_WIDTH

REACH = "particle_gym/ChainReach-v0"

# a later process: make, reset, step; print numba's cache hits and misses of the env step,
# whether numba's compiler registries were imported (a compile needs them, loading does not) and
# how many specialisations of the attractor loop (the chain has no attractors) were compiled
LATER_PROCESS = r"""
import json, logging, sys
import gymnasium as gym
import particle_gym
from particle_gym.envs import step
from particle_gym.physics import forces
notices = []
logging.getLogger("particle_gym").addHandler(logging.Handler())
logging.getLogger("particle_gym").handlers[-1].emit = lambda record: notices.append(record)
kwargs = {"dim": int(sys.argv[3])} if len(sys.argv) > 3 else {}
env = gym.make(sys.argv[1], **kwargs) if sys.argv[2] == "1" else gym.make_vec(
    sys.argv[1], num_envs=int(sys.argv[2]), vectorization_mode="vector_entry_point", **kwargs)
env.reset(seed=0)
env.step(env.action_space.sample())
print(json.dumps({"hits": sum(step.env_step._cache_hits.values()),
                  "misses": sum(step.env_step._cache_misses.values()),
                  "notices": len(notices),
                  "compiler registries": "numba.np.linalg" in sys.modules,
                  "attractor loops": len(forces.add_attractors.overloads)}))
"""


def fresh_env(cache_dir) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    env.pop("NUMBA_DISABLE_JIT", None)
    return env


def test_combinations_are_one_per_compiled_lane_width():
    # 1 and 2 systems run in one-lane blocks, 256 and 1024 in LANE_WIDTH-lane blocks
    assert 2 * 2 < LANE_WIDTH <= 2 * 256
    todo = combinations([REACH], ["rk4"], [2, 3], [1, 2, 256, 1024])
    assert todo == [(REACH, "rk4", 2, 1), (REACH, "rk4", 2, 256),
                    (REACH, "rk4", 3, 1), (REACH, "rk4", 3, 256)]
    # implicit Euler has one-lane blocks only: one combination whatever the batch size
    assert combinations([REACH], ["implicit_euler"], [None], [1, 256]) == [
        (REACH, "implicit_euler", None, 1)]


@pytest.mark.parametrize("argv", [["--envs", "Nope-v0"], ["--integrators", "rk5"],
                                  ["--dims", "4"], ["--num-envs", "0"], ["--jobs", "0"]])
def test_bad_arguments_are_refused_before_compiling(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert argv[0] in capsys.readouterr().err


@pytest.mark.slow
def test_a_later_process_loads_what_the_command_compiled(tmp_path):
    warm = subprocess.run([sys.executable, "-m", "particle_gym.compile", "--envs", REACH,
                           "--num-envs", "1"], env=fresh_env(tmp_path), capture_output=True,
                          text=True, timeout=600)
    assert warm.returncode == 0, warm.stderr
    assert "1/1" in warm.stderr and str(tmp_path) in warm.stderr
    assert "FAILED" not in warm.stderr and "compiling the physics kernels" not in warm.stderr

    later = subprocess.run([sys.executable, "-c", LATER_PROCESS, REACH, "1"],
                           env=fresh_env(tmp_path), capture_output=True, text=True, timeout=600)
    assert later.returncode == 0, later.stderr
    stats = json.loads(later.stdout.splitlines()[-1])
    assert stats == {"hits": 1, "misses": 0, "notices": 0, "compiler registries": False,
                     "attractor loops": 0}


@pytest.mark.slow
def test_two_jobs_compile_in_two_processes_into_the_cache_a_later_process_loads(tmp_path):
    warm = subprocess.run([sys.executable, "-m", "particle_gym.compile", "--envs", REACH,
                           "--dims", "2", "3", "--num-envs", "1", "--jobs", "2"],
                          env=fresh_env(tmp_path), capture_output=True, text=True, timeout=600)
    assert warm.returncode == 0, warm.stderr
    assert "in 2 worker processes" in warm.stderr
    assert "2/2" in warm.stderr and "FAILED" not in warm.stderr
    assert "compiling the physics kernels" not in warm.stderr  # the workers keep quiet too
    for dim in ("2", "3"):
        later = subprocess.run([sys.executable, "-c", LATER_PROCESS, REACH, "1", dim],
                               env=fresh_env(tmp_path), capture_output=True, text=True,
                               timeout=600)
        assert later.returncode == 0, later.stderr
        stats = json.loads(later.stdout.splitlines()[-1])
        assert stats["hits"] == 1 and stats["misses"] == 0 and stats["notices"] == 0, dim


@pytest.mark.slow
def test_without_the_command_a_cold_process_compiles_and_says_so(tmp_path):
    # the counterpart of the test above: the same process in an empty cache misses and logs
    cold = subprocess.run([sys.executable, "-c", LATER_PROCESS, REACH, "1"],
                          env=fresh_env(tmp_path), capture_output=True, text=True, timeout=600)
    assert cold.returncode == 0, cold.stderr
    stats = json.loads(cold.stdout.splitlines()[-1])
    assert stats["hits"] == 0 and stats["misses"] == 1 and stats["notices"] == 1
    assert stats["compiler registries"]
    assert stats["attractor loops"] == 0  # the chain has no attractors
