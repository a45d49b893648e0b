"""Golden trajectories: every integrator, both tasks, single and vector envs, walls and none.

Each case runs 1,000 steps through public interfaces only (``ParticleSystem`` and
``gym.make`` / ``gym.make_vec``) from a fixed seed with actions drawn from a fixed stream, and
reduces the run to a SHA-256 digest of every value it produced, step by step, as float64 bytes
(so a change of dtype alone does not count, a change of any value in any bit does). A few
snapshots (every 100 steps) are kept beside the digest so that a mismatch can be located.

``python tests/golden/trajectories.py`` records ``golden.npz`` next to this file; the test
``tests/test_golden.py`` replays every case and compares. Re-record only on purpose, with the
reason in the commit message.
"""

from __future__ import annotations

import hashlib
import os
import sys

import gymnasium as gym
import numpy as np

import particle_gym  # noqa: F401  (registers the ids)
from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem

STEPS = 1000
SNAPSHOT_EVERY = 100
SNAPSHOT_ROWS = 2  # envs of a batch whose snapshots are kept
PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden.npz")
ENV_IDS = ("particle_gym/ChainReach-v0", "particle_gym/ChainBounce-v0")
# info entries added after the recording, left out of the digests: they split n_contacts (which
# the digests cover) into impacts and resting contacts, and count the last line of defence's
# fixes; tests/test_physics_collisions.py, tests/test_faults.py and tests/test_contacts.py check
# them
NEWER_INFO = frozenset({"n_impacts", "n_resting", "n_fixes"})
VECTOR_ENVS = 70  # one full block of lanes and a padded one


def chain(num_particles: int = 10, walls: bool = True):
    """The benchmark chain: 0.1 kg particles 0.2 m apart, damped springs, gravity, drag, and the
    2 m box."""
    b = ModelBuilder(dim=2)
    for i in range(num_particles):
        b.add_particle([(i - (num_particles - 1) / 2.0) * 0.2, 1.0], mass=0.1)
    for i in range(num_particles - 1):
        b.add_spring(i, i + 1, stiffness=100.0, damping=0.5, rest_length=0.2)
    b.add_gravity([0.0, -9.81])
    b.add_drag(0.05)
    if walls:
        b.add_box(lower=[-1.0, 0.0], upper=[1.0, 2.0], restitution=0.8)
    return b.finalize()


def everything(dim: int, walls: bool = True):
    """Every force type: 5 particles of unequal mass, neighbour springs and one between 0 and 2
    (a spring graph that is not a chain), gravity, drag, an attractor, a wind, the box."""
    b = ModelBuilder(dim=dim)
    up = np.zeros(dim)
    up[1] = 1.0
    for i in range(5):
        x = up.copy()
        x[0] = 0.25 * i
        b.add_particle(x, mass=0.1 + 0.05 * i)
    for i in range(4):
        b.add_spring(i, i + 1, stiffness=40.0 + 10.0 * i, damping=0.1 + 0.05 * i)
    b.add_spring(0, 2, stiffness=30.0, damping=0.2, rest_length=0.45)
    b.add_gravity(-9.81 * up)
    b.add_drag(0.05)
    c = 1.5 * up
    c[0] = 0.5
    b.add_attractor(c, strength=0.8, softening=0.2)
    base = np.zeros(dim)
    base[0] = 0.3
    b.add_wind(base, np.full(dim, 0.2), frequency=1.3, phase=0.4)
    if walls:
        lo = np.full(dim, -1.0)
        lo[1] = 0.0
        b.add_box(lo, np.full(dim, 2.0) + up, restitution=0.7)
    return b.finalize()


MODELS = {
    "chain_walls": lambda: chain(walls=True),
    "chain_free": lambda: chain(walls=False),
    "everything_2d_walls": lambda: everything(2, walls=True),
    "everything_2d_free": lambda: everything(2, walls=False),
    "everything_3d_walls": lambda: everything(3, walls=True),
}


class Digest:
    """SHA-256 over float64 bytes of every value fed, and snapshots of chosen steps."""

    def __init__(self):
        self.sha = hashlib.sha256()
        self.snapshots: list[np.ndarray] = []

    def feed(self, *values) -> None:
        for value in values:
            self.sha.update(np.asarray(value, dtype=np.float64).tobytes())

    def snapshot(self, *values) -> None:
        """Keep the first SNAPSHOT_ROWS rows (envs) of each value."""
        self.snapshots.append(np.concatenate(
            [np.asarray(v, dtype=np.float64)[:SNAPSHOT_ROWS].ravel() for v in values]))

    def result(self) -> tuple[str, np.ndarray]:
        return self.sha.hexdigest(), np.stack(self.snapshots)


