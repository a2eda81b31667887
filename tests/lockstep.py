"""Bit-for-bit comparison of observations, infos and arrays (the lockstep tests' one check)."""

from __future__ import annotations

import numpy as np


def _cmp(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), (path, set(a) ^ set(b))
        for k in a:
            _cmp(a[k], b[k], f"{path}/{k}")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, (path, a.shape, b.shape)
    if a.dtype == object:
        assert a.tolist() == b.tolist(), path
        return
    assert a.dtype == b.dtype, (path, a.dtype, b.dtype)
    assert np.array_equal(a, b), (path, np.argwhere(a != b)[:5])
    if a.dtype.kind == "f":  # bit for bit: signs of zeros too
        assert np.array_equal(np.signbit(a), np.signbit(b)), path
