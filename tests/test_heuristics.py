"""Heuristic baselines against the exact label solver and the route checker."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.heuristics import (
    BeamChoice,
    RandomChoice,
    SlackChoice,
    beam_route,
    beam_search,
    failure_draws,
    fly_closed_loop,
    fly_route,
    greedy,
    greedy_choice,
    random_feasible,
    slack_greedy,
    start_state,
    to_go_greedy,
    to_go_length_greedy,
)
from baselines.labels import solve
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.probability import exact_probability
from uavgbs_env.route import simulate

HEURISTICS = {"greedy": greedy, "slack_greedy": slack_greedy, "to_go_greedy": to_go_greedy,
              "to_go_length_greedy": to_go_length_greedy, "random": random_feasible,
              "beam4": lambda i: beam_search(i, 4), "beam32": lambda i: beam_search(i, 32)}


@pytest.fixture(scope="module")
def generated():
    # small boxes keep small instances feasible; (80, 80 km, seed 3) has no route at all
    specs = [(30, 40e3, 0), (30, 40e3, 1), (40, 50e3, 1), (40, 50e3, 3), (60, 60e3, 1), (60, 60e3, 3),
             (80, 80e3, 1), (80, 80e3, 3), (200, 100e3, 4), (300, 100e3, 6)]
    insts = [generate(config=GeneratorConfig(n_stations=n, box=(L, L, L / 10)), seed=s) for n, L, s in specs]
    out = [(i, solve(i)) for i in insts]
    assert sum(o.status == "infeasible" for _, o in out) == 1
    return out


@pytest.mark.parametrize("name", sorted(HEURISTICS))
def test_heuristics_never_beat_the_optimum(generated, name):
    found = 0
    for inst, opt in generated:
        plan = HEURISTICS[name](inst)
        if opt.status == "infeasible":
            assert plan.status == "no_route"  # a heuristic proves nothing: it found no route
            continue
        if plan.status == "no_route":
            assert plan.route == [] and plan.stats["reason"].startswith("dead end")
            continue
        found += 1
        assert plan.status == "feasible" and plan.method
        tr = simulate(inst, plan.route)
        assert tr.feasible and tr.count == plan.count
        assert abs(tr.length - plan.length) < 1e-6
        # lexicographic: never fewer stations; at equal count never shorter
        assert (plan.count, plan.length) >= (opt.count, opt.length - 1e-6)
    if name.startswith("beam32"):
        assert found == sum(o.status == "optimal" for _, o in generated)


def test_greedy_rule_by_hand(generated):
    inst, _ = generated[-2]
    rules = inst.rules
    s = start_state(inst)
    for _ in range(inst.n):
        j = greedy_choice(inst, s)
        feas = np.flatnonzero(rules.next_mask(s.node, s.v, s.h, s.mask(inst.n)))
        if j is None:
            assert feas.size == 0
            break
        if rules.next_mask(s.node, s.v, s.h, s.mask(inst.n))[inst.dest]:
            assert j == inst.dest
        else:
            stations = [k for k in feas if k != inst.dest]
            assert inst.dist[j, inst.dest] == min(inst.dist[k, inst.dest] for k in stations)
        from baselines.heuristics import advance

        s = advance(inst, s, j)
        if j == inst.dest:
            break


def test_beam_width_monotone_enough_and_exact_on_small(generated):
    """A wide beam finds the optimum on small instances; width 1 is still a valid route."""
    for inst, opt in generated[:6]:
        if opt.status != "optimal":
            continue
        wide = beam_search(inst, 256)
        assert (wide.count, round(wide.length, 6)) == (opt.count, round(opt.length, 6))
        narrow = beam_search(inst, 1)
        if narrow.found:
            assert (narrow.count, narrow.length) >= (wide.count, wide.length - 1e-6)


def test_random_feasible_is_random_and_valid(generated):
    inst, _ = generated[0]
    plans = [random_feasible(inst, seed=s) for s in range(20)]
    routes = {tuple(p.route or p.stats["partial_route"]) for p in plans}
    assert len(routes) > 1
    for p in plans:
        if p.found:
            assert simulate(inst, p.route).feasible
    with pytest.raises(ValueError):
        beam_search(inst, 0)


def test_contest_greedy_and_beam(ds1, ds2):
    """Issue 5: greedy reaches the optimal count, 7.1 % / 2.1 % longer than the optimum
    on ds1 / ds2 (measured: 7.12 % and 2.05 %); a width-64 beam reaches the optimum count
    within 0.01 %."""
    for inst, gap in ((ds1, 7.12), (ds2, 2.05)):
        opt = solve(inst)
        g = greedy(inst)
        assert g.count == opt.count
        assert abs(100 * (g.length / opt.length - 1) - gap) < 0.01
        b = beam_search(inst, 64)
        assert b.count == opt.count and b.length <= opt.length * 1.0001


def test_contest_random_rate(ds1):
    """The issue's bar: a uniformly random feasible policy reaches B in about 10 % of ds1 episodes."""
    ok = sum(random_feasible(ds1, seed=s).found for s in range(400))
    assert 0.06 < ok / 400 < 0.15


