"""Flying a trained agent: deterministic routes and closed-loop episodes under given failure draws."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

from baselines.heuristics import Episode
from uavgbs_env.env import CANDIDATE_ORDERS, default_candidate_order
from uavgbs_env.errors import ArgumentError, ModelError
from uavgbs_env.instance import Instance

from .envs import eval_env
from .policy import REQUIRED_KEYS, CandidatePolicy, candidate_logits, pick_candidate


class Agent:
    """A trained MaskablePPO candidate-scoring model as a policy on any instance (its
    :class:`CandidatePolicy` reads only the candidate slots, so it runs on instances of any
    size). ``env``: the observation it reads, ``{"max_candidates", "to_go_features",
    "candidate_order", "reliability_feature"}`` (from the model file's metadata: :func:`agents.load`)."""

    def __init__(self, model: Any, name: str = "agent", env: dict[str, Any] | None = None):
        if not isinstance(model.policy, CandidatePolicy):
            raise ModelError("an Agent needs a candidate-scoring policy (agents.policy.CandidatePolicy)")
        self.model = model
        self.policy = model.policy
        self.name = name
        self.policy.set_training_mode(False)
        env = dict(env or {})
        k = int(self.policy.max_candidates)  # CandidatePolicy: the candidate slots of its observation
        to_go = bool(env.get("to_go_features", True))
        order = env.get("candidate_order") or default_candidate_order(to_go)
        if order not in CANDIDATE_ORDERS:
            raise ArgumentError(f"candidate order {order!r}: expected one of {CANDIDATE_ORDERS}")
        if order == "relaxed" and not to_go:
            raise ArgumentError("the relaxed candidate order needs a model trained with the stations-to-go features")
        rel = env.get("reliability_feature", False)
        if not isinstance(rel, (bool, np.bool_)):
            raise ArgumentError(f"reliability_feature={rel!r}: expected True or False")
        self._env: dict[str, Any] = {"max_candidates": k, "to_go_features": to_go, "candidate_order": str(order),
                                     "reliability_feature": bool(rel)}

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The observation the model reads: ``eval_env(instance, **agent.env_kwargs)``."""
        return dict(self._env)

    @property
    def to_go_features(self) -> bool:
        """Whether the model reads the observation's stations-to-go columns."""
        return bool(self._env["to_go_features"])

    @property
    def reliability_feature(self) -> bool:
        """Whether the model reads the observation's ``fail_prob`` column (each station's 1 - p_j)."""
        return bool(self._env["reliability_feature"])

    @property
    def candidate_order(self) -> str:
        """The env's candidate order the agent decodes with."""
        return str(self._env["candidate_order"])

    @property
    def max_candidates(self) -> int:
        """K, the candidate slots of the observation the model was trained on."""
        return int(self._env["max_candidates"])

    def with_candidate_order(self, order: str, name: str | None = None) -> Agent:
        """A second agent on the same network, decoding with the env's candidate ``order`` (the
        network reads a set of candidates, so it runs under either); this one is unchanged."""
        return Agent(self.model, name or self.name, env={**self._env, "candidate_order": order})

    def predict(self, observation: dict[str, np.ndarray], state: Any = None, episode_start: Any = None,
                deterministic: bool = False, rng: np.random.Generator | None = None) -> tuple[np.ndarray, None]:
        """Stable-Baselines3's ``predict``: ``(action, None)`` for one observation (an action of
        shape ``()``) or a batch (shape ``(B,)``); ``deterministic`` takes the most likely
        candidate, else one is sampled from ``rng`` (default: a fresh generator)."""
        batched = np.asarray(observation["candidate_features"]).ndim == 3
        rows = [observation] if not batched else [
            {k: np.asarray(v)[b] for k, v in observation.items()} for b in range(len(observation["candidate_features"]))]
        acts = np.array([pick_candidate(self.policy, o, deterministic, rng) for o in rows], dtype=np.int64)
        return (acts if batched else acts[0]), None


def run_agent(agent: Agent, instance: Instance, u: np.ndarray | None = None, env=None,
              deterministic: bool = True, seed: int = 0) -> Episode:
    """One episode of ``agent`` on ``instance``: failures off when ``u`` is None, else the
    correction at node ``j`` fails iff ``Rules.draw_failure(j, u[j])`` (common random
    numbers with :func:`baselines.heuristics.fly_closed_loop`). A stochastic agent's own
    sampling draws from ``default_rng(seed)``."""
    env = env if env is not None else eval_env(instance, failures=u is not None, **agent.env_kwargs)
    if env.unwrapped.instance is not instance:
        raise ValueError("env and instance differ")
    if u is not None and not env.unwrapped.failures:
        raise ValueError("run_agent: the env must have failures=True when draws are given")
    obs, info = env.reset(seed=seed, options={"failure_draws": u} if u is not None else None)
    rng = np.random.default_rng(seed)
    for _ in range(instance.n + 1):
        a, _ = agent.predict(obs, deterministic=deterministic, rng=rng)
        obs, _, term, trunc, info = env.step(int(a))
        if term or trunc:
            break
    return Episode(bool(info["is_success"]), list(info["route"]), float(info["length"]), int(info["count"]),
                   list(info["failed"]), info["reason"])


def route_choices(agent: Agent, instance: Instance, route: list[int]) -> list[dict[str, Any]]:
    """How ``agent`` (a candidate policy) rates each decision of ``route`` (failures off): per
    leg, the node the route takes, its probability under the policy, its rank among the
    candidates by that probability (1: the greedy choice), the greedy node and the number of
    candidates. Shows where a policy leaves a given route (an optimum) and how unlikely the
    route's choice has become. A route that breaks a rule, or leaves the candidate slots, is
    an :class:`ArgumentError` naming the leg."""
    if len(route) < 2 or route[0] != instance.start or route[-1] != instance.dest:
        raise ArgumentError(f"route must run from A ({instance.start}) to B ({instance.dest})")
    env = eval_env(instance, **agent.env_kwargs)
    obs, _ = env.reset(seed=0)
    rows = []
    for leg, node in enumerate(route[1:], start=1):
        logits, idx, mask = candidate_logits(agent.policy, {k: np.asarray(obs[k])[None] for k in REQUIRED_KEYS})
        p = th.softmax(logits[0].double(), dim=0).numpy()
        cand = idx[0].numpy()[mask[0].numpy()]
        p = p[: len(cand)]
        hit = np.flatnonzero(cand == node)
        if not hit.size:
            raise ArgumentError(f"leg {leg} ({route[leg - 1]} -> {node}): not among the {len(cand)} candidates")
        k = int(hit[0])
        rows.append({"leg": leg, "from": int(route[leg - 1]), "node": int(node), "prob": float(p[k]),
                     "rank": int(1 + np.sum(p > p[k])), "greedy": int(cand[int(np.argmax(p))]),
                     "candidates": int(len(cand))})
        obs, _, term, trunc, _ = env.step(int(node))
        if (term or trunc) and leg < len(route) - 1:
            raise ArgumentError(f"the episode ended at leg {leg} ({node}) before the route's end")
    return rows