def physics_case(model_name: str, integrator: str, num_envs: int) -> tuple[str, np.ndarray]:
    """1,000 ``step(h, 3)`` calls of a ``ParticleSystem``; a new random control every call."""
    model = MODELS[model_name]()
    system = ParticleSystem(model, num_envs, integrator, parallel=False)
    rng = np.random.default_rng(7)
    shape = system.x.shape
    system.x[:] = model.initial_position + rng.uniform(-0.05, 0.05, shape)
    system.v[:] = rng.uniform(-2.0, 2.0, shape)
    # implicit Euler is the stiff-scene method: it gets a larger step
    h = 0.05 / 3 if integrator == "implicit_euler" else 0.01 / 3
    digest = Digest()
    for step in range(STEPS + 1):
        if step % SNAPSHOT_EVERY == 0:
            digest.snapshot(system.x, system.v, system.t)
        if step == STEPS:
            break
        system.control[:] = rng.uniform(-0.5, 0.5, shape)
        system.step(h, 3)
        digest.feed(system.x, system.v, system.t, system.contacts)
    return digest.result()


def _info_values(info: dict) -> list:
    """The values of a single env's info in key order (numbers only)."""
    return [info[k] for k in sorted(info) if k not in NEWER_INFO
            and (np.isscalar(info[k]) or np.ndim(info[k]) == 0)]


def single_env_case(env_id: str, integrator: str) -> tuple[str, np.ndarray]:
    """1,000 steps of ``gym.make(env_id, integrator=...)``, reset (seed chain) at episode end."""
    env = gym.make(env_id, integrator=integrator)
    rng = np.random.default_rng(11)
    obs, info = env.reset(seed=3)
    digest = Digest()
    digest.feed(obs, _info_values(info))
    for step in range(STEPS):
        if step % SNAPSHOT_EVERY == 0:
            digest.snapshot(obs[None])
        action = rng.uniform(-1.2, 1.2, env.action_space.shape)
        obs, reward, terminated, truncated, info = env.step(action)
        digest.feed(obs, reward, terminated, truncated, _info_values(info))
        if terminated or truncated:
            obs, info = env.reset()
            digest.feed(obs, _info_values(info))
    digest.snapshot(obs[None])
    env.close()
    return digest.result()


def _vector_info_values(info: dict) -> list:
    """Info values where their mask is set, in key order (``final_obs`` / ``final_info`` too)."""
    out = []
    for key in sorted(info):
        if key.startswith("_") or key in NEWER_INFO:
            continue
        mask = info["_" + key]
        value = info[key]
        if key == "final_info":
            out += _vector_info_values(value)
        elif key == "final_obs":
            out += [value[i] for i in np.flatnonzero(mask)]
        else:
            out.append(np.asarray(value)[mask])
    return out


def vector_env_case(env_id: str, integrator: str) -> tuple[str, np.ndarray]:
    """1,000 steps of ``gym.make_vec(env_id, 70, integrator=...)`` (native, NEXT_STEP)."""
    envs = gym.make_vec(env_id, num_envs=VECTOR_ENVS, vectorization_mode="vector_entry_point",
                        integrator=integrator, parallel=False)
    rng = np.random.default_rng(13)
    obs, info = envs.reset(seed=5)
    digest = Digest()
    digest.feed(obs, *_vector_info_values(info))
    for step in range(STEPS):
        if step % SNAPSHOT_EVERY == 0:
            digest.snapshot(obs)
        actions = rng.uniform(-1.2, 1.2, envs.action_space.shape)
        obs, reward, terminated, truncated, info = envs.step(actions)
        digest.feed(obs, reward, terminated, truncated, *_vector_info_values(info))
    digest.snapshot(obs)
    envs.close()
    return digest.result()


def cases() -> dict:
    """name -> zero-argument function returning (digest, snapshots)."""
    out = {}
    for integrator in INTEGRATORS:
        for model_name in MODELS:
            for num_envs in (1, VECTOR_ENVS):
                out[f"physics/{model_name}/{integrator}/{num_envs}"] = (
                    lambda m=model_name, i=integrator, n=num_envs: physics_case(m, i, n))
        for env_id in ENV_IDS:
            out[f"single/{env_id}/{integrator}"] = (
                lambda e=env_id, i=integrator: single_env_case(e, i))
            out[f"vector/{env_id}/{integrator}"] = (
                lambda e=env_id, i=integrator: vector_env_case(e, i))
    return out


def load() -> dict:
    """name -> (digest, snapshots) as recorded."""
    data = np.load(PATH)
    return {key.removeprefix("digest:"): (str(data[key]), data["snap:" + key.removeprefix(
        "digest:")]) for key in data.files if key.startswith("digest:")}


def record() -> None:
    arrays = {}
    for name, run in cases().items():
        digest, snaps = run()
        arrays["digest:" + name] = np.array(digest)
        arrays["snap:" + name] = snaps
        print(f"{name}: {digest[:16]}", flush=True)
    np.savez_compressed(PATH, **arrays)
    print(f"wrote {PATH} ({len(arrays) // 2} cases)")


if __name__ == "__main__":
    sys.exit(record())
