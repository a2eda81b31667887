"""The Gymnasium environment: API conformance, exact masks, the published route, failure
statistics, rule-abiding random rollouts, the reward ranking, invalid actions, vector envs."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import uavgbs_env
from uavgbs_env.env import FEATURE_NAMES, GLOBAL_NAMES, RewardWeights, UAVGBSEnv
from uavgbs_env.errors import ArgumentError
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.probability import exact_probability, wilson_interval
from uavgbs_env.route import simulate

DS1_ROUTE = [0, 503, 294, 91, 607, 540, 250, 340, 277, 612]
F = {k: i for i, k in enumerate(FEATURE_NAMES)}
G = {k: i for i, k in enumerate(GLOBAL_NAMES)}


def masked_random_action(env, rng) -> int:
    idx = np.flatnonzero(env.action_masks())
    return int(idx[rng.integers(len(idx))])


def brute_force_mask(env: UAVGBSEnv) -> np.ndarray:
    """Feasibility of every node, one ``rules.step`` call per node (no vectorised code)."""
    inst, rules = env.instance, env.instance.rules
    out = np.zeros(inst.n, dtype=bool)
    for j in range(inst.n):
        if env.visited[j]:  # includes A and the current node
            continue
        *_, bad = rules.step(env.current, j, env.v, env.h, False)
        out[j] = bad is None
    return out


# -- registration and API ------------------------------------------------------------------
def test_registered_and_make():
    assert "UAVGBS-v1" in gym.registry and "UAVGBS-v0" in gym.registry
    uavgbs_env._register_env()  # a second registration is a no-op, not an error
    for env_id in ("UAVGBS-v1", "uavgbs_env:UAVGBS-v1"):
        env = gym.make(env_id, instance="generated:20:3", observation="compact")
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert info["route"] == [0] and info["count"] == 0
        env.close()
    # v1's default observation is the compact one; v0 is the same env with its old default, full
    assert "nodes" not in gym.make("UAVGBS-v1", instance="generated:20:3").observation_space.spaces
    assert "nodes" in gym.make("UAVGBS-v0", instance="generated:20:3").observation_space.spaces
    assert uavgbs_env.UAVGBSEnv is UAVGBSEnv and uavgbs_env.UAVGBSVectorEnv.__name__ == "UAVGBSVectorEnv"


@pytest.mark.parametrize("bad", [3.0, 3.9, "3", True, np.bool_(True), None, np.float32(2.0), [3, 4]])
def test_actions_must_be_integer_node_indices(bad):
    """The one action rule of both envs: integers (numpy ones too) only, nothing read as one."""
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    env = UAVGBSEnv("generated:20:3")
    env.reset(seed=0)
    j = int(np.flatnonzero(env.action_masks())[0])
    with pytest.raises(ValueError, match="not a node index"):
        env.step(bad)
    assert env.steps == 0
    env.step(np.int32(j))  # numpy integers are node indices
    venv = UAVGBSVectorEnv(2, instance="generated:20:3")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="node ind|shape"):
        venv.step(np.array([bad, bad], dtype=object) if not isinstance(bad, list) else np.array([bad, bad]))
    with pytest.raises(ValueError, match="not node indices"):
        venv.step(np.array([j + 0.9, j + 0.9]))
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed="abc")  # not three seeds
    venv.step(np.array([j, j], dtype=np.int16))


def test_time_limit_mask_in_observation_and_reason_code():
    env = gym.make("UAVGBS-v1", instance="generated:200:0", failures=False, max_steps=2,
                   mask_in_observation=True)
    obs, info = env.reset(seed=0)
    assert np.array_equal(obs["action_mask"], info["action_mask"].astype(np.int8))
    assert env.observation_space.contains(obs) and info["reason_code"] == 0
    for _ in range(2):
        mask = env.unwrapped.action_masks()
        mask[env.unwrapped.instance.dest] = False
        obs, _, term, trunc, info = env.step(int(np.flatnonzero(mask)[0]))
    assert trunc and not term and info["reason"] == "max_steps" and info["reason_code"] == 4
    assert not obs["action_mask"].any()
    assert UAVGBSEnv("generated:20:3", candidate_order="distance").candidate_order == "b"
    venv = gym.make_vec("UAVGBS-v1", num_envs=2, vectorization_mode="vector_entry_point",
                        instance="generated:200:0", max_episode_steps=5)
    assert venv.unwrapped.max_steps == 5


@pytest.mark.parametrize("observation", ["full", "compact"])
def test_check_env(observation):
    # check_env steps with unmasked random actions, so invalid actions must not raise here.
    env = UAVGBSEnv("generated:40:1", observation=observation, invalid_action="terminate")
    check_env(env, skip_render_check=True)
    env = UAVGBSEnv(generator=GeneratorConfig(n_stations=30), observation=observation,
                    invalid_action="terminate", max_candidates=8)
    check_env(env, skip_render_check=True)


def test_default_instance_and_arguments():
    env = UAVGBSEnv()
    assert env.instance.name == "generated:200:0" and env.action_space.n == 202
    assert env.max_steps == 201
    with pytest.raises(ValueError, match="invalid_action"):
        UAVGBSEnv("generated:40:1", invalid_action="ignore")
    with pytest.raises(ValueError, match="observation"):
        UAVGBSEnv("generated:40:1", observation="tiny")
    with pytest.raises(ValueError, match="not both"):
        UAVGBSEnv("generated:40:1", generator=True)
    with pytest.raises(ValueError, match="unknown weight"):
        UAVGBSEnv("generated:40:1", reward={"stations": 2.0})
    with pytest.raises(ValueError, match="no node is reachable from A"):
        UAVGBSEnv("generated:10:0")
    env = UAVGBSEnv("generated:40:1", reward=RewardWeights(station=2.0))
    assert env.length_weight == 2.0 / env.length_bound and env.failure_penalty == 2.0 * env.max_steps + 1
    assert env.reward_ranking_holds()
    env = UAVGBSEnv("generated:40:1", overrides={"p": 0.5})
    assert env.instance.params.p == 0.5


def test_same_seed_same_trajectory():
    def run(seed):
        env = UAVGBSEnv(generator=GeneratorConfig(n_stations=60), observation="compact")
        rng = np.random.default_rng(7)
        out = []
        obs, info = env.reset(seed=seed)
        out.append(obs["global"].tobytes())
        for _ in range(300):
            obs, r, term, trunc, info = env.step(masked_random_action(env, rng))
            out.append((obs["candidate_features"].tobytes(), r, term, trunc, tuple(info["route"]),
                        tuple(info["failed"])))
            if term or trunc:
                obs, info = env.reset()
                out.append(obs["global"].tobytes())
        return out

    a, b, c = run(11), run(11), run(12)
    assert a == b
    assert a != c
    assert any(len(x[5]) for x in a if isinstance(x, tuple)), "no failure drawn: the test would not see them"


# -- masks and observations ------------------------------------------------------------------
def test_masks_equal_brute_force_on_random_states():
    rng = np.random.default_rng(0)
    checked = 0
    for seed in range(4):
        env = UAVGBSEnv(generate(80, seed=seed), max_candidates=16, observation="full")
        obs, _ = env.reset(seed=seed)
        for _ in range(120):
            mask = env.action_masks()
            np.testing.assert_array_equal(mask, brute_force_mask(env))
            np.testing.assert_array_equal(mask, env.instance.rules.next_mask(env.current, env.v, env.h, env.visited))
            np.testing.assert_array_equal(obs["nodes"][:, F["feasible"]] == 1, mask)
            checked += 1
            if not mask.any():
                obs, _ = env.reset()
                continue
            obs, _, term, trunc, _ = env.step(masked_random_action(env, rng))
            if term or trunc:
                obs, _ = env.reset()
    assert checked == 480


def test_compact_observation_equals_full():
    inst = generate(300, seed=6)
    full, compact = UAVGBSEnv(inst, max_candidates=12), UAVGBSEnv(inst, max_candidates=12, observation="compact")
    of, _ = full.reset(seed=4)
    oc, _ = compact.reset(seed=4)
    rng = np.random.default_rng(2)
    for _ in range(200):
        assert set(oc) == {"position", "errors", "candidates", "candidate_mask", "candidate_features", "global"}
        for key in oc:
            np.testing.assert_array_equal(oc[key], of[key], err_msg=key)
        a = masked_random_action(full, rng)
        of, _, term, trunc, _ = full.step(a)
        oc, *_ = compact.step(a)
        if term or trunc:
            of, _ = full.reset()
            oc, _ = compact.reset()


@pytest.mark.parametrize("order,failures", [("relaxed", True), ("relaxed", False), ("b", True)])
def test_observation_contents(order, failures):
    inst = generate(300, seed=5)
    env = UAVGBSEnv(inst, max_candidates=5, candidate_order=order, failures=failures, observation="full")
    full_env = UAVGBSEnv(inst, max_candidates=400, candidate_order=order, failures=failures, observation="full")
    fobs, _ = full_env.reset(seed=3)
    rng = np.random.default_rng(1)
    obs, info = env.reset(seed=3)
    rules, E = inst.rules, max(inst.params.alpha1, inst.params.alpha2, inst.params.beta1, inst.params.beta2,
                               inst.params.theta)
    L = E / inst.params.delta
    seen_truncated = False
    for _ in range(12):
        mask = env.action_masks()
        feas = np.flatnonzero(mask)
        cand = obs["candidates"][obs["candidate_mask"] == 1]
        assert len(cand) == min(len(feas), 5) and set(cand) <= set(feas)
        d_b = inst.dist[:, inst.dest]
        every = fobs["candidates"][fobs["candidate_mask"] == 1]  # K = 400: every feasible node
        assert sorted(every) == sorted(feas)
        cf = obs["candidate_features"][: len(cand)]
        if order == "b":
            # the feasible nodes closest to B (B first), at most K of them
            assert np.all(np.diff(d_b[cand]) >= 0)
        else:
            # B first, then (failures on) the shorter failure-robust completion, then no
            # proven dead end before a live node, fewer stations to go, the shorter relaxed
            # completion, closer to B: the relaxations' own ranking
            robust = cf[:, F["robust_length"]] if failures else np.zeros(len(cand))
            key = list(zip(-cf[:, F["is_b"]], robust, cf[:, F["dead_end"]], cf[:, F["to_go"]],
                           cf[:, F["to_go_length"]], d_b[cand]))
            assert key == sorted(key)
            # the features (their excess columns too) are those of the untruncated observation
            np.testing.assert_array_equal(cf, fobs["candidate_features"][: len(cand)])
        # truncation keeps a prefix of the untruncated order
        np.testing.assert_array_equal(cand, every[: len(cand)])
        if len(feas) > 5:
            seen_truncated = True
            assert info["candidates_truncated"]
            if order == "b":
                assert d_b[cand].max() <= np.sort(d_b[feas])[4] + 1e-9
        np.testing.assert_array_equal(cf, obs["nodes"][cand])
        assert not obs["candidate_features"][len(cand):].any()
        # per-node features against the rules, node by node
        i, v, h = env.current, env.v, env.h
        for j in rng.choice(inst.n, size=10, replace=False):
            row = obs["nodes"][j]
            va, ha = rules.leg(i, j, v, h)
            np.testing.assert_allclose(row[F["dist"]], inst.dist[i, j] / L, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(row[[F["dx"], F["dy"], F["dz"]]], (inst.xyz[j] - inst.xyz[i]) / L,
                                       rtol=1e-5, atol=1e-5)
            if j != inst.start:
                np.testing.assert_allclose(row[F["v_arr_ratio"]], va / rules.lim[j, 0], rtol=1e-5)
                np.testing.assert_allclose(row[F["slack_h"]], (rules.lim[j, 1] - ha) / E, rtol=1e-4, atol=1e-5)
                vo, ho = rules.correct(j, va, ha, False)
                np.testing.assert_allclose(row[[F["v_after"], F["h_after"]]], np.array([vo, ho]) / E,
                                           rtol=1e-5, atol=1e-6)
                vf, hf = rules.correct(j, va, ha, True)
                resid = (vf if rules.corr_axis[j] == 0 else hf) if rules.can_fail(j) else 0.0
                np.testing.assert_allclose(row[F["fail_residual"]], resid / E, rtol=1e-5, atol=1e-6)
                vb, hb = rules.leg(j, inst.dest, vo, ho)
                assert (row[F["b_margin_after"]] >= -1e-6) == (rules.violation(inst.dest, vb, hb) is None) \
                    or abs(row[F["b_margin_after"]]) < 1e-5
            assert row[F["visited"]] == env.visited[j]
            assert row[F["is_current"]] == (j == i)
        np.testing.assert_allclose(obs["errors"], np.array([v, h]) / E, rtol=1e-6)
        assert obs["global"][G["v"]] == obs["errors"][0]
        # the observation and the mask do not depend on max_candidates
        np.testing.assert_array_equal(full_env.action_masks(), mask)
        if not mask.any():
            break
        a = int(obs["candidates"][0]) if obs["candidates"][0] != inst.dest else int(cand[-1])
        obs, _, term, trunc, info = env.step(a)
        fobs, *_ = full_env.step(a)
        if term or trunc:
            break
    assert seen_truncated


def test_candidate_order_arguments(ds1):
    """``candidate_order`` defaults to "relaxed" with the stations-to-go features and to "b"
    without them (the only order it can rank by); "relaxed" without them, or an unknown order,
    is refused with one line."""
    assert UAVGBSEnv(ds1).candidate_order == "relaxed"
    assert UAVGBSEnv(ds1, to_go_features=False).candidate_order == "b"
    with pytest.raises(ArgumentError, match="needs to_go_features=True"):
        UAVGBSEnv(ds1, to_go_features=False, candidate_order="relaxed")
    with pytest.raises(ArgumentError, match="candidate_order='x'"):
        UAVGBSEnv(ds1, candidate_order="x")


# -- the published dataset-1 route ---------------------------------------------------------------
def fly(env, route_ids):
    inst = env.instance
    total, info = 0.0, {}
    for nid in route_ids[1:]:
        _, r, term, trunc, info = env.step(inst.index_of(nid))
        total += r
    return total, term, info


def test_published_ds1_route_without_failures(ds1):
    env = UAVGBSEnv(ds1, failures=False)
    env.reset(seed=0)
    ret, term, info = fly(env, DS1_ROUTE)
    trace = simulate(ds1, DS1_ROUTE)
    assert term and info["is_success"] and info["reason"] == "success"
    assert info["route"] == DS1_ROUTE and info["count"] == 8 == trace.count
    assert info["length"] == pytest.approx(trace.length, abs=1e-9)
    assert info["length"] == pytest.approx(104861.07, abs=0.01)  # published figure (104 861.065 m here)
    assert info["failed"] == []
    assert ret == pytest.approx(-8 - info["length"] * env.length_weight)


def test_published_ds1_route_success_rate_with_failures(ds1):
    p_exact = exact_probability(ds1, DS1_ROUTE)
    assert p_exact == pytest.approx(0.64)  # 91 and 340 each break it alone (PROBLEM.md's rule 6)
    env = UAVGBSEnv(ds1, observation="compact")
    env.reset(seed=2024)
    idx = ds1.indices_of(DS1_ROUTE)
    episodes, successes = 3000, 0
    for _ in range(episodes):
        info = {}
        for j in idx[1:]:
            if not env.action_masks()[j]:
                break
            _, _, term, trunc, info = env.step(j)
            if term:
                break
        if info.get("is_success"):
            successes += 1
            assert info["route"] == DS1_ROUTE
        # replaying the drawn failures through the route checker gives the same outcome
        if info:
            tr = simulate(ds1, DS1_ROUTE, failed=info["failed"])
            assert tr.feasible == info["is_success"]
        env.reset()
    ci = wilson_interval(successes, episodes, confidence=0.99)
    assert p_exact in ci, (successes, episodes, ci)


# -- random rollouts never break a rule ---------------------------------------------------------
@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_random_masked_rollouts_respect_the_rules():
    rng = np.random.default_rng(3)
    steps = episodes = successes = dead = 0
    envs = [UAVGBSEnv(generator=GeneratorConfig(n_stations=120), observation="compact"),
            UAVGBSEnv(generate(300, seed=1), observation="full"),
            UAVGBSEnv(generate(150, seed=4), observation="compact", reward={"shaping": 2.0})]
    for env in envs:
        env.reset(seed=int(rng.integers(1 << 30)))
        while steps < 4000 * (envs.index(env) + 1):
            obs, r, term, trunc, info = env.step(masked_random_action(env, rng))
            steps += 1
            assert env.observation_space.contains(obs)
            assert all(np.isfinite(x).all() for x in obs.values())
            assert abs(r) <= 2 + env.weights.shaping * 2 or (term and not info["is_success"])
            if term or trunc:
                episodes += 1
                inst = env.instance
                tr = simulate(inst, info["route"], failed=info["failed"])
                # every arrival held (the route checker re-flies it with the same failures)
                assert tr.broken_at is None, tr.reason
                assert tr.length == pytest.approx(info["length"], rel=1e-12)
                assert tr.count == info["count"]
                last = tr.legs[-1]
                assert (last.v_after, last.h_after) == pytest.approx(info["errors"], abs=1e-9)
                assert info["is_success"] == tr.feasible
                if info["is_success"]:
                    successes += 1
                else:
                    assert info["reason"] == "dead_end"
                    dead += 1
                    # a dead end really has no feasible next node (brute force)
                    assert not brute_force_mask(env).any()
                env.reset()
    assert steps >= 10_000 and episodes > 100 and successes > 0 and dead > 0


# -- reward ---------------------------------------------------------------------------------------
def all_episodes(env):
    """Every complete episode of a failure-free env, by depth-first search over valid actions
    (each episode replayed from reset): returns (count, length, return, success)."""
    out = []

    def replay(prefix):
        env.reset(seed=0)
        ret, term, trunc, info = 0.0, False, False, {}
        for a in prefix:
            _, r, term, trunc, info = env.step(a)
            ret += r
        return ret, term or trunc, info

    stack = [[]]
    while stack:
        prefix = stack.pop()
        ret, done, info = replay(prefix)
        if done:
            out.append((info["count"], info["length"], ret, info["is_success"]))
            continue
        stack.extend(prefix + [int(a)] for a in np.flatnonzero(env.action_masks()))
    return out


@pytest.mark.parametrize("weights", [{}, {"shaping": 3.0}, {"success": 5.0, "station": 2.0}])
def test_reward_ranks_every_episode_lexicographically(weights):
    # a dense little instance: 392 complete episodes, successes with 2 to all 8 stations
    inst = generate(config=GeneratorConfig(n_stations=8, box=(32_000.0, 10_000.0, 1_000.0)), seed=1)
    env = UAVGBSEnv(inst, failures=False, reward=weights)
    assert env.reward_ranking_holds()
    eps = all_episodes(env)
    succ = [e for e in eps if e[3]]
    fail = [e for e in eps if not e[3]]
    assert len(succ) > 100 and len(fail) > 100 and {e[0] for e in succ} == set(range(2, 9))
    # any success above any failure
    assert min(e[2] for e in succ) > max(e[2] for e in fail)
    # successes: return order == lexicographic (count, length) order
    by_lex = sorted(succ, key=lambda e: (e[0], e[1]))
    for (c1, l1, r1, _), (c2, l2, r2, _) in zip(by_lex, by_lex[1:]):
        assert (c1, l1) < (c2, l2) and r1 > r2


def test_reward_bound_covers_the_worst_case():
    """The ranking proof's inequalities on the bound itself, with the extreme numbers."""
    for inst in (generate(50, seed=0), generate(300, seed=2)):
        env = UAVGBSEnv(inst)
        w = env.length_weight
        assert w == 1.0 / env.length_bound
        # no elementary route is longer than the bound: (n_stations + 1) longest feasible legs
        assert env.length_bound >= (inst.n_stations + 1) * env.max_leg
        r = inst.rules
        ok = (r.growth <= np.minimum(r.lim_v, r.lim_h)[None, :]) & r.target[None, :]
        np.fill_diagonal(ok, False)
        assert env.max_leg == inst.dist[ok].max()
        # (i) a success with c stations and the longest length beats one with c + 1 and length |AB|
        ab = inst.dist[inst.start, inst.dest]
        for c in (0, 5, inst.n_stations - 1):
            assert -c - w * env.length_bound > -(c + 1) - w * ab
        # (iii) the worst success beats the best failure
        worst_success = -(env.max_steps - 1) - w * env.length_bound
        best_failure = -env.failure_penalty
        assert worst_success > best_failure
    env = UAVGBSEnv("generated:40:1", reward={"length": 1.0})  # length dominates: no guarantee
    assert not env.reward_ranking_holds()


