"""Training over a distribution of instances: an SB3 ``VecEnv`` of slots whose instances
(layout, size, mission parameters, failures on or off) are redrawn as episodes end.

Each slot runs its own :class:`~uavgbs_env.env.UAVGBSEnv` (compact observation, the
training reward of :mod:`agents.envs`) on an instance drawn from an
:class:`~uavgbs_env.distribution.InstanceDistribution`; after ``episodes_per_instance``
episodes the slot draws a new instance. Instances differ in size, so the adapter's action
space is ``Discrete(n_max)`` (``n_max`` = the largest node count the distribution draws)
and each slot's (n,) action mask is padded with False: the candidate policy reads only
the candidate slots (node indices of the slot's own instance), so nothing else changes.
A drawn instance whose B is not reachable even in the relaxed leg graph (hop bound
infinite) is redrawn: it could teach nothing.

Randomness: slot ``k``'s instance stream is ``default_rng([seed, k])``; the failures are
its env's own ``np_random`` (seeded from the same stream).

Speed (``benchmarks/results/mixture_speed.md``): a new instance costs its leg graph and the
relaxation tables the observation reads (stations to go, length to go, and with failures the
robust lengths: all compiled, :mod:`uavgbs_env.gridgraph`), tens of milliseconds, about once per
``episodes_per_instance`` episodes of a slot (and 128 at the first reset, paid once per run); a step calls each slot's env core once
(``tests/test_mixture.py``: the scalar env in lockstep). The slots are not one batched core:
instances differ in node count and mission parameters, which the core keeps per env.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from uavgbs_env.distribution import InstanceDistribution
from uavgbs_env.env import UAVGBSEnv
from uavgbs_env.errors import ArgumentError
from uavgbs_env.instance import Instance

from .envs import TRAIN_MAX_STEPS, training_reward
from .vec import finished_info


class MixtureVecEnv(VecEnv):
    """``num_envs`` slots over ``distribution`` (see the module docstring)."""

    def __init__(self, num_envs: int, distribution: InstanceDistribution | None = None, seed: int = 0,
                 max_candidates: int = 16, episodes_per_instance: int = 4, failure_share: float = 0.5,
                 max_steps: int = TRAIN_MAX_STEPS, length_weight: float = 1.0, to_go_features: bool = True,
                 candidate_order: str | None = None, reliability_feature: bool = False) -> None:
        self.distribution = distribution or InstanceDistribution()
        self.length_weight = float(length_weight)
        self.to_go_features = bool(to_go_features)
        self.reliability_feature = bool(reliability_feature)
        self.candidate_order = candidate_order
        self.K = int(max_candidates)
        self.episodes_per_instance = int(episodes_per_instance)
        self.failure_share = float(failure_share)
        self.max_steps = int(max_steps)
        self.n_max = int(self.distribution.max_stations) + 2  # A and B besides the stations
        self.seed_value = int(seed)
        self.rngs = [np.random.default_rng([self.seed_value, k]) for k in range(num_envs)]
        self.envs: list[UAVGBSEnv | None] = [None] * num_envs
        self.left = np.zeros(num_envs, dtype=np.int64)
        self.instances_drawn = 0
        probe = self._make(0)
        # a spaces.Dict at run time; gymnasium types Dict as Space[dict[str, Space]], not a Space of its samples
        obs_space = self._space(probe.observation_space)  # type: ignore[arg-type]
        self.render_mode = None
        super().__init__(num_envs, obs_space, spaces.Discrete(self.n_max))
        self.envs[0] = probe
        self._actions = np.zeros(num_envs, dtype=np.int64)
        self._ret = np.zeros(num_envs)
        self._len = np.zeros(num_envs, dtype=np.int64)
        self._t0 = time.time()
        self._obs: dict[str, np.ndarray] = {k: np.zeros((num_envs, *cast(tuple[int, ...], s.shape)), dtype=s.dtype)
                                            for k, s in obs_space.spaces.items()}

    # -- slots ----------------------------------------------------------------------------
    def _space(self, single: spaces.Dict) -> spaces.Dict:
        d = dict(single.spaces)
        d["candidates"] = spaces.Box(0, self.n_max - 1, (self.K,), np.int64)
        return spaces.Dict(d)

    def draw_instance(self, k: int) -> Instance:
        return self.distribution.sample_routable(self.rngs[k], name=f"train:{k}")

    def _make(self, k: int) -> UAVGBSEnv:
        inst = self.draw_instance(k)
        self.instances_drawn += 1
        failures = bool(self.rngs[k].uniform() < self.failure_share)
        ms = min(self.max_steps, inst.n_stations + 1)
        reward = training_reward(inst, ms, length_weight=self.length_weight)
        env = UAVGBSEnv(instance=inst, failures=failures, max_steps=ms, reward=reward,
                        max_candidates=self.K, observation="compact", to_go_features=self.to_go_features,
                        candidate_order=self.candidate_order, reliability_feature=self.reliability_feature)
        env.reset(seed=int(self.rngs[k].integers(2**31)))
        self.left[k] = self.episodes_per_instance
        return env

    def _reset_slot(self, k: int) -> None:
        env = self.envs[k]
        if env is None or self.left[k] <= 0:
            env = self.envs[k] = self._make(k)
            obs, _ = env.reset()
        else:
            obs, _ = env.reset()
        self.left[k] -= 1
        self._put(k, obs)

    def _put(self, k: int, obs: dict[str, np.ndarray]) -> None:
        for key, buf in self._obs.items():
            buf[k] = obs[key]

    def _copy_obs(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs.items()}

    # -- the VecEnv protocol ----------------------------------------------------------------
    def reset(self):
        seeds = [s for s in self._seeds if s is not None]
        if seeds:
            self.rngs = [np.random.default_rng([int(seeds[0]), k]) for k in range(self.num_envs)]
            self.envs = [None] * self.num_envs
        self._reset_seeds()
        self._reset_options()
        for k in range(self.num_envs):
            self._reset_slot(k)
        self._ret[:] = 0.0
        self._len[:] = 0
        return self._copy_obs()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        """Each slot's env core stepped directly (``UAVGBSEnv.step`` without its per-step checks
        and info dict: the actions come from the masks, the infos are read at episode ends)."""
        rew = np.zeros(self.num_envs, dtype=np.float32)
        done = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        zero = np.zeros(1, np.int64)
        for k, (env, j) in enumerate(zip(self.envs, self._actions.tolist())):
            assert env is not None  # reset() fills every slot
            core = env._core
            if not 0 <= j < core.n:
                raise ArgumentError(f"slot {k}: action {j} out of range: its instance has {core.n} nodes")
            r, term, trunc = core._advance(zero, np.array([j]))
            obs = core._observe()
            rew[k] = r[0]
            self._ret[k] += r[0]
            self._len[k] += 1
            if term[0] or trunc[0]:
                done[k] = True
                values = {"is_success": bool(core._success[0]), "count": int(core._count[0]),
                          "length": float(core._length[0])}
                infos[k] = finished_info(values, {key: v[0] for key, v in obs.items()}, bool(trunc[0] and not term[0]),
                                         float(self._ret[k]), int(self._len[k]), round(time.time() - self._t0, 6))
                self._ret[k] = 0.0
                self._len[k] = 0
                self._reset_slot(k)
            else:
                for key, buf in self._obs.items():
                    buf[k] = obs[key][0]
        return self._copy_obs(), rew, done, infos

    def action_masks(self) -> np.ndarray:
        m = np.zeros((self.num_envs, self.n_max), dtype=bool)
        for k, env in enumerate(self.envs):
            assert env is not None  # reset() fills every slot (and resets a finished one at once)
            row = env._core._mask[0]
            m[k, :row.size] = row
        return m

    def close(self) -> None:
        self.envs = [None] * self.num_envs

    def has_attr(self, attr_name: str) -> bool:
        return hasattr(self, attr_name)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":  # SB3 asks before the slots exist; the slots never render
            return [None for _ in self._get_indices(indices)]
        return [getattr(self.envs[i], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for i in self._get_indices(indices):
            setattr(self.envs[i], attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        if method_name == "action_masks":
            return list(self.action_masks()[list(self._get_indices(indices))])
        return [getattr(self.envs[i], method_name)(*method_args, **method_kwargs) for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs
