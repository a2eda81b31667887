"""``reliability_feature=True``: the per-station ``fail_prob`` column (1 - p_j) appended to the
node and candidate features of both envs; the default observation is unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from lockstep import _cmp
from test_vector_env import lockstep

from uavgbs_env import kernels
from uavgbs_env.env import FEATURE_NAMES, UAVGBSEnv
from uavgbs_env.errors import ArgumentError
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.vector_env import UAVGBSVectorEnv

F = len(FEATURE_NAMES)


@pytest.fixture(scope="module")
def het():
    """A generated instance with heterogeneous p_j on its problem stations."""
    inst = generate(150, seed=3, reliability="beta:8,2")
    assert inst.heterogeneous
    return inst


def _expected(inst) -> np.ndarray:
    return np.where(inst.problem, 1.0 - inst.reliability, 0.0).astype(np.float32)


def _walk(env, steps=40):
    """Observations along ``steps`` seeded random candidate picks, reset at each episode end
    (the same actions for either flag: they read only the candidate mask)."""
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    out = [obs]
    for _ in range(steps):
        obs, _, te, tr, _ = env.step(int(obs["candidates"][rng.choice(np.flatnonzero(obs["candidate_mask"]))]))
        if te or tr:
            obs, _ = env.reset()
        out.append(obs)
    return out


def test_fail_prob_is_one_minus_each_stations_p(het):
    fp = _expected(het)
    assert len(np.unique(fp[het.problem])) > 5  # heterogeneous: one value per station, not one p
    env = UAVGBSEnv(instance=het, observation="full", reliability_feature=True)
    assert env.feature_names == (*FEATURE_NAMES, "fail_prob")
    assert env.observation_space["candidate_features"].shape == (64, F + 1)
    assert env.observation_space["nodes"].shape == (het.n, F + 1)
    seen = False
    for obs in _walk(env):
        assert obs["nodes"].shape == (het.n, F + 1)
        assert np.array_equal(obs["nodes"][:, -1], fp)
        cm = obs["candidate_mask"] > 0
        col = obs["candidate_features"][:, -1]
        assert np.array_equal(col[cm], fp[obs["candidates"][cm]])
        assert not col[~cm].any()  # zeros on padding
        seen |= bool(col[cm].any())
    assert seen  # some candidate is a problem station
    # failures off: nothing can fail, the column is 0 everywhere
    off = UAVGBSEnv(instance=het, observation="full", failures=False, reliability_feature=True)
    for obs in _walk(off, 4):
        assert not obs["nodes"][:, -1].any() and not obs["candidate_features"][:, -1].any()


@pytest.mark.parametrize("observation", ["full", "compact"])
@pytest.mark.parametrize("order", ["relaxed", "b"])
def test_default_observation_unchanged(het, observation, order):
    """Off (the default): F columns, and the flag only appends its column: the first F are
    the default observation bit for bit (the shipped model's input)."""
    kw = dict(instance=het, observation=observation, candidate_order=order, max_candidates=16)
    plain, extra = UAVGBSEnv(**kw), UAVGBSEnv(reliability_feature=True, **kw)
    assert plain.feature_names == FEATURE_NAMES and plain.reliability_feature is False
    assert plain.observation_space["candidate_features"].shape == (16, F)
    a, b = _walk(plain), _walk(extra)
    assert len(a) == len(b) > 1
    for x, y in zip(a, b):
        assert x["candidate_features"].shape == (16, F)
        for key in ("candidate_features", "nodes"):
            if key in x:
                y[key] = y[key][..., :F]
        _cmp(x, y)


def test_bad_flag_is_refused(het):
    with pytest.raises(ArgumentError, match="reliability_feature"):
        UAVGBSEnv(instance=het, reliability_feature="yes")


@pytest.mark.parametrize("observation", ["full", "compact"])
def test_lockstep_scalar_vector_and_both_paths_with_the_flag(het, observation):
    """Vector env == sync vector of scalar envs == the core's other path (numpy / compiled),
    bit for bit, with the flag on (lockstep's three-way check)."""
    kw = dict(instance=het, observation=observation, max_candidates=16, reliability_feature=True)
    n, ep = lockstep(kw, 4, 120, seed=2)
    assert ep > 0


def test_lockstep_generator_with_the_flag():
    """Per-slot instances (the pool tables carry the column), candidate order "b"."""
    kw = dict(generator=GeneratorConfig(n_stations=60), failures=True, observation="compact",
              max_candidates=16, candidate_order="b", reliability_feature=True)
    lockstep(kw, 3, 80, seed=4)


@pytest.mark.skipif(not kernels.AVAILABLE, reason="needs numba")
def test_compiled_equals_numpy_with_the_flag(het):
    kw = dict(instance=het, observation="compact", max_candidates=16, reliability_feature=True)
    a, b = UAVGBSVectorEnv(2, compiled=True, **kw), UAVGBSVectorEnv(2, compiled=False, **kw)
    oa, ob = a.reset(seed=1)[0], b.reset(seed=1)[0]
    rng = np.random.default_rng(0)
    for _ in range(60):
        _cmp(oa, ob)
        assert oa["candidate_features"].shape == (2, 16, F + 1)
        acts = np.array([rng.choice(np.flatnonzero(m)) if m.any() else 0 for m in a.action_masks()])
        oa, ob = a.step(acts)[0], b.step(acts)[0]
