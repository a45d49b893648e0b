"""Golden trajectories (``tests/golden/trajectories.py``): every recorded case replays bitwise.

A mismatch means the physics or an env's outputs changed in some bit; re-record only on purpose
(``python tests/golden/trajectories.py``) and say why in the commit.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "golden"))
import trajectories  # noqa: E402

RECORDED = trajectories.load()
CASES = trajectories.cases()


def test_every_case_is_recorded():
    assert sorted(RECORDED) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden_trajectory_replays_bitwise(name):
    digest, snapshots = CASES[name]()
    want_digest, want_snapshots = RECORDED[name]
    if digest != want_digest:
        # locate the first snapshot that differs, for the message
        diff = [int(np.argmax(np.any(snapshots != want_snapshots, axis=1)))
                if snapshots.shape == want_snapshots.shape else -1]
        step = diff[0] * trajectories.SNAPSHOT_EVERY
        err = (float(np.abs(snapshots - want_snapshots).max())
               if snapshots.shape == want_snapshots.shape else float("nan"))
        pytest.fail(f"{name}: digest {digest[:16]} != recorded {want_digest[:16]}; snapshots "
                    f"first differ at step ~{step}, max abs difference {err:.3g}")
