"""The exact label solver against the published reference points and brute force."""

from __future__ import annotations

import functools

import pytest
from reference_instances import revisit_instance, small_instance

from baselines.bruteforce import enumerate_routes, exact_probability_bruteforce, paper_probability_bruteforce
from baselines.labels import hop_lower_bounds, solve
from uavgbs_env.route import simulate

QUERIES = [("count-first", None, "exact"), ("length-first", None, "exact")] + [
    (order, p, model) for order in ("count-first", "length-first") for p in (1.0, 0.8, 0.64)
    for model in ("exact", "paper")]


class AllRoutes:
    """Every elementary feasible route of an instance, and the lexicographic optimum of any
    query found by scanning them all (probabilities by enumerating failure patterns)."""

    def __init__(self, inst, max_routes: int = 60_000):
        self.inst = inst
        self.routes = []
        d = inst.dist
        for r in enumerate_routes(inst, max_routes=max_routes):
            # every node between A and B is a station; length summed leg by leg like simulate()
            length = 0.0
            for i, j in zip(r, r[1:]):
                length += float(d[i, j])
            self.routes.append((len(r) - 2, length, tuple(r)))

    @functools.cache  # noqa: B019 - one oracle per test instance, kept for the session on purpose
    def prob(self, route: tuple, model: str) -> float:
        f = exact_probability_bruteforce if model == "exact" else paper_probability_bruteforce
        return f(self.inst, list(route))

    def optimum(self, order: str, p_min, model: str):
        key = (lambda t: (t[0], t[1])) if order == "count-first" else (lambda t: (t[1], t[0]))
        for count, length, route in sorted(self.routes, key=key):
            if p_min is None or self.prob(route, model) >= p_min - 1e-12:
                return count, length
        return None


def _small_cases(n_generated: int = 40, n_revisit: int = 12):
    """Generated 12-18 station instances (both feasible and infeasible ones) small enough to
    enumerate, plus instances whose relaxed optimum revisits a station."""
    cases, seed = [], 0
    while len(cases) < n_generated:
        inst = small_instance(seed)
        seed += 1
        try:
            cases.append(AllRoutes(inst))
        except RuntimeError:  # too many routes to enumerate in a test
            continue
    seed, revisits = 0, 0
    while revisits < n_revisit:
        inst = revisit_instance(seed, extra=5)
        seed += 1
        if solve(inst).stats["dssr_iterations"] > 1:
            cases.append(AllRoutes(inst))
            revisits += 1
    return cases


@pytest.fixture(scope="module")
def cases():
    return _small_cases()


def test_reference_points_ds1(ds1):
    plan = solve(ds1)
    assert plan.status == "optimal"
    assert plan.count == 8
    assert plan.length == pytest.approx(104861.07, abs=0.01)
    assert plan.route == [0, 503, 294, 91, 607, 540, 250, 340, 277, 612]
    trace = simulate(ds1, plan.route)
    assert trace.feasible and trace.length == pytest.approx(plan.length, rel=1e-12)


def test_reference_points_ds2(ds2):
    plan = solve(ds2)
    assert plan.status == "optimal"
    assert plan.count == 12
    assert plan.length == pytest.approx(109342.28, abs=0.01)
    assert plan.route == [0, 163, 114, 8, 309, 305, 123, 45, 160, 92, 93, 61, 292, 326]
    assert simulate(ds2, plan.route).feasible


@pytest.mark.slow  # the brute-force family (a 30-40 s fixture): run by `pytest -m slow` (.ci/run)
def test_brute_force_family_is_meaningful(cases):
    """The comparison below exercises what it should: feasible and infeasible instances,
    binding chance constraints, the two models disagreeing, and revisits."""
    assert len(cases) >= 50
    feasible = [c for c in cases if c.routes]
    assert len(feasible) >= 30 and len(cases) - len(feasible) >= 3
    binds = sum(c.optimum("count-first", 1.0, "exact") != c.optimum("count-first", None, "exact") for c in feasible)
    assert binds >= 10
    revisits = [c for c in cases if c.inst.name.startswith("revisit")]
    assert len(revisits) >= 10


