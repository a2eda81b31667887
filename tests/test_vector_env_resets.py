"""The native vector env's resets: start routes, copy_from, autoreset modes, common random numbers,
batched agent episodes and per-station reliability (split from test_vector_env.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from lockstep import _cmp

import uavgbs_env
from uavgbs_env.generator import generate
from uavgbs_env.route import simulate
from uavgbs_env.vector_env import UAVGBSVectorEnv


def test_start_routes_resume_the_flight_and_branch_within_the_candidates(ds1):
    """``start_routes``: a slot started after a prefix of the optimum and then flown along
    it ends with the optimum's length, count and route; ``branch`` adds one candidate leg
    (never B, a move left), the same one for the same seed; bad starts are refused."""
    from baselines.labels import solve
    from uavgbs_env.errors import ArgumentError

    plan = solve(ds1)
    r = [ds1.index_of(x) for x in plan.route]
    env = UAVGBSVectorEnv(num_envs=3, instance=ds1, max_candidates=16)
    env.reset(seed=0)
    mask = np.array([True, True, False])
    obs, _ = env.reset(options={"reset_mask": mask, "start_routes": {0: r[:4]}})
    assert env.start_route(0) == r[:4] and env.start_route(1) == [r[0]] == env.start_route(2)
    assert obs["global"][0, 5] > 0 and obs["global"][1, 5] == 0  # stations so far (count)
    for k, j in enumerate(r[4:]):
        acts = np.array([j, obs["candidates"][1, 0], obs["candidates"][2, 0]])
        obs, rew, term, trunc, info = env.step(acts)
        assert term[0] == (k == len(r) - 5)
    assert info["is_success"][0] and info["route"][0] == plan.route
    assert info["length"][0] == pytest.approx(plan.length, rel=1e-12) and info["count"][0] == plan.count
    seen = set()
    for seed in range(12):
        got, again = [], []
        for out in (got, again):
            env.reset(seed=seed, options={"reset_mask": mask, "start_routes": {0: r[:3], 1: r[:3]}, "branch": True})
            out.extend(env.start_route(0))
        assert got == again  # the slot's generator draws the branch
        assert got[:3] == r[:3] and len(got) == 4 and got[3] != ds1.dest
        assert got[3] in {int(c) for c in _candidates_after(ds1, r[:3])}
        assert env.action_masks()[0].any()
        seen.add(got[3])
    assert len(seen) > 1  # the branch is random
    for bad in ({0: [r[0], r[0]]}, {0: r[:2] + [ds1.dest]}, {2: r[:2]}, {0: [r[1]]}):
        with pytest.raises(ArgumentError, match="start_routes"):
            env.reset(options={"reset_mask": mask, "start_routes": bad})
    with pytest.raises(ArgumentError, match="unknown option"):
        env.reset(options={"start_route": {}})


def _candidates_after(inst, route):
    """The first 16 feasible nodes after ``route`` closest to B (the scalar env's candidates in
    the ``"b"`` order: where an exploring start's branch is drawn, whatever the env's order)."""
    env = gym.make("UAVGBS-v1", instance=inst, max_candidates=16, candidate_order="b").unwrapped
    env.reset(seed=0)
    for j in route[1:]:
        obs, *_ = env.step(j)
    return obs["candidates"][obs["candidate_mask"] > 0]


def test_exploring_starts_adapter(ds1):
    """SB3 adapter with ``explore_starts``: a share of the episodes start off recorded
    successful routes (every one re-checks through the route checker), and those carry
    no ``episode`` record."""
    from agents.envs import native_vec_env
    from agents.vec import SB3VecEnv

    v = SB3VecEnv(native_vec_env(8, instance=ds1, max_candidates=16), seed=0, explore_starts=0.5)
    obs = v.reset()
    rng = np.random.default_rng(0)
    records = explored = 0
    for _ in range(1500):
        m = v.action_masks()
        acts = np.array([obs["candidates"][e][0] if rng.random() < 0.9 else rng.choice(np.flatnonzero(m[e]))
                         for e in range(8)])
        v.step_async(acts)
        obs, _, done, infos = v.step_wait()
        for e in np.flatnonzero(done):
            records += "episode" in infos[e]
            explored += "episode" not in infos[e]
    assert records > 50 and explored > 50 and len(v.successes) > 10
    for route in list(v.successes)[-20:]:
        assert simulate(ds1, route, ids=False).feasible
    with pytest.raises(ValueError, match="explore_starts"):
        SB3VecEnv(native_vec_env(2, instance=ds1), explore_starts=1.0)


def test_start_routes_lockstep_with_the_scalar_env(ds1):
    """The scalar env's ``start_route`` and the vector env's ``start_routes`` start at the
    same state (observation, info, mask bit for bit) and then step alike; a branch is a
    candidate leg in both, and a bad start is refused by both."""
    from baselines.labels import solve
    from uavgbs_env.errors import ArgumentError

    r = [ds1.index_of(x) for x in solve(ds1).route]
    kw = dict(instance=ds1, failures=False, observation="compact", max_candidates=16)
    mine = UAVGBSVectorEnv(num_envs=4, **kw)
    refs = [gym.make("UAVGBS-v1", **kw).unwrapped for _ in range(4)]
    rng = np.random.default_rng(0)
    for rep in range(8):
        starts = {e: r[:int(rng.integers(1, len(r)))] for e in range(4)}
        o1, i1 = mine.reset(seed=rep, options={"start_routes": starts})
        for e, env in enumerate(refs):
            o2, i2 = env.reset(seed=rep + e, options={"start_route": starts[e]})
            _cmp({k: v[e] for k, v in o1.items()}, o2, f"{rep}/{e}/obs")
            for k in ("route", "count", "length", "steps", "v", "h"):
                if k in i2:
                    _cmp(np.asarray(i1[k][e]), np.asarray(i2[k]), f"{rep}/{e}/info/{k}")
        live = np.ones(4, bool)
        for t in range(12):
            m1 = mine.action_masks()
            for e, env in enumerate(refs):
                if live[e]:
                    _cmp(m1[e], env.action_masks(), f"{rep}/t{t}/{e}/mask")
            acts = np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in m1])
            o1, rew, term, trunc, _ = mine.step(acts)
            for e, env in enumerate(refs):
                if live[e]:
                    o2, r2, te2, tr2, _ = env.step(int(acts[e]))
                    _cmp({k: v[e] for k, v in o1.items()}, o2, f"{rep}/t{t}/{e}/obs")
                    assert (rew[e], term[e], trunc[e]) == (r2, te2, tr2)
                    live[e] = not (te2 or tr2)
            if not live.any():
                break
    env = gym.make("UAVGBS-v1", **kw).unwrapped
    for seed in range(5):
        obs, info = env.reset(seed=seed, options={"start_route": r[:3], "branch": True})
        assert env.route[:3] == r[:3] and len(env.route) == 4 and env.route[3] in set(_candidates_after(ds1, r[:3]))
        assert env.action_masks().any() and info["route"] == [int(x) for x in ds1.ids[env.route]]
    with pytest.raises(ArgumentError, match="start_route"):
        env.reset(options={"start_route": [r[1], r[2]]})



def test_copy_from_is_start_routes_without_the_replay(ds1):
    """``copy_from``: slots started at other slots' live states (two copies of one source
    included) equal, bit for bit, slots started from those sources' routes by ``start_routes``,
    and then fly the same episodes under the same moves; copies into a slot not reset, from an
    unknown slot or a finished episode, a slot given both, and copies in generator mode are
    refused."""
    from baselines.labels import solve
    from uavgbs_env.errors import ArgumentError

    plan = solve(ds1)
    r = [ds1.index_of(x) for x in plan.route]
    env = UAVGBSVectorEnv(num_envs=4, instance=ds1, max_candidates=16)
    first, _ = env.reset(seed=0, options={"start_routes": {0: r[:3], 1: r[:2]}})
    env.step(np.array([r[3], r[2], first["candidates"][2, 0], first["candidates"][3, 0]]))  # 0 at r[:4], 1 at r[:3]
    copied, _ = env.reset(seed=0, options={"copy_from": {0: 0, 1: 0, 2: 1}})
    ref = UAVGBSVectorEnv(num_envs=4, instance=ds1, max_candidates=16)
    replayed, _ = ref.reset(seed=0, options={"start_routes": {0: r[:4], 1: r[:4], 2: r[:3]}})
    for k in copied:
        assert np.array_equal(copied[k], replayed[k]), k
    assert [env.start_route(e) for e in range(4)] == [ref.start_route(e) for e in range(4)]
    assert env.start_route(0) == r[:4] and env.start_route(3) == [r[0]]
    for name in ("_cur", "_v", "_h", "_visited", "_length", "_count", "_steps"):
        assert np.array_equal(getattr(env, name), getattr(ref, name)), name
    rng = np.random.default_rng(0)
    for _ in range(12):  # the same moves from here on: the same episodes
        m = env.action_masks()
        assert np.array_equal(m, ref.action_masks())
        acts = np.array([rng.choice(np.flatnonzero(m[e])) if m[e].any() else 0 for e in range(4)])
        (o1, r1, t1, u1, i1), (o2, r2, t2, u2, i2) = env.step(acts), ref.step(acts)
        assert all(np.array_equal(o1[k], o2[k]) for k in o1)
        assert np.array_equal(r1, r2) and np.array_equal(t1, t2) and np.array_equal(u1, u2)
        assert [list(x) for x in i1["route"]] == [list(x) for x in i2["route"]]
    env.reset(seed=0)
    mask = np.array([True, True, False, True])
    for bad, match in (({2: 0}, "not reset here"), ({0: 9}, "no slot 9")):
        with pytest.raises(ArgumentError, match=match):
            env.reset(options={"reset_mask": mask, "copy_from": bad})
    with pytest.raises(ArgumentError, match="both"):
        env.reset(options={"start_routes": {0: r[:2]}, "copy_from": {0: 1}})
    last, _ = env.reset(seed=0, options={"start_routes": {0: r[:-1]}})
    _, _, term, _, _ = env.step(np.array([r[-1], *last["candidates"][1:, 0]]))
    assert term[0]
    with pytest.raises(ArgumentError, match="is over"):
        env.reset(options={"copy_from": {1: 0}})
    gen = UAVGBSVectorEnv(num_envs=2, generator=True, max_candidates=16)
    gen.reset(seed=0)
    with pytest.raises(ArgumentError, match="generator"):
        gen.reset(options={"copy_from": {0: 1}})


# -- the one core: autoreset modes, common random numbers --------------------------------------
@pytest.mark.parametrize("mode", ["same_step", "disabled"])
def test_autoreset_modes(mode):
    """SAME_STEP and DISABLED against the sync vector env over the same core's scalar envs."""
    kw = dict(instance="generated:60:2", failures=True, max_candidates=8, max_steps=6)
    mine = UAVGBSVectorEnv(4, autoreset_mode=mode, **kw)
    ref = gym.vector.SyncVectorEnv([lambda: gym.make("UAVGBS-v1", **kw) for _ in range(4)],
                                   autoreset_mode=AutoresetMode[mode.upper()])
    assert mine.autoreset_mode == AutoresetMode[mode.upper()] == mine.metadata["autoreset_mode"]
    o1, _ = mine.reset(seed=3)
    o2, _ = ref.reset(seed=3)
    rng = np.random.default_rng(0)
    ended = 0
    for t in range(120):
        m = mine.action_masks()
        acts = np.array([rng.choice(np.flatnonzero(x)) if x.any() else 0 for x in m])
        o1, r1, te1, tr1, i1 = mine.step(acts)
        o2, r2, te2, tr2, i2 = ref.step(acts)
        _cmp(o1, o2, f"t{t}/obs")
        _cmp((r1, te1, tr1), (r2, te2, tr2), f"t{t}/step")
        done = te1 | tr1
        ended += int(done.sum())
        if mode == "same_step" and done.any():
            assert np.array_equal(i1["_final_obs"], done)
            for e in np.flatnonzero(done):
                _cmp(i1["final_obs"][e], i2["final_obs"][e], f"t{t}/final_obs")
            _cmp(i1["final_info"], i2["final_info"], f"t{t}/final_info")
            _cmp({k: v for k, v in i1.items() if "final" not in k}, {k: v for k, v in i2.items() if "final" not in k})
        if mode == "disabled" and done.any():
            with pytest.raises(RuntimeError, match="reset"):
                mine.step(acts)
            mine.reset(options={"reset_mask": done})
            ref.reset(options={"reset_mask": done})
    assert ended >= 20
    with pytest.raises(ValueError, match="autoreset_mode"):
        UAVGBSVectorEnv(2, autoreset_mode="later", **kw)


