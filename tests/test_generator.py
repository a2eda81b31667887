"""The seeded generator."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.labels import is_feasible
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.params import get_preset


def test_same_seed_same_instance():
    a, b = generate(50, seed=11), generate(50, seed=11)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert a.kinds.tolist() == b.kinds.tolist() and a.problem.tolist() == b.problem.tolist()
    assert not np.array_equal(a.xyz, generate(50, seed=12).xyz)


def test_pinned_stream():
    # PCG64 streams are stable across platforms and NumPy versions: this pins the layout
    # of the draw so an accidental change of the generator's code is caught
    g = generate(5, seed=0)
    np.testing.assert_allclose(g.xyz[1], [63696.168732, 26978.671376, 409.735239], rtol=0, atol=1e-4)
    assert g.kinds.tolist() == ["A", "H", "H", "V", "V", "V", "B"]


def test_contest_like_defaults():
    g = generate(2000, seed=1)
    assert g.n == 2002 and g.ids[g.start] == 0 and g.ids[g.dest] == 2001
    assert g.xyz[g.start].tolist() == [0.0, 50_000.0, 5_000.0]
    assert g.xyz[g.dest][0] == 100_000.0 and 50_000 <= g.xyz[g.dest][1] <= 80_000
    st = g.is_station
    assert abs(g.is_v[st].mean() - 0.5) < 0.05 and abs(g.problem[st].mean() - 0.24) < 0.05
    assert g.xyz[st].min() >= 0 and (g.xyz[st].max(axis=0) <= [100_000, 100_000, 10_000]).all()
    assert not g.problem[[g.start, g.dest]].any()


def test_custom_config_and_feasibility():
    cfg = GeneratorConfig(n_stations=30, box=(60_000, 20_000, 2_000), v_ratio=0.3, problem_ratio=0.0)
    g = generate(config=cfg, seed=4, params=get_preset("ds2"))
    assert g.n_stations == 30 and not g.problem.any() and g.params == get_preset("ds2")
    f = generate(config=GeneratorConfig(n_stations=15, box=(50_000, 20_000, 3_000)), seed=0, require_feasible=is_feasible)
    from baselines.labels import solve

    assert solve(f).status == "optimal"
    with pytest.raises(RuntimeError, match="no instance with a feasible route"):
        generate(config=GeneratorConfig(n_stations=0), seed=0, require_feasible=is_feasible, max_tries=3)


@pytest.mark.parametrize("kw,pattern", [
    (dict(n_stations=-1), "non-negative integer"),
    (dict(box=(1, 0, 1)), "three positive lengths"),
    (dict(problem_ratio=1.5), r"problem_ratio=1.5 must be in \[0, 1\]"),
    (dict(b_y=(0.9, 0.1)), "lo <= hi"),
])
def test_bad_config(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        GeneratorConfig(**kw)