def test_closed_loop_without_failures_equals_open_loop(generated):
    for inst, _opt in generated[:8]:
        for rule, plan in ((greedy_choice, greedy(inst)), (SlackChoice(), slack_greedy(inst)),
                           (BeamChoice(16), beam_search(inst, 16))):
            ep = fly_closed_loop(inst, rule, None)
            assert ep.success == plan.found
            if plan.found:
                assert ep.route == plan.route and abs(ep.length - plan.length) < 1e-6


def test_fixed_route_under_failures_matches_exact_probability(ds1):
    """Flying the optimum under common random failure draws: the success rate estimates
    the route's exact probability (independent evaluator), within a 4-sigma band."""
    opt = solve(ds1)
    u = failure_draws(ds1, 3000, seed=7)
    ok = np.array([fly_route(ds1, opt.route, u[e]).success for e in range(len(u))])
    p = exact_probability(ds1, opt.route)
    sd = np.sqrt(p * (1 - p) / len(u))
    assert abs(ok.mean() - p) < 4 * sd


def test_closed_loop_under_failures_is_consistent(ds1):
    """Every closed-loop episode is a route the rules accept given its own failures, and
    the same draws give the same episode (common random numbers)."""
    u = failure_draws(ds1, 60, seed=3)
    for rule in (greedy_choice, SlackChoice(), BeamChoice(8), RandomChoice(5)):
        for e in range(len(u)):
            ep = fly_closed_loop(ds1, rule, u[e])
            tr = simulate(ds1, ep.route, failed=ep.failed)
            assert tr.length == pytest.approx(ep.length)
            if ep.success:
                assert tr.feasible
            else:
                # a dead end: every arrival held, and no feasible next node from where it stopped
                assert not tr.complete and all(r.ok for r in tr.legs)
                idx = ds1.indices_of(ep.route)
                visited = np.zeros(ds1.n, dtype=bool)
                visited[idx] = True
                last = tr.legs[-1] if tr.legs else None
                v, h = (last.v_after, last.h_after) if last else (0.0, 0.0)
                assert not ds1.rules.next_mask(idx[-1], v, h, visited).any()
            for f in ep.failed:
                assert u[e][ds1.index_of(f)] >= ds1.params.p
        if not isinstance(rule, RandomChoice):
            again = [fly_closed_loop(ds1, rule, u[e]) for e in range(5)]
            assert [a.route for a in again] == [fly_closed_loop(ds1, rule, u[e]).route for e in range(5)]


def test_beam_route_from_a_mid_state(generated):
    """Re-planning from an intermediate state returns a route extending that state."""
    inst, opt = generated[6]
    assert opt.status == "optimal"
    from baselines.heuristics import advance

    s = advance(inst, start_state(inst), inst.index_of(opt.route[1]))
    r = beam_route(inst, s, 32)
    assert r is not None and r[:2] == list(s.route) and r[-1] == inst.dest
    assert simulate(inst, r, ids=False).feasible


def test_to_go_greedy_reaches_the_optimal_count_on_the_contest_data(ds1, ds2):
    """Measured: dataset 1 at 8 stations (+4.1 % length), dataset 2 exactly the optimum."""
    for inst in (ds1, ds2):
        p, opt = to_go_greedy(inst), solve(inst)
        assert p.found and p.count == opt.count and p.length >= opt.length - 1e-6
        assert simulate(inst, p.route).feasible
