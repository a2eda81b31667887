"""Decision-time search (agents.search): its continuations start from the true state, and
with failures off it is never worse than the network it rolls out (the rollout algorithm's
policy improvement, exact when the continuations are deterministic)."""

from __future__ import annotations

import pytest

import agents
from agents.rollout import run_agent
from agents.search import RolloutSearch, fly_with_search
from baselines.heuristics import failure_draws
from baselines.labels import is_feasible
from uavgbs.policies import make_runner
from uavgbs.suites import get_suite
from uavgbs_env.distribution import failure_heavy_instance
from uavgbs_env.errors import UsageError


@pytest.fixture(scope="module")
def agent():
    return agents.load("pretrained")


@pytest.fixture(scope="module")
def tight():
    return failure_heavy_instance("validation", 5, require=is_feasible)


def test_continuations_replay_the_true_state_with_its_failures(agent, tight):
    inst = tight
    u = failure_draws(inst, 30, 0)
    search = RolloutSearch(agent)
    checked = 0
    for e in range(len(u)):
        ep = run_agent(agent, inst, u[e])
        route = inst.indices_of(ep.route)
        failed = set(inst.indices_of(ep.failed))
        first = next((t for t, j in enumerate(route) if j in failed), None)
        if first is None or first + 2 >= len(route):
            continue
        for t in (first + 1, len(route) - 1):  # just after the first failure, and the last move
            ok, count, length = search.continuations(inst, route[:t], [j for j in route[:t] if j in failed],
                                                     [route[t]], 1, True, ("test", e, t), u=u[e][None])
            assert (bool(ok[0]), int(count[0])) == (ep.success, ep.count)
            assert length[0] == pytest.approx(ep.length, rel=1e-12)
        checked += 1
    assert checked >= 3  # episodes with a failure and moves after it


def test_search_without_failures_is_never_worse_than_the_network(agent):
    suite = get_suite("gen200-ds2")
    search = RolloutSearch(agent)
    for k in range(3):
        inst = suite.instance(k)
        base, ep = run_agent(agent, inst), fly_with_search(search, inst, None)
        kb = (not base.success, base.count, round(base.length, 6))
        ks = (not ep.success, ep.count, round(ep.length, 6))
        assert ks <= kb
    assert search.searches > 0


def test_search_decisions_are_a_function_of_the_state(agent, tight):
    u = failure_draws(tight, 4, 1)
    first = [fly_with_search(RolloutSearch(agent, rollouts=8), tight, x) for x in u]
    again = RolloutSearch(agent, rollouts=8)
    for x, ep in zip(u, first):
        e2 = fly_with_search(again, tight, x)
        assert (e2.route, e2.failed, e2.success) == (ep.route, ep.failed, ep.success)


def test_agent_search_spec():
    r = make_runner("agent:pretrained")  # the shipped agent flies with its search
    assert r.name == "agent:pretrained" and r.search is not None
    assert make_runner("agent-net:pretrained").search is None
    with pytest.raises(UsageError, match="agent-net:pretrained"):
        make_runner("agent-net:")
    with pytest.raises(UsageError, match="no such model"):
        make_runner("agent-net:no/such/model.zip")
    with pytest.raises(UsageError, match="agent:PATH flies with the search now"):
        make_runner("agent+search:pretrained")
    with pytest.raises(ValueError):
        RolloutSearch(r.agent, top=0)


def test_safe_base_is_the_envs_ranking():
    """The continuation rule ranks the env's own candidate rows: "safe" never picks a node after
    which B needs a problem station when some candidate does not (or B)."""
    import numpy as np

    from agents.search import _rule
    from uavgbs_env.features import FEATURE_NAMES
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    inst = get_suite("failure-heavy").instance(8)
    rows = np.arange(16)
    rng = np.random.default_rng(0)
    sd = FEATURE_NAMES.index("safe_dead_end")
    for failures in (False, True):
        env = UAVGBSVectorEnv(num_envs=16, instance=inst, failures=failures, candidate_order="relaxed",
                              max_candidates=64, full_info=False)
        obs, _ = env.reset(seed=0)
        checked = 0
        for _ in range(12):
            live = obs["candidate_mask"].any(axis=1)
            pick = _rule(obs, rows, "safe")
            for e in np.flatnonzero(live):
                real = obs["candidate_mask"][e] > 0
                safe_dead = obs["candidate_features"][e, real, sd]
                at = np.flatnonzero(obs["candidates"][e, real] == pick[e])[0]
                assert safe_dead[at] == safe_dead.min() or obs["candidate_features"][e, real, 7][at] == 1  # or B
                checked += 1
            m = env.action_masks()
            obs = env.step(np.array([rng.choice(np.flatnonzero(r)) if r.any() else 0 for r in m]))[0]
        assert checked > 50


def test_bases_are_chosen_at_a_and_the_winning_base_is_followed(agent, monkeypatch):
    """The safe ranking is rolled out only where it beats the network from A (suite instance 8: it
    does, 0.61 against 0.30 from A; instance 4: it does not), and after a move it won, its next move
    is the incumbent (first) of the next search."""
    suite = get_suite("failure-heavy")
    s = RolloutSearch(agent)
    assert s.active_bases(suite.instance(4), True) == (0,)
    inst = suite.instance(8)
    s = RolloutSearch(agent)
    assert s.active_bases(inst, True) == (0, 1)
    assert RolloutSearch(agent, bases=("net",)).active_bases(inst, True) == (0,)
    seen = []
    real = RolloutSearch._search

    def spy(self, instance, route, failed, cands, failures, key, active):
        out = real(self, instance, route, failed, cands, failures, key, active)
        seen.append((list(route), list(failed), cands, out))
        return out

    monkeypatch.setattr(RolloutSearch, "_search", spy)
    for x in failure_draws(inst, 3, 0):
        fly_with_search(s, inst, x)
    followed = 0
    for (route, _f, _, (move, base)), (route2, failed2, cands2, _) in zip(seen, seen[1:]):
        if base == 1 and route2 == route + [move]:
            assert cands2[0] == s._move(inst, route2, failed2, True, "safe")
            followed += 1
    assert followed >= 1


def test_safe_ranking_policy_flies_the_search_rule(agent):
    """agents.search:SafeRanking (a leaderboard policy, in the scalar env the leaderboard drives) flies
    the episodes the search's rule base flies from A in the batched env, draw for draw."""
    import numpy as np

    from agents.search import SafeRanking
    from uavgbs.policies import make_runner

    inst = get_suite("failure-heavy").instance(8)
    u = failure_draws(inst, 24, 0)
    runner = make_runner("agents.search:SafeRanking")
    assert isinstance(runner.policy, SafeRanking)
    eps = [runner.fly(inst, x) for x in u]
    s = RolloutSearch(agent)
    A = [inst.start]
    ok, _, _ = s.continuations(inst, A, [], [s._move(inst, A, [], True, "safe")], len(u), True, ("t",), u=u,
                               base="safe")
    assert np.array_equal(ok, [e.success for e in eps])
    assert 0 < ok.sum() < len(u)  # both outcomes occur
