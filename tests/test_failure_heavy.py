"""The failure-heavy family (its splits never meet), the closed-loop ceiling in the references,
the leaderboard's gap to it and its heuristic-agreement table."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from baselines.adaptive import closed_loop_ceiling, solve_adaptive
from baselines.adaptive.search import EPS_P
from baselines.labels import solve
from uavgbs.leaderboard import AGREEMENT_RULES, agreement_table, benchmark, table, write_outputs
from uavgbs.store import ReferenceStore, compute_reference
from uavgbs.suites import content_hash, get_suite
from uavgbs_env.distribution import (
    FAILURE_HEAVY,
    FAILURE_HEAVY_TAG,
    SPLITS,
    InstanceDistribution,
    failure_heavy_instance,
    failure_heavy_rng,
)
from uavgbs_env.errors import ArgumentError
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.params import get_preset


# -- the family --------------------------------------------------------------------------------------
def test_failure_heavy_is_ds2_tight_and_long_with_many_problem_stations():
    seen = set()
    for j in range(12):
        inst = FAILURE_HEAVY.sample_routable(failure_heavy_rng("train", j))
        fam = inst.name.split(":")[1]
        seen.add(fam)
        assert inst.params == get_preset("ds2")
        lo, hi = FAILURE_HEAVY.tight_n if fam == "tight" else FAILURE_HEAVY.n_range
        assert lo <= inst.n_stations <= hi
        assert inst.problem[inst.is_station].mean() > 0.35  # drawn from 0.5-0.7 per instance
    assert seen == {"tight", "long"}
    assert FAILURE_HEAVY.max_stations == FAILURE_HEAVY.n_range[1]
    assert replace(FAILURE_HEAVY, families=("tight",)).max_stations == FAILURE_HEAVY.tight_n[1]


def test_default_mixture_does_not_depend_on_the_tight_family():
    # the default distribution never draws "tight": its streams ignore every tight setting
    a, b = InstanceDistribution(), InstanceDistribution(tight_n=(5, 6), tight_density=(0.5, 0.6))
    for j in range(5):
        assert content_hash(a.sample(np.random.default_rng(j))) == content_hash(b.sample(np.random.default_rng(j)))


def test_bad_split_and_family_are_one_line_errors():
    with pytest.raises(ArgumentError, match="split"):
        failure_heavy_rng("test", 0)
    with pytest.raises(ArgumentError, match="index"):
        failure_heavy_rng("train", -1)
    with pytest.raises(ArgumentError, match="families"):
        failure_heavy_instance("train", 0, family="uniform")
    with pytest.raises(ArgumentError, match="tight_n"):
        InstanceDistribution(tight_n=(0, 3))


def test_training_validation_and_held_out_never_meet():
    # every split's streams start with their own words, unlike any training slot's [seed, k]
    words = {s: failure_heavy_rng(s, 3).bit_generator.seed_seq.entropy for s in SPLITS}  # type: ignore[attr-defined]
    assert len({tuple(w) for w in words.values()}) == len(SPLITS)
    assert all(w[0] == FAILURE_HEAVY_TAG and len(w) == 3 for w in words.values())
    n = 25
    hashes = {s: {content_hash(FAILURE_HEAVY.sample_routable(failure_heavy_rng(s, j))) for j in range(n)}
              for s in SPLITS}
    # the mixture's training slots (train.py --distribution with this family): default_rng([seed, k])
    slots = {content_hash(FAILURE_HEAVY.sample_routable(np.random.default_rng([seed, k])))
             for seed in range(3) for k in range(8)}
    suite = get_suite("failure-heavy")
    held = {content_hash(suite.instance(k)) for k in range(2)}
    assert all(len(h) == n for h in hashes.values())  # no repeats inside a split either
    assert not hashes["train"] & hashes["validation"]
    assert not hashes["train"] & hashes["held_out"]
    assert not hashes["validation"] & hashes["held_out"]
    assert not slots & (hashes["validation"] | hashes["held_out"] | held)
    assert not held & (hashes["train"] | hashes["validation"])
    # the suite is the held-out split (families alternating, redrawn until the exact solver finds a route)
    from baselines.labels import is_feasible

    assert content_hash(suite.instance(1)) == content_hash(
        failure_heavy_instance("held_out", 1, require=is_feasible, family="long"))


# -- the ceiling -------------------------------------------------------------------------------------
def _small(seed: int):
    params = get_preset("ds2").with_overrides({"cap": 10})
    return generate(config=GeneratorConfig(n_stations=10, box=(35000.0, 15000.0, 3000.0), problem_ratio=0.5),
                    seed=seed, params=params)


@pytest.mark.parametrize("seed", [8, 23])
def test_ceiling_is_the_best_budget_solved_one_by_one(seed):
    inst = _small(seed)
    c = closed_loop_ceiling(inst, extra=4)
    k0 = c["budgets"][0]
    rows = [(K, solve_adaptive(inst, budget=K)) for K in range(k0, min(k0 + 4, inst.n_stations) + 1)]
    assert [lv["budget"] for lv in c["levels"]] == [K for K, _ in rows]
    pbest = max(r.success_probability for _, r in rows)
    lbest = min(r.expected_length for _, r in rows if r.success_probability >= pbest - EPS_P)
    assert c["status"] == "optimal" and c["success_probability"] == pytest.approx(pbest, abs=1e-12)
    assert c["expected_length"] == pytest.approx(lbest, rel=1e-9)
    chosen = dict(rows)[c["budget"]]
    assert chosen.expected_length == pytest.approx(lbest, rel=1e-9)
    assert c["expected_length_given_success"] == pytest.approx(chosen.expected_length_given_success, rel=1e-9)


def test_ceiling_time_limit_says_where():
    inst = get_suite("failure-heavy").instance(1)  # a long mission: far more than a millisecond
    k0 = solve(inst).count
    c = closed_loop_ceiling(inst, extra=10, time_limit=1e-3, k0=k0)
    assert c["status"] == "time_limit"
    at = int(re.search(r"0\.001 s limit ran out at budget (\d+)", c["reason"]).group(1))
    assert k0 <= at <= k0 + 10 and [lv["budget"] for lv in c["levels"]] == list(range(k0, at))
    if c["levels"] and max(lv["success_probability"] for lv in c["levels"]) > 0:  # the best of the budgets solved before the limit is kept
        assert c["success_probability"] == max(lv["success_probability"] for lv in c["levels"])
    c = closed_loop_ceiling(inst, extra=10, time_limit=1e-4)  # the optimal count itself not known in time
    assert c["status"] == "time_limit" and "before the optimal count was known" in c["reason"]
    with pytest.raises(ArgumentError):
        closed_loop_ceiling(inst, extra=-1)


# -- the leaderboard -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fh_board(tmp_path_factory):
    """Two small instances whose references hold the ceiling, flown by the ceiling's own policy."""
    d = tmp_path_factory.mktemp("fh")
    insts = [_small(8), _small(23)]
    with ReferenceStore(d / "refs.sqlite") as st:
        # first without the ceiling: the ceiling run must find those rows stale and replace them
        benchmark(insts, ["greedy"], store=st)
        b = benchmark(insts, ["to_go_length_greedy", "robust_length_greedy", "greedy"], episodes=200, store=st,
                      ceiling=True)
        refs = [st.get(content_hash(i)) for i in insts]
    return b, refs, insts, d