def test_failure_draws_are_common_random_numbers(ds1):
    """reset(options={"failure_draws": u}) on the vector env flies the failures the scalar env
    flies with the same u, slot by slot (what the many-episode flyers rely on)."""
    from baselines.heuristics import failure_draws

    u = failure_draws(ds1, 6, seed=0)
    venv = UAVGBSVectorEnv(6, instance=ds1, max_candidates=16)
    venv.reset(seed=0, options={"failure_draws": u})
    envs = [uavgbs_env.env.UAVGBSEnv(ds1, max_candidates=16) for _ in range(6)]
    for e, env in enumerate(envs):
        env.reset(seed=100 + e, options={"failure_draws": u[e]})
    live = np.ones(6, bool)
    while live.any():
        m = venv.action_masks()
        acts = np.array([int(np.flatnonzero(x)[0]) if x.any() else 0 for x in m])  # the first valid node
        _, r, te, tr, info = venv.step(acts)
        for e in np.flatnonzero(live):
            _, rs, tes, trs, inf = envs[e].step(int(acts[e]))
            assert rs == r[e] and tes == te[e] and trs == tr[e] and inf["failed"] == info["failed"][e]
        live &= ~(te | tr)
    with pytest.raises(ValueError, match="failure_draws"):
        venv.reset(options={"failure_draws": u[:, :5]})


