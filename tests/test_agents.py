"""agents/train.py and agents/evaluate.py, run as a user runs them (subprocess), on a few thousand
steps: the run folder has every file it promises and each one loads; evaluate.py reproduces the
final evaluation of train.py from the saved model and statistics. Learning itself is measured
in docs/training.md (minutes per run), not here."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import particle_gym

REPO = Path(__file__).resolve().parents[1]
TRAIN = REPO / "agents" / "train.py"
EVALUATE = REPO / "agents" / "evaluate.py"
SUMMARY = re.compile(
    r"trained return (-?[\d.]+) ± ([\d.]+), success (\d+) % \| "
    r"random return (-?[\d.]+) ± ([\d.]+), success (\d+) % "
    r"\((\d+) episodes, seeds (\d+)\.\.(\d+)\)")

sys.path.insert(0, str(REPO / "agents"))
import train  # noqa: E402  (the script under test, imported for its helpers)


def run(script: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(script), *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, f"{script.name} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory) -> tuple[Path, str]:
    """One 2048-step PPO run of ChainReach with every output switched on (checkpoints, GIF)."""
    log_folder = tmp_path_factory.mktemp("runs")
    proc = run(TRAIN, "--n-timesteps", "2000", "--eval-freq", "1000", "--eval-episodes", "2",
               "--save-freq", "1000", "--final-episodes", "8", "--gif-steps", "10",
               "--n-envs", "4", "--hyperparams", "n_steps:256", "batch_size:256", "n_epochs:2",
               "--log-folder", str(log_folder), "--no-progress-bar")
    (run_dir,) = log_folder.iterdir()
    return run_dir, proc.stdout


@pytest.mark.slow
def test_train_writes_a_complete_run_folder(ppo_run):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from particle_gym.sb3 import make_vec_env

    run_dir, stdout = ppo_run
    assert run_dir.name.startswith("ChainReach-v0_ppo_0_")
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert config["env"] == "particle_gym/ChainReach-v0" and config["algo"] == "ppo"
    assert config["n_timesteps"] == 2000 and config["n_envs"] == 4
    # overrides are recorded as applied, typed
    assert config["hyperparams"]["n_steps"] == 256 and config["hyperparams"]["n_epochs"] == 2

    venv = make_vec_env("particle_gym/ChainReach-v0", n_envs=1, seed=0)
    for model_file, stats_file in [("final_model.zip", "vecnormalize.pkl"),
                                   ("best_model/best_model.zip", "best_model/vecnormalize.pkl")]:
        model = PPO.load(run_dir / model_file, device="cpu")
        assert model.observation_space.shape == venv.observation_space.shape
        stats = VecNormalize.load(str(run_dir / stats_file), venv)
        # the statistics saw the training steps: not the initial (mean 0, count ~0) state
        assert stats.obs_rms.count > 1000
        assert np.all(np.isfinite(stats.obs_rms.mean)) and np.any(stats.obs_rms.mean != 0)
    checkpoints = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert "model_1000_steps.zip" in checkpoints
    assert "model_vecnormalize_1000_steps.pkl" in checkpoints

    evaluations = np.load(run_dir / "evaluations.npz")
    # evaluation every 1000 steps = every 250 calls of 4 envs: at 1000 and 2000 steps
    assert list(evaluations["timesteps"]) == [1000, 2000]
    assert evaluations["results"].shape == (2, 2)
    assert evaluations["successes"].shape == (2, 2)

    assert (run_dir / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    results = yaml.safe_load((run_dir / "final_evaluation.yml").read_text())
    assert results["episodes"] == 8 and results["seeds"] == [10000, 10007]
    match = SUMMARY.search(stdout)
    assert match, stdout
    assert float(match.group(1)) == pytest.approx(results["trained"]["return_mean"], abs=0.051)
    assert float(match.group(4)) == pytest.approx(results["random"]["return_mean"], abs=0.051)


@pytest.mark.slow
def test_train_gif(ppo_run):
    import imageio.v2 as imageio

    run_dir, stdout = ppo_run
    if "skipped the GIF" in stdout:
        pytest.skip(stdout.split("skipped the GIF")[1].splitlines()[0])
    frames = imageio.mimread(run_dir / "agent.gif")
    assert len(frames) == 5  # 10 steps, every 2nd frame
    assert frames[0].ndim == 3 and frames[0].dtype == np.uint8


@pytest.mark.slow
def test_evaluate_reproduces_the_final_evaluation(ppo_run, tmp_path):
    """Same seeds, same saved model and statistics: the same numbers as train.py printed."""
    run_dir, train_stdout = ppo_run
    gif = tmp_path / "clip.gif"
    proc = run(EVALUATE, str(run_dir), "--episodes", "8", "--gif", str(gif), "--steps", "6")
    assert SUMMARY.search(proc.stdout).groups() == SUMMARY.search(train_stdout).groups()
    if "wrote" in proc.stdout:
        assert gif.stat().st_size > 0


@pytest.mark.slow
def test_evaluate_best_model(ppo_run, capsys):
    import evaluate  # in-process (agents/ is on sys.path): the subprocess path is tested above

    run_dir, _ = ppo_run
    results = evaluate.main([str(run_dir), "--model", "best", "--episodes", "3", "--seed", "5"])
    assert SUMMARY.search(capsys.readouterr().out).group(7, 8, 9) == ("3", "5", "7")
    assert results["trained"]["returns"].shape == (3,)
    # the random baseline ignores the model: the same seeds give the same episodes
    again = train.run_episodes("particle_gym/ChainReach-v0", {}, 3, 5)
    np.testing.assert_array_equal(results["random"]["returns"], again["returns"])


@pytest.mark.slow
def test_sac_smoke(tmp_path):
    run(TRAIN, "--algo", "sac", "--env", "particle_gym/ChainBounce-v0", "--n-timesteps", "300",
        "--hyperparams", "learning_starts:100", "--eval-freq", "200", "--eval-episodes", "2",
        "--final-episodes", "2", "--gif-steps", "0", "--log-folder", str(tmp_path),
        "--no-progress-bar")
    (run_dir,) = tmp_path.iterdir()
    assert run_dir.name.startswith("ChainBounce-v0_sac_0_")
    for name in ("final_model.zip", "config.yml", "evaluations.npz", "final_evaluation.yml"):
        assert (run_dir / name).is_file(), name


def test_unknown_env_suggests_the_closest_id():
    proc = subprocess.run([sys.executable, str(TRAIN), "--env", "particle_gym/ChainRech-v0"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Did you mean 'particle_gym/ChainReach-v0'?" in proc.stderr


def test_every_registered_task_has_hyperparameters():
    from particle_gym.sb3 import make_vec_env

    for algo in train.ALGOS:
        for env_id in particle_gym.ENVS:
            hp = train.load_hyperparams(algo, env_id, {})
            assert hp["n_timesteps"] > 0 and hp["n_envs"] >= 1, (algo, env_id)
            # every key but the script's own is a constructor argument of the algorithm
            env = make_vec_env(env_id, n_envs=hp["n_envs"], seed=0)
            train.ALGOS[algo](hp["policy"], env, **train.model_kwargs(hp), device="cpu")


def test_parse_key_values():
    parsed = train.parse_key_values(
        ["learning_rate:1e-3", "n_steps:64", "net:[64, 64]", "act:relu", "pk:{a: 1}", "f:true"],
        "--hyperparams")
    assert parsed == {"learning_rate": 1e-3, "n_steps": 64, "net": [64, 64], "act": "relu",
                      "pk": {"a": 1}, "f": True}
    with pytest.raises(SystemExit, match="key:value"):
        train.parse_key_values(["n_steps"], "--hyperparams")
