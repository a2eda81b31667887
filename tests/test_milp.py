"""The MILP baseline (baselines.milp) against the label solver, plus its pruning and plumbing.

The label solver is the reference: the MILP must return the same optimum (count equal,
length to 1e-6 relative) or the same infeasibility, and every MILP route must pass the
route checker. The pruning is checked on its own: every known optimum survives it and
satisfies every constraint of the model, and the error-state pruning agrees with an
independent dense implementation.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pyomo.environ as pyo
import pytest

from baselines import milp
from baselines.labels import solve as labels_solve
from baselines.milp import SolverUnavailable, build_model, max_breaks, prune_arcs, route_values, set_values, solve_milp
from uavgbs.cli import main
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.params import get_preset
from uavgbs_env.route import simulate

ORDERS = ("count-first", "length-first")


def small(seed: int):
    cfg = GeneratorConfig(n_stations=12 + seed % 7, box=(45000.0, 20000.0, 3000.0), problem_ratio=0.4)
    return generate(config=cfg, seed=seed, params=get_preset("ds1"))


SMALL_SEEDS = range(24)


def assert_same(instance, m, ref):
    """The MILP plan ``m`` has the label solver's optimum and a route the checker accepts."""
    assert m.method == "milp"
    assert m.status == ref.status, (m.status, ref.status, m.stats)
    if not ref.found:
        assert not m.found
        return
    assert m.count == ref.count, (m.route, ref.route)
    assert abs(m.length - ref.length) <= 1e-6 * ref.length, (m.length, ref.length)
    trace = simulate(instance, m.route)
    assert trace.feasible, trace.reason
    assert trace.count == m.count and abs(trace.length - m.length) <= 1e-9 * trace.length
    if m.p_min is not None and m.p_min > 0:
        assert m.paper_probability >= m.p_min - 1e-12
    assert [s["stage"] for s in m.stats["stages"]] == [1, 2]
    for st in m.stats["stages"]:
        assert st["status"] == "optimal" and st["seconds"] >= 0
        assert st["bound"] is not None and st["gap"] is not None and st["gap"] <= 1e-6


# -- against the label solver ---------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS)
def test_small_instances_match_labels(order):
    feasible = infeasible = 0
    for seed in SMALL_SEEDS:
        inst = small(seed)
        for p_min in (None, 0.8, 1.0):
            ref = labels_solve(inst, order=order, p_min=p_min, prob_model="paper")
            m = solve_milp(inst, order=order, p_min=p_min, prob_model="paper")
            assert_same(inst, m, ref)
            if p_min is None:
                feasible += ref.found
                infeasible += not ref.found
    assert feasible >= 12 and infeasible >= 3  # both outcomes are exercised


@pytest.mark.parametrize("order", ORDERS)
def test_plain_formulation_matches_labels(order):
    """Without deepening and error-state pruning the solver does the work: the formulation
    itself (errors, subtours, chance constraint) is what gets tested here."""
    for seed in range(0, 24, 2):
        inst = small(seed)
        for p_min in (None, 0.8):
            ref = labels_solve(inst, order=order, p_min=p_min, prob_model="paper")
            m = solve_milp(inst, order=order, p_min=p_min, prob_model="paper", deepen=False, state_pruning=False)
            assert_same(inst, m, ref)


def test_dataset2_deterministic(ds2):
    for order in ORDERS:
        assert_same(ds2, solve_milp(ds2, order=order), labels_solve(ds2, order=order))


@pytest.mark.parametrize("p_min", [0.8, 0.64])
def test_dataset2_paper_chance_constraint(ds2, p_min):
    ref = labels_solve(ds2, p_min=p_min, prob_model="paper")
    assert_same(ds2, solve_milp(ds2, p_min=p_min, prob_model="paper"), ref)


def test_dataset2_warm_start(ds2):
    ref = labels_solve(ds2, p_min=0.64, prob_model="paper")
    m = solve_milp(ds2, p_min=0.64, prob_model="paper", warm_start=True)
    assert_same(ds2, m, ref)
    assert m.stats["warm_start"] and m.stats["warm_start_status"] == "optimal"


