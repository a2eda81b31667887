"""Flying a trained agent: deterministic routes and closed-loop episodes under given failure draws."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from baselines.heuristics import Episode
from uavgbs_env.env import default_candidate_order
from uavgbs_env.errors import ModelError
from uavgbs_env.instance import Instance

from .envs import eval_env
from .policy import CandidatePolicy, pick_candidate


class Agent:
    """A trained MaskablePPO model as a policy on any instance.

    A :class:`CandidatePolicy` reads only the candidate slots, so it runs on instances of
    any size; a plain MLP policy needs the instance it was trained on (same ``n``)."""

    def __init__(self, model: Any, name: str = "agent"):
        self.model = model
        self.policy = model.policy
        self.name = name
        self.candidate = isinstance(self.policy, CandidatePolicy)
        self.policy.set_training_mode(False)

    @property
    def to_go_features(self) -> bool:
        """Whether the model was trained with the observation's stations-to-go columns."""
        return bool(getattr(self.model, "to_go_features", True))

    @property
    def env_kwargs(self) -> dict:
        """The observation the model was trained on: ``eval_env(instance, **agent.env_kwargs)``."""
        return {"max_candidates": self.max_candidates, "to_go_features": self.to_go_features,
                "candidate_order": self.candidate_order}

    def use_candidate_order(self, order: str) -> Agent:
        """Decode with the env's candidate ``order`` instead of the model's own (the network reads
        a set of candidates, so it runs under either); returns the agent. ``"relaxed"`` needs a
        model trained with the stations-to-go features (an :class:`ArgumentError` otherwise)."""
        from uavgbs_env.env import CANDIDATE_ORDERS
        from uavgbs_env.errors import ArgumentError

        if order not in CANDIDATE_ORDERS:
            raise ArgumentError(f"candidate order {order!r}: expected one of {CANDIDATE_ORDERS}")
        if order == "relaxed" and not self.to_go_features:
            raise ArgumentError("the relaxed candidate order needs a model trained with the stations-to-go features")
        self.model.candidate_order = order
        return self

    @property
    def candidate_order(self) -> str:
        """The env's candidate order the model was trained with (or, for the shipped model, chosen
        on validation seeds: ``agents/pretrained/manifest.json``)."""
        return str(getattr(self.model, "candidate_order", None) or default_candidate_order(self.to_go_features))

    @property
    def max_candidates(self) -> int:
        """K, the candidate slots of the observation the model was trained on."""
        return int(self.policy.observation_space.spaces["candidate_features"].shape[0])

    @classmethod
    def load(cls, path: str | Path, name: str = "agent") -> Agent:
        """The model at ``path`` (a .zip, or a train.py folder: its ``best_model.zip``),
        rebuilt from its ``uavgbs.json`` and plain tensors: nothing in the file is
        unpickled (:mod:`agents.modelio`); a bad file is a :class:`ModelError`."""
        from .modelio import load_model

        p = Path(path)
        if p.is_dir():
            p = p / "best_model.zip"
        if not p.exists():
            raise ModelError(f"{p}: no such model file")
        return cls(load_model(p), name)

    def act(self, env, obs: dict[str, np.ndarray], deterministic: bool = True,
            rng: np.random.Generator | None = None) -> int:
        if self.candidate:
            return pick_candidate(self.policy, obs, deterministic, rng)
        n = int(self.policy.action_space.n)
        if n != env.unwrapped.instance.n:
            raise ValueError(f"this MLP policy was trained on {n} nodes; the instance has "
                             f"{env.unwrapped.instance.n} (only the candidate policy transfers)")
        a, _ = self.model.predict(obs, deterministic=deterministic, action_masks=env.unwrapped.action_masks())
        return int(a)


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
        a = agent.act(env, obs, deterministic, rng)
        obs, _, term, trunc, info = env.step(a)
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
    import torch as th

    from uavgbs_env.errors import ArgumentError

    from .policy import REQUIRED_KEYS, candidate_logits

    if not agent.candidate:
        raise ArgumentError("route_choices needs a candidate policy")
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