@pytest.mark.slow  # the brute-force family (a 30-40 s fixture): run by `pytest -m slow` (.ci/run)
@pytest.mark.parametrize("order,p_min,model", QUERIES)
def test_solver_equals_brute_force(cases, order, p_min, model):
    for case in cases:
        expected = case.optimum(order, p_min, model)
        plan = solve(case.inst, order=order, p_min=p_min, prob_model=model)
        where = f"{case.inst.name} {order} p_min={p_min} {model}"
        if expected is None:
            assert plan.status == "infeasible", where
            continue
        assert plan.status == "optimal", where
        assert plan.count == expected[0], where
        assert plan.length == pytest.approx(expected[1], rel=1e-9), where
        trace = simulate(case.inst, plan.route)
        assert trace.feasible and len(set(plan.route)) == len(plan.route), where
        prob = plan.success_probability if model == "exact" else plan.paper_probability
        if p_min is not None:
            assert prob >= p_min - 1e-12, where
            assert prob == pytest.approx(case.prob(tuple(case.inst.indices_of(plan.route)), model)), where


def test_revisits_are_excluded_not_hoped_away():
    """On the constructed instances the relaxation's walk revisits the V station; the solver
    must detect that, forbid it, and return an elementary optimum or prove infeasibility."""
    statuses = set()
    for seed in range(60):
        inst = revisit_instance(seed, extra=5)
        plan = solve(inst)
        if plan.stats["dssr_iterations"] > 1:
            assert plan.stats["critical"], inst.name
            statuses.add(plan.status)
            if plan.found:
                assert len(set(plan.route)) == len(plan.route)
    assert statuses == {"optimal", "infeasible"}


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
def test_hop_bounds_are_lower_bounds(cases):
    for case in cases[:20]:
        hop = hop_lower_bounds(case.inst.rules)
        start = case.inst.start
        for count, _, _ in case.routes:
            assert hop[start] <= count


def test_chance_constrained_contest_levels(ds1, ds2):
    """Every p_min level on the contest data: feasible, re-simulated, probability honoured,
    and count-first optimal counts never decrease as p_min grows."""
    for inst in (ds1, ds2):
        for model in ("exact", "paper"):
            last = 0
            for p_min in (0.512, 0.64, 0.8, 1.0):
                plan = solve(inst, p_min=p_min, prob_model=model)
                assert plan.status == "optimal"
                prob = plan.success_probability if model == "exact" else plan.paper_probability
                assert prob >= p_min - 1e-12
                assert plan.paper_probability >= plan.success_probability - 1e-12
                assert plan.count >= last
                last = plan.count


def test_length_first_is_never_longer(ds1, ds2):
    for inst in (ds1, ds2):
        a, b = solve(inst), solve(inst, order="length-first")
        assert b.length <= a.length + 1e-9 and b.count >= a.count


def test_bad_arguments(ds2):
    with pytest.raises(ValueError, match="order"):
        solve(ds2, order="fastest")
    with pytest.raises(ValueError, match="probability model"):
        solve(ds2, p_min=0.8, prob_model="bayes")
    with pytest.raises(ValueError, match="p_min"):
        solve(ds2, p_min=1.5)


def test_time_limit_status(ds1):
    plan = solve(ds1, p_min=0.8, time_limit=1e-9)  # 0 is refused now (issue 11: one check with the MILP)
    assert plan.status == "time_limit" and not plan.found
    with pytest.raises(ValueError, match="time_limit=0.0"):
        solve(ds1, p_min=0.8, time_limit=0.0)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
@pytest.mark.parametrize("p_min,model", [(None, "exact"), (0.8, "exact"), (0.64, "paper")])
def test_station_budget_equals_brute_force(cases, p_min, model):
    """``max_stations``: the shortest route with at most K stations (length-first), and the
    count-first optimum unchanged when K is at least its count."""
    checked = 0
    for case in cases[:30]:
        for K in range(0, 6):
            routes = [r for r in case.routes if r[0] <= K
                      and (p_min is None or case.prob(r[2], model) >= p_min - 1e-12)]
            plan = solve(case.inst, order="length-first", p_min=p_min, prob_model=model, max_stations=K)
            if not routes:
                assert plan.status == "infeasible", (case.inst.name, K)
                continue
            best = min(routes, key=lambda r: (r[1], r[0]))
            assert plan.status == "optimal" and plan.count <= K, (case.inst.name, K)
            assert plan.length == pytest.approx(best[1], rel=1e-9), (case.inst.name, K)
            checked += 1
    assert checked >= 30


