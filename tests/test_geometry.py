"""The one distance formula (uavgbs_env.geometry): the same bits for numpy arrays and Python
floats, and the bits numpy's einsum of the differences gave (every stored result was
computed with it)."""

from __future__ import annotations

import numpy as np
import pytest

from uavgbs_env.geometry import distance, norms
from uavgbs_env.loaders import resolve_instance


def _pairs(inst, k=20000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, inst.n, k), rng.integers(0, inst.n, k)


@pytest.mark.parametrize("which", ["ds1", "ds2", "generated"])
def test_norms_equal_the_einsum_of_the_differences(which, request):
    inst = resolve_instance("generated:3000:7") if which == "generated" else request.getfixturevalue(which)
    i, j = _pairs(inst)
    diff = inst.xyz[i] - inst.xyz[j]
    assert np.array_equal(norms(diff), np.sqrt(np.einsum("ij,ij->i", diff, diff)))


@pytest.mark.parametrize("which", ["ds1", "generated"])
def test_one_pair_in_python_equals_the_arrays_and_the_dense_matrix(which, request):
    inst = resolve_instance("generated:1500:3") if which == "generated" else request.getfixturevalue(which)
    i, j = _pairs(inst, 5000, seed=1)
    pts = inst.xyz.tolist()
    one = [distance(pts[a], pts[b]) for a, b in zip(i.tolist(), j.tolist())]
    assert np.array_equal(np.array(one), inst.distance(i, j))
    assert np.array_equal(np.array([inst.distance(int(a), int(b)) for a, b in zip(i, j)]), inst.dist[i, j])
    assert np.array_equal(inst.distances(int(i[0])), inst.dist[int(i[0])])


def test_random_points_far_and_near():
    rng = np.random.default_rng(2)
    a = rng.uniform(-1e7, 1e7, (50000, 3)) * rng.choice([1e-6, 1.0, 1e3], (50000, 1))
    b = a + rng.normal(0, 1, (50000, 3)) * rng.choice([1e-9, 1.0, 1e6], (50000, 1))
    diff = a - b
    assert np.array_equal(norms(diff), np.sqrt(np.einsum("ij,ij->i", diff, diff)))
    assert [distance(p, q) for p, q in zip(a[:2000].tolist(), b[:2000].tolist())] == norms(diff[:2000]).tolist()
