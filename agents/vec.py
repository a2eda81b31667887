"""SB3 ``VecEnv`` over the native batched :class:`uavgbs_env.vector_env.UAVGBSVectorEnv`.

MaskablePPO collects rollouts from a ``stable_baselines3`` ``VecEnv``; this adapter gives
it the batched env directly (no per-env Python loop, no ``DummyVecEnv``):

- SB3 resets finished episodes in the same step (the returned observation is the next
  episode's first one, the last one goes to ``infos[i]["terminal_observation"]``), while
  Gymnasium 1.x vector envs reset on the *next* step (``AutoresetMode.NEXT_STEP``). The
  adapter resets the finished slots at once with ``reset(options={"reset_mask": done})``,
  which clears the pending autoreset of those slots, so no step is ever wasted.
- ``env_method("action_masks")`` returns the (N, n) mask (``sb3_contrib``'s
  ``get_action_masks`` stacks it); ``has_attr("action_masks")`` is True.
- Each finished episode's info carries what SB3's ``Monitor`` would record
  (``episode = {r, l, t}``) and the env's ``is_success``, ``count``, ``length``.
- Exploring starts (``explore_starts=q``): a finished slot starts its next episode, with
  probability ``q``, from a random prefix of one of the last successful routes flown here
  plus one uniformly random other leg (the vector env's ``start_routes`` / ``branch``
  reset options), so the states one decision off the policy's own path get visited and
  valued. The start state distribution changes, not the learner (still on-policy PPO: the
  forced leg is part of the reset, never a recorded action), and the optimal policy is
  the same from every state. Those episodes' returns start mid-route, so they carry no
  ``episode`` record (the logged mean return is that of episodes from A).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

INFO_KEYS = ("is_success", "count", "length", "reason")


class SB3VecEnv(VecEnv):
    """``UAVGBSVectorEnv`` as an SB3 ``VecEnv`` (see the module docstring)."""

    def __init__(self, venv: Any, seed: int | None = None, explore_starts: float = 0.0) -> None:
        if not 0.0 <= explore_starts < 1.0:
            raise ValueError(f"explore_starts must be in [0, 1), got {explore_starts}")
        if explore_starts and getattr(venv, "generator_config", None) is not None:
            raise ValueError("explore_starts needs one instance: a generator redraws it every episode")
        self.venv = venv
        self.explore_starts = float(explore_starts)
        self._rng = np.random.default_rng(seed)
        self._paths: list[list[int]] = [[] for _ in range(venv.num_envs)]
        self._explored = np.zeros(venv.num_envs, bool)
        self.successes: deque[list[int]] = deque(maxlen=256)  # recent successful routes (node indices)
        self.render_mode = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._first_seed = seed
        self._actions: np.ndarray | None = None
        self._ret = np.zeros(self.num_envs)
        self._len = np.zeros(self.num_envs, dtype=np.int64)
        self._t0 = time.time()

    # -- the VecEnv protocol --------------------------------------------------------------
    def reset(self):
        seeds = [s for s in self._seeds if s is not None]
        seed = seeds[0] if seeds else self._first_seed
        self._first_seed = None
        obs, _ = self.venv.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        self._ret[:] = 0.0
        self._len[:] = 0
        self._paths = [[] for _ in range(self.num_envs)]
        self._explored[:] = False
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        actions = self._actions
        assert actions is not None  # step_async came first
        obs, rew, term, trunc, info = self.venv.step(actions)
        if self.explore_starts:
            for k, a in enumerate(actions.tolist()):
                self._paths[k].append(a)
        done = np.logical_or(term, trunc)
        self._ret += rew
        self._len += 1
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if done.any():
            idx = np.flatnonzero(done)
            now = round(time.time() - self._t0, 6)
            for e in idx:
                infos[e] = finished_info({k: _item(info, k, e) for k in INFO_KEYS if k in info},
                                         {k: v[e] for k, v in obs.items()}, bool(trunc[e] and not term[e]),
                                         float(self._ret[e]), int(self._len[e]), now)
                if self._explored[e]:
                    del infos[e]["episode"]  # a return from mid-route: not an episode from A
            self._ret[idx] = 0.0
            self._len[idx] = 0
            new_obs, _ = self.venv.reset(options={"reset_mask": done, **self._starts(idx, info)})
            for k in obs:
                obs[k] = np.where(_expand(done, obs[k].ndim), new_obs[k], obs[k])
        return obs, rew.astype(np.float32), done, infos

    def _starts(self, idx: np.ndarray, info: dict[str, Any]) -> dict[str, Any]:
        """The reset options of the finished slots ``idx`` (exploring starts, see the module
        docstring); records their routes first."""
        if not self.explore_starts:
            return {}
        starts: dict[int, list[int]] = {}
        for e in idx.tolist():
            if bool(info["is_success"][e]):
                self.successes.append(self.venv.start_route(e) + self._paths[e])
            self._paths[e] = []
            self._explored[e] = False
            if self.successes and self._rng.random() < self.explore_starts:
                route = self.successes[int(self._rng.integers(len(self.successes)))]
                # a prefix ending anywhere from A to the last station before B
                starts[e] = route[:int(self._rng.integers(1, len(route)))]
                self._explored[e] = True
        return {"start_routes": starts, "branch": True} if starts else {}

    def close(self) -> None:
        self.venv.close()

    def has_attr(self, attr_name: str) -> bool:
        return hasattr(self.venv, attr_name)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"SB3VecEnv: cannot set {attr_name!r} on a batched env")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        out = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        if method_name == "action_masks":
            rows = list(self._get_indices(indices))
            return list(np.asarray(out)[rows])
        return [out for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def action_masks(self) -> np.ndarray:
        return self.venv.action_masks()

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs


def finished_info(values: dict[str, Any], terminal_obs: dict[str, np.ndarray], time_limit: bool, ret: float,
                  length: int, t: float) -> dict[str, Any]:
    """SB3's info of a finished episode: the env's ``values``, ``terminal_observation`` (copied),
    ``TimeLimit.truncated`` and Monitor's ``episode`` record."""
    return {**values, "terminal_observation": {k: np.array(v) for k, v in terminal_obs.items()},
            "TimeLimit.truncated": time_limit, "episode": {"r": ret, "l": length, "t": t}}


def _item(info: dict[str, Any], key: str, e: int | np.integer) -> Any:
    v = info[key][e]
    return v.item() if isinstance(v, np.generic) else v


def _expand(mask: np.ndarray, ndim: int) -> np.ndarray:
    return mask.reshape(mask.shape + (1,) * (ndim - 1))
