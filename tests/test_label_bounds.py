"""The label solver's chance-constraint pruning (issue 32's speed work) keeps it exact.

Three pieces, each checked on its own and then against the solver with them switched off:
``LegGraph.survival_limits`` (a failure pattern whose error on leaving a node is above the
bound breaks on every route from there: the exact model drops its atom, the paper model
counts its lone failure as breaking, at once) and ``atoms_ratio`` (the cross-axis dominance
of the exact model: a shortfall on one axis made up on the other) and the error-aware count
bound of count-first chance-constrained searches (``STATE_COUNT_BOUND``).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from reference_instances import small_instance

import baselines.labels as labels
from baselines.bruteforce import enumerate_routes
from uavgbs_env.generator import with_reliability
from uavgbs_env.probability import atoms_dominate, atoms_ratio
from uavgbs_env.route import simulate


def _instances():
    """(instance, its elementary feasible routes): six small instances few enough routes to
    enumerate, each with the scalar p and with per-station p_j."""
    out, seed = [], 0
    while len(out) < 12:
        inst = small_instance(seed)
        seed += 1
        try:
            routes = enumerate_routes(inst, max_routes=3_000)
        except RuntimeError:  # too many routes for a test
            continue
        out.append((inst, routes))
        out.append((with_reliability(inst, "uniform:0.4,0.95", seed), routes))
    return out


CASES = _instances()
INSTANCES = [inst for inst, _ in CASES]


@pytest.mark.parametrize("k", range(0, len(CASES), 2))  # the bound does not read p: the scalar copies
def test_survival_limits_bound_every_succeeding_failure_pattern(k):
    """Brute force: on 300 elementary feasible routes (every one where there are fewer), under
    every failure pattern of up to 4 of its problem stations that still reaches B, the errors
    on leaving each node are within the bound (so no pattern that can succeed is ever
    dropped); and the bound is not vacuous."""
    inst, routes = CASES[k]
    surv = inst.rules.graph.survival_limits() + labels.SURVIVAL_SLACK
    checked = 0
    for route in routes[:: max(1, len(routes) // 300)]:
        risky = [j for j in route if inst.rules.can_fail(j)]
        for m in range(min(len(risky), 4) + 1):
            for failed in itertools.combinations(risky, m):
                tr = simulate(inst, route, failed=failed, ids=False)
                if not tr.feasible:
                    continue
                for i, leg in zip(route[1:-1], tr.legs[:-1]):
                    assert leg.v_after <= surv[0, i] and leg.h_after <= surv[1, i], (route, failed, i)
                    checked += 1
    stations = inst.is_station
    lim = np.stack([inst.rules.lim_v, inst.rules.lim_h])[:, stations]
    assert (surv[:, stations] < lim).any()  # tighter than the arrival limits somewhere
    assert checked > 0 or not routes


@pytest.mark.parametrize("k", range(0, len(CASES), 2))
def test_state_count_bound_is_below_every_route(k):
    """The error-aware count bound of the chance-constrained search (stations_to_go without the
    2-cycle elimination, at the error left minus the slack) is at most the stations every
    elementary feasible route still visits after each of its stations, and above the hop
    bound somewhere (it prunes)."""
    inst, routes = CASES[k]
    graph, hop = inst.rules.graph, labels.hop_lower_bounds(inst.rules)
    above = False
    for route in routes:
        tr = simulate(inst, route, ids=False)
        for pos, (j, leg) in enumerate(zip(route[1:-1], tr.legs[:-1]), start=1):
            e = leg.h_after if inst.rules.corr_axis[j] == 0 else leg.v_after
            bound = float(graph.stations_to_go(-1, [j], [e - labels.SURVIVAL_SLACK])[0])
            assert bound <= len(route) - 2 - pos, (route, j)
            above |= bound > hop[j]
    assert above or not routes


def test_atoms_ratio_is_the_tight_expectation_bound():
    """``E_a[f] >= r E_b[f]`` for every non-increasing ``f >= 0``, with equality at an indicator;
    ``r >= 1`` exactly where ``atoms_dominate`` holds."""
    rng = np.random.default_rng(0)
    for _ in range(300):
        def atoms():
            vals = np.unique(np.round(rng.uniform(0, 10, rng.integers(1, 5)), 1))
            return tuple((float(e), float(m)) for e, m in zip(vals, rng.uniform(0.05, 0.5, vals.size)))
        a, b = atoms(), atoms()
        r = atoms_ratio(a, b)
        grid = sorted({e for e, _ in a} | {e for e, _ in b})
        for _ in range(20):
            f = np.sort(rng.uniform(0, 1, len(grid)))[::-1]
            fv = dict(zip(grid, f))
            ea, eb = sum(m * fv[e] for e, m in a), sum(m * fv[e] for e, m in b)
            assert ea >= r * eb - 1e-12
        tight = min(sum(m for e, m in a if e <= t) / sum(m for e, m in b if e <= t) for t, _ in b)
        assert r == pytest.approx(tight)
        assert (r >= 1.0) == atoms_dominate(a, b, eps=0.0) or abs(r - 1.0) < 1e-9


def _solve_all(monkeypatch, on: bool):
    with monkeypatch.context() as mp:
        if not on:
            mp.setattr(labels, "SURVIVAL_SLACK", math.inf)
            mp.setattr(labels, "STATE_COUNT_BOUND", False)
            mp.setattr(labels, "atoms_ratio", lambda a, b: 0.0)
        out = {}
        for k, inst in enumerate(INSTANCES):
            for order in ("count-first", "length-first"):
                for p_min in (0.95, 0.8, 0.64, 0.5, 0.3):
                    for model in ("exact", "paper"):
                        plan = labels.solve(inst, order=order, p_min=p_min, prob_model=model)
                        out[k, order, p_min, model] = (plan.status, plan.count, plan.length, plan.stats["labels"])
        return out


def test_optimum_unchanged_with_the_pruning_on_or_off(monkeypatch):
    """Same status, count and length (to 1e-6 m) with the three pieces on as with all off, over
    the 12 instances (scalar and per-station p), both orders, five p_min and both models; and they
    do prune: fewer labels in all, and on some cases."""
    on, off = _solve_all(monkeypatch, True), _solve_all(monkeypatch, False)
    fewer = 0
    for case, (status, count, length, n_labels) in on.items():
        s0, c0, l0, n0 = off[case]
        assert (status, count) == (s0, c0), case
        assert (length is None and l0 is None) or abs(length - l0) < 1e-6, case
        fewer += n_labels < n0
    assert fewer > 0
    assert sum(v[3] for v in on.values()) < sum(v[3] for v in off.values())


def _walk(inst, route, model):
    """The chance-constrained label search's states along ``route``: per station on it (its
    position, node, corrected axis, the model's state and the nominal error on the other axis
    on leaving), or ``None`` where the search would prune the route (below ``p_min``)."""
    rules = inst.rules
    tr = simulate(inst, route, ids=False)
    extra, out = model.initial, []
    for pos, (i, j, leg) in enumerate(zip(route, route[1:], tr.legs), start=1):
        extra, ok = model.step(extra, i, j, float(rules.leg_growth(i, j)), leg.v_arrival, leg.h_arrival,
                               leg.v_after, leg.h_after)
        if not ok:
            return None
        if rules.corr_axis[j] >= 0:
            out.append((pos, j, int(rules.corr_axis[j]), extra, leg.h_after if rules.corr_axis[j] == 0 else leg.v_after))
    return out


# two cases (one scalar, one per-station p) in the plain run, all twelve in the slow one
@pytest.mark.parametrize("k", [k if k < 2 else pytest.param(k, marks=pytest.mark.slow) for k in range(len(CASES))])
def test_chance_count_bound_is_below_every_route_meeting_p_min(k):
    """Brute force on the enumerated routes (scalar p and per-station p_j, cap 5 and 15), both
    models, four p_min: at every station of every route the search keeps to B (all its steps above p_min),
    the chance-aware count bound (baselines.chance_bounds, from the state the search carries
    there) is at most the stations the route still visits; a route whose probability clears
    p_min is kept; and the bound is above the plain error-aware one somewhere (it prunes)."""
    from uavgbs_env.probability import exact_probability, paper_probability

    base, routes = CASES[k]
    above = checked = 0
    # and with cap 15: failures leave more than the growth of most legs (the same routes: cap
    # does not change which routes fly without failures)
    for inst, p_min in itertools.product((base, base.with_params(base.params.with_overrides({"cap": 15.0}))),
                                         (0.95, 0.8, 0.64, 0.5)):
        graph, slack = inst.rules.graph, labels.SURVIVAL_SLACK
        for name, cls, prob in (("exact", labels._Exact, exact_probability), ("paper", labels._Paper, paper_probability)):
            model, chance = cls(inst.rules, p_min), labels.ChanceCount(inst.rules, p_min)
            for route in routes[:: max(1, len(routes) // 200)]:
                states = _walk(inst, route, model)
                if states is None:
                    assert prob(inst, route, ids=False) < p_min + 1e-9, (name, p_min, route)
                    continue
                stations = len(route) - 2
                for pos, j, axis, extra, nominal in states:
                    own, other, budget = model.chance_state(extra, axis)
                    bound = chance.bound(budget, j, own - slack, max(other, nominal) - slack)
                    assert bound <= stations - pos, (name, p_min, route, j)
                    plain = float(graph.stations_to_go(-1, [j], [nominal - slack])[0])
                    above += bound > plain
                    checked += 1
    assert checked > 0 or not routes
    assert above > 0 or not routes


def test_tables_and_their_plain_fallback_give_the_same_optimum(monkeypatch, data_dir):
    """Where the chance-aware tables would cost too much the solver falls back to the plain
    error-aware count bound: the same status, count and length either way (count-first, both
    models, three p_min, the 12 small instances and dataset 2 with scalar and per-station p),
    and the tables prune more in all."""
    from baselines import chance_bounds
    from uavgbs_env.loaders import contest_instance

    ds2 = contest_instance(2, data_dir)
    cases = [*INSTANCES, ds2, with_reliability(ds2, "beta:8,2", 0)]

    def run(plain: bool):
        with monkeypatch.context() as mp:
            if plain:
                mp.setattr(chance_bounds, "NS_PER_LEG_PASS", math.inf)
            return {(k, p_min, model): labels.solve(inst, p_min=p_min, prob_model=model)
                    for k, inst in enumerate(cases) for p_min in (0.8, 0.64, 0.512) for model in ("exact", "paper")}

    tables, plain = run(False), run(True)
    for case, a in tables.items():
        b = plain[case]
        assert (a.status, a.count) == (b.status, b.count), case
        assert (a.length is None and b.length is None) or abs(a.length - b.length) < 1e-6, case
    assert sum(a.stats["labels"] for a in tables.values()) < sum(b.stats["labels"] for b in plain.values())