def test_shaping_is_potential_based():
    inst = generate(60, seed=3)
    base, shaped = UAVGBSEnv(inst, failures=False), UAVGBSEnv(inst, failures=False, reward={"shaping": 4.0})
    rng = np.random.default_rng(0)
    base.reset(seed=0)
    shaped.reset(seed=0)
    s0 = inst.dist[inst.start, inst.dest]
    tot_b = tot_s = 0.0
    while True:
        a = masked_random_action(base, rng)
        _, rb, term, trunc, info = base.step(a)
        _, rs, *_ = shaped.step(a)
        tot_b += rb
        tot_s += rs
        if term or trunc:
            break
    j = base.current
    shaping = 4.0 * (s0 - inst.dist[j, inst.dest]) / s0
    assert tot_s == pytest.approx(tot_b + shaping, abs=1e-9)


# -- invalid actions --------------------------------------------------------------------------------
def test_invalid_action_raise(ds1):
    env = UAVGBSEnv(ds1, failures=False, invalid_action="raise")  # the strict mode (not the default)
    env.reset(seed=0)
    env.step(ds1.index_of(503))
    with pytest.raises(ValueError, match=r"node id 503.*current node"):
        env.step(ds1.index_of(503))
    env.step(ds1.index_of(294))
    with pytest.raises(ValueError, match=r"action 503 \(node id 503, kind V\) from node id 294: .*already visited"):
        env.step(ds1.index_of(503))
    with pytest.raises(ValueError, match=r"A cannot"):
        env.step(ds1.start)
    far = int(np.argmax(ds1.dist[ds1.index_of(294)]))
    with pytest.raises(ValueError, match=r"arrival limit broken: node \d+: [vh] = [\d.]+ > (alpha|beta)[12]"):
        env.step(far)
    with pytest.raises(ValueError, match="out of range"):
        env.step(ds1.n)
    # the failed attempts changed nothing
    assert env.route_ids == [0, 503, 294] and env.action_masks().any()
    env.step(ds1.index_of(91))


