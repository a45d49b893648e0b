"""agents/train.py and agents/evaluate.py, run as a user runs them (subprocess), on a few thousand
steps: the run folder has every file it promises and each one loads; evaluate.py reproduces the
final evaluation of train.py from the saved model and statistics. Learning itself is measured
in docs/training.md (minutes per run), not here."""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
import time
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
            hp, used_default = train.load_hyperparams(algo, env_id, {})
            # ChainHold has no tuned entry: it trains on the default one
            assert used_default == (env_id == "particle_gym/ChainHold-v0"), (algo, env_id)
            assert hp["n_timesteps"] > 0 and hp["n_envs"] >= 1, (algo, env_id)
            # every key but the script's own is a constructor argument of the algorithm
            env = make_vec_env(env_id, n_envs=hp["n_envs"], seed=0)
            train.ALGOS[algo](hp["policy"], env, **train.model_kwargs(hp, train.ALGOS[algo]),
                              device="cpu")


def test_parse_key_values():
    parsed = train.parse_key_values(
        ["learning_rate:1e-3", "n_steps:64", "net:[64, 64]", "act:relu", "pk:{a: 1}", "f:true"],
        "--hyperparams")
    assert parsed == {"learning_rate": 1e-3, "n_steps": 64, "net": [64, 64], "act": "relu",
                      "pk": {"a": 1}, "f": True}
    with pytest.raises(SystemExit, match="key:value"):
        train.parse_key_values(["n_steps"], "--hyperparams")


# --- a new task: the file's default entry ------------------------------------------------------


def test_an_env_without_an_entry_trains_with_the_default_entry(tmp_path, capsys):
    conf = tmp_path / "only_default.yml"
    conf.write_text("default:\n  n_timesteps: 1000\n  n_envs: 2\n  policy: MlpPolicy\n"
                    "  n_steps: 64\n  policy_kwargs: \"dict(net_arch=[8])\"\n")
    setup = train.prepare(train.parse_args(["--env", "particle_gym/ChainBounce-v0",
                                            "--conf-file", str(conf)]))
    assert (f"particle_gym/ChainBounce-v0 has no entry in {conf}: using its 'default' "
            "hyperparameters") in capsys.readouterr().out
    assert setup.source == f"{conf} [default]"
    assert setup.n_timesteps == 1000 and setup.n_envs == 2 and setup.norm_kwargs is None
    assert setup.model.n_steps == 64 and setup.model.policy.net_arch == [8]
    setup.env.close()
    setup.eval_env.close()


# --- bad input: one line naming it, before any run folder exists --------------------------------


def _refused(args: list[str], tmp_path: Path) -> str:
    """train.main(args) must end with one line (SystemExit) and leave the log folder empty."""
    log_folder = tmp_path / "runs"
    with pytest.raises(SystemExit) as info:
        train.main([*args, "--log-folder", str(log_folder), "--no-progress-bar"])
    message = str(info.value.code)
    assert message.startswith("train.py: error: ") and "\n" not in message, message
    assert not log_folder.exists() or not any(log_folder.iterdir())
    return message


@pytest.mark.parametrize("args, named", [
    (["--hyperparams", "n_step:64"],
     "'n_step' is not an argument of PPO (did you mean 'n_steps'?)"),
    (["--hyperparams", "n_steps:abc"], "n_steps must be an integer (PPO's default is 2048), "
                                       "got 'abc'"),
    (["--hyperparams", "learning_rate:fast"], "learning_rate must be a number or 'lin_<initial"),
    (["--hyperparams", "policy_kwargs:dict(activation_fn=nn.Tanh())"],
     "--hyperparams policy_kwargs:dict(activation_fn=nn.Tanh()): policy_kwargs:"),
    (["--hyperparams", "policy_kwargs:{activation_fn: tanh}"],
     "activation_fn must be a torch.nn class such as nn.Tanh"),
    (["--hyperparams", "policy_kwargs:dict(net_arc=[8])"], "unexpected keyword argument 'net_arc'"),
    (["--hyperparams", "batch_size:1"], "refused the hyperparameters"),
    (["--hyperparams", "normalize:{norm_ob: true}"], "normalize: ['norm_ob'] not VecNormalize"),
    (["--hyperparams", "env_wrapper:x"], "env_wrapper is an rl_zoo3 option"),
    (["--hyperparams", "policy:CnnPolicyy"], "policy must be one of"),
    (["--algo", "sac", "--hyperparams", "ent_coef:auto", "tau:[1]"],
     "tau must be a number (SAC's default is 0.005), got [1]"),
    (["--env-kwargs", "n_particles:-1"], "n_particles must be an integer in [2, 1000], got -1"),
    (["--env-kwargs", "n_particle:5"], "'n_particle' is not an argument of ChainReach"),
    (["--n-timesteps", "0"], None),
])
def test_bad_hyperparameters_and_env_kwargs_are_named(tmp_path, args, named):
    if named is None:  # argparse's own check: usage + one error line, status 2
        with pytest.raises(SystemExit) as info:
            train.main([*args, "--log-folder", str(tmp_path / "runs")])
        assert info.value.code == 2 and not (tmp_path / "runs").exists()
        return
    assert named in _refused(args, tmp_path)


