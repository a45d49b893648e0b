"""RLlib (Ray) on the particle_gym envs: env creators that work in every env runner.

RLlib builds its envs inside env runners: Ray actors, each a fresh Python process, on any node of
the cluster. An id that ``import particle_gym`` registered in the driver is unknown there, so
``.environment("particle_gym/ChainReach-v0")`` alone fails in every runner
(``NamespaceNotFound``, then ``IndexError`` in ``get_spaces`` on the driver). Two ways work:

* No registration: Gymnasium's ``module:id`` form, ``"particle_gym:particle_gym/ChainReach-v0"``,
  makes ``gym.make_vec`` import ``particle_gym`` in each runner before it looks the id up::

      config = (PPOConfig()
                .environment("particle_gym:particle_gym/ChainReach-v0")
                .env_runners(gym_env_vectorize_mode="vector_entry_point",
                             num_envs_per_env_runner=64))

  ``gym_env_vectorize_mode="vector_entry_point"`` makes each runner build one native vector env
  of ``num_envs_per_env_runner`` envs, stepped in one compiled call, instead of RLlib's default,
  a ``SyncVectorEnv`` looping over single envs in Python. ``env_config`` reaches the env's
  constructor as keyword arguments (``n_particles``, ``integrator``, ``parallel``, ...).

* :func:`register_rllib_envs` registers each id with ``ray.tune.register_env`` under its own
  name, so the plain ``"particle_gym/ChainReach-v0"`` works as well. Its creator
  (:class:`EnvCreator`) imports the package in the runner, returns the native vector env when
  RLlib asks for ``num_envs`` (``"vector_entry_point"`` mode) and a single env otherwise, and
  defaults ``parallel`` to False in a runner with fewer than two CPUs (:func:`default_parallel`).

Every node that runs an env runner needs particle_gym installed (it brings numba). A runner whose
env cannot be built is taken out of service and RLlib trains on with the others, saying so only in
its log: :func:`check_env_runners` raises instead.

RLlib's env runners expect Gymnasium's default ``next_step`` autoreset, the native vector env's
default; :class:`EnvCreator` refuses any other ``autoreset_mode``.

Importing this module does not import ray; :func:`register_rllib_envs` needs it
(``pip install "particle-gym[rllib]"``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numba
from gymnasium.vector import AutoresetMode

from particle_gym import ENVS  # importing the package registers the ids in this process

INSTALL_HINT = 'pip install "particle-gym[rllib]" (or pip install "ray[rllib]")'


def _import_ray_tune_registry():
    try:
        from ray.tune.registry import register_env
    except ImportError as exc:
        raise ImportError(
            f"particle_gym.rllib.register_rllib_envs requires ray[rllib], which is not installed. "
            f"Install the extra: {INSTALL_HINT}") from exc
    return register_env


def ray_worker_cpus() -> float | None:
    """CPUs Ray assigned to this process when it is a Ray worker (an env runner gets
    ``num_cpus_per_env_runner``, 1 by default); None in a driver or without Ray.

    Never imports ray: a process that has not imported it is no Ray worker.
    """
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return None
    context = ray.get_runtime_context()
    if context.worker.mode != ray.WORKER_MODE:
        return None
    return float(context.get_assigned_resources().get("CPU", 0.0))


def available_threads() -> int:
    """Threads this process can run at once: numba's thread pool size, capped by the CPUs the
    process may run on (its affinity mask where the platform has one)."""
    threads = numba.config.NUMBA_NUM_THREADS
    if hasattr(os, "sched_getaffinity"):
        threads = min(threads, len(os.sched_getaffinity(0)))
    return threads


def default_parallel() -> bool | str:
    """The ``parallel`` argument :class:`EnvCreator` gives a vector env when ``env_config`` has
    none: False in a Ray worker assigned fewer than 2 CPUs, or where only one thread can run
    (``NUMBA_NUM_THREADS=1``, a one-CPU affinity mask); else ``"auto"`` (the env's default).

    Ray does not confine a worker to its CPUs: numba's threads would start one per core of the
    node and contend with the other runners there.
    """
    cpus = ray_worker_cpus()
    if cpus is not None and cpus < 2:
        return False
    if available_threads() < 2:
        return False
    return "auto"


def _check_env_id(env_id: str) -> str:
    if env_id not in ENVS:
        raise ValueError(f"env_id must be one of {sorted(ENVS)}, got {env_id!r}")
    return env_id


@dataclass(frozen=True)
class EnvCreator:
    """RLlib env creator for ``env_id``: ``creator(env_config)`` -> env.

    Picklable by reference: the runner that unpickles it imports this module, hence
    ``particle_gym``, which registers the ids there.

    What RLlib passes (``SingleAgentEnvRunner.make_env``): its ``env_config`` (an
    ``EnvContext``, a dict of the env's keyword arguments); in
    ``gym_env_vectorize_mode="vector_entry_point"`` mode a plain dict of the same plus
    ``num_envs`` = ``num_envs_per_env_runner``.

    Returns ``gym.make_vec(env_id, num_envs, vectorization_mode="vector_entry_point", **config)``
    (the native vector env, ``parallel`` defaulting to :func:`default_parallel`) when ``num_envs``
    is given, else ``gym.make(env_id, **config)`` (RLlib's ``"sync"`` and ``"async"`` modes
    vectorise single envs themselves). Bad arguments raise the env's ``ValueError``.
    """

    env_id: str

    def __post_init__(self):
        _check_env_id(self.env_id)

    def __call__(self, config: Mapping[str, Any] | None = None) -> gym.Env | gym.vector.VectorEnv:
        kwargs = dict(config or {})
        num_envs = kwargs.pop("num_envs", None)
        if num_envs is None:
            return gym.make(self.env_id, **kwargs)
        mode = kwargs.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        try:
            next_step = AutoresetMode(mode) == AutoresetMode.NEXT_STEP
        except ValueError:
            next_step = False
        if not next_step:
            # RLlib records the step after an episode's end as the next episode's reset
            raise ValueError(f"autoreset_mode must be AutoresetMode.NEXT_STEP ('NextStep') for "
                             f"RLlib's env runners, got {mode!r}")
        kwargs.setdefault("parallel", default_parallel())
        return gym.make_vec(self.env_id, num_envs=num_envs,
                            vectorization_mode="vector_entry_point", **kwargs)


def register_rllib_envs(env_ids: Iterable[str] | None = None) -> list[str]:
    """Register :class:`EnvCreator` s with ``ray.tune.register_env``, each under its Gymnasium id.

    Call it in the driver before building the algorithm (before or after ``ray.init``); then
    ``config.environment("particle_gym/ChainReach-v0")`` builds the env through the creator in
    every env runner.

    Args:
        env_ids: ids of :data:`particle_gym.ENVS`; None: all of them.

    Returns:
        The registered names.
    """
    ids = sorted(ENVS) if env_ids is None else [_check_env_id(i) for i in env_ids]
    register_env = _import_ray_tune_registry()
    for env_id in ids:
        register_env(env_id, EnvCreator(env_id))
    return ids


def check_env_runners(algo) -> int:
    """Number of healthy remote env runners of an RLlib ``Algorithm``; ``RuntimeError`` if it is
    smaller than ``config.num_env_runners``.

    RLlib takes a runner whose construction or sampling failed out of service and trains on with
    the others (with ``restart_failed_env_runners=True``, its default, it retries in the
    background); the error is in the runner's log. Call this after ``build_algo()`` and, to catch
    runners lost later, after ``train()``.
    """
    expected = algo.config.num_env_runners
    healthy = algo.env_runner_group.num_healthy_remote_env_runners()
    if healthy < expected:
        raise RuntimeError(
            f"{healthy} of {expected} env runners are healthy; RLlib trains on with the healthy "
            f"ones. The runners' errors are in the log above (a node without particle_gym "
            f"installed: ModuleNotFoundError or NamespaceNotFound; install it on every node: "
            f"pip install particle-gym)")
    return healthy


__all__ = [
    "EnvCreator",
    "check_env_runners",
    "default_parallel",
    "register_rllib_envs",
]