def test_station_budget_on_contest(ds2):
    free = solve(ds2, order="length-first", p_min=0.64)
    capped = solve(ds2, order="length-first", p_min=0.64, max_stations=free.count - 1)
    assert capped.status == "optimal" and capped.count <= free.count - 1 and capped.length >= free.length
    assert solve(ds2, max_stations=11).status == "infeasible"  # the optimum needs 12
    with pytest.raises(ValueError, match="max_stations"):
        solve(ds2, max_stations=-1)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
def test_optimal_continuation_equals_brute_force_from_every_prefix():
    """From the state a route prefix leaves (failures off), ``optimal_continuation`` gives
    the lexicographic optimum over every elementary route that starts with that prefix
    (brute force), or ``None`` exactly when there is none; from A it is the optimum."""
    import numpy as np

    from baselines.labels import optimal_continuation
    from uavgbs_env.flight import FlightState, advance

    checked = none = 0
    for seed in range(8):
        inst = small_instance(seed) if seed % 3 else revisit_instance(seed, extra=5)
        try:
            routes = enumerate_routes(inst, max_routes=60_000)
        except RuntimeError:
            continue
        rules = inst.rules
        opt = solve(inst)
        got = optimal_continuation(inst, inst.start, 0.0, 0.0, [inst.start])
        assert (got is None) == (not opt.found)
        if got is not None:
            assert [int(inst.ids[j]) for j in got] == opt.route
        # the brute-force optimum after every prefix: (stations, metres) still to fly
        best: dict[tuple, tuple[int, float]] = {}
        for r in routes:
            legs = [float(inst.dist[i, j]) for i, j in zip(r, r[1:])]
            for k in range(1, len(r)):
                rest = (len(r) - 1 - k, sum(legs[k - 1:]))
                key = tuple(r[:k])
                if rest < best.get(key, (inst.n + 1, 0.0)):
                    best[key] = rest
        rng = np.random.default_rng(seed)
        prefixes = sorted(best)
        prefixes = [prefixes[i] for i in rng.permutation(len(prefixes))[:60]]
        # and prefixes one random move longer, some of them dead ends
        for p in list(prefixes[:30]):
            s = FlightState.start(rules)
            for j in p[1:]:
                s, _ = advance(rules, s, j)
            js = rules.next_targets(s.node, s.v, s.h, s.mask(inst.n))
            js = js[js != inst.dest]
            if js.size:
                t, bad = advance(rules, s, int(rng.choice(js)))
                assert bad is None
                prefixes.append(t.route)
        for p in prefixes:
            s = FlightState.start(rules)
            for j in p[1:]:
                s, bad = advance(rules, s, j)
                assert bad is None
            got = optimal_continuation(inst, s.node, s.v, s.h, s.visited)
            want = best.get(tuple(p))
            if want is None:
                assert got is None, (seed, p, got)
                none += 1
                continue
            assert got is not None and got[0] == p[-1], (seed, p, got)
            length = float(sum(inst.dist[i, j] for i, j in zip(got, got[1:])))
            assert len(got) - 2 == want[0] and abs(length - want[1]) <= 1e-6 * max(1.0, want[1]), (seed, p, got, want)
            checked += 1
    assert checked >= 200 and none >= 5, (checked, none)


def test_optimum_choice_flies_the_optimum_and_recovers_off_its_plan(ds1):
    """``OptimumChoice`` flies the optimum with one solve; after a detour it re-solves once
    and flies the optimum from there; where every continuation is lost it returns None."""
    from baselines.heuristics import OptimumChoice, route_from
    from baselines.labels import optimal_continuation
    from uavgbs_env.flight import FlightState, advance

    rule = OptimumChoice()
    route, _ = route_from(ds1, rule)
    assert [int(ds1.ids[j]) for j in route] == solve(ds1).route and rule.solves == 1
    rules = ds1.rules
    s = FlightState.start(rules)
    s, _ = advance(rules, s, route[1])
    detour = [int(j) for j in rules.next_targets(s.node, s.v, s.h, s.mask(ds1.n)) if j not in route][0]
    s, bad = advance(rules, s, detour)
    assert bad is None
    rule = OptimumChoice()
    tail, _ = route_from(ds1, rule, s)
    want = optimal_continuation(ds1, s.node, s.v, s.h, s.visited)
    assert tail[len(s.route) - 1:] == want and rule.solves == 1
