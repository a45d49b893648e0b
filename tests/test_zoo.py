"""rl-baselines3-zoo on the shipped hyperparameter files, run as a user runs it (subprocesses of
``python -m rl_zoo3.train`` and ``python -m rl_zoo3.enjoy``), on a few thousand steps.

Needs the ``zoo`` extra (``pip install -e ".[zoo]"``), which the ``test`` extra does not pull in
(rl_zoo3 brings optuna, SQLAlchemy, huggingface_hub, moviepy, ... and downgrades pillow); the
tests skip without it and ``.ci/run`` installs it and runs them. Learning itself is measured in
docs/training.md."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from particle_gym import hyperparams

pytest.importorskip("rl_zoo3", reason="needs the zoo extra: pip install -e \".[zoo]\"")

REPO = Path(__file__).resolve().parents[1]
ENV = "particle_gym/ChainReach-v0"
pytestmark = pytest.mark.slow


def zoo(command: str, *args: str, cwd: Path, timeout: float = 300) -> str:
    proc = subprocess.run([sys.executable, "-m", f"rl_zoo3.{command}", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"rl_zoo3.{command} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def zoo_train(conf: str, env_id: str, logs: Path, *extra: str) -> str:
    logs.parent.mkdir(parents=True, exist_ok=True)
    return zoo("train", "--algo", "ppo", "--env", env_id, "--gym-packages", "particle_gym",
               "-conf", conf, "-n", "4096", "--seed", "0", "--num-threads", "1", "-f", str(logs),
               *extra, cwd=logs.parent)


def test_zoo_trains_on_the_shipped_file_and_enjoy_replays_it(tmp_path):
    from stable_baselines3 import PPO

    logs = tmp_path / "logs"
    stdout = zoo_train(str(hyperparams.path("ppo")), ENV, logs, "--eval-freq", "2048",
                       "--eval-episodes", "2", "--save-freq", "2048")
    assert "Using 'default' hyperparameters" not in stdout  # the env's own entry
    run = logs / "ppo" / "particle_gym-ChainReach-v0_1"
    params = run / "particle_gym-ChainReach-v0"
    for path in (run / "particle_gym-ChainReach-v0.zip", run / "best_model.zip",
                 run / "rl_model_2048_steps.zip", params / "vecnormalize.pkl",
                 params / "config.yml", run / "evaluations.npz"):
        assert path.is_file(), path

    # the zoo built what the file says (the string policy_kwargs it evaluates itself)
    model = PPO.load(run / "particle_gym-ChainReach-v0.zip", device="cpu")
    assert model.num_timesteps == 4096 and model.n_envs == 16
    assert (model.n_steps, model.batch_size, model.n_epochs) == (256, 512, 10)
    assert model.policy.net_arch == [128, 128]
    assert model.policy.activation_fn.__name__ == "Tanh"
    assert float(model.policy.log_std.detach().mean()) == pytest.approx(-0.5, abs=0.05)

    stdout = zoo("enjoy", "--algo", "ppo", "--env", ENV, "--gym-packages", "particle_gym",
                 "-f", str(logs), "--exp-id", "1", "--no-render", "-n", "400", cwd=tmp_path)
    assert "Mean reward:" in stdout and "Success rate:" in stdout

    # agents/evaluate.py reads the zoo's run folder too
    proc = subprocess.run([sys.executable, str(REPO / "agents" / "evaluate.py"), str(run),
                           "--episodes", "3"], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "PPO ChainReach-v0 seed 0 (final): trained return" in proc.stdout


def test_zoo_reads_the_module_form_and_falls_back_to_the_default_entry(tmp_path):
    # -conf particle_gym.hyperparams.ppo: the module's dict, from any folder
    stdout = zoo_train("particle_gym.hyperparams.ppo", "particle_gym/ChainBounce-v0",
                       tmp_path / "module" / "logs", "--eval-freq", "-1")
    assert "Using 'default' hyperparameters" not in stdout
    assert "Loading hyperparameters from: particle_gym.hyperparams.ppo" in stdout
    assert "'dict(net_arch=[128, 128], activation_fn=nn.Tanh, '" in stdout  # pprint's wrapping

    # a file holding only the default entry: the zoo uses it for an env id it does not list
    only_default = tmp_path / "only_default.yml"
    table = hyperparams.read_table(hyperparams.path("ppo"))
    only_default.write_text(yaml.safe_dump({"default": table["default"]}))
    stdout = zoo_train(str(only_default), ENV, tmp_path / "default" / "logs", "--eval-freq", "-1")
    assert "Using 'default' hyperparameters" in stdout
