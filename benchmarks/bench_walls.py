"""What the walls' contact model costs: the envs' physics with and without their walls.

Run: ``python benchmarks/bench_walls.py`` (about a minute).

For the default and the heavy setting of ``bench_throughput.py`` (``n_particles=10,
integrator="rk4", substeps=10``), a native vector env of ``--num-envs`` (1024) ChainReach-v0 envs
takes ``--warm-steps`` (50) random actions, so that its chains lie, slide and bounce in their
boxes as in training. From that state, side by side in interleaved rounds (``_common.py``), one
env step's physics (``ParticleSystem.step(h, substeps)`` of the batch, serial and threaded) is
timed on the env's model and on the same model without walls, each run restarting from the same
state. The table gives the ratio and what one call did per env: impacts, resting contacts (held
pair-substeps), and the fixes of the last line of defence.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
from _common import fmt_rate, load_average, machine_header, measure_interleaved, print_table

import particle_gym  # noqa: F401  (registers the ids)
from particle_gym.physics import ParticleSystem

SETTINGS = {"default": {}, "heavy": {"n_particles": 10, "integrator": "rk4", "substeps": 10}}


def warmed_state(setting: dict, num_envs: int, warm_steps: int, seed: int = 0):
    """(model, integrator, h, substeps, x, v, control) of a vector env after ``warm_steps``
    random actions."""
    env = gym.make_vec("particle_gym/ChainReach-v0", num_envs=num_envs, **setting)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(warm_steps):
        env.step(env.action_space.sample())
    batch = env.unwrapped.batch
    system = batch.system
    out = (system.model, system.integrator, batch.h, batch.substeps, system.x.copy(),
           system.v.copy(), system.control.copy())
    env.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=1024)
    ap.add_argument("--warm-steps", type=int, default=50)
    ap.add_argument("--target-s", type=float, default=0.4)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    print("# bench_walls: the envs' physics with and without their walls")
    print(machine_header())
    print(f"protocol: best of {args.repeats} runs of ~{args.target_s} s, interleaved\n")
    rows = []
    for name, setting in SETTINGS.items():
        model, integrator, h, substeps, x, v, control = warmed_state(
            setting, args.num_envs, args.warm_steps)
        cases, runs, setups = [], [], []
        for walls in (True, False):
            for parallel in (False, True):
                system = ParticleSystem(model if walls else model.without_walls(),
                                        args.num_envs, integrator, parallel=parallel)
                system.control[:] = control

                def setup(system=system, x=x, v=v):
                    system.x[:] = x
                    system.v[:] = v

                def run(k, system=system, setup=setup, h=h, substeps=substeps):
                    elapsed = 0.0
                    for _ in range(k):
                        setup()
                        start = time.perf_counter()
                        system.step(h, substeps)
                        elapsed += time.perf_counter() - start
                    return elapsed

                cases.append((walls, parallel, system))
                runs.append(run)
                setups.append(setup)
        rates = measure_interleaved(runs, args.target_s, args.repeats, setups)
        free = {parallel: rate for (walls, parallel, _), rate in zip(cases, rates, strict=True)
                if not walls}
        for (walls, parallel, system), rate in zip(cases, rates, strict=True):
            system.x[:] = x
            system.v[:] = v
            system.step(h, substeps)
            per_env = args.num_envs
            rows.append([name, "walls" if walls else "no walls",
                         "threaded" if parallel else "serial",
                         fmt_rate(rate.best * per_env), f"{1e3 / rate.best:.2f}",
                         f"{rate.best / free[parallel].best:.2f}",
                         f"{system.impacts.sum() / per_env:.2f}",
                         f"{system.contacts.sum() / per_env:.1f}",
                         str(int(system.fixes.sum()))])
    print_table(["setting", "model", "batch", "env-steps/s (best)", "ms per step",
                 "vs no walls", "impacts per env-step", "contacts per env-step", "fixes"], rows)
    print(f"\nload average at end: {load_average()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