@pytest.mark.parametrize("text, named", [
    ("", "is empty"),
    ("particle_gym/ChainBounce-v0: {n_timesteps: 10}\n",
     "has no entry for 'particle_gym/ChainReach-v0' and no 'default' entry (did you mean "
     "'particle_gym/ChainBounce-v0'?)"),
    ("default:\n  n_timesteps: 0\n", "[default]: n_timesteps must be a whole number >= 1, got 0"),
    ("default:\n  n_timesteps: 10\n  learning_rate: 3e-4\n", "write !!float 3e-4"),
])
def test_bad_hyperparameter_files_are_named(tmp_path, text, named):
    conf = tmp_path / "conf.yml"
    conf.write_text(text)
    assert named in _refused(["--conf-file", str(conf)], tmp_path)


def test_an_empty_hyperparameter_file_is_one_line_in_a_real_process(tmp_path):
    conf = tmp_path / "empty.yml"
    conf.write_text("")
    proc = subprocess.run([sys.executable, str(TRAIN), "--conf-file", str(conf), "--log-folder",
                           str(tmp_path / "runs")], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 1
    assert proc.stderr == f"train.py: error: {conf} is empty: it must map env ids (and " \
                          "'default') to hyperparameters\n"
    assert not (tmp_path / "runs").exists()


# --- Ctrl-C, evaluation of a stopped run, resume ------------------------------------------------


def _default_sigint():
    # a process started in the background by a non-interactive shell inherits SIGINT ignored,
    # and Python then installs no KeyboardInterrupt handler: give the child the default back
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
def test_ctrl_c_saves_the_model_and_the_run_can_be_evaluated_and_resumed(tmp_path):
    log_folder = tmp_path / "runs"
    proc = subprocess.Popen(
        [sys.executable, str(TRAIN), "--n-timesteps", "100000000", "--n-envs", "4",
         "--hyperparams", "n_steps:64", "batch_size:128", "n_epochs:1", "--eval-freq", "0",
         "--save-freq", "256", "--log-folder", str(log_folder), "--no-progress-bar"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=_default_sigint)
    try:
        # training has started once the first checkpoint (256 steps) is written
        deadline = time.monotonic() + 90
        while not list(log_folder.glob("*/checkpoints/model_*_steps.zip")):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no checkpoint within 90 s"
            time.sleep(0.2)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == train.EXIT_INTERRUPTED, (stdout, stderr)
    assert "Traceback" not in stderr, stderr
    (run_dir,) = log_folder.iterdir()
    step = yaml.safe_load((run_dir / "interrupted.yml").read_text())["timesteps"]
    assert step >= 256
    assert f"interrupted (Ctrl-C) at step {step:,} of 100,000,000" in stdout
    assert f"{run_dir / 'final_model.zip'}, {run_dir / 'vecnormalize.pkl'}" in stdout
    assert f"evaluate it: python agents/evaluate.py {run_dir}" in stdout
    assert f"resume it:   python agents/train.py --resume {run_dir}" in stdout
    from stable_baselines3 import PPO

    assert PPO.load(run_dir / "final_model.zip", device="cpu").num_timesteps == step

    # the printed evaluate command works on the stopped run
    proc = run(EVALUATE, str(run_dir), "--episodes", "3")
    assert f"its final model is the one of step {step:,}" in proc.stdout
    assert SUMMARY.search(proc.stdout)

    # and so does resuming it, to 512 steps past the stop
    target = step + 512
    proc = run(TRAIN, "--resume", str(run_dir), "--n-timesteps", str(target), "--eval-freq", "0",
               "--save-freq", "0", "--final-episodes", "2", "--gif-steps", "0",
               "--log-folder", str(log_folder), "--no-progress-bar")
    assert f"resuming {run_dir} at step {step:,} of {target:,}" in proc.stdout
    (resumed,) = [p for p in log_folder.iterdir() if p != run_dir]
    config = yaml.safe_load((resumed / "config.yml").read_text())
    assert config["resumed_from"] == str(run_dir) and config["resumed_at_timesteps"] == step
    assert config["hyperparams"]["n_steps"] == 64
    assert PPO.load(resumed / "final_model.zip", device="cpu").num_timesteps >= target
    assert (resumed / "final_evaluation.yml").is_file()


@pytest.mark.slow
def test_evaluate_names_the_models_a_run_without_a_final_model_has(ppo_run, tmp_path):
    run_dir = tmp_path / ppo_run[0].name
    shutil.copytree(ppo_run[0], run_dir)
    (run_dir / "final_model.zip").unlink()  # as a run killed before its end leaves it
    proc = subprocess.run([sys.executable, str(EVALUATE), str(run_dir)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and ".zip.zip" not in proc.stderr
    error = proc.stderr.splitlines()[-1]
    assert error == (f"evaluate.py: error: --model final: {run_dir / 'final_model.zip'} does not "
                     "exist; available: best (best_model/best_model.zip), "
                     "checkpoints/model_1000_steps.zip, checkpoints/model_2000_steps.zip")
    # a checkpoint, by the path the error gave, with its own statistics
    proc = run(EVALUATE, str(run_dir), "--model", "checkpoints/model_1000_steps.zip",
               "--episodes", "2")
    assert "(model_1000_steps.zip)" in proc.stdout and SUMMARY.search(proc.stdout)
