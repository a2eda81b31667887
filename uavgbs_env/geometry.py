"""The one formula of a distance: ``sqrt((dx*dx + dz*dz) + dy*dy)`` in metres.

Written out elementwise (no reduction whose summation order is the library's choice), so
numpy arrays and Python floats give the same bits: :func:`norms` for arrays, :func:`distance`
for one pair at Python speed (0.45 us against 11 us for a (1, 3) numpy call). The order of
the sum is the one numpy's ``einsum("ij,ij->i")`` used on this project's machines, so every
stored result computed with it is unchanged (tests/test_geometry.py checks both).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def sq_norm(dx, dy, dz):
    """The squared distance of the differences (arrays or floats): ``(dx*dx + dz*dz) + dy*dy``."""
    return (dx * dx + dz * dz) + dy * dy


def norms(diff: np.ndarray) -> np.ndarray:
    """Distances of the difference vectors ``diff`` (..., 3)."""
    return np.sqrt(sq_norm(diff[..., 0], diff[..., 1], diff[..., 2]))


def distance(a: Sequence[float], b: Sequence[float]) -> float:
    """The distance of two points given as Python sequences of 3 floats."""
    return math.sqrt(sq_norm(a[0] - b[0], a[1] - b[1], a[2] - b[2]))
