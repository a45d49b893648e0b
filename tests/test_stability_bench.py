"""The work-precision report (``python -m particle_gym.bench accuracy``): its references against
closed forms, its analysis helpers on made-up runs, and the quick run end to end."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from particle_gym.bench import accuracy, reference
from particle_gym.bench.accuracy import Run, cheapest, fitted_order, pareto_front
from particle_gym.bench.scenes import bounce, sqrt2_grid, swing
from particle_gym.physics import INTEGRATORS


@pytest.mark.parametrize("zeta", [0.1, 1.0, 10.0])
def test_reference_matches_the_damped_oscillator(zeta):
    assert accuracy.oscillator_check(zeta) < 1e-9


def test_event_located_reference_matches_bounce_heights():
    # apex after bounce n = k_r^(2n) h0, to the solver's tolerance
    assert accuracy.bounce_check() < 1e-9


def test_reference_tolerances_agree_on_a_scene_with_walls():
    scene = bounce(duration=0.5)
    a, b = reference.solve(scene, 1e-12), reference.solve(scene, 1e-13)
    assert a.impacts == b.impacts >= 3
    assert np.abs(a.x - b.x).max() < 1e-9


def test_sqrt2_grid():
    assert sqrt2_grid(1, 64) == [1, 2, 3, 4, 6, 8, 11, 16, 23, 32, 45, 64]
    assert sqrt2_grid(5, 20) == [6, 8, 11, 16]


def run(integrator, substeps, error, seconds, status="ok"):
    return Run("s", integrator, substeps, 0.05 / substeps, error, error, substeps, seconds, status)


def test_pareto_front_and_cheapest():
    runs = [run("a", 1, 1e-1, 1.0), run("a", 2, 1e-2, 2.0), run("b", 1, 5e-2, 1.5),
            run("b", 2, 1e-4, 3.0), run("c", 1, math.nan, 0.5, "nan"),
            run("c", 2, 2e-2, 2.5)]
    front = pareto_front(runs)
    assert [(r.integrator, r.substeps) for r in front] == [("a", 1), ("b", 1), ("a", 2),
                                                           ("b", 2)]
    assert cheapest(runs, 1e-2).integrator == "a" and cheapest(runs, 1e-2).substeps == 2
    assert cheapest(runs, 1e-3).integrator == "b"
    assert cheapest(runs, 1e-5) is None  # failures never count


def test_fitted_order_recovers_a_power_law():
    # errors 30 (0.05/n)^2 = 7.5e-2, 1.9e-2, 4.7e-3, 1.2e-3, 2.9e-4, 7.3e-5
    runs = [run("a", n, 30.0 * (0.05 / n) ** 2, 1.0) for n in (1, 2, 4, 8, 16, 32)]
    order, used = fitted_order(runs, floor=0.0)
    assert order == pytest.approx(2.0, abs=1e-9)
    assert used == 4  # the two above 1e-2 m left out
    order, used = fitted_order(runs, floor=1e-6)  # 100 x floor = 1e-4 excludes the finest
    assert used == 3 and order == pytest.approx(2.0, abs=1e-9)
    assert fitted_order(runs[:2], floor=0.0)[0] is None


def test_a_swing_run_is_measured_against_its_reference():
    scene = swing(duration=0.2)
    ref = reference.solve(scene)
    scale = max(scene.kinetic(v) for v in ref.v)
    errors = [accuracy.measure(scene, "rk4", n, ref, scale, 1).position_error for n in (8, 16)]
    # rk4: 16x smaller error at half the step
    assert math.log2(errors[0] / errors[1]) == pytest.approx(4.0, abs=0.3)
    # semi-implicit Euler at h omega_max = 0.05 * 200 = 10 > 2: unstable, reported, not dropped
    r = accuracy.measure(scene, "semi_implicit_euler", 1, ref, scale, 1)
    assert r.status in ("nan", "escape") and math.isnan(r.position_error)
    assert r.evals == scene.num_actions
    assert accuracy.force_evaluations("verlet", 3, 10) == 40
    assert accuracy.force_evaluations("rk4", 3, 10) == 120


def test_quick_report_end_to_end(tmp_path):
    out = tmp_path / "docs"
    result = subprocess.run(
        [sys.executable, "-m", "particle_gym.bench", "accuracy", "--quick", "--out", str(out)],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = (out / "accuracy.md").read_text()
    for name in INTEGRATORS:
        assert name in report
    for section in ("## Fitted convergence orders", "## Cheapest integrator for an error target",
                    "## Recommended default for the chain envs", "Pareto front"):
        assert section in report
    assert "--quick" in report  # the command that produced it
    for scene in ("swing", "bounce", "env_free", "env_default"):
        png = out / "accuracy" / f"{scene}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (out / "accuracy" / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 * len(INTEGRATORS) * 4


def test_cli_help_and_bad_arguments():
    help_text = subprocess.run([sys.executable, "-m", "particle_gym.bench", "--help"],
                               capture_output=True, text=True).stdout
    assert "accuracy" in help_text
    acc_help = subprocess.run([sys.executable, "-m", "particle_gym.bench", "accuracy", "--help"],
                              capture_output=True, text=True).stdout
    for flag in ("--quick", "--out", "--scenes", "--integrators", "--repeats"):
        assert flag in acc_help
    bad = subprocess.run([sys.executable, "-m", "particle_gym.bench", "accuracy", "--quick",
                          "--scenes", "nope", "--out", "/tmp/unused"], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and "unknown scene" in bad.stderr
