"""The rules module, the route checker and the probability evaluators."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.bruteforce import exact_probability_bruteforce, paper_probability_bruteforce
from uavgbs_env.generator import generate
from uavgbs_env.instance import Instance
from uavgbs_env.params import get_preset
from uavgbs_env.probability import (
    atoms_dominate,
    exact_probability,
    monte_carlo_probability,
    paper_probability,
    wilson_interval,
)
from uavgbs_env.route import RouteError, simulate
from uavgbs_env.rules import TOL

DS1_ROUTE = [0, 503, 294, 91, 607, 540, 250, 340, 277, 612]


def line_instance(xs, kinds, problem=None, preset="ds1"):
    """Nodes on the x axis at the given kilometre marks (delta = 1 per km under ds1)."""
    n = len(xs)
    xyz = np.zeros((n, 3))
    xyz[:, 0] = np.asarray(xs, dtype=float) * 1000.0
    return Instance(np.arange(n), xyz, np.array(kinds), np.array(problem or [0] * n, dtype=bool), get_preset(preset))


def test_limits_are_inclusive_with_tolerance():
    # A -> V at exactly alpha2 = 15 km of h: allowed; 15 km + 2e-9 of error: not
    inst = line_instance([0, 15, 40], ["A", "V", "B"])
    r = inst.rules
    assert r.violation(1, 15.0, 15.0) is None
    assert r.violation(1, 15.0, 15.0 + 0.5 * TOL) is None
    bad = r.violation(1, 15.0, 15.0 + 2 * TOL)
    assert bad is not None and (bad.axis, bad.limit_name, bad.limit) == ("h", "alpha2", 15.0)
    assert r.violation(1, 25.0 + 2 * TOL, 1.0).limit_name == "alpha1"
    assert simulate(inst, [0, 1, 2]).reason.startswith("node 2: h = 40")  # h is not reset at V


def test_corrections_and_failures():
    inst = line_instance([0, 10, 20, 30], ["A", "V", "H", "B"], [0, 1, 1, 0])
    r = inst.rules
    assert r.correct(1, 10.0, 10.0) == (0.0, 10.0)
    assert r.correct(2, 7.0, 20.0) == (7.0, 0.0)
    assert r.correct(1, 10.0, 10.0, failed=True) == (5.0, 10.0)  # min(e, cap)
    assert r.correct(1, 3.0, 10.0, failed=True) == (3.0, 10.0)
    assert r.correct(3, 4.0, 5.0) == (4.0, 5.0)  # B corrects nothing
    v, h = r.correct(1, np.array([10.0, 10.0]), np.array([1.0, 2.0]), failed=np.array([False, True]))
    assert v.tolist() == [0.0, 5.0] and h.tolist() == [1.0, 2.0]
    u = np.array([0.0, 0.79, 0.8, 0.99])
    assert r.draw_failure(1, u).tolist() == [False, False, True, True]  # fails iff u >= p
    assert not r.draw_failure(0, u).any()  # A is not a problem station


def test_next_mask_equals_per_node_checks():
    inst = generate(80, seed=5)
    r = inst.rules
    rng = np.random.default_rng(0)
    for _ in range(300):
        i = int(rng.integers(inst.n))
        v, h = rng.uniform(0, 30, size=2)
        visited = rng.uniform(size=inst.n) < 0.2
        mask = r.next_mask(i, v, h, visited)
        for j in range(inst.n):
            va, ha = r.leg(i, j, v, h)
            expect = j != i and j != inst.start and not visited[j] and r.violation(j, va, ha) is None
            assert mask[j] == expect


def test_route_checker_trace(ds1):
    t = simulate(ds1, DS1_ROUTE)
    assert t.feasible and t.count == 8 and t.length == pytest.approx(104861.065, abs=1e-3)
    assert [leg.node_id for leg in t.legs] == DS1_ROUTE[1:]
    first = t.legs[0]
    assert (first.kind, first.problem, first.limit_v, first.limit_h) == ("V", True, 25.0, 15.0)
    assert first.v_arrival == pytest.approx(ds1.params.delta * first.leg) and first.v_after == 0.0
    assert t.legs[-1].limit_v == 30.0
    # failures at 503 and 91 together break the route at 540 (v > alpha1)
    f = simulate(ds1, DS1_ROUTE, failed=[503, 91])
    assert not f.feasible and f.broken_at == 540 and f.violation.limit_name == "alpha1"
    assert "node 540: v = " in f.reason and "> alpha1 = 25" in f.reason
    assert f.legs[0].failed and f.legs[0].v_after == 5.0
    assert "VIOLATED" in f.table() and "correction failed" in f.table()


def test_route_checker_rejections(ds1):
    assert simulate(ds1, [0, 503, 294, 503, 612]).reason.startswith("node 503 visited twice")
    assert simulate(ds1, DS1_ROUTE[:-1]).reason == "the route does not end at B"
    assert not simulate(ds1, [0, 612]).feasible  # 100 km at once
    with pytest.raises(RouteError, match="no node with id 9999"):
        simulate(ds1, [0, 9999, 612])
    with pytest.raises(RouteError, match="starts at A"):
        simulate(ds1, [503, 612])
    with pytest.raises(RouteError, match="607 is not a problem station"):
        simulate(ds1, DS1_ROUTE, failed=[607])
    with pytest.raises(RouteError, match="not on the route"):
        simulate(ds1, DS1_ROUTE, failed=[2])


def random_routes(inst, count, rng):
    """Random feasible elementary walks to B: uniform among the 6 feasible next stations
    nearest to B, B taken when reachable with probability 1/3."""
    r, out, tries = inst.rules, [], 0
    while len(out) < count and tries < 50 * count:
        tries += 1
        route, v, h, visited = [inst.start], 0.0, 0.0, np.zeros(inst.n, dtype=bool)
        visited[inst.start] = True
        while True:
            m = r.next_mask(route[-1], v, h, visited)
            if not m.any():
                break
            if m[inst.dest] and rng.uniform() < 1 / 3:
                route.append(inst.dest)
                out.append(route)
                break
            m[inst.dest] = False
            if not m.any():
                break
            near = np.flatnonzero(m)[np.argsort(inst.dist[np.flatnonzero(m), inst.dest])[:6]]
            j = int(rng.choice(near))
            v, h = r.correct(j, *r.leg(route[-1], j, v, h))
            visited[j] = True
            route.append(j)
    return out


def test_probabilities_against_enumeration(ds1, ds2):
    rng = np.random.default_rng(1)
    insts = [generate(200, seed=s, params=get_preset("ds1")) for s in range(2)] + [ds1, ds2]
    checked = 0
    for inst in insts:
        for route in random_routes(inst, 15, rng):
            if sum(inst.problem[route]) > 16:
                continue
            pe = exact_probability(inst, route, ids=False)
            pp = paper_probability(inst, route, ids=False)
            assert pe == pytest.approx(exact_probability_bruteforce(inst, route), abs=1e-12)
            assert pp == pytest.approx(paper_probability_bruteforce(inst, route), abs=1e-12)
            assert pp >= pe - 1e-12
            checked += 1
    assert checked >= 30


def test_paper_can_exceed_exact(ds1, ds2):
    # ds1's published route: 91 and 340 each break it alone, so paper = 0.8 ** 2
    assert not simulate(ds1, DS1_ROUTE, failed=[91]).feasible and simulate(ds1, DS1_ROUTE, failed=[503]).feasible
    assert paper_probability(ds1, DS1_ROUTE) == pytest.approx(0.64)
    # the paper model's p_min = 0.64 optimum on ds2: two failures together break it where
    # neither does alone, so the paper figure overstates the true probability
    route = [0, 163, 114, 238, 8, 176, 230, 225, 267, 148, 90, 156, 213, 164, 50, 323, 61, 292, 326]
    pe, pp = exact_probability(ds2, route), paper_probability(ds2, route)
    assert pp == pytest.approx(0.64) and pe < pp - 0.01
    assert pe == pytest.approx(exact_probability_bruteforce(ds2, ds2.indices_of(route)), abs=1e-12)


def test_monte_carlo_agrees(ds1, ds2):
    for inst, route in ((ds1, DS1_ROUTE), (ds2, [0, 163, 114, 8, 309, 305, 123, 45, 160, 92, 93, 61, 292, 326])):
        est = monte_carlo_probability(inst, route, samples=40_000, seed=3, confidence=0.999)
        assert exact_probability(inst, route) in est
        assert est.trials == 40_000 and est.low < est.value < est.high


def test_wilson_interval():
    e = wilson_interval(0, 10)
    assert e.low == 0.0 and 0.2 < e.high < 0.35
    e = wilson_interval(50, 100)
    assert e.low == pytest.approx(0.4038, abs=1e-3) and e.high == pytest.approx(0.5962, abs=1e-3)


def test_atom_dominance():
    assert atoms_dominate(((0.0, 1.0),), ((0.0, 0.8), (5.0, 0.2)))
    assert not atoms_dominate(((0.0, 0.8), (5.0, 0.2)), ((0.0, 1.0),))
    assert not atoms_dominate(((3.0, 1.0),), ((0.0, 0.5), (10.0, 0.5)))
    assert atoms_dominate(((1.0, 0.9),), ((1.0, 0.5), (2.0, 0.4)))
