"""The sparse leg graph at scale: pointwise distances, next_targets, the hop bound, the
density-preserving generator, the MILP's size limit, and label-solver results equal to
the dense solver's (stored references computed before the sparse rewrite).

``UAVGBS_SCALE_TESTS=1`` adds the 5 000-station and the slow 2 000-station reference cases
(about 1.5 minutes); by default the suite runs the few-second 2 000-station ones.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from baselines.labels import hop_lower_bounds, solve
from uavgbs_env.env import UAVGBSEnv
from uavgbs_env.errors import ArgumentError
from uavgbs_env.generator import DENSITIES, GeneratorConfig, generate
from uavgbs_env.leggraph import leg_graph

REFS = json.loads((Path(__file__).parent / "data" / "labels_scale_refs.json").read_text())["cases"]
FAST = {"2000:0:contest:det", "2000:0:contest:exact:0.8", "2000:0:contest:paper:0.8",
        "2000:0:generator:det", "2000:0:generator:exact:0.8", "2000:0:generator:paper:0.8", "2000:0:default:det"}
SCALE = os.environ.get("UAVGBS_SCALE_TESTS") == "1"


def _instance(n: int, seed: int, density: str):
    return generate(n, seed=seed) if density == "default" else generate(n, seed=seed, density=density)


def _dense_mask(inst, i, v, h, visited=None):
    """The dense definition of the next-node mask (before the leg graph)."""
    r = inst.rules
    g = r.growth[i]
    m = (g <= r.lim_v - v) & (g <= r.lim_h - h) & r.target
    m[i] = False
    if visited is not None:
        m &= ~visited
    return m


def _dense_hop(inst):
    """The label solver's former hop bound: BFS on the dense relaxed leg graph."""
    r = inst.rules
    reach = r.growth <= np.minimum(r.lim_v, r.lim_h)[None, :]
    reach[:, r.start] = False
    np.fill_diagonal(reach, False)
    hop = np.full(r.n, np.inf)
    frontier = np.zeros(r.n, dtype=bool)
    frontier[r.dest] = True
    level = -1
    while frontier.any():
        hop[frontier & np.isinf(hop)] = level
        pred = reach[:, frontier].any(axis=1) & np.isinf(hop)
        pred[r.dest] = False
        frontier = pred
        level += 1
    hop[r.dest] = 0
    return hop


@pytest.fixture(scope="module")
def mid():
    return generate(1500, seed=3, density="contest")


def test_distances_bit_identical(mid, ds1):
    for inst in (mid, ds1):
        D = inst.dist
        rng = np.random.default_rng(0)
        for i in rng.integers(0, inst.n, 20):
            assert np.array_equal(inst.distances(i), D[i])
            js = rng.integers(0, inst.n, 50)
            assert np.array_equal(inst.distances(i, js), D[i, js])
            assert inst.distance(int(i), int(js[0])) == D[i, js[0]]
        ii, jj = rng.integers(0, inst.n, 500), rng.integers(0, inst.n, 500)
        assert np.array_equal(inst.distance(ii, jj), D[ii, jj])
        assert np.array_equal(inst.rules.leg_growth(ii, jj), inst.rules.growth[ii, jj])


def test_dist_is_lazy():
    inst = generate(300, seed=1, density="contest")
    inst.rules.next_mask(inst.start, 0.0, 0.0)
    solve(inst)
    assert inst._dist is None and inst.rules._growth is None  # nothing dense was built


def test_next_targets_equal_dense_mask(mid, ds1):
    for inst in (mid, ds1):
        r = inst.rules
        rng = np.random.default_rng(1)
        for _ in range(200):
            i = int(rng.integers(inst.n))
            v, h = rng.uniform(0, 30, 2) * rng.integers(0, 2, 2)
            visited = rng.uniform(size=inst.n) < 0.2
            dense = _dense_mask(inst, i, v, h, visited)
            assert np.array_equal(r.next_mask(i, v, h, visited), dense)
            assert np.array_equal(r.next_targets(i, v, h, visited), np.flatnonzero(dense))
            tb = r.next_targets(i, v, h, visited, order="b")
            db = inst.distances(inst.dest, tb)
            key = sorted(range(len(tb)), key=lambda k: (tb[k] != inst.dest, db[k], tb[k]))
            assert list(tb) == [tb[k] for k in key]


