"""PPO with RLlib on particle_gym/ChainReach-v0: each env runner steps one native vector env.

Local run (Ray starts on this machine, with this machine's CPUs)::

    pip install "particle-gym[rllib]"
    python examples/rllib_ppo.py

Cluster run (every node has particle_gym installed, see docs/rllib.md)::

    ray start --head --port 6379                   # on the head node
    ray start --address HEAD_IP:6379               # on each other node
    python examples/rllib_ppo.py --address HEAD_IP:6379 --num-env-runners 8

The whole env set-up is one line of the config::

    .environment("particle_gym:particle_gym/ChainReach-v0")
    .env_runners(gym_env_vectorize_mode="vector_entry_point", num_envs_per_env_runner=64)

``particle_gym:`` (Gymnasium's ``module:id`` form) makes every env runner import the package
before it looks the id up, and ``"vector_entry_point"`` makes it build the native vector env of
64 envs instead of RLlib's default ``SyncVectorEnv`` over 64 single envs.

Each node should have a warm numba cache (``python -m particle_gym.compile`` in its image):
with a cold one, the runners compile the kernels during their first ``sample()``, which can
outlast RLlib's ``sample_timeout_s`` (60 s), so the first iterations may return no samples.

RLlib takes an env runner whose env fails to build out of service and trains on with the others,
saying so only in its log; this script stops instead (``particle_gym.rllib.check_env_runners``
after the build and after every iteration).
"""

from __future__ import annotations

import argparse
import time

import ray
import torch
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.connectors.env_to_module.mean_std_filter import MeanStdFilter
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

from particle_gym.rllib import check_env_runners


def ppo_config(env: str, num_env_runners: int, num_envs_per_env_runner: int, seed: int):
    """PPO close to agents/hyperparams/ppo.yml (SB3): 4096-step batches, 512-sample minibatches,
    10 epochs, 128x128 tanh networks, observations normalised by a running mean and std."""
    return (
        PPOConfig()
        .environment(env)
        .env_runners(gym_env_vectorize_mode="vector_entry_point",
                     num_envs_per_env_runner=num_envs_per_env_runner,
                     num_env_runners=num_env_runners,
                     env_to_module_connector=lambda env, spaces, device: MeanStdFilter())
        .training(train_batch_size_per_learner=4096, minibatch_size=512, num_epochs=10,
                  lr=3e-4, gamma=0.99, lambda_=0.95, clip_param=0.2, entropy_coeff=0.0,
                  grad_clip=0.5, vf_loss_coeff=0.5,
                  # SB3's PPO has neither a KL penalty nor a clipped value loss (RLlib's
                  # default clip, 10, stalls the value function on returns of -20 to -250)
                  use_kl_loss=False, vf_clip_param=float("inf"))
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=[128, 128],
                                                   fcnet_activation="tanh",
                                                   vf_share_layers=False))
        .debugging(seed=seed)
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--address", default="local",
                        help="a running Ray cluster (HEAD_IP:6379, or 'auto' for the one "
                             "started on this machine); default 'local': start a new Ray "
                             "instance here")
    parser.add_argument("--env", default="particle_gym:particle_gym/ChainReach-v0")
    parser.add_argument("--num-env-runners", type=int, default=2)
    parser.add_argument("--num-envs-per-env-runner", type=int, default=64)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="torch threads of the learner, which runs in this process; 1 keeps "
                             "it off the cores of the env runners on a small machine")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.torch_threads)
    ray.init(address=args.address)
    print(f"Ray: {ray.cluster_resources().get('CPU', 0):g} CPUs on "
          f"{len(ray.nodes())} node(s)")
    algo = ppo_config(args.env, args.num_env_runners, args.num_envs_per_env_runner,
                      args.seed).build_algo()
    try:
        check_env_runners(algo)
        start = time.perf_counter()
        for i in range(args.iterations):
            result = algo.train()
            # no "env_runners" entry when no runner returned samples in time, e.g. while they
            # compile the kernels on a node with a cold numba cache (docs/rllib.md)
            runners = result.get("env_runners", {})
            print(f"iter {i + 1:3d}  "
                  f"env steps {runners.get('num_env_steps_sampled_lifetime', 0):>9,.0f}  "
                  f"return {runners.get('episode_return_mean', float('nan')):8.1f}  "
                  f"healthy runners {check_env_runners(algo)}  "
                  f"{time.perf_counter() - start:6.1f} s")
    finally:
        algo.stop()
        ray.shutdown()


if __name__ == "__main__":
    main()
