"""The adaptive (closed-loop) optimum against an independent backward induction over full
histories, the best fixed routes, Monte Carlo in the env, JSON and the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from reference_instances import brute_force_adaptive

from baselines.adaptive import (
    AdaptivePolicy,
    PolicyError,
    Search,
    adaptive_vs_fixed_table,
    best_fixed_route,
    evaluate_policy,
    monte_carlo_policy,
    solve_adaptive,
    to_policy,
)
from baselines.bruteforce import enumerate_routes, exact_probability_bruteforce
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.params import get_preset
from uavgbs_env.probability import wilson_interval
from uavgbs_env.route import simulate


# -- the reference: backward induction over full histories (reference_instances.brute_force_adaptive)
def fixed_by_k(inst) -> dict[int, tuple[float, float]]:
    """Best fixed route per budget by brute force: {K: (max P, shortest length at that P)}."""
    rows = []
    for rt in enumerate_routes(inst):
        tr = simulate(inst, rt, ids=False)
        rows.append((tr.count, exact_probability_bruteforce(inst, rt), tr.length))
    out = {}
    for K in range(inst.n_stations + 1):
        ok = [(P, L) for c, P, L in rows if c <= K]
        if ok:
            pmax = max(P for P, _ in ok)
            out[K] = (pmax, min(L for P, L in ok if P >= pmax - 1e-12))
    return out


def make(preset: str, cap: float, box, n: int, seed: int):
    params = get_preset(preset).with_overrides({"cap": cap})
    return generate(config=GeneratorConfig(n_stations=n, box=box, problem_ratio=0.5), seed=seed, params=params)


WIDE, TIGHT = (45000.0, 20000.0, 3000.0), (35000.0, 15000.0, 3000.0)
# chosen by a scan: adaptivity beats every fixed route on most of them, and on most the
# relaxation without visited sets revisits stations (so the DSSR rounds are exercised)
CASES = [("ds1", 5, WIDE, 8, 24), ("ds1", 5, WIDE, 10, 4), ("ds1", 15, TIGHT, 8, 0), ("ds1", 15, TIGHT, 9, 4),
         ("ds1", 15, TIGHT, 10, 19), ("ds2", 10, TIGHT, 10, 8), ("ds2", 10, TIGHT, 10, 23), ("ds1", 15, TIGHT, 9, 20)]


@pytest.fixture(scope="module")
def solved():
    """Every case at every budget: (instance, K, result, brute force, fixed optimum)."""
    out = []
    for case in CASES:
        inst = make(*case)
        fixed = fixed_by_k(inst)
        for K in range(inst.n_stations + 1):
            out.append((case, inst, K, solve_adaptive(inst, budget=K), brute_force_adaptive(inst, K), fixed.get(K)))
    return out


@pytest.mark.slow
def test_equals_backward_induction_over_histories(solved):
    for case, _inst, K, res, (P, L, LS), _ in solved:
        got = res.success_probability
        assert got == pytest.approx(P, abs=1e-9), (case, K)
        assert res.expected_length == pytest.approx(L, rel=1e-9, abs=1e-6), (case, K)
        if P > 0:
            assert res.status == "optimal"
            assert res.expected_length_given_success == pytest.approx(LS / P, rel=1e-9), (case, K)
        else:
            assert res.status == "infeasible" and res.expected_length == 0.0


@pytest.mark.slow
def test_cases_exercise_dssr_and_adaptivity(solved):
    # the test above would be weak if no case needed a DSSR round or adaptivity never helped
    assert sum(res.stats["dssr_iterations"] > 1 for *_, res, _b, _f in solved) >= 10
    assert sum(f is not None and res.success_probability > f[0] + 1e-9 for *_, res, _b, f in solved) >= 10


@pytest.mark.slow
def test_never_below_best_fixed_route(solved):
    for case, _inst, K, res, _, fixed in solved:
        if fixed is None:
            continue
        assert res.success_probability >= fixed[0] - 1e-12, (case, K)
        if fixed[0] == pytest.approx(1.0):
            # a sure fixed route is itself a policy of probability 1
            assert res.expected_length <= fixed[1] + 1e-6, (case, K)


@pytest.mark.slow
def test_sure_success_needs_as_many_stations_as_a_fixed_route(solved):
    first_fixed, first_adaptive = {}, {}
    for case, _inst, K, res, _, fixed in solved:
        if fixed is not None and fixed[0] >= 1 - 1e-12:
            first_fixed.setdefault(case, K)
        if res.success_probability >= 1 - 1e-12:
            first_adaptive.setdefault(case, K)
    assert first_fixed == first_adaptive


@pytest.mark.slow
def test_policies_are_elementary_within_budget_and_rechecked(solved):
    for _case, inst, K, res, _, _ in solved:
        if res.policy is None:
            continue
        ev = evaluate_policy(inst, res.policy)  # raises on a revisit, a broken leg or an overrun
        assert ev.max_stations <= K and not ev.repeats
        assert ev.success_probability == pytest.approx(res.success_probability, abs=1e-12)
        for route, failed, leaf, _ in res.policy.leaves():
            assert len(set(route)) == len(route)
            tr = simulate(inst, route, failed=failed)
            if leaf.is_abort:
                assert tr.reason == "the route does not end at B" and tr.broken_at is None
            else:
                assert tr.feasible and tr.count <= K


def test_relaxation_without_visited_sets_would_cheat():
    # without DSSR the search's optimum revisits stations and overstates the value
    inst = make("ds1", 5, WIDE, 8, 24)
    K = 6
    s = Search(inst, {}, math.inf)
    e = s.value(inst.start, 0.0, 0.0, K, 0)
    ev = evaluate_policy(inst, to_policy(inst, s, e, K), allow_repeats=True)
    P, _, _ = brute_force_adaptive(inst, K)
    assert ev.repeats and e.P > P + 1e-9
    assert solve_adaptive(inst, budget=K).success_probability == pytest.approx(P, abs=1e-12)


def test_random_small_instances_match_backward_induction():
    n_checked = 0
    for seed in range(12):
        inst = generate(config=GeneratorConfig(n_stations=8 + seed % 3, box=WIDE, problem_ratio=0.5), seed=seed)
        for K in range(0, inst.n_stations + 1, 2):
            P, L, _ = brute_force_adaptive(inst, K)
            res = solve_adaptive(inst, budget=K)
            assert res.success_probability == pytest.approx(P, abs=1e-9), (seed, K)
            assert res.expected_length == pytest.approx(L, rel=1e-9, abs=1e-6), (seed, K)
            n_checked += P > 0
    assert n_checked >= 10


def test_p_min_is_the_smallest_sufficient_budget():
    inst = make("ds1", 15, TIGHT, 9, 4)
    values = [brute_force_adaptive(inst, K)[0] for K in range(inst.n_stations + 1)]
    for q in (0.5, 0.9, 0.95, 0.99, 1.0):
        res = solve_adaptive(inst, p_min=q)
        ok = [K for K, P in enumerate(values) if P >= q - 1e-12 and P > 0]
        if ok:
            assert res.status == "optimal" and res.budget == ok[0], q
            assert res.success_probability == pytest.approx(values[ok[0]], abs=1e-12)
            assert [lv["budget"] for lv in res.levels][-1] == ok[0]
        else:
            assert res.status == "infeasible"


def test_p_min_unreachable_is_infeasible():
    inst = make("ds1", 5, WIDE, 8, 24)
    top = max(brute_force_adaptive(inst, K)[0] for K in range(inst.n_stations + 1))
    assert top < 1
    res = solve_adaptive(inst, p_min=min(1.0, top + 0.01))
    assert res.status == "infeasible" and res.policy is None


def test_bad_arguments():
    inst = make("ds1", 5, WIDE, 8, 24)
    for kw in ({}, {"budget": 3, "p_min": 0.5}, {"budget": -1}, {"budget": 2.5}, {"p_min": 1.5},
               {"budget": True}):
        with pytest.raises(ValueError):
            solve_adaptive(inst, **kw)


def test_time_limit():
    inst = make("ds1", 15, TIGHT, 10, 19)
    res = solve_adaptive(inst, budget=10, time_limit=1e-9)
    assert res.status in ("time_limit", "optimal")  # tiny instances can finish before the first check


# -- the policy object ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def risky_case():
    inst = make("ds1", 15, TIGHT, 10, 4)
    res = solve_adaptive(inst, budget=6)
    assert 0.3 < res.success_probability < 1 and res.branches > 2
    return inst, res


def test_monte_carlo_with_rules_matches_value(risky_case):
    inst, res = risky_case
    est, mean_len = monte_carlo_policy(inst, res.policy, episodes=20_000, seed=1, confidence=0.999)
    assert res.success_probability in est
    # the mean length flown estimates E[L]: failed flights stop where the policy aborts
    assert mean_len == pytest.approx(res.expected_length, rel=0.02)


def test_monte_carlo_in_the_env_matches_value(risky_case):
    from uavgbs_env.env import UAVGBSEnv

    inst, res = risky_case
    env = UAVGBSEnv(instance=inst, failures=True)
    wins, lengths, episodes = 0, [], 4000
    for e in range(episodes):
        obs, info = env.reset(seed=e)
        while True:
            a = res.policy.act(info)
            if a is None:  # the policy aborts: B is out of reach on this branch
                break
            assert info["action_mask"][a]
            obs, rew, term, trunc, info = env.step(a)
            if term or trunc:
                break
        wins += bool(info["is_success"])
        lengths.append(info["length"])
    est = wilson_interval(wins, episodes, 0.999)
    assert res.success_probability in est
    assert np.mean(lengths) == pytest.approx(res.expected_length, rel=0.03)


def test_json_round_trip_and_acting(risky_case, tmp_path):
    inst, res = risky_case
    path = tmp_path / "policy.json"
    res.policy.save(path)
    back = AdaptivePolicy.load(path)
    assert back.to_dict() == res.policy.to_dict()
    ev = evaluate_policy(inst, back)
    assert ev.success_probability == pytest.approx(res.success_probability, abs=1e-12)
    assert ev.expected_length == pytest.approx(res.expected_length, rel=1e-12)
    for route, failed, leaf, _ in res.policy.leaves():
        for t in range(1, len(route)):
            fl = [f for f in failed if f in route[:t]]
            assert back.next_id(route[:t], fl) == route[t]
        if leaf.is_abort:
            assert back.next_id(route, failed) is None
    # the CLI's JSON carries the same tree
    assert AdaptivePolicy.from_dict(json.loads(json.dumps(res.to_dict()))["policy"]).to_dict() == back.to_dict()


def test_policy_errors(risky_case, tmp_path):
    inst, res = risky_case
    pol = res.policy
    first = pol.root.segment[0]
    other = next(int(x) for x in inst.ids if int(x) not in (first, pol.start_id))
    with pytest.raises(PolicyError, match="left the policy"):
        pol.next_id([pol.start_id, other])
    with pytest.raises(PolicyError, match="start at A"):
        pol.next_id([first])
    with pytest.raises(PolicyError):
        pol.act({"errors": (0, 0)})
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(PolicyError, match="not JSON"):
        AdaptivePolicy.load(bad)
    with pytest.raises(PolicyError, match="not an adaptive policy"):
        AdaptivePolicy.from_dict({"format": "x"})
    d = pol.to_dict()
    d["tree"]["segment"] = ["a"]
    with pytest.raises(PolicyError, match="integers"):
        AdaptivePolicy.from_dict(d)
    other_inst = make("ds1", 15, TIGHT, 9, 4)
    with pytest.raises(PolicyError, match="another instance"):
        evaluate_policy(other_inst, pol)


def test_evaluator_rejects_invalid_trees(risky_case):
    inst, res = risky_case
    d = res.policy.to_dict()
    tree = d["tree"]
    assert "success" in tree  # the root segment ends at a problem station
    # flying through that problem station without branching on its outcome
    flat = dict(d, tree={"segment": tree["segment"] + tree["success"]["segment"],
                         **{k: v for k, v in tree["success"].items() if k != "segment"}})
    with pytest.raises(PolicyError, match="without branching"):
        evaluate_policy(inst, AdaptivePolicy.from_dict(flat))
    with pytest.raises(PolicyError, match="more than 1 stations"):
        evaluate_policy(inst, AdaptivePolicy.from_dict(dict(d, budget=1)))
    # an abort where the policy was supposed to go on changes the value, not the validity
    cut = dict(d, tree=dict(tree, failure={"segment": []}))
    ev = evaluate_policy(inst, AdaptivePolicy.from_dict(cut))
    assert ev.success_probability < res.success_probability


def test_render_shows_the_tree(risky_case):
    inst, res = risky_case
    text = res.policy.render()
    assert "P(success)" in text and " ok " in text and " FAILED " in text and "so far:" in text
    assert text.count("\n") >= res.branches - 1


# -- comparison helpers against brute force -----------------------------------------------------------------
def test_best_fixed_route_matches_brute_force():
    for case in CASES[:4]:
        inst = make(*case)
        fixed = fixed_by_k(inst)
        for K in range(inst.n_stations + 1):
            got = best_fixed_route(inst, K)
            if K not in fixed:
                assert got["status"] == "infeasible"
                continue
            assert got["probability"] == pytest.approx(fixed[K][0], abs=1e-12), (case, K)
            assert got["count"] <= K
            if got["length_exact"]:
                assert got["length"] == pytest.approx(fixed[K][1], rel=1e-9), (case, K)
            else:
                assert got["length"] >= fixed[K][1] - 1e-6


def test_adaptive_vs_fixed_table_rows():
    inst = make("ds1", 15, TIGHT, 9, 4)
    rows = adaptive_vs_fixed_table(inst, [3, 5, 7])
    assert [r["budget"] for r in rows] == [3, 5, 7]
    for r in rows:
        assert r["adaptive_probability"] == pytest.approx(brute_force_adaptive(inst, r["budget"])[0], abs=1e-9)
        assert r["adaptive_probability"] >= r["fixed_probability"] - 1e-12


# -- contest data ---------------------------------------------------------------------------------------------
def test_contest_ds1_budgets_8_and_9(ds1):
    r8, r9 = solve_adaptive(ds1, budget=8), solve_adaptive(ds1, budget=9)
    f8, f9 = best_fixed_route(ds1, 8), best_fixed_route(ds1, 9)
    assert r8.status == r9.status == "optimal"
    assert f8["probability"] < r8.success_probability < 1
    assert r9.success_probability == pytest.approx(1.0) and f9["probability"] == pytest.approx(1.0)
    assert r9.expected_length <= f9["length"] + 1e-6
    assert solve_adaptive(ds1, budget=7).status == "infeasible"  # the deterministic minimum is 8
    est, _ = monte_carlo_policy(ds1, r8.policy, episodes=4000, seed=3, confidence=0.999)
    assert r8.success_probability in est


def test_contest_ds2_small_budgets(ds2):
    for K in (12, 13, 14):
        res = solve_adaptive(ds2, budget=K)
        fx = best_fixed_route(ds2, K)
        assert res.status == "optimal"
        assert res.success_probability >= fx["probability"] - 1e-12
    assert res.success_probability > fx["probability"] + 1e-3  # K = 14: closed loop strictly better


# -- the command line -------------------------------------------------------------------------------------------
def test_cli(data_dir, capsys):
    from uavgbs.cli import main

    base = ["solve", "--instance", str(data_dir / "contest2019_dataset1.csv"), "--preset", "ds1", "--adaptive"]
    assert main(base + ["--budget", "8", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("status", "success_probability", "budget", "expected_length", "expected_length_given_success",
                "branches", "seconds", "policy"):
        assert key in out
    assert out["status"] == "optimal" and out["budget"] == 8 and 0.9 < out["success_probability"] < 1
    assert AdaptivePolicy.from_dict(out["policy"]).branches == out["branches"]
    assert main(base + ["--p-min", "0.95", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["budget"] == 9 and out["success_probability"] == pytest.approx(1.0)
    assert main(base + ["--budget", "8"]) == 0
    text = capsys.readouterr().out
    assert "success probability" in text and "FAILED" in text
    assert main(base + ["--budget", "5"]) == 1
    assert "infeasible" in capsys.readouterr().out
    for bad in ([], ["--budget", "8", "--p-min", "0.9"], ["--budget", "-1"], ["--budget", "8", "--method", "milp"]):
        assert main(base + bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--" in err[0]


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
def test_a_budget_deeper_than_the_recursion_limit_is_solved():
    """The search recurses once per station of a branch: a budget capped at the station count
    (611 on dataset 1) once raised RecursionError past Python's 1 000 frames. Reproduced small:
    with the interpreter's limit at 150, budget 200 must still be solved, and the limit restored."""
    import sys

    from baselines.adaptive import solve_adaptive
    from uavgbs_env.loaders import resolve_instance

    inst = resolve_instance("generated:200:0")
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(150)
    try:
        res = solve_adaptive(inst, budget=200, time_limit=60)
        assert sys.getrecursionlimit() == 150
    finally:
        sys.setrecursionlimit(old)
    assert res.status == "optimal" and res.success_probability > 0