def test_hop_bound_one_definition(mid, ds1, ds2):
    for inst in (mid, ds1, ds2):
        assert np.array_equal(hop_lower_bounds(inst.rules), _dense_hop(inst))
        hb = leg_graph(inst).hop_bounds()
        assert hb[inst.dest] == 0 and np.array_equal(np.isfinite(hb), np.isfinite(_dense_hop(inst)))


def test_density_generator():
    base = GeneratorConfig(n_stations=400)
    assert base.effective_box == base.box  # the default stream is unchanged
    a = generate(400, seed=5)
    b = generate(config=GeneratorConfig(n_stations=400), seed=5)
    assert np.array_equal(a.xyz, b.xyz)
    degrees = []
    for n in (611, 2444):
        inst = generate(n, seed=2, density="contest")
        box = GeneratorConfig(n_stations=n, density="contest").effective_box
        assert box[0] == pytest.approx(100_000.0 * np.sqrt(n / DENSITIES["contest"]))
        assert box[2] == 10_000.0
        assert inst.xyz[inst.start, 0] == 0.0 and inst.xyz[inst.dest, 0] == box[0]  # opposite faces
        assert inst.xyz[:, 1].max() <= box[1] and inst.name.endswith(":contest")
        degrees.append(leg_graph(inst).n_legs / inst.n)
    assert abs(degrees[1] - degrees[0]) < 0.25 * degrees[0]  # degree kept (edge effects aside)
    with pytest.raises(ArgumentError):
        GeneratorConfig(density="dense")


def test_milp_refuses_large():
    from baselines.milp import solve_milp

    inst = generate(3100, seed=0, density="contest")
    with pytest.raises(ArgumentError, match="limited to"):
        solve_milp(inst)
    assert inst._dist is None


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
@pytest.mark.parametrize("order", ["b", "relaxed"])
def test_env_on_contest_density(order):
    inst = generate(3000, seed=0, density="contest")
    env = UAVGBSEnv(inst, observation="compact", max_candidates=16, candidate_order=order)
    wide = UAVGBSEnv(inst, observation="compact", max_candidates=3000, candidate_order=order)
    obs, info = env.reset(seed=0)
    wobs, _ = wide.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(40):
        m = env.action_masks()
        assert np.array_equal(m, _dense_mask(inst, env.current, env.v, env.h, env.visited))
        feas = np.flatnonzero(m)
        k = int(obs["candidate_mask"].sum())
        if order == "b":
            first = sorted(feas, key=lambda j: (j != inst.dest, inst.dist[j, inst.dest], j))[:16]
        else:  # the first 16 of every feasible node in the relaxed order
            assert sorted(wobs["candidates"][wobs["candidate_mask"] > 0]) == sorted(feas)
            first = list(wobs["candidates"][:min(len(feas), 16)])
        assert list(obs["candidates"][:k]) == first
        a = int(obs["candidates"][rng.integers(k)])
        obs, _, term, trunc, _ = env.step(a)
        wobs, *_ = wide.step(a)
        if term or trunc:
            obs, _ = env.reset()
            wobs, _ = wide.reset()


@pytest.mark.parametrize("key", sorted(REFS))
def test_labels_equal_dense_reference(key):
    if key not in FAST and not SCALE:
        pytest.skip("set UAVGBS_SCALE_TESTS=1 for the slow reference cases")
    n, seed, density, *pm = key.split(":")
    inst = _instance(int(n), int(seed), density)
    kw = {} if pm == ["det"] else dict(prob_model=pm[0], p_min=float(pm[1]))
    plan = solve(inst, **kw)
    ref = REFS[key]
    assert plan.status == ref["status"]
    assert plan.route == ref["route"]
    assert plan.count == ref["count"]
    assert plan.length == pytest.approx(ref["length"], rel=1e-12)
    assert plan.success_probability == pytest.approx(ref["success_probability"], rel=1e-12)
    assert plan.paper_probability == pytest.approx(ref["paper_probability"], rel=1e-12)


def test_cli_generate_density(tmp_path):
    from uavgbs.cli import main
    from uavgbs_env.loaders import load_instance

    out = tmp_path / "g.json"
    assert main(["generate", "--stations", "300", "--seed", "4", "--density", "contest", "--out", str(out)]) == 0
    inst = load_instance(out)
    ref = generate(300, seed=4, density="contest")
    np.testing.assert_allclose(inst.xyz, ref.xyz, rtol=1e-12)
    assert 60_000.0 < inst.xyz[:, 0].max() < 100_000.0  # the box shrank below 100 km for 300 < 611 stations
