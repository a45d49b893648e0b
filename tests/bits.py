"""Bitwise comparison shared by the env and vector tests."""

import numpy as np


def same_bits(a, b) -> bool:
    """True if ``a`` and ``b`` have the same shape, the same dtype kind and the same bytes
    (floats compared as float64, so a float32 observation equals its float64 twin's cast)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
        return False
    if a.dtype.kind == "f":
        a, b = a.astype(np.float64), b.astype(np.float64)
    return a.tobytes() == b.tobytes()
