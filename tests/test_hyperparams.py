"""The shipped rl-baselines3-zoo hyperparameter files (particle_gym/hyperparams/) and the reader
agents/train.py uses: the files are package data, hold the configuration docs/training.md
measured, fall back to their `default` entry for a new env id, and the zoo's Python-expression
strings are read without running code."""

from __future__ import annotations

import importlib
import sys
from importlib.resources import files
from pathlib import Path

import pytest
import torch

import particle_gym
from particle_gym import hyperparams as hpf

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "agents"))
import train  # noqa: E402  (the script under test, imported for its helpers)

# The configuration every measured run of docs/training.md used (the constructor arguments after
# parsing), written out here so that an edit of a shipped file that changes what trains is seen.
MEASURED = {
    "ppo": dict(n_timesteps=500_000, n_envs=16, policy="MlpPolicy", normalize={"gamma": 0.99},
                model=dict(n_steps=256, batch_size=512, n_epochs=10, gamma=0.99, gae_lambda=0.95,
                           learning_rate=3e-4, clip_range=0.2, ent_coef=0.0, max_grad_norm=0.5,
                           policy_kwargs=dict(net_arch=[128, 128], activation_fn=torch.nn.Tanh,
                                              log_std_init=-0.5))),
    "sac": dict(n_timesteps=50_000, n_envs=4, policy="MlpPolicy",
                normalize={"norm_obs": True, "norm_reward": False, "gamma": 0.98},
                model=dict(learning_rate=1e-3, buffer_size=300_000, learning_starts=5000,
                           batch_size=256, tau=0.02, gamma=0.98, train_freq=1, gradient_steps=2,
                           ent_coef="auto", policy_kwargs=dict(net_arch=[256, 256]))),
}


@pytest.mark.parametrize("algo", hpf.ALGOS)
def test_shipped_files_are_package_resources(algo):
    resource = files("particle_gym") / "hyperparams" / f"{algo}.yml"
    assert resource.is_file()
    assert hpf.path(algo).read_text() == resource.read_text()
    # the zoo's "-conf particle_gym.hyperparams.<algo>" form reads the same table
    module = importlib.import_module(f"particle_gym.hyperparams.{algo}")
    assert module.hyperparams == hpf.read_table(hpf.path(algo))


def test_path_rejects_an_unknown_algo():
    with pytest.raises(ValueError, match=r"algo must be one of \['ppo', 'sac'\], got 'a2c'"):
        hpf.path("a2c")


@pytest.mark.parametrize("algo", hpf.ALGOS)
@pytest.mark.parametrize("env_id", [*particle_gym.ENVS, hpf.DEFAULT_ENTRY])
def test_every_entry_is_the_measured_configuration(algo, env_id):
    table = hpf.read_table(hpf.path(algo))
    hp, used_default = hpf.entry(table, env_id)
    # the chain tasks have entries of their own; ChainHold (no tuned hyperparameters) shows the
    # fallback to the default entry
    assert used_default == (env_id == "particle_gym/ChainHold-v0")
    want = MEASURED[algo]
    args = train.parse_args(["--algo", algo])
    n_timesteps, n_envs, policy, env_kwargs = train.script_settings(hp, args)
    assert (n_timesteps, n_envs, policy, env_kwargs) == (want["n_timesteps"], want["n_envs"],
                                                         want["policy"], {})
    assert train.normalize_kwargs(hp) == want["normalize"]
    assert train.model_kwargs(hp, train.ALGOS[algo]) == want["model"]


def test_an_env_id_without_an_entry_gets_the_default():
    table = hpf.read_table(hpf.path("ppo"))
    hp, used_default = hpf.entry(table, "particle_gym/SomeNewTask-v0", "ppo.yml")
    assert used_default and hp == table[hpf.DEFAULT_ENTRY]
    hp, used_default = hpf.entry(table, "particle_gym/ChainReach-v0")
    assert not used_default
    hp["n_envs"] = 1  # a copy: the table is unchanged
    assert table["particle_gym/ChainReach-v0"]["n_envs"] == 16
    with pytest.raises(ValueError, match=r"no entry for 'X-v0' and no 'default' entry; entries: a"):
        hpf.entry({"a": {}}, "X-v0", "f.yml")


@pytest.mark.parametrize("text, problem", [
    ("", "is empty"),
    ("- 1\n- 2\n", "got a list"),
    ("a: 1\n", "the entry 'a' must be a mapping"),
    ("a: [1\n", "is not valid YAML"),
])
def test_read_table_refuses_malformed_files(tmp_path, text, problem):
    path = tmp_path / "bad.yml"
    path.write_text(text)
    with pytest.raises(ValueError, match=problem):
        hpf.read_table(path)


@pytest.mark.parametrize("text, value", [
    ("dict(net_arch=[128, 128], activation_fn=nn.Tanh, log_std_init=-0.5)",
     {"net_arch": [128, 128], "activation_fn": torch.nn.Tanh, "log_std_init": -0.5}),
    ("dict(net_arch=dict(pi=[64], vf=[64]), activation_fn=th.nn.ReLU, ortho_init=False)",
     {"net_arch": {"pi": [64], "vf": [64]}, "activation_fn": torch.nn.ReLU, "ortho_init": False}),
    ("{'norm_obs': True, 'norm_reward': False}", {"norm_obs": True, "norm_reward": False}),
    ("dict(a=(1, 'x'), b=None, c=+2.5e-3, d=torch.nn.ELU)",
     {"a": (1, "x"), "b": None, "c": 2.5e-3, "d": torch.nn.ELU}),
])
def test_python_value_reads_the_zoo_expressions(text, value):
    assert hpf.python_value(text, "policy_kwargs") == value


@pytest.mark.parametrize("text, problem", [
    ("__import__('os').system('echo hi')", "is not accepted"),
    ("dict(activation_fn=nn.Tanh())", r"'nn.Tanh\(\)' is not accepted"),
    ("dict(optimizer_class=th.optim.Adam)", "only classes of torch.nn"),
    ("dict(a=().__class__)", "is not accepted"),
    ("dict(a=1 + 1)", r"'1 \+ 1' is not accepted"),
    ("dict(**{'a': 1})", "is not accepted"),
    ("dict(activation_fn=nn.Tanhh)", "torch.nn has no class 'Tanhh'"),
    ("dict(activation_fn=nn.functional)", "torch.nn has no class 'functional'"),
    ("dict(a=", "is not a Python expression"),
    ("lambda: 0", "is not accepted"),
])
def test_python_value_refuses_anything_else(text, problem):
    with pytest.raises(ValueError, match=problem) as info:
        hpf.python_value(text, "policy_kwargs")
    assert str(info.value).startswith("policy_kwargs: ")


def test_schedule_values():
    schedule = hpf.schedule_value("learning_rate", "lin_3e-4")
    assert schedule == hpf.LinearSchedule(3e-4)
    assert schedule(1.0) == 3e-4 and schedule(0.5) == 1.5e-4 and schedule(0.0) == 0.0
    assert hpf.schedule_value("clip_range", 0.2) == 0.2
    with pytest.raises(ValueError, match=r"YAML reads 3e-4 as text: write !!float 3e-4"):
        hpf.schedule_value("learning_rate", "3e-4")
    with pytest.raises(ValueError, match=r"learning_rate must be a number or 'lin_<initial"):
        hpf.schedule_value("learning_rate", "cos_1e-3")
