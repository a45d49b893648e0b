"""Where PPO's wall time goes: the share of ``model.learn`` spent stepping the environment.

    python agents/profile_env_step.py                      # PPO, ChainReach-v0, 200k steps
    python agents/profile_env_step.py --env particle_gym/ChainBounce-v0 --n-timesteps 100000

Runs ``agents/train.py``'s ``main`` with timers (``time.perf_counter``) around four nested
layers, without a profiler's per-call overhead:

* ``vector_env.step``: the native batch (one compiled physics call + the task's reward/info);
* ``ChainSB3VecEnv.step_wait``: the above + the SB3 adapter (the list of info dicts, resets);
* ``VecNormalize.step_wait``: the above + ``VecMonitor`` and the normalisation, i.e. everything
  ``env.step`` costs the learner;
* ``PPO.train``: the gradient updates (the rest of ``learn`` is rollout collection: policy
  forward passes on the rollout, buffer writes, callbacks).

Periodic evaluation is switched off (``--eval-freq 0``) so only training is measured.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

from particle_gym.envs.vector import ParticleVectorEnv
from particle_gym.sb3 import ChainSB3VecEnv

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train  # noqa: E402

TOTALS: dict[str, float] = defaultdict(float)


def timed(cls, name: str, key: str) -> None:
    """Replace ``cls.name`` by a wrapper that adds its wall time to ``TOTALS[key]``."""
    method = getattr(cls, name)

    def wrapper(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return method(self, *args, **kwargs)
        finally:
            TOTALS[key] += time.perf_counter() - t0

    setattr(cls, name, wrapper)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="particle_gym/ChainReach-v0")
    parser.add_argument("--n-timesteps", type=int, default=200_000)
    parser.add_argument("--log-folder", default="/tmp/particle_gym_profile")
    args = parser.parse_args()

    timed(ParticleVectorEnv, "step", "native vector_env.step")
    timed(ChainSB3VecEnv, "step_wait", "adapter step_wait")
    timed(VecNormalize, "step_wait", "VecNormalize step_wait (env.step as PPO sees it)")
    timed(PPO, "train", "PPO.train (gradient updates)")
    snapshot = {}
    learn = PPO.learn

    def timed_learn(self, *a, **k):
        t0 = time.perf_counter()
        out = learn(self, *a, **k)
        snapshot.update(TOTALS, learn=time.perf_counter() - t0)  # before the final evaluation
        return out

    PPO.learn = timed_learn
    train.main(["--env", args.env, "--n-timesteps", str(args.n_timesteps), "--eval-freq", "0",
                "--save-freq", "0", "--final-episodes", "1", "--gif-steps", "0",
                "--log-folder", args.log_folder, "--no-progress-bar"])
    learn_seconds = snapshot.pop("learn")
    print(f"\nPPO on {args.env}, {args.n_timesteps} steps: learn took {learn_seconds:.1f} s")
    for key, seconds in snapshot.items():
        print(f"  {key:52s} {seconds:7.1f} s  {100 * seconds / learn_seconds:5.1f} % of learn")


if __name__ == "__main__":
    main()