def test_batched_agent_episodes_are_the_one_at_a_time_episodes(ds1):
    """fly_episodes (what `uavgbs fly --policy agent:...` uses) flies every episode of the same
    draws together in the vector env and gets run_agent's outcomes, episode by episode."""
    import agents
    from agents.rollout import run_agent
    from agents.solver import fly_episodes
    from baselines.heuristics import failure_draws

    agent = agents.load("pretrained")
    inst = generate(120, seed=4)
    u = failure_draws(inst, 24, seed=1)
    batched = fly_episodes(agent, inst, u, batch=10)  # three batches, the last one short
    assert batched == [run_agent(agent, inst, u[e]) for e in range(24)]
    assert fly_episodes(agent, inst, None, episodes=2) == [run_agent(agent, inst)] * 2


def test_per_station_reliability_in_the_env(ds1):
    """Rule 6 with each station's own p_j (Instance.reliability): a problem station with
    p_j = 1e-12 fails (for any u >= 1e-12) even where the instance's p is 1, the others never."""
    from baselines.labels import solve

    inst = ds1.with_reliability(None)
    route = inst.indices_of(solve(inst).route)
    probs = [j for j in route if inst.problem[j]]
    assert probs
    p = np.full(inst.n, np.nan)
    p[probs[0]] = 1e-12  # fails unless u < 1e-12
    het = ds1.__class__(inst.ids, inst.xyz, inst.kinds, inst.problem, inst.params.with_overrides({"p": 1.0}),
                        "het", None, None, p)
    env = UAVGBSVectorEnv(3, instance=het, observation="compact")
    env.reset(seed=0)
    for j in route[1:]:
        _, _, te, tr, info = env.step(np.full(3, j))
        if te.any() or tr.any():
            break
    assert all(f == [int(het.ids[probs[0]])] for f in info["failed"])
