"""The built distribution, as a user gets it: ``python -m build`` (sdist, then the wheel built
from the sdist), the wheel installed into a fresh virtual environment, and the package used
from there (not from this checkout): the envs step and the hyperparameter files are readable
as package resources.

Needs the ``build`` package and a package index for the fresh venv's dependencies; skipped
without ``build`` (``.ci/run`` installs it and runs this file). About a minute, most of it the
fresh venv's install and numba compiling the kernels there."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

pytest.importorskip("build", reason="needs the build package: pip install build")

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

# run by the fresh venv's python, from a folder outside the checkout
SMOKE = textwrap.dedent("""
    import sys
    from importlib.resources import files
    from pathlib import Path

    import gymnasium as gym
    import particle_gym

    assert Path(particle_gym.__file__).is_relative_to(sys.prefix), particle_gym.__file__
    for env_id in particle_gym.ENVS:
        env = gym.make(env_id)
        env.reset(seed=0)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == env.observation_space.shape and "is_success" in info, env_id
    for algo in ("ppo", "sac"):
        text = (files("particle_gym") / "hyperparams" / f"{algo}.yml").read_bytes()
        sys.stdout.buffer.write(algo.encode() + b" " + str(len(text)).encode() + b"\\n")
        assert text == Path(sys.argv[1], f"{algo}.yml").read_bytes(), algo
    print("ok")
""")


def test_the_wheel_installs_into_a_fresh_venv_and_works(tmp_path):
    dist = tmp_path / "dist"
    proc = subprocess.run([sys.executable, "-m", "build", "--outdir", str(dist), str(REPO)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # setuptools warns about a deprecated license table (or anything else deprecated) here
    assert "deprecated" not in (proc.stdout + proc.stderr).lower(), proc.stdout + proc.stderr
    (wheel,) = dist.glob("particle_gym-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        (metadata,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        fields = archive.read(metadata).decode().split("\n\n")[0].splitlines()
    for name in ("particle_gym/hyperparams/ppo.yml", "particle_gym/hyperparams/sac.yml",
                 "particle_gym/hyperparams/__init__.py", "particle_gym/sb3.py"):
        assert name in names, name
    assert "License-Expression: MIT" in fields
    assert not [n for n in names if n.startswith(("tests/", "docs/", "agents/"))]

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    proc = subprocess.run([str(python), "-m", "pip", "install", "-q", str(wheel)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    proc = subprocess.run([str(python), "-c", SMOKE, str(REPO / "particle_gym" / "hyperparams")],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.splitlines()[-1] == "ok"
