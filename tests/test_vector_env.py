"""The sparse leg graph, the flight model (scalar and batched) and the native vector env
``UAVGBSVectorEnv`` in lockstep with Gymnasium's sync vector env over the scalar env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from lockstep import _cmp

import uavgbs_env
from uavgbs_env import kernels
from uavgbs_env.flight import FlightState, advance, advance_batch
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.leggraph import LegGraph
from uavgbs_env.route import simulate, simulate_batch
from uavgbs_env.vector_env import UAVGBSVectorEnv


# -- leg graph ------------------------------------------------------------------------------
def dense_legs(inst) -> np.ndarray:
    r = inst.rules
    reach = np.minimum(r.lim_v, r.lim_h)
    ok = (r.growth <= reach[None, :]) & r.target[None, :]
    np.fill_diagonal(ok, False)
    return ok


def _graph_instances(ds1, ds2):
    return [ds1, ds2] + [generate(n, seed) for n, seed in ((30, 0), (120, 1), (250, 7))]


def test_leg_graph_equals_dense_definition(ds1, ds2):
    for inst in _graph_instances(ds1, ds2):
        g = LegGraph(inst.rules)
        assert np.array_equal(g.dense(), dense_legs(inst)), inst.name
        # bit-identical distances and growth, CSR consistency
        assert np.array_equal(g.dist, inst.dist[g.sources, g.indices])
        assert np.array_equal(g.growth, inst.rules.growth[g.sources, g.indices])
        assert g.indptr[0] == 0 and g.indptr[-1] == g.n_legs and np.all(np.diff(g.indptr) == g.out_degree)
        assert g.max_leg == pytest.approx(inst.dist[dense_legs(inst)].max())
        db = inst.dist[:, inst.dest]
        for i in range(0, inst.n, max(1, inst.n // 40)):
            row = g.row(i)
            # B first, then ascending distance to B, ties by index
            key = [(-1.0 if j == inst.dest else db[j], j) for j in row]
            assert key == sorted(key)
        T, Gr, Dm = g.padded()
        assert T.shape == (inst.n, g.max_degree)
        for i in (0, inst.dest, inst.n // 2):
            k = g.out_degree[i]
            assert np.array_equal(T[i, :k], g.row(i)) and np.all(T[i, k:] == -1) and np.all(np.isinf(Gr[i, k:]))
        with pytest.raises(ValueError):
            g.padded(g.max_degree - 1)


def test_hop_bounds_are_bfs_to_b(ds1):
    g = LegGraph(ds1.rules)
    hops = g.hop_bounds()
    assert hops[ds1.dest] == 0
    adj = g.dense()
    # Bellman check: hops[i] = 1 + min over successors
    for i in range(ds1.n):
        if i == ds1.dest:
            continue
        succ = np.flatnonzero(adj[i])
        best = hops[succ].min() + 1 if succ.size else np.inf
        assert hops[i] == best
    # the optimum route has 9 legs; the bound may not exceed it
    assert hops[ds1.start] <= 9


# -- flight model ----------------------------------------------------------------------------
def _random_states(inst, rng, n_states):
    """States reached by random masked walks (failures drawn), as (node, v, h, visited)."""
    r = inst.rules
    out = []
    while len(out) < n_states:
        i, v, h = inst.start, 0.0, 0.0
        vis = np.zeros(inst.n, bool)
        vis[i] = True
        for _ in range(30):
            out.append((i, v, h, vis.copy()))
            m = r.next_mask(i, v, h, vis)
            if not m.any() or i == inst.dest:
                break
            j = int(rng.choice(np.flatnonzero(m)))
            f = bool(r.problem[j]) and rng.random() < 0.3
            *_, v, h, bad = r.step(i, j, v, h, f)
            assert bad is None
            i = j
            vis[j] = True
    return out[:n_states]


def test_scalar_and_batched_flight_agree(ds1):
    inst = generate(80, 4)
    r = inst.rules
    rng = np.random.default_rng(0)
    states = [s for s in _random_states(inst, rng, 300) if s[0] != inst.dest]
    N = len(states)
    node = np.array([s[0] for s in states])
    v = np.array([s[1] for s in states])
    h = np.array([s[2] for s in states])
    vis = np.array([s[3] for s in states])
    j = rng.integers(0, inst.n, N)
    failed = rng.random(N) < 0.5
    b = advance_batch(r, node, v, h, vis, j, failed)
    for k in range(N):
        st = FlightState(int(node[k]), float(v[k]), float(h[k]), frozenset(np.flatnonzero(vis[k]).tolist()))
        new, bad = advance(r, st, int(j[k]), bool(failed[k]))
        assert (bad is None) == bool(b.ok[k])
        if bad is None:
            assert new.v == b.v_out[k] and new.h == b.h_out[k] and new.node == j[k]
            va, ha, vo, ho, bad2 = r.step(int(node[k]), int(j[k]), float(v[k]), float(h[k]),
                                          bool(failed[k]) and bool(r.problem[j[k]]))
            assert bad2 is None and (vo, ho) == (new.v, new.h) and (va, ha) == (b.v_arr[k], b.h_arr[k])


def test_flight_matches_route_simulate(ds1):
    route_ids = [0, 503, 294, 91, 607, 540, 250, 340, 277, 612]
    idx = ds1.indices_of(route_ids)
    problems = [k for k in idx if ds1.problem[k]]
    r = ds1.rules
    rng = np.random.default_rng(1)
    patterns = rng.random((64, len(idx))) < 0.3
    batch_ok = simulate_batch(ds1, route_ids, patterns)
    N = len(patterns)
    node = np.full(N, ds1.start)
    v = np.zeros(N)
    h = np.zeros(N)
    vis = np.zeros((N, ds1.n), bool)
    vis[:, ds1.start] = True
    alive = np.ones(N, bool)
    for pos in range(1, len(idx)):
        j = np.full(N, idx[pos])
        b = advance_batch(r, node, v, h, vis, j, patterns[:, pos])
        alive &= b.ok
        node, v, h = j, b.v_out, b.h_out
        vis[:, idx[pos]] = True
    assert np.array_equal(alive, batch_ok)
    for s in range(N):
        failed = [ds1.ids[k] for pos, k in enumerate(idx) if patterns[s, pos] and ds1.problem[k]]
        tr = simulate(ds1, route_ids, failed=failed)
        st = FlightState.start(r)
        for pos in range(1, len(idx)):
            st, bad = advance(r, st, idx[pos], bool(patterns[s, pos]))
            if bad is not None:
                break
        assert (bad is None) == tr.feasible == bool(batch_ok[s])
        if tr.feasible:
            assert st.length == pytest.approx(tr.length) and st.stations == tr.count
    assert problems  # the route has problem stations, so the patterns matter


# -- vector env: lockstep with the sync vector env -------------------------------------------
def lockstep(kwargs, num_envs, steps, seed=0, unmasked=0.0):
    """Drive both vector envs with the same seeded random valid actions; returns env-steps."""
    mine = gym.make_vec("UAVGBS-v1", num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)
    ref = gym.make_vec("UAVGBS-v1", num_envs=num_envs, vectorization_mode="sync", **kwargs)
    # the core's other path (numpy where numba compiles, or compiled where it runs numpy): bit for bit
    plain = UAVGBSVectorEnv(num_envs, compiled=not mine.unwrapped._compiled, **kwargs) if kernels.AVAILABLE else None
    assert isinstance(mine.unwrapped, UAVGBSVectorEnv)
    assert mine.observation_space == ref.observation_space and mine.action_space == ref.action_space
    o1, i1 = mine.reset(seed=seed)
    o2, i2 = ref.reset(seed=seed)
    _cmp(o1, o2, "reset/obs")
    _cmp(i1, i2, "reset/info")
    if plain is not None:
        _cmp(o1, plain.reset(seed=seed)[0], "reset/obs (other path)")
    rng = np.random.default_rng(seed)
    episodes = 0
    for t in range(steps):
        m1 = mine.call("action_masks")
        m2 = np.array(ref.call("action_masks"))
        _cmp(m1, m2, f"t{t}/mask")
        acts = np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in m1])
        if unmasked:
            wild = rng.random(num_envs) < unmasked
            acts[wild] = rng.integers(0, mine.single_action_space.n, int(wild.sum()))
        out1, out2 = mine.step(acts), ref.step(acts)
        for name, x, y in zip(("obs", "reward", "terminated", "truncated", "info"), out1, out2):
            _cmp(x, y, f"t{t}/{name}")
        if plain is not None:
            for name, x, y in zip(("obs", "reward", "terminated", "truncated", "info"), out1, plain.step(acts)):
                _cmp(x, y, f"t{t}/{name} (other path)")
        episodes += int(np.sum(out1[2] | out1[3]))
    mine.close()
    ref.close()
    return steps * num_envs, episodes


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_lockstep_ds1_compact_no_failures(ds1):
    n, ep = lockstep(dict(instance=ds1, failures=False, observation="compact"), 16, 650)
    assert n >= 10_000 and ep >= 100


def test_lockstep_generated_compact_no_failures():
    inst = generate(150, 5)
    kw = dict(instance=inst, failures=False, observation="compact", max_candidates=16)
    n, ep = lockstep(kw, 16, 650, seed=3)
    assert n >= 10_000 and ep >= 100


def test_lockstep_training_kwargs(ds1):
    """The kwargs agents/envs.make_env trains with (compact, failures off, capped, training reward)."""
    from agents.envs import TRAIN_MAX_STEPS, training_reward

    kw = dict(instance=ds1, failures=False, observation="compact", max_steps=TRAIN_MAX_STEPS,
              reward=training_reward(ds1), max_candidates=64)
    lockstep(kw, 8, 150, seed=11)


def test_lockstep_failures_full_and_terminate(ds1):
    # failures on: the per-slot streams (seed + i) give the sync env's failures
    lockstep(dict(instance=ds1, failures=True, observation="compact"), 8, 250, seed=5)
    lockstep(dict(instance=ds1, failures=True, observation="full"), 4, 80, seed=6)
    lockstep(dict(instance="generated:60:2", failures=True, observation="full", max_steps=6,
                  invalid_action="terminate", max_candidates=8), 6, 200, seed=7, unmasked=0.1)


@pytest.mark.parametrize("order", ["relaxed", "b"])
def test_lockstep_candidate_orders(ds1, order):
    """Both candidate orders bit for bit, where K truncates the feasible legs (ds1 has ~27 per
    state) and where it does not (K = 64), with failures and in full mode."""
    kw = dict(instance=ds1, failures=True, observation="compact", candidate_order=order)
    for K in (8, 64):
        lockstep({**kw, "max_candidates": K}, 8, 200, seed=9)
    lockstep(dict(instance="generated:80:3", failures=False, observation="full", max_candidates=4,
                  candidate_order=order), 4, 100, seed=3)
    env = UAVGBSVectorEnv(num_envs=2, **kw, max_candidates=8)
    _, info = env.reset(seed=0)
    assert info["candidates_truncated"].all()  # the first case truncates


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_lockstep_generator_mode():
    cfg = GeneratorConfig(n_stations=50)
    lockstep(dict(generator=cfg, failures=True, observation="compact", max_candidates=16), 8, 250, seed=2)
    lockstep(dict(generator=cfg, failures=True, observation="full"), 4, 80, seed=4)


# -- vector env: failures, masks, API ---------------------------------------------------------
def test_fixed_optimum_success_rate_with_failures(ds1):
    from baselines.labels import solve

    plan = solve(ds1)
    route = ds1.indices_of(plan.route)
    assert plan.count == 8
    N = 4096
    env = UAVGBSVectorEnv(N, instance=ds1, failures=True, observation="compact", invalid_action="terminate")
    env.reset(seed=123)
    success = np.zeros(N, bool)
    alive = np.ones(N, bool)
    for pos in range(1, len(route)):
        _, _, term, trunc, info = env.step(np.full(N, route[pos]))
        success |= alive & info["is_success"]
        alive &= ~(term | trunc)
    assert not alive.any()
    p = 0.64
    se = np.sqrt(p * (1 - p) / N)
    assert abs(success.mean() - p) <= 4 * se, success.mean()


def test_masks_equal_brute_force(ds1):
    inst = generate(120, 9)
    for instance in (ds1, inst):
        env = UAVGBSVectorEnv(32, instance=instance, failures=True, observation="compact")
        env.reset(seed=1)
        rng = np.random.default_rng(2)
        r = instance.rules
        for t in range(40):
            masks = env.action_masks()
            for e in range(0, env.num_envs, 3):
                if env._done[e]:
                    assert not masks[e].any()
                    continue
                i, v, h, vis = int(env._cur[e]), float(env._v[e]), float(env._h[e]), env._visited[e]
                brute = np.zeros(instance.n, bool)
                for j in range(instance.n):
                    if vis[j] or j == i:
                        continue
                    va, ha = r.leg(i, j, v, h)
                    brute[j] = r.violation(j, va, ha) is None
                assert np.array_equal(masks[e], brute), (t, e)
            acts = np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in masks])
            env.step(acts)


def test_vector_api_and_metadata(ds1):
    env = gym.make_vec("UAVGBS-v1", num_envs=3, vectorization_mode="vector_entry_point",
                       instance="generated:40:1", observation="compact", invalid_action="raise")
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.call("action_masks").shape == (3, env.single_action_space.n)
    assert set(info) >= {"route", "_route", "action_mask", "_action_mask", "is_success", "reason"}
    # reset determinism: the same seed, the same episode
    o2, _ = env.reset(seed=0)
    _cmp(obs, o2)
    # step determinism and unshared data
    rng = np.random.default_rng(0)
    for _ in range(30):
        m = env.call("action_masks")
        acts = np.array([rng.choice(np.flatnonzero(x)) if x.any() else 0 for x in m])
        o, r, te, tr, inf = env.step(acts)
        assert env.observation_space.contains(o)
        assert r.dtype == np.float64 and te.dtype == np.bool_ and tr.dtype == np.bool_
    # partial reset, as SyncVectorEnv
    mask = np.array([True, False, True])
    _, info = env.reset(options={"reset_mask": mask})
    assert np.array_equal(info["_route"], mask) and info["route"][0] == [0]
    # invalid actions raise (the strict option) before anything moves
    env.reset(seed=0)
    before = env.unwrapped._cur.copy()
    with pytest.raises(ValueError, match="invalid action"):
        env.step(np.zeros(3, dtype=np.int64))  # A is never valid
    assert np.array_equal(before, env.unwrapped._cur)
    with pytest.raises(ValueError):
        UAVGBSVectorEnv(2, instance="generated:40:1", render_mode="human")
    env.close()
    assert "UAVGBS-v1" in gym.registry and gym.registry["UAVGBS-v1"].vector_entry_point


def test_generator_slots_draw_their_own_instances():
    env = UAVGBSVectorEnv(4, generator=GeneratorConfig(n_stations=40), observation="compact")
    env.reset(seed=0)
    insts = env.instances()
    assert len({id(x) for x in insts}) == 4
    assert len({tuple(np.round(x.xyz[1], 3)) for x in insts}) == 4
    ref = uavgbs_env.env.UAVGBSEnv(generator=GeneratorConfig(n_stations=40), observation="compact")
    ref.reset(seed=2)
    assert np.array_equal(ref.instance.xyz, insts[2].xyz)  # slot i is seeded seed + i


def test_lockstep_without_to_go_features(ds1):
    """to_go_features=False: both envs leave the nine columns 0, and still agree bit for bit."""
    kw = dict(instance=ds1, max_candidates=16, observation="full", to_go_features=False)
    lockstep(kw, num_envs=4, steps=300)
    env = gym.make("UAVGBS-v1", **kw)
    obs, _ = env.reset(seed=0)
    assert not obs["candidate_features"][:, 21:30].any() and not obs["nodes"][:, 21:30].any()
    on = gym.make("UAVGBS-v1", instance=ds1, observation="full").reset(seed=0)[0]
    assert on["nodes"][:, 21].any() and on["nodes"][:, 24].any() and on["candidate_features"][:, 25].any()
    assert on["candidate_features"][:, 28].any() and on["nodes"][:, 28].any()  # failures on: the robust columns


# -- exploring starts -------------------------------------------------------------------------


@pytest.mark.skipif(not kernels.AVAILABLE, reason="needs numba")
def test_compiled_views_are_the_arenas_arrays():
    """The kernels read their arrays through views they build from the arenas' layouts
    (kernels._state, _tables, _obs, dtype and rank written out per entry): each is the very
    array the core keeps under that name (dtype, shape, address), so a layout entry edited on
    one side only fails here, not as garbage read by the kernels."""
    env = UAVGBSVectorEnv(instance=generate(60, 1), num_envs=3, max_candidates=8)
    env.reset(seed=0)
    core = env  # the vector env is the core
    for layout, views, (buf, lay) in ((kernels.STATE, kernels._state, core._sarena),
                                      (kernels.TABLES, kernels._tables, core._tarena)):
        got = views(buf, lay)
        assert len(got) == len(layout)
        for (name, dt, nd), a in zip(layout, got):
            want = getattr(core, name)
            assert (a.dtype, a.ndim, a.shape, a.ctypes.data) == (np.dtype(dt), nd, want.shape, want.ctypes.data), name
    buf, lay = core._oarena
    for k in (0, core._obs_steps - 1):
        for (name, dt, nd), a, pool in zip(kernels.OBS, kernels._obs(buf, lay, k), core._opool):
            assert (a.dtype, a.ndim + 1, a.shape, a.ctypes.data) == (np.dtype(dt), nd, pool[k].shape,
                                                                     pool[k].ctypes.data), name


@pytest.mark.skipif(not kernels.AVAILABLE, reason="needs numba")
def test_compiled_observation_pools_are_reused_only_when_nothing_holds_them():
    """The compiled path writes each step's observation into a pool of steps (core._obs_buffers)
    that it takes again once nothing else holds any of its arrays: a dropped observation's pool
    is reused (the one buffer, every entry written again: the lockstep tests check the values),
    a held observation is never written again."""
    import copy
    import weakref

    env = UAVGBSVectorEnv(instance=generate(60, 1), num_envs=2, max_candidates=8, failures=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step():
        m = env.action_masks()
        return env.step(np.array([rng.choice(np.flatnonzero(r)) if r.any() else 0 for r in m]))[0]

    first = weakref.ref(env._oarena[0])  # no reference of the test's own
    for _ in range(2 * env._obs_steps + 1):
        step()
    assert env._oarena[0] is first()
    held = step()
    kept = copy.deepcopy(held)
    for _ in range(2 * env._obs_steps + 1):
        step()
    _cmp(held, kept, "held")
    assert env._oarena[0] is not first() and first() is not None
    del held
    for _ in range(2 * env._obs_steps + 1):
        step()
    assert env._oarena[0] is first() or env._opools[0][0][0] is first()


@pytest.mark.skipif(not kernels.AVAILABLE, reason="needs numba")
def test_scalar_env_observations_held_are_never_written_again():
    """The scalar env hands out cached views of the pool's steps (core._obs_buffers): an observation
    held (the dict, or one array of it) keeps its values while the pool turns over, and a pool
    nothing holds is taken again (no new buffer)."""
    import copy

    from uavgbs_env.env import UAVGBSEnv

    env = UAVGBSEnv(generate(60, 1), max_candidates=8)
    env.reset(seed=0)
    core, rng = env._core, np.random.default_rng(0)

    def step():
        a = rng.choice(np.flatnonzero(env.action_masks()))
        o, _, term, trunc, _ = env.step(a)
        return env.reset()[0] if term or trunc else o

    turns = 2 * core._obs_steps + 1
    held, one = step(), step()["candidate_features"]
    kept, kept_one = copy.deepcopy(held), one.copy()
    for _ in range(turns):
        step()
    _cmp(held, kept, "held")
    assert np.array_equal(one, kept_one)
    del held, one
    for _ in range(turns):
        step()
    buffers = {id(p[0][0]) for p in core._opools}
    for _ in range(3 * turns):
        step()
    assert {id(p[0][0]) for p in core._opools} <= buffers  # no new pool once nothing is held


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=pytest.mark.skipif(
    not kernels.AVAILABLE, reason="needs numba"))])
@pytest.mark.parametrize("kw", [{}, {"observation": "full"}, {"mask_in_observation": True}])
def test_observation_keys_in_the_space_order(compiled, kw):
    """Before: the compiled compact observation came in the order it was built in, not the
    space's (the numpy path's); a consumer iterating the dict got the columns in another order."""
    env = UAVGBSVectorEnv(instance=generate(60, 1), num_envs=2, compiled=compiled, **kw)
    keys = tuple(env.single_observation_space.spaces)
    obs, _ = env.reset(seed=0)
    assert tuple(obs) == keys
    obs, *_ = env.step(np.array([int(np.flatnonzero(m)[0]) for m in env.action_masks()]))
    assert tuple(obs) == keys
    scalar = uavgbs_env.UAVGBSEnv(instance=generate(60, 1), compiled=compiled, **kw)
    obs, _ = scalar.reset(seed=0)
    assert tuple(obs) == tuple(scalar.observation_space.spaces)