def test_references_hold_the_ceiling_and_the_gaps_follow(fh_board):
    b, refs, insts, _ = fh_board
    assert all("ceiling" in r for r in refs)
    for inst, r in zip(insts, refs):
        assert r["ceiling"]["success_probability"] == pytest.approx(
            closed_loop_ceiling(inst, extra=10)["success_probability"], abs=1e-12)
    for p in b["policies"].values():
        assert p["ceiling_instances"] == 2
        for row in p["per_instance"]:
            assert row["ceiling_success_gap"] == pytest.approx(row["success_rate"] - row["ceiling_p"])
            if row["mean_length"] is not None:
                assert row["ceiling_length_gap_pct"] == pytest.approx(
                    100 * (row["mean_length"] / row["ceiling_length"] - 1))
            se = math.sqrt(row["ceiling_p"] * (1 - row["ceiling_p"]) / row["episodes"])
            assert row["ceiling_within_noise"] == (row["success_rate"] >= row["ceiling_p"] - 2.5 * se - 1e-12)
            # no policy beats the exact ceiling by more than sampling noise allows (4 SE, or 2 episodes)
            assert row["success_rate"] <= row["ceiling_p"] + max(4 * se, 2 / row["episodes"])
        assert p["ceiling_success_gap"] == pytest.approx(np.mean([r["ceiling_success_gap"] for r in p["per_instance"]]))
    assert "gap to the closed-loop ceiling" in table(b)


def test_agreement_is_route_equality(fh_board):
    b, refs, insts, d = fh_board
    pols = b["policies"]
    assert pols["greedy"]["agreement"]["greedy"] == 1.0
    assert pols["to_go_length_greedy"]["agreement"]["to_go_length_greedy"] == 1.0
    for k in range(len(insts)):
        r1, r2 = (pols[n]["per_instance"][k]["route"] for n in ("greedy", "to_go_length_greedy"))
        same = pols["greedy"]["per_instance"][k]["same_route_as"].split()
        assert ("to_go_length_greedy" in same) == (r1 == r2)
        assert ("optimum" in same) == (r1 == refs[k]["optimum"]["route"])
    txt = agreement_table(b)
    assert all(h in txt for h in AGREEMENT_RULES)
    paths = write_outputs(b, d / "out")
    md = paths["md"].read_text()
    assert "## Same route as a heuristic" in md and "## The closed-loop ceiling" in md
    assert "same_route_as" in paths["csv"].read_text().splitlines()[0]


def test_compute_reference_without_ceiling_has_none():
    inst = _small(8)
    assert "ceiling" not in compute_reference(inst, adaptive_time_limit=None)
    assert compute_reference(inst, adaptive_time_limit=None, ceiling=True)["ceiling"]["extra"] == 10


def test_closed_loop_from_a_true_state_continues_the_episode():
    from baselines.heuristics import RobustLengthChoice, advance, failure_draws, fly_closed_loop, start_state

    inst = get_suite("failure-heavy").instance(0)
    u = failure_draws(inst, 6, 0)
    for e in range(6):
        full = fly_closed_loop(inst, RobustLengthChoice(), u[e])
        idx = inst.indices_of(full.route)
        s = start_state(inst)
        for j in idx[1:3]:  # replay the first two moves with the failures they met
            s = advance(inst, s, j, bool(inst.rules.draw_failure(j, u[e, j])))
        tail = fly_closed_loop(inst, RobustLengthChoice(), u[e], state=s)
        assert (tail.success, tail.route, tail.failed) == (full.success, full.route, full.failed)
        assert tail.length == pytest.approx(full.length) and tail.count == full.count
