"""``train.py --distribution``'s env (:class:`agents.mixture.MixtureVecEnv`): step for step the
scalar env on the same seeded instance sequence, its action space sized by the distribution's
largest draw, and the compiled grid relaxations it builds per instance equal to the numpy path."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agents.envs import training_reward
from agents.mixture import MixtureVecEnv
from uavgbs.suites import content_hash
from uavgbs_env import gridgraph
from uavgbs_env.distribution import FAILURE_HEAVY, InstanceDistribution
from uavgbs_env.env import UAVGBSEnv
from uavgbs_env.leggraph import LegGraph

SMALL = InstanceDistribution(n_range=(20, 60))


class _Slot:
    """One slot flown by the plain scalar env through its public API: the instance stream
    ``default_rng([seed, k])`` as the mixture's module docstring states it."""

    def __init__(self, seed: int, k: int, dist, per: int, share: float, K: int) -> None:
        self.rng, self.k, self.dist, self.per, self.share, self.K = np.random.default_rng([seed, k]), k, dist, per, share, K
        self.env: UAVGBSEnv | None = None
        self.left = 0
        self.names: list[str] = []

    def reset(self):
        if self.env is None or self.left <= 0:
            inst = self.dist.sample_routable(self.rng, name=f"train:{self.k}")
            self.names.append(content_hash(inst))
            failures = bool(self.rng.uniform() < self.share)
            ms = min(64, inst.n_stations + 1)
            self.env = UAVGBSEnv(instance=inst, failures=failures, max_steps=ms, reward=training_reward(inst, ms),
                                 max_candidates=self.K, observation="compact")
            self.env.reset(seed=int(self.rng.integers(2**31)))
            self.left = self.per
        self.left -= 1
        return self.env.reset()[0]


def test_mixture_is_the_scalar_env_in_lockstep():
    """Observations, padded masks, rewards, episode ends and their infos equal the scalar env's,
    slot by slot, over several instances per slot with failures on and off."""
    N, K, per = 3, 16, 2
    mix = MixtureVecEnv(N, distribution=SMALL, seed=5, max_candidates=K, episodes_per_instance=per)
    ref = [_Slot(5, k, SMALL, per, 0.5, K) for k in range(N)]
    obs = mix.reset()
    robs = [s.reset() for s in ref]
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(400):
        masks = mix.action_masks()
        for k, s in enumerate(ref):
            assert s.env is not None
            n = s.env.instance.n
            assert np.array_equal(masks[k, :n], s.env.action_masks()) and not masks[k, n:].any()
            for key, v in robs[k].items():
                assert np.array_equal(obs[key][k], v), key
        acts = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        obs, rew, done, infos = mix.step(acts)
        for k, s in enumerate(ref):
            assert s.env is not None
            o, r, term, trunc, info = s.env.step(int(acts[k]))
            assert rew[k] == np.float32(r) and done[k] == (term or trunc)
            if done[k]:
                ends += 1
                assert {key: infos[k][key] for key in ("is_success", "count", "length")} == \
                    {key: info[key] for key in ("is_success", "count", "length")}
                for key, v in o.items():
                    assert np.array_equal(infos[k]["terminal_observation"][key], v), key
                o = s.reset()
            robs[k] = o
    assert ends > 10 and min(len(s.names) for s in ref) >= 3  # several instances per slot were flown
    assert mix.instances_drawn == sum(len(s.names) for s in ref)  # the probe of the spaces is slot 0's first


def test_mixture_instance_sequence_is_seeded():
    def names(seed):
        mix = MixtureVecEnv(2, distribution=SMALL, seed=seed, episodes_per_instance=1)
        return [content_hash(mix.draw_instance(k)) for k in (0, 1, 0)]

    assert names(3) == names(3) and names(3) != names(4)


def test_mixture_action_space_is_the_largest_draw():
    """``Discrete(max_stations + 2)``: the distribution's largest instance, over the families it
    names (the ``tight`` family's own station counts included)."""
    tight = replace(SMALL, families=("tight", "uniform"), tight_n=(70, 90))
    for dist in (SMALL, tight):
        mix = MixtureVecEnv(2, distribution=dist, seed=0)
        mix.reset()
        assert mix.action_space.n == dist.max_stations + 2 == mix.action_masks().shape[1]
    assert tight.max_stations == 90


@pytest.mark.skipif(not gridgraph.ENABLED, reason="numba not installed (or UAVGBS_NUMBA=0)")
def test_compiled_grid_relaxations_are_the_numpy_path(monkeypatch, ds2):
    """LegGraph.length_to_go (both grids) and robust_length_to_go, compiled and numpy, bit for bit."""
    insts = [ds2] + [d.sample(np.random.default_rng([9, j])) for j, d in enumerate((SMALL, SMALL, FAILURE_HEAVY))]
    for inst in insts:
        out = {}
        for on in (False, True):
            monkeypatch.setattr(gridgraph, "ENABLED", on)
            g = LegGraph(inst.rules)
            out[on] = (*g.length_to_go(), *g.length_to_go(4), *g.robust_length_to_go(), *g.robust_length_to_go(8))
        for a, b in zip(out[False], out[True]):
            assert a.dtype == b.dtype and np.array_equal(a, b), inst.name
