"""The stations-to-go bound of the leg graph (``LegGraph.to_go_tables``): a lower bound on
the stations still needed from a post-correction state, checked against the exact label
solver from A and against a forward brute force over the relaxed states (rule 5 ignored but
for flying straight back), and its compiled levels (``uavgbs_env.gridgraph.to_go_levels``)
against the numpy path."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.labels import solve
from uavgbs_env import gridgraph
from uavgbs_env.distribution import FAILURE_HEAVY, InstanceDistribution
from uavgbs_env.generator import generate
from uavgbs_env.leggraph import TO_GO_LEVELS, LegGraph, to_go_counts
from uavgbs_env.params import PRESETS


def test_contest_datasets_bound_is_the_optimum(ds1, ds2):
    for inst, count in ((ds1, 8), (ds2, 12)):
        g = inst.rules.graph
        assert g.stations_lower_bound() == count == solve(inst).count
        best, via, second = g.to_go_tables()
        for t in (best, second):
            assert t.shape == (inst.n, TO_GO_LEVELS + 1)
            assert np.all(t[:, 1:] >= t[:, :-1])  # more stations allowed: a larger admissible error
            assert np.all(t[inst.dest] == np.inf)
        assert np.all(second <= best)
        for safe in (False, True):  # every leg's own thresholds grow with the level: the compiled
            legs = g.to_go_thresholds(g.sources, g.indices, safe=safe)  # reader stops at the first >= e
            assert np.all(legs[:, 1:] >= legs[:, :-1])


@pytest.mark.parametrize("preset", ["ds1", "ds2"])
def test_bound_never_exceeds_the_optimum(preset):
    equal = total = 0
    for seed in range(25):
        inst = generate(80, seed, PRESETS[preset], density="generator")
        lb = inst.rules.graph.stations_lower_bound()
        opt = solve(inst)
        if not opt.found:
            continue  # an unreachable B may still have a relaxed route (rule 5 relaxed)
        total += 1
        assert lb <= opt.count, (seed, lb, opt.count)
        equal += lb == opt.count
    assert total >= 10 and equal >= 0.8 * total, (equal, total)  # measured: every one equal


def _brute_to_go(inst, i: int, j: int, e: float, depth: int, safe: bool = False) -> float:
    """Forward search over the relaxed states (rule 5 ignored but for flying straight back
    to the station one came from): the least error per (node, previous node) and depth
    dominates (every condition is monotone in it). ``safe``: never to a problem station."""
    r = inst.rules
    n = inst.n
    dist = inst.dist
    frontier = {(i, j): e}
    for d in range(depth + 1):
        nxt: dict[tuple[int, int], float] = {}
        for (prev, k), ek in frontier.items():
            u = 1 if r.corr_axis[k] == 0 else 0  # the axis k leaves uncorrected
            for m in range(n):
                if m in (k, prev) or not r.target[m] or (safe and inst.problem[m] and m != inst.dest):
                    continue
                gm = r.delta * dist[k, m]
                arr = [0.0, 0.0]
                arr[u], arr[1 - u] = ek + gm, gm
                if arr[0] > r.lim_v[m] or arr[1] > r.lim_h[m]:
                    continue
                if m == inst.dest:
                    return float(d)
                left = arr[1] if r.corr_axis[m] == 0 else arr[0]  # m corrects its axis
                if left < nxt.get((k, m), np.inf):
                    nxt[(k, m)] = left
        frontier = nxt
    return np.inf


@pytest.mark.parametrize("safe", [False, True])
def test_to_go_equals_a_forward_brute_force(safe):
    rng = np.random.default_rng(0)
    checked = 0
    for seed in range(6):
        inst = generate(14, seed, PRESETS["ds1"])
        g = inst.rules.graph
        for _ in range(25):
            leg = int(rng.integers(g.n_legs))
            i, j = int(g.sources[leg]), int(g.indices[leg])
            if not inst.is_station[j]:
                continue
            tau = g.to_go_thresholds(i, [j], safe=safe)[0]
            # probe just below / above the thresholds and at random errors
            finite = tau[np.isfinite(tau) & (tau >= 0)]
            probes = list(rng.uniform(0, 30, 2)) + [max(0.0, float(t) - 1e-6) for t in finite[:2]] + \
                [float(t) + 1e-6 for t in finite[:2]]
            for e in probes:
                n_go, dead = to_go_counts(tau[None, :], np.array([e]))
                got = np.inf if dead[0] else float(n_go[0])
                want = _brute_to_go(inst, i, j, e, depth=inst.n, safe=safe)
                assert got == want, (seed, i, j, e, got, want)
                checked += 1
    assert checked > 100


def test_two_cycle_elimination_finds_the_long_missions_counts():
    """Held-out long missions of benchmarks/bench_generalist.py (seeds 940 012, 940 065) on
    which the bound without 2-cycle elimination (rule 5 wholly relaxed: a route could shed
    its error flying back and forth between a V and an H station) sent ``to_go_length_greedy``
    into a dead end (measured before the elimination: both dead-ended): with it, the greedy
    reaches B at the optimal count, and the elimination binds (some leg's thresholds lie
    below its target's best)."""
    from baselines.heuristics import to_go_length_greedy
    from uavgbs_env.distribution import InstanceDistribution

    dist = InstanceDistribution(families=("long",))
    for seed in (940_012, 940_065):
        inst = dist.sample(np.random.default_rng(seed), name=f"held-out:{seed}")
        opt = solve(inst)
        plan = to_go_length_greedy(inst)
        assert opt.found and plan.found and plan.count == opt.count, (seed, plan.count, opt.count)
        g = inst.rules.graph
        best, via, second = g.to_go_tables()
        assert g.stations_lower_bound() <= opt.count
        legs = g.to_go_thresholds(g.sources, g.indices)
        assert np.all(legs <= best[g.indices]) and np.any(legs < best[g.indices])


def test_env_features_are_the_bound(ds1, ds2):
    """The observation's to_go / to_go_excess / dead_end columns against the float64 bound
    on the true state (float32 thresholds may differ at an exact tie: measured none here),
    and its to_go_length / to_go_length_excess against the float64 relaxation."""
    import gymnasium as gym

    from uavgbs_env.env import FEATURE_NAMES, TO_GO_EXCESS_CAP
    from uavgbs_env.rules import V_AXIS

    col = {k: FEATURE_NAMES.index(k) for k in ("to_go", "to_go_excess", "dead_end", "to_go_length",
                                                "to_go_length_excess", "safe_to_go", "safe_dead_end")}
    rng = np.random.default_rng(1)
    checked = mismatched = lengths = len_off = 0
    for inst in (ds1, ds2):
        env = gym.make("UAVGBS-v0", instance=inst, max_candidates=16, observation="compact")
        g, r = inst.rules.graph, inst.rules
        legs = env.unwrapped._s.legs_needed
        for ep in range(20):
            obs, _ = env.reset(seed=ep)
            done = False
            while not done:
                u = env.unwrapped
                k = int(obs["candidate_mask"].sum())
                cand = obs["candidates"][:k]
                va, ha = r.leg(u.current, cand, u.v, u.h)
                left = np.where(r.corr_axis[cand] == V_AXIS, ha, va)
                want = np.minimum(g.stations_to_go(u.current, cand, left), TO_GO_LEVELS)
                feats = obs["candidate_features"][:k]
                got = np.rint(feats[:, col["to_go"]] * legs)
                dead = ~np.isfinite(g.stations_to_go(u.current, cand, left))
                checked += k
                mismatched += int(np.sum((got != want) | (feats[:, col["dead_end"]] != dead)))
                excess = np.minimum(want - want.min(), TO_GO_EXCESS_CAP) if k else want
                mismatched += int(np.sum(feats[:, col["to_go_excess"]] != excess.astype(np.float32)))
                ts = g.to_go_thresholds(u.current, cand, safe=True)
                s_go, s_dead = to_go_counts(ts, left)
                mismatched += int(np.sum(np.rint(feats[:, col["safe_to_go"]] * legs) != s_go))
                mismatched += int(np.sum(feats[:, col["safe_dead_end"]] != s_dead))
                # the relaxed completion (float64 reader of the same grid) and its excess
                ab = inst.distance(inst.start, inst.dest)
                est = (inst.distances(u.current, cand) + g.length_to_go_at(cand, left)) / ab
                got_len = feats[:, col["to_go_length"]]
                lengths += k
                len_off += int(np.sum(~np.isclose(got_len, np.minimum(est, 4.0), rtol=1e-5, atol=1e-6)))
                if k:
                    best = est[want == want.min()].min()
                    pct = np.where(np.isfinite(est - best), 100 * (est - best), np.inf)
                    x = np.clip(np.where(np.isfinite(pct), np.sign(pct) * np.log2(1 + 100 * np.abs(pct)), 10.0), -10, 10)
                    len_off += int(np.sum(~np.isclose(feats[:, col["to_go_length_excess"]], x, atol=1e-3)))
                a = int(cand[rng.integers(k)]) if k else 0
                obs, _, term, trunc, _ = env.step(a)
                done = term or trunc
    assert checked > 1000 and mismatched == 0, (checked, mismatched)
    # float32 errors may land on the other side of a grid point: measured 0 of this many
    assert lengths == checked and len_off <= 0.002 * lengths, (lengths, len_off)


def _states_on(inst, plan):
    """(node, error left on the other axis, stations after it, metres after it) at each station
    of ``plan``'s route, flown through the flight model."""
    from baselines.heuristics import advance, start_state

    route = [inst.index_of(i) for i in plan.route]
    s = start_state(inst)
    out = []
    for j in route[1:]:
        s = advance(inst, s, j)
        if j != inst.dest:
            out.append([j, max(s.v, s.h), s.stations, s.length])
    for row in out:
        row[2], row[3] = plan.count - row[2], plan.length - row[3]
    return out


def test_length_to_go_is_a_lexicographic_lower_bound(ds1, ds2):
    """At every station of the exact optimum's route, the relaxation's (stations, metres) to B
    is lexicographically no larger than what the optimum still flies from there."""
    insts = [ds1, ds2] + [generate(80, seed, PRESETS[p], density="generator") for p in ("ds1", "ds2")
                          for seed in range(12)]
    checked = same_count = 0
    for inst in insts:
        opt = solve(inst)
        if not opt.found:
            continue
        g = inst.rules.graph
        length, count, step = g.length_to_go()
        assert length.shape == count.shape == (inst.n, 16) and np.all(step > 0)
        assert length[inst.dest].tolist() == [0.0] * 16
        # a smaller error on the grid never needs more: monotone along each row
        fin = np.isfinite(length)
        assert np.all(fin[:, :-1] | ~fin[:, 1:])
        for j, e, st, metres in _states_on(inst, opt):
            b = int(np.clip(np.floor(e / step[j]), 0, 15))
            c, lg = int(count[j, b]), float(length[j, b])
            assert float(g.length_to_go_at([j], [e])[0]) == lg
            assert c >= 0 and (c < st or (c == st and lg <= metres + 1e-3)), (j, e, c, st, lg, metres)
            checked += 1
            same_count += c == st
    assert checked > 100 and same_count >= 0.9 * checked, (checked, same_count)


def test_to_go_length_greedy_on_the_contest_data(ds1, ds2):
    """The relaxation flown greedily: the exact optimum on both datasets (measured), never
    fewer stations than the optimum, every route re-checked by make_plan."""
    from baselines.heuristics import to_go_greedy, to_go_length_greedy

    for inst in (ds1, ds2):
        p, opt, plain = to_go_length_greedy(inst), solve(inst), to_go_greedy(inst)
        assert p.status == "feasible" and p.count == opt.count
        assert p.length <= plain.length + 1e-6
        assert p.length == pytest.approx(opt.length, rel=1e-9)


def _fly_rule(inst, rule, u):
    from baselines.heuristics import fly_closed_loop

    return fly_closed_loop(inst, rule, u)


def test_robust_relaxation_tables(ds2):
    """LegGraph.robust_length_to_go: after a success never longer than after a failure
    (the failure's residual only removes legs), equal where a station cannot fail; a cap
    above every limit leaves no leg out of a failed problem station (the residual is
    charged: removing it fails this); with p = 1 nothing is charged (success = failure)."""
    from dataclasses import replace

    g = ds2.rules.graph
    fail, succ, step = g.robust_length_to_go()
    assert fail.shape == succ.shape == (ds2.n, 64) and step.shape == (ds2.n,)
    assert np.all(succ <= fail) and fail[ds2.dest].max() == 0.0
    safe = ~ds2.problem.astype(bool)
    assert np.array_equal(succ[safe], fail[safe])
    prob = np.flatnonzero(ds2.problem)
    assert np.isfinite(fail[prob]).any() and np.any(succ[prob] < fail[prob])

    def variant(**kw):
        return ds2.with_params(replace(ds2.params, **kw))

    huge = variant(cap=1e6).rules.graph.robust_length_to_go()
    assert np.all(np.isinf(huge[0][prob])) and np.isfinite(huge[1][prob]).any()
    sure = variant(p=1.0).rules.graph.robust_length_to_go()
    assert np.array_equal(sure[0], sure[1])


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_robust_length_greedy_on_the_contest_data(ds1, ds2):
    """The failure-aware heuristic under 1000 failure episodes (common random numbers, seed
    0): success >= 0.99 with a mean length below the best fixed route with P = 1 on both
    datasets (measured: 1.000 / 104 331 m and 0.998 / 151 887 m), where to_go_length_greedy
    loses about half of dataset 2's missions (measured: 153 of 300 reach B); and flown with
    *every* problem correction failing it still reaches B (its plan survives the worst case)."""
    from baselines.heuristics import RobustLengthChoice, ToGoLengthChoice, failure_draws

    for inst, fixed_p1 in ((ds1, 104_864.38), (ds2, 161_650.41)):
        u = failure_draws(inst, 1000, 0)
        eps = [_fly_rule(inst, RobustLengthChoice(), u[e]) for e in range(1000)]
        ok = [e for e in eps if e.success]
        assert len(ok) >= 990 and np.mean([e.length for e in ok]) < fixed_p1, (len(ok), np.mean([e.length for e in ok]))
        worst = _fly_rule(inst, RobustLengthChoice(), np.ones(inst.n))
        assert worst.success and len(worst.failed) > 0, worst
    base = [_fly_rule(ds2, ToGoLengthChoice(), u[e]).success for e in range(300)]
    assert np.mean(base) < 0.6


def test_robust_columns_are_the_heuristic(ds2):
    """The env's robust_length columns (failures on) are the heuristic's float64 estimate
    on float32 copies, their argmin is its choice, and they are 0 with failures off."""
    from baselines.heuristics import RobustLengthChoice
    from uavgbs_env.env import FEATURE_NAMES, UAVGBSEnv

    k28, k29 = FEATURE_NAMES.index("robust_length"), FEATURE_NAMES.index("robust_length_excess")
    rule = RobustLengthChoice()
    env = UAVGBSEnv(instance=ds2, failures=True, observation="compact", max_candidates=64)
    rules, g = ds2.rules, ds2.rules.graph
    checked = 0
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            s = env.flight_state()
            m = obs["candidate_mask"].astype(bool)
            js = obs["candidates"][m]
            f = obs["candidate_features"][m]
            vo, ho = rules.correct_batch(js, *rules.leg(s.node, js, s.v, s.h))
            left = np.maximum(vo, ho)
            ref = g.robust_length_at(js, left, ds2.distances(s.node, js)) / env.unwrapped._s.ab
            ref[~np.isfinite(g.stations_to_go(s.node, js, left))] = np.inf  # proven dead ends: capped, as the heuristic skips them
            fin = np.isfinite(ref) & (ref < 4)
            assert np.allclose(f[fin, k28], ref[fin], rtol=1e-5, atol=1e-6)
            assert np.all(f[~np.isfinite(ref), k28] == 4.0)
            j = rule(ds2, s)
            if j is not None and j != ds2.dest and np.isfinite(ref).any():
                assert f[js == j, k29][0] == f[:, k29].min() == 0.0
                checked += 1
            if j is None or not np.any(js == j):
                break
            obs, _, term, trunc, _ = env.step(int(j))
            done = term or trunc
    assert checked > 20
    off = UAVGBSEnv(instance=ds2, failures=False, observation="compact")
    obs, _ = off.reset(seed=0)
    assert not obs["candidate_features"][:, k28:k29 + 1].any()


@pytest.mark.skipif(not gridgraph.ENABLED, reason="numba not installed (or UAVGBS_NUMBA=0)")
def test_compiled_to_go_tables_are_the_numpy_path(monkeypatch, ds1, ds2):
    """``to_go_tables`` (all legs and safe, the env's 32 levels, fewer than the levels found,
    none, and more than ever settle) compiled and numpy, bit for bit, on the contest data and
    drawn instances (the training distribution and the failure-heavy one)."""
    drawn = [d.sample(np.random.default_rng([7, j])) for j, d in enumerate([InstanceDistribution()] * 6 + [FAILURE_HEAVY] * 2)]
    for inst in [ds1, ds2, *drawn]:
        out = {}
        for on in (False, True):
            monkeypatch.setattr(gridgraph, "ENABLED", on)
            g = LegGraph(inst.rules)
            out[on] = [a for safe in (False, True) for lv in (TO_GO_LEVELS, 2, 0, 400) for a in g.to_go_tables(lv, safe)]
        for a, b in zip(out[False], out[True], strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), inst.name
        assert any(np.isfinite(a).any() and not np.array_equal(a[:, 0], a[:, -1]) for a in out[True][::3]), inst.name


def test_leg_thresholds_grow_with_the_level_on_drawn_instances():
    """The compiled stations-to-go reader stops at a leg's first threshold >= e, which is exact
    only if every leg's thresholds grow with the level: on instances of every family of the
    training distribution and the failure-heavy one (the contest datasets: the test above)."""
    rng = np.random.default_rng(11)
    for dist in (InstanceDistribution(), FAILURE_HEAVY):
        for _ in range(4):
            g = dist.sample_routable(rng).rules.graph
            for safe in (False, True):
                legs = g.to_go_thresholds(g.sources, g.indices, safe=safe)
                assert np.all(legs[:, 1:] >= legs[:, :-1])