# -- the pruning and the model admit every optimum ----------------------------------------------
def _check_admits(inst, route_ids, p_min, count, length):
    """The route survives pruning at its own objective (count and length bounds, rules 1-7)
    and gives a point of the model that violates nothing; the model's arrival errors are
    the route checker's."""
    rules = inst.rules
    route = inst.indices_of(route_ids)
    breaks = max_breaks(rules, p_min)
    for kw in ({}, {"max_count": count}, {"max_length": length * (1 + 1e-9)},
               {"max_count": count, "max_length": length * (1 + 1e-9)}):
        arcs = prune_arcs(rules, breaks=breaks, **kw)
        built = build_model(inst, arcs, "length" if "max_length" in kw else "count", p_min=p_min,
                            fix_count=kw.get("max_count"), max_length=kw.get("max_length"))
        set_values(built, route_values(built, inst, route))  # SolverBug if an arc was pruned
        assert milp.max_violation(built) <= 1e-7, kw
    trace = simulate(inst, route_ids)
    for k, leg in enumerate(trace.legs, start=1):
        j = route[k]
        assert pyo.value(built.model.arr_v[j]) == pytest.approx(leg.v_arrival, abs=1e-9)
        assert pyo.value(built.model.arr_h[j]) == pytest.approx(leg.h_arrival, abs=1e-9)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_pruning_and_model_admit_label_optima(ds2):
    checked = 0
    for seed in SMALL_SEEDS:
        inst = small(seed)
        for order in ORDERS:
            for p_min in (None, 0.8, 0.64):
                ref = labels_solve(inst, order=order, p_min=p_min, prob_model="paper")
                if ref.found:
                    _check_admits(inst, ref.route, p_min, ref.count, ref.length)
                    checked += 1
    for p_min in (None, 0.8, 0.64):
        ref = labels_solve(ds2, p_min=p_min, prob_model="paper")
        _check_admits(ds2, ref.route, p_min, ref.count, ref.length)
    assert checked >= 40


def _dense_state_keep(rules, ok, K):
    """An independent dense implementation of pruning rule 6 without the chance constraint."""
    n, s, b = rules.n, rules.start, rules.dest
    g = rules.growth
    corr = rules.corr_axis.astype(int)
    st = corr >= 0
    car, cor = np.where(st, 1 - corr, 0), np.where(st, corr, 0)
    lim = np.stack([rules.lim_v, rules.lim_h], 1)
    same = st[:, None] & st[None, :] & (corr[:, None] == corr[None, :])
    other = st[:, None] & st[None, :] & ~same
    limcar, limcor = lim[np.arange(n), car], lim[np.arange(n), cor]
    C = np.full((K + 1, n), -np.inf)  # largest carried error at j with <= t more stations to B
    C[0] = np.where(ok[:, b] & st & (g[:, b] <= lim[b, cor]), lim[b, car] - g[:, b], -np.inf)
    for t in range(1, K + 1):
        via_s = np.where(ok & same, np.minimum(limcar, C[t - 1])[None, :] - g, -np.inf)
        via_o = np.where(ok & other & (g <= np.minimum(limcar, C[t - 1])[None, :]), limcor[None, :] - g, -np.inf)
        C[t] = np.where(st, np.maximum(C[t - 1], np.maximum(via_s.max(1), via_o.max(1))), -np.inf)
    F = np.full((K + 1, n), np.inf)  # least carried error at i after <= t stations, i included
    F[1] = np.where(ok[s] & st, g[s], np.inf)
    for t in range(2, K + 1):
        cs = np.where(ok & same & (F[t - 1][:, None] + g <= limcar[None, :]), F[t - 1][:, None] + g, np.inf)
        co = np.where(ok & other & (F[t - 1][:, None] + g <= limcor[None, :]), g, np.inf)
        F[t] = np.minimum(F[t - 1], np.minimum(cs.min(0), co.min(0)))
    keep = np.zeros_like(ok)
    keep[s, b] = ok[s, b]
    keep[s] |= ok[s] & st & (g[s] <= C[K - 1])
    keep[:, b] |= ok[:, b] & st & (F[K] <= C[0])
    for s1 in range(1, K):
        fi = F[s1][:, None]
        nxt = np.where(same, fi + g, g)
        fits = np.where(same, fi + g <= limcar[None, :], fi + g <= limcor[None, :])
        keep |= ok & (same | other) & fits & (nxt <= C[K - s1 - 1][None, :])
    return keep


def test_error_state_pruning_matches_dense_reference(ds2):
    cases = [(ds2, K) for K in (11, 12, 13, 16)] + [(small(seed), K) for seed in range(8) for K in (3, 4, 6)]
    for inst, K in cases:
        rules = inst.rules
        base = prune_arcs(rules, state=False)
        ok = np.zeros((rules.n, rules.n), dtype=bool)
        ok[base.tail, base.head] = True
        got = milp.state_keep_arcs(rules, ok, K, base.carry_lo)
        assert np.array_equal(got, _dense_state_keep(rules, ok, K)), (inst.name, K)


