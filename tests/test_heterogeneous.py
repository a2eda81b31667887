"""Issue 32: per-station reliability p_j through every layer, certified by brute force.

Independent references: every elementary route (``enumerate_routes``), every failure pattern
of a route flown at once (``exact_probability_bruteforce``: weights ``prod p_j`` / ``1 - p_j``
per pattern), every lone failure (``paper_probability_bruteforce``) and a backward induction
over full histories for the closed loop. The scalar ``p`` is the special case: an all-default
``p`` column changes nothing."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from reference_instances import brute_force_adaptive, small_instance

from baselines.adaptive import solve_adaptive
from baselines.bruteforce import enumerate_routes, exact_probability_bruteforce, paper_probability_bruteforce
from baselines.labels import solve
from baselines.milp import solve_milp
from uavgbs.suites import content_hash, get_suite
from uavgbs_env.distribution import InstanceDistribution
from uavgbs_env.generator import GeneratorConfig, Reliability, generate, with_reliability
from uavgbs_env.instance import Instance, InstanceError
from uavgbs_env.loaders import load_instance, save_instance
from uavgbs_env.params import get_preset
from uavgbs_env.probability import exact_probability, monte_carlo_probability, paper_probability
from uavgbs_env.route import simulate

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
P_MINS = (0.9, 0.75, 0.6, 0.45, 0.3)


def cli(*argv, timeout=300):
    r = subprocess.run([sys.executable, "-m", "uavgbs.cli", *map(str, argv)], capture_output=True, text=True,
                       env=ENV, timeout=timeout, cwd=str(ROOT))
    return r.returncode, r.stdout, r.stderr


def het(seed: int, spec: str = "uniform:0.4,0.95") -> Instance:
    """A brute-forceable 12-18 station instance (half problem stations), each problem station
    with its own p_j."""
    return with_reliability(small_instance(seed), spec, seed)


class Oracle:
    """Every elementary route of an instance; its brute-force probabilities computed on demand."""

    def __init__(self, inst: Instance):
        self.inst = inst
        self.rows = []
        for r in enumerate_routes(inst, max_routes=8_000):
            tr = simulate(inst, r, ids=False)
            self.rows.append((tr.count, tr.length, tuple(r)))
        self._p: dict[tuple, tuple[float, float]] = {}

    def prob(self, route: tuple) -> tuple[float, float]:
        """(exact, paper) by brute force: every failure pattern, every lone failure."""
        if route not in self._p:
            self._p[route] = (exact_probability_bruteforce(self.inst, list(route)),
                              paper_probability_bruteforce(self.inst, list(route)))
        return self._p[route]

    def optimum(self, order: str, p_min: float | None, model: str):
        key = (lambda t: (t[0], t[1])) if order == "count-first" else (lambda t: (t[1], t[0]))
        for c, length, r in sorted(self.rows, key=key):
            if p_min is None or self.prob(r)[0 if model == "exact" else 1] >= p_min - 1e-12:
                return c, length
        return None


@pytest.fixture(scope="module")
def oracles():
    out, seed = [], 0
    while len(out) < 10:
        inst = het(seed)
        seed += 1
        if not inst.heterogeneous:
            continue
        try:
            out.append(Oracle(inst))
        except RuntimeError:  # too many routes for a test
            continue
    return out


# -- the instance and the files ----------------------------------------------------------------
def test_reliability_is_per_station_and_scalar_is_the_special_case():
    inst = small_instance(3)
    assert inst.p_station is None and not inst.heterogeneous
    assert np.array_equal(inst.reliability, np.where(inst.problem, 0.8, 1.0))
    h = with_reliability(inst, "beta:4,1", 7)
    assert h.heterogeneous and np.array_equal(h.problem, inst.problem)
    rp = h.reliability[h.problem]
    assert ((rp > 0) & (rp < 1)).all() and len(set(rp.tolist())) == len(rp)
    assert (h.reliability[~h.problem] == 1.0).all()
    assert np.array_equal(with_reliability(inst, "beta:4,1", 7).reliability, h.reliability)  # seeded
    assert not np.array_equal(with_reliability(inst, "beta:4,1", 8).reliability, h.reliability)
    # explicit values equal to the instance's p: the same instance in every result and hash
    same = inst.with_reliability(np.where(inst.problem, 0.8, np.nan))
    assert not same.heterogeneous and content_hash(same) == content_hash(inst)
    assert content_hash(h) != content_hash(inst)
    # --set p=...: stations with their own p keep it, the others follow
    q = h.with_params(h.params.with_overrides({"p": 0.5}))
    assert np.array_equal(q.reliability, h.reliability)
    part = inst.with_reliability(np.where(np.arange(inst.n) == np.flatnonzero(inst.problem)[0], 0.3, np.nan))
    part9 = part.with_params(part.params.with_overrides({"p": 0.9}))
    assert sorted(set(part9.reliability[part9.problem].tolist())) == [0.3, 0.9]


def _rows(inst, p_cells):
    rows = [["id", "x", "y", "z", "kind", "problem", "p"]]
    for k in range(inst.n):
        rows.append([int(inst.ids[k]), *map(repr, inst.xyz[k].tolist()), inst.kinds[k], int(inst.problem[k]),
                     p_cells(k)])
    return rows


def _write(path, rows):
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    return path


def test_p_column_errors_name_row_and_column(tmp_path):
    inst = small_instance(1)
    pb = int(np.flatnonzero(inst.problem)[0])
    ok = int(np.flatnonzero(inst.is_station & ~inst.problem)[0])
    cases = [(ok, "0.5", "problem = 0"), (pb, "0", "(0, 1]"), (pb, "1.5", "(0, 1]"), (pb, "abc", "not a number"),
             (pb, "-0.2", "(0, 1]"), (inst.start, "0.9", "problem = 0")]
    for i, (k, cell, needle) in enumerate(cases):
        path = _write(tmp_path / "bad.csv", _rows(inst, lambda m, k=k, cell=cell: cell if m == k else ""))
        with pytest.raises(InstanceError) as e:
            load_instance(path, preset="ds1")
        msg = str(e.value)
        assert f"row {k + 2}, column 'p'" in msg and needle in msg and "\n" not in msg, msg
        if i not in (0, 3):  # the command line on one range error and one unreadable cell: the loader's message
            continue
        code, out, err = cli("check", "--instance", path, "--preset", "ds1", "--route", "0 1")
        assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert f"row {k + 2}, column 'p'" in err


def test_p_column_and_field_read_and_round_trip(tmp_path):
    inst = small_instance(2)
    pbs = np.flatnonzero(inst.problem)
    given = {int(pbs[0]): "0.55", int(pbs[1]): "1"}  # p = 1 on a problem row: not a problem station
    path = _write(tmp_path / "a.csv", _rows(inst, lambda k: given.get(k, "")))
    a = load_instance(path, preset="ds1")
    assert a.reliability[pbs[0]] == 0.55 and not a.problem[pbs[1]] and a.reliability[pbs[1]] == 1.0
    assert (a.reliability[pbs[2:]] == 0.8).all()  # empty: the instance's p
    for suffix in (".csv", ".json"):
        save_instance(a, tmp_path / f"b{suffix}")
        b = load_instance(tmp_path / f"b{suffix}", preset="ds1")
        assert np.array_equal(b.reliability, a.reliability) and np.array_equal(b.problem, a.problem)
        assert content_hash(b) == content_hash(a)
    doc = json.loads((tmp_path / "b.json").read_text())
    assert [n.get("p") for n in doc["nodes"] if "p" in n] == [0.55]
    doc["nodes"][int(pbs[2])]["p"] = 2
    (tmp_path / "c.json").write_text(json.dumps(doc))
    with pytest.raises(InstanceError, match=rf"nodes\[{int(pbs[2])}\], column 'p'"):
        load_instance(tmp_path / "c.json")
    # without own p the writers keep the old layout (no p column)
    save_instance(inst, tmp_path / "d.csv")
    assert (tmp_path / "d.csv").read_text().splitlines()[0] == "id,x,y,z,kind,problem"


def test_xlsx_seventh_column(tmp_path):
    import openpyxl

    inst = small_instance(4)
    pb = int(np.flatnonzero(inst.problem)[0])
    wb = openpyxl.Workbook()
    ws = wb.active
    ws.append(["note"])
    ws.append(["id", "X", "Y", "Z", "kind", "problem", "p"])
    for k in range(inst.n):
        kind = {"A": "A点", "B": "B点", "V": 1, "H": 0}[str(inst.kinds[k])]
        ws.append([int(inst.ids[k]), *inst.xyz[k].tolist(), kind, int(inst.problem[k]), 0.3 if k == pb else None])
    wb.save(tmp_path / "w.xlsx")
    x = load_instance(tmp_path / "w.xlsx", preset="ds1")
    assert x.reliability[pb] == 0.3 and x.heterogeneous
    ws.cell(row=pb + 3, column=7).value = 0.0
    wb.save(tmp_path / "w.xlsx")
    with pytest.raises(InstanceError, match="column 'p'"):
        load_instance(tmp_path / "w.xlsx", preset="ds1")


@pytest.mark.parametrize("dataset", [1, 2])
def test_contest_identical_with_all_default_p_column(data_dir, tmp_path, dataset):
    """An empty p column, and one spelling out 0.8 on every problem row: every result as before."""
    base = load_instance(data_dir / f"contest2019_dataset{dataset}.csv", preset=f"ds{dataset}")
    empty = _write(tmp_path / "e.csv", _rows(base, lambda k: ""))
    spelled = _write(tmp_path / "s.csv", _rows(base, lambda k: "0.8" if base.problem[k] else ""))
    variants = [load_instance(p, preset=f"ds{dataset}") for p in (empty, spelled)]
    queries = [(None, "exact"), (0.8, "exact"), (0.6, "exact"), (0.64, "paper"), (0.5, "paper")]
    for p_min, model in queries:
        ref = solve(base, p_min=p_min, prob_model=model)
        for v in variants:
            assert content_hash(v) == content_hash(base)
            got = solve(v, p_min=p_min, prob_model=model)
            assert (got.route, got.length, got.success_probability, got.paper_probability) == \
                (ref.route, ref.length, ref.success_probability, ref.paper_probability)


# -- probabilities against brute force ----------------------------------------------------------
@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
def test_exact_and_paper_probability_equal_brute_force(oracles):
    checked = differ = 0
    for o in oracles:
        for _c, _l, r in o.rows[:: max(1, len(o.rows) // 400)]:
            pe, pp = o.prob(r)
            assert exact_probability(o.inst, list(r), ids=False) == pytest.approx(pe, abs=1e-12)
            assert paper_probability(o.inst, list(r), ids=False) == pytest.approx(pp, abs=1e-12)
            assert pp >= pe - 1e-12
            checked += 1
            differ += all(abs(pe - 0.8 ** k) > 1e-9 for k in range(30))
    assert checked > 1500 and differ > 100  # heterogeneous probabilities, not powers of 0.8


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
@pytest.mark.parametrize("model", ["exact", "paper"])
@pytest.mark.parametrize("order", ["count-first", "length-first"])
def test_chance_constrained_labels_equal_brute_force(oracles, order, model):
    binding = 0
    for o in oracles:
        free = o.optimum(order, None, model)
        for p_min in P_MINS:
            want = o.optimum(order, p_min, model)
            plan = solve(o.inst, order=order, p_min=p_min, prob_model=model)
            where = f"{o.inst.name} {order} {model} p_min={p_min}"
            if want is None:
                assert plan.status == "infeasible", where
                continue
            assert plan.status == "optimal" and plan.count == want[0], where
            assert plan.length == pytest.approx(want[1], rel=1e-9), where
            binding += want != free
    assert binding >= 10  # the constraint changes the optimum often


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
def test_milp_equals_labels_on_the_paper_model(oracles):
    for o in oracles[:8]:
        for p_min in (0.75, 0.45):
            ref = solve(o.inst, p_min=p_min, prob_model="paper")
            m = solve_milp(o.inst, p_min=p_min, prob_model="paper")
            assert m.status == ref.status, o.inst.name
            if ref.found:
                assert m.count == ref.count and m.length == pytest.approx(ref.length, rel=1e-6), o.inst.name
                assert m.paper_probability >= p_min - 1e-12


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run): keeps `pytest` under 3 minutes on 2 cores
def test_cli_check_and_solve_equal_brute_force(oracles, tmp_path):
    """Held-out files with a ``p`` column: ``check --json`` and ``solve --p-min P --json``."""
    held = [o for o in oracles if o.optimum("count-first", 0.6, "exact") != o.optimum("count-first", None, "exact")]
    assert len(held) >= 2
    for o in held[:2]:
        path = tmp_path / f"{o.inst.name.replace(':', '_')}.csv"
        save_instance(o.inst, path)
        assert "p" in path.read_text().splitlines()[0].split(",")
        for p_min in (0.9, 0.6, 0.3):
            code, out, err = cli("solve", "--instance", path, "--preset", "ds1", "--p-min", p_min, "--json")
            want = o.optimum("count-first", p_min, "exact")
            if want is None:
                assert code == 1, err
                continue
            doc = json.loads(out)
            assert (doc["count"], pytest.approx(doc["length"], rel=1e-9)) == (want[0], want[1]), (p_min, err)
        _c, _l, r = max(o.rows, key=lambda t: (len(t[2]), t[1]))
        code, out, err = cli("check", "--instance", path, "--preset", "ds1", "--route",
                             " ".join(map(str, o.inst.ids_of(r))), "--json")
        assert code == 0, err
        assert json.loads(out)["success_probability"] == pytest.approx(o.prob(r)[0], abs=1e-12)


# -- the closed loop -------------------------------------------------------------------------------
def test_adaptive_optimum_equals_backward_induction():
    box = (35000.0, 15000.0, 3000.0)
    checked = 0
    for seed in range(6):
        base = generate(config=GeneratorConfig(n_stations=8 + seed % 2, box=box, problem_ratio=0.5), seed=seed,
                        params=get_preset("ds1").with_overrides({"cap": 15}))
        inst = with_reliability(base, "uniform:0.3,0.95", seed)
        for K in range(inst.n_stations + 1):
            res = solve_adaptive(inst, budget=K)
            P, L, _ = brute_force_adaptive(inst, K)
            assert res.success_probability == pytest.approx(P, abs=1e-9), (seed, K)
            if P > 0:
                assert res.expected_length == pytest.approx(L, rel=1e-6), (seed, K)
                checked += P < 1
    assert checked >= 5


def test_adaptive_policy_keeps_its_stations_p_in_json(tmp_path):
    from baselines.adaptive import AdaptivePolicy, PolicyError, evaluate_policy

    def cases():
        for seed in range(6):
            base = generate(config=GeneratorConfig(n_stations=8 + seed % 2, box=(35000.0, 15000.0, 3000.0),
                                                   problem_ratio=0.5), seed=seed,
                            params=get_preset("ds1").with_overrides({"cap": 15}))
            inst = with_reliability(base, "uniform:0.3,0.95", seed)
            for K in range(inst.n_stations + 1):
                yield inst, solve_adaptive(inst, budget=K)

    inst, res = next((i, r) for i, r in cases() if 0 < r.success_probability < 1 and r.policy.branches > 1)
    assert res.policy.p_station
    res.policy.save(tmp_path / "pol.json")
    back = AdaptivePolicy.load(tmp_path / "pol.json")
    won = sum(prob for route, _f, _leaf, prob in back.leaves() if route[-1] == int(inst.ids[inst.dest]))
    assert won == pytest.approx(res.success_probability, abs=1e-12)
    assert evaluate_policy(inst, back).success_probability == pytest.approx(res.success_probability, abs=1e-12)
    d = back.to_dict()
    d["p_station"] = {"x": 2}
    with pytest.raises(PolicyError, match="p_station"):
        AdaptivePolicy.from_dict(d)


# -- Monte Carlo on larger instances ---------------------------------------------------------------
def test_monte_carlo_within_four_standard_errors():
    suite = get_suite("hetp200")
    seen = 0
    for k in range(3):
        inst = suite.instance(k)
        assert inst.heterogeneous
        for p_min in (None, 0.5):
            plan = solve(inst, p_min=p_min)
            if not plan.found:
                continue
            exact = plan.success_probability
            est = monte_carlo_probability(inst, plan.route, samples=40_000, seed=k)
            se = math.sqrt(max(exact * (1 - exact), 1e-12) / est.trials)
            assert abs(est.value - exact) <= 4 * se + 1e-12, (inst.name, p_min, est.value, exact)
            seen += exact < 1
    assert seen >= 2


# -- generator, distribution, suite ----------------------------------------------------------------
def test_generator_cli_reliability(tmp_path):
    code, out, err = cli("generate", "--stations", 30, "--seed", 5, "--reliability", "beta:8,2", "--out",
                         tmp_path / "g.json")
    assert code == 0, err
    inst = load_instance(tmp_path / "g.json")
    again = generate(30, seed=5, reliability="beta:8,2")
    assert np.array_equal(inst.reliability, again.reliability) and inst.heterogeneous
    assert np.array_equal(inst.xyz, generate(30, seed=5).xyz)  # the layout's stream is untouched
    code, out, err = cli("generate", "--stations", 30, "--reliability", "beta:8", "--out", tmp_path / "h.json")
    assert code == 2 and "beta:A,B" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="positive"):
        Reliability.parse("beta:0,1")


def test_distribution_reliability_is_additive():
    plain, hetero = InstanceDistribution(n_range=(30, 60)), InstanceDistribution(n_range=(30, 60),
                                                                                 reliability="beta:4,1")
    a = plain.sample(np.random.default_rng(3))
    b = hetero.sample(np.random.default_rng(3))
    assert np.array_equal(a.xyz, b.xyz) and a.params == b.params and not a.heterogeneous and b.heterogeneous


def test_heterogeneous_suite_is_pinned():
    """hetp200's instances are the same on every machine (PCG64 streams, float64 bits, hashed);
    their layouts are gen-style uniform draws and only the p_j are added."""
    s = get_suite("hetp200")
    a = s.instance(0)
    assert content_hash(a) == "ee6f74aa1cadc7e5ae428a5b592778037ef95debe76eed27b055809ba3b734fa"
    assert a.name == "hetp200/0000" and a.heterogeneous and s.info()["reliability"] == "beta:4,1"
    plain = a.with_reliability(None)
    assert not plain.heterogeneous and content_hash(plain) != content_hash(a)
