"""Environments for training and evaluating agents: the env's own class, with the
training reward and episode cap used by :mod:`agents.training`.

Training reward
---------------
The env's default weights provably rank *every* pair of episodes count-first, but the
price is a length weight of ``1 / (n_stations * longest leg)``: on dataset 1 the whole
length term of a route is below 0.01, and the 7 % greedy-vs-optimum difference is a
return difference of 0.0004, far below PPO's noise. The agent trains instead with

- ``station = 1`` per station, ``length = 1 / |AB|`` per metre,
- potential shaping toward B with weight 1 (``Phi = -d(., B) / |AB|``), so a leg's
  reward is minus its *detour* ``(d(i, j) + d(j, B) - d(i, B)) / |AB|`` minus the
  station penalty (the shaping telescopes to the same constant for every success),
- a dead-end penalty ``failure`` (default ``max_steps``) plus 1 per step left before
  ``max_steps`` (``failure_per_step_left``): a dead end after ``t`` legs costs about the
  same whenever it happens. Without that term an early dead end saves the station
  penalties a long failing episode pays, and on dataset 2 (where a random policy almost
  never reaches B) PPO learned to fly into a dead end at the second leg (measured: a
  return of -66 against -81 for wandering; every later evaluation failed).

Every route is at least ``|AB|`` long, so this ranks count-first among all routes
shorter than ``2 |AB|`` (a count difference of one is worth ``|AB|`` of length), which
covers every sensible route on the contest-shaped data; evaluation never uses the
reward: it compares (count, length) lexicographically.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym

from uavgbs_env.env import UAVGBSEnv
from uavgbs_env.generator import GeneratorConfig
from uavgbs_env.instance import Instance

TRAIN_MAX_STEPS = 64  # episode cap while training (routes of interest have far fewer legs)


def training_reward(instance: Instance, max_steps: int = TRAIN_MAX_STEPS,
                    failure: float | None = None, length_weight: float = 1.0) -> dict[str, float]:
    """Reward weights of the training env for ``instance`` (see the module docstring);
    ``length_weight`` scales the length term (``length_weight / |AB|`` per metre)."""
    ab = max(float(instance.distance(instance.start, instance.dest)), 1.0)
    return {"station": 1.0, "length": float(length_weight) / ab, "shaping": float(length_weight),
            "failure": float(max_steps if failure is None else failure), "failure_per_step_left": 1.0}


def make_env(instance: Instance | None = None, generator: GeneratorConfig | bool | None = None,
             failures: bool = False, seed: int | None = None, max_steps: int | None = TRAIN_MAX_STEPS,
             reward: dict[str, float] | None = None, max_candidates: int = 64, params=None,
             observation: str = "compact", length_weight: float = 1.0, to_go_features: bool = True,
             candidate_order: str | None = None, reliability_feature: bool = False) -> UAVGBSEnv:
    """A compact-observation env for training (training reward unless ``reward`` is given)."""
    kw = _train_kwargs(instance, generator, failures, max_steps, reward, params, length_weight)
    env = UAVGBSEnv(max_candidates=max_candidates, observation=observation, to_go_features=to_go_features,
                    candidate_order=candidate_order, reliability_feature=reliability_feature, **kw)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def native_vec_env(num_envs: int, instance: Instance | None = None, generator: GeneratorConfig | bool | None = None,
                   failures: bool = False, max_steps: int | None = TRAIN_MAX_STEPS,
                   reward: dict[str, float] | None = None, max_candidates: int = 64, params=None,
                   observation: str = "compact", length_weight: float = 1.0, to_go_features: bool = True,
                   candidate_order: str | None = None, reliability_feature: bool = False):
    """The batched training env (:class:`uavgbs_env.vector_env.UAVGBSVectorEnv`) with the same
    episode cap and reward as :func:`make_env` (and without the per-slot info lists, which
    training never reads)."""
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    kw = _train_kwargs(instance, generator, failures, max_steps, reward, params, length_weight)
    return UAVGBSVectorEnv(num_envs=num_envs, full_info=False, max_candidates=max_candidates,
                           observation=observation, to_go_features=to_go_features,
                           candidate_order=candidate_order, reliability_feature=reliability_feature, **kw)


def _train_kwargs(instance, generator, failures, max_steps, reward, params, length_weight=1.0) -> dict[str, Any]:
    """UAVGBSEnv keyword arguments of the training env (see :func:`make_env`)."""
    if generator:
        cfg = generator if isinstance(generator, GeneratorConfig) else GeneratorConfig()
        ref = UAVGBSEnv(generator=cfg, params=params, failures=failures).instance
    else:
        ref = instance
    if max_steps is not None and generator is None and instance is not None:
        max_steps = min(max_steps, instance.n_stations + 1)
    w = reward if reward is not None else training_reward(ref, max_steps or ref.n_stations + 1,
                                                          length_weight=length_weight)
    if generator:
        return dict(generator=cfg, params=params, failures=failures, max_steps=max_steps, reward=w)
    return dict(instance=instance, failures=failures, max_steps=max_steps, reward=w)


def env_factory(seed: int, **kwargs: Any) -> Callable[[], gym.Env]:
    """A picklable factory for SB3's vector envs (``Monitor`` records episode stats)."""
    return _Factory(seed, kwargs)


class _Factory:
    def __init__(self, seed: int, kwargs: dict[str, Any]):
        self.seed, self.kwargs = seed, kwargs

    def __call__(self) -> gym.Env:
        from stable_baselines3.common.monitor import Monitor

        return Monitor(make_env(seed=self.seed, **self.kwargs), info_keywords=("is_success", "count", "length"))


def eval_env(instance: Instance, failures: bool = False, max_candidates: int = 64,
             to_go_features: bool = True, candidate_order: str | None = None,
             reliability_feature: bool = False) -> UAVGBSEnv:
    """An env for evaluation: the instance's own episode cap (the longest elementary route);
    pass an agent's observation (:attr:`Agent.env_kwargs`: ``max_candidates``, ``to_go_features``,
    ``candidate_order``, ``reliability_feature``)."""
    return UAVGBSEnv(instance=instance, failures=failures, max_candidates=max_candidates, observation="compact",
                     to_go_features=to_go_features, candidate_order=candidate_order,
                     reliability_feature=reliability_feature)