def test_chance_pruning_only_relaxes(ds2):
    """With the chance constraint the error-state rules keep a subset of the deterministic
    arcs, and stricter p_min keeps a subset of looser p_min."""
    r = ds2.rules
    sizes = []
    for p_min in (None, 0.512, 0.64, 0.8, 1.0):
        arcs = prune_arcs(r, max_count=19, breaks=max_breaks(r, p_min))
        sizes.append({(int(a), int(b)) for a, b in zip(arcs.tail, arcs.head)})
    for looser, stricter in zip(sizes, sizes[1:]):
        assert stricter <= looser


# -- statuses, errors, options ----------------------------------------------------------------
def test_time_limit_returns_incumbent(ds1):
    ref = labels_solve(ds1, p_min=0.8, prob_model="paper")
    m = solve_milp(ds1, p_min=0.8, prob_model="paper", warm_start=True, time_limit=0.3)
    assert m.status == "time_limit" and m.stats["stages"][-1]["status"] == "time_limit"
    if m.found:  # the incumbent is the warm start's route (re-simulated by make_plan)
        assert simulate(ds1, m.route).feasible and m.count >= ref.count
    m = solve_milp(ds1, p_min=0.8, prob_model="paper", time_limit=0.3)
    assert m.status == "time_limit" and not m.found


def test_unknown_solver_is_a_clear_error(capsys, data_dir):
    inst = small(0)
    with pytest.raises(SolverUnavailable, match="nosuchsolver"):
        solve_milp(inst, solver="nosuchsolver")
    rc = main(["solve", "--instance", str(data_dir / "contest2019_dataset2.csv"), "--preset", "ds2",
               "--method", "milp", "--solver", "nosuchsolver"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("uavgbs: error:") and "nosuchsolver" in err and "\n" not in err


def test_exact_model_is_refused():
    with pytest.raises(ValueError, match="paper probability only.*labels"):
        solve_milp(small(0), p_min=0.8, prob_model="exact")
    # no chance constraint: the probability model does not matter
    assert solve_milp(small(1), p_min=None, prob_model="exact").method == "milp"


def test_bad_arguments():
    inst = small(0)
    for kw in ({"order": "shortest"}, {"p_min": 1.5}, {"mip_gap": -1.0}, {"threads": 0}, {"time_limit": 0.0},
               {"export": "model.txt"}):
        with pytest.raises(ValueError):
            solve_milp(inst, **kw)


def test_export_lp_and_mps(tmp_path):
    inst = small(3)
    for ext in ("lp", "mps"):
        path = tmp_path / f"model.{ext}"
        plan = solve_milp(inst, p_min=0.8, prob_model="paper", export=str(path))
        assert path.exists() and (tmp_path / f"model.stage2.{ext}").exists() == plan.found
        text = path.read_text()
        assert "x(0)" in text or "x[0]" in text
        if ext == "lp":
            assert text.count("\nmin") == 1 and "t(" in text  # the chance constraint's binaries


def test_options_and_generic_pyomo_path():
    inst = small(5)
    ref = labels_solve(inst, p_min=0.8, prob_model="paper")
    assert_same(inst, solve_milp(inst, p_min=0.8, prob_model="paper", threads=1, mip_gap=0.0), ref)
    loose = solve_milp(inst, p_min=0.8, prob_model="paper", mip_gap=0.5)
    assert loose.status in ("optimal", "feasible") and loose.found == ref.found
    # any Pyomo solver name goes through SolverFactory: HiGHS's own Pyomo plugin here
    arcs = prune_arcs(inst.rules, state=False)
    a = build_model(inst, arcs, "count", p_min=0.8)
    b = build_model(inst, arcs, "count", p_min=0.8)
    ra = milp.run_pyomo(a, "highs", 30.0, None, 1, False, False)
    rb = milp.run_highs(b, 30.0, None, None, False, False)
    assert ra.status == rb.status
    if rb.has_solution:
        assert ra.objective == pytest.approx(rb.objective)
        route = milp.extract_route(a, inst)
        assert simulate(inst, route, ids=False).feasible


def test_cli_json_has_labels_keys_plus_bound(capsys, data_dir):
    csv = str(data_dir / "contest2019_dataset2.csv")
    assert main(["solve", "--instance", csv, "--preset", "ds2", "--json"]) == 0
    lab = json.loads(capsys.readouterr().out)
    assert main(["solve", "--instance", csv, "--preset", "ds2", "--method", "milp", "--json"]) == 0
    mil = json.loads(capsys.readouterr().out)
    assert set(lab) <= set(mil) and {"bound", "gap"} <= set(mil)
    assert mil["status"] == "optimal" and mil["method"] == "milp"
    assert mil["count"] == lab["count"] == 12 and math.isclose(mil["length"], lab["length"], rel_tol=1e-6)
    assert mil["gap"] is not None and mil["gap"] <= 1e-6