def test_invalid_action_terminate():
    env = UAVGBSEnv("generated:60:2")  # "terminate" is the default (Gymnasium's check_env samples actions)
    env.reset(seed=0)
    bad = int(np.flatnonzero(~env.action_masks())[1])
    obs, r, term, trunc, info = env.step(bad)
    assert term and not trunc and r == -env.failure_penalty
    assert info["reason"] == "invalid_action" and not info["is_success"] and info["route"] == [0]
    assert env.observation_space.contains(obs) and not env.action_masks().any()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(bad)


def test_truncation_at_max_steps():
    env = UAVGBSEnv("generated:200:0", max_steps=2, failures=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _k in range(2):
        mask = env.action_masks()
        mask[env.instance.dest] = False  # avoid finishing
        _, r, term, trunc, info = env.step(int(np.flatnonzero(mask)[rng.integers(mask.sum())]))
    assert trunc and not term and info["reason"] == "max_steps"
    assert env.failure_penalty == 3.0  # w_station * max_steps + 1


# -- vector envs and pickling -------------------------------------------------------------------------
def _make(seed=0):
    return lambda: UAVGBSEnv(generate(50, seed=seed), observation="compact", max_candidates=16)


def test_pickle_roundtrip():
    env = _make()()
    env.reset(seed=0)
    env.step(masked_random_action(env, np.random.default_rng(0)))
    clone = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(clone.action_masks(), env.action_masks())
    assert clone.route_ids == env.route_ids


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_gymnasium_vector_env(kind):
    cls = gym.vector.SyncVectorEnv if kind == "sync" else gym.vector.AsyncVectorEnv
    venv = cls([_make(0), _make(1)])
    try:
        obs, info = venv.reset(seed=[0, 1])
        assert obs["candidate_features"].shape == (2, 16, len(FEATURE_NAMES))
        rng = np.random.default_rng(0)
        finished = 0
        for _ in range(60):
            masks = np.stack(venv.call("action_masks"))
            acts = [int(rng.choice(np.flatnonzero(m))) if m.any() else 0 for m in masks]
            obs, r, term, trunc, info = venv.step(np.array(acts))
            finished += int(np.sum(term | trunc))
            assert venv.observation_space.contains(obs)
        assert finished > 0
    finally:
        venv.close()


@pytest.mark.parametrize("kind", ["dummy", pytest.param("subproc", marks=pytest.mark.slow)])
def test_sb3_vec_env_and_masks(kind):
    from sb3_contrib.common.maskable.utils import get_action_masks
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    venv = (DummyVecEnv if kind == "dummy" else SubprocVecEnv)([_make(0), _make(1)])
    try:
        obs = venv.reset()
        rng = np.random.default_rng(0)
        dones = 0
        for _ in range(60):
            masks = get_action_masks(venv)
            assert masks.shape == (2, 52) and masks.any(axis=1).all()
            acts = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
            obs, r, done, infos = venv.step(acts)
            dones += int(done.sum())
            for d, inf in zip(done, infos):
                if d:
                    assert inf["reason"] in ("success", "dead_end") and "terminal_observation" in inf
        assert dones > 0
    finally:
        venv.close()


def test_failure_penalty_per_step_left(ds1):
    """A failure after t steps costs failure + failure_per_step_left * (max_steps - t), in
    the scalar env and (the same float64 arithmetic) the vector env."""
    kw = dict(instance=ds1, max_steps=20, reward={"failure": 10.0, "failure_per_step_left": 2.0})
    env = UAVGBSEnv(**kw)
    env.reset(seed=0)
    assert env.failure_cost(0) == 50.0 and env.failure_cost(20) == 10.0 and env.failure_cost(25) == 10.0
    bad = int(np.flatnonzero(~env.action_masks())[1])
    _, r, term, _, info = env.step(bad)
    assert term and info["reason"] == "invalid_action" and r == -(10.0 + 2.0 * 19)
    venv = gym.make_vec("UAVGBS-v1", num_envs=2, vectorization_mode="vector_entry_point", **kw)
    venv.reset(seed=0)
    _, rv, tv, _, _ = venv.step(np.array([bad, bad]))
    assert tv.all() and np.all(rv == r)
