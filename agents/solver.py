"""The agent as a solver: a route from the policy, re-checked like every other method's.

:func:`solve_agent` flies the deterministic (greedy-decoded) policy once and, with
``samples = K``, K stochastic rollouts at once in the batched
:class:`~uavgbs_env.vector_env.UAVGBSVectorEnv` (one network call per step for all K),
and keeps the lexicographically best route (fewest stations, then shortest). The plan
comes from :func:`baselines.plan.make_plan`, which re-simulates the route through the
rules; its status is ``feasible`` (a route, not proven optimal) or ``infeasible`` (the
policy found none: *not* a proof that none exists).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch as th

from baselines.plan import Plan, make_plan
from uavgbs_env.instance import Instance

from .policy import NEG, REQUIRED_KEYS
from .rollout import Agent, run_agent


def sample_routes(agent: Agent, instance: Instance, samples: int, seed: int = 0) -> list[list[int]]:
    """``samples`` stochastic rollouts (failures off) stepped together; the routes (ids) that
    reach B."""
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    if samples <= 0:
        return []
    venv = UAVGBSVectorEnv(num_envs=samples, instance=instance, failures=False, observation="compact",
                           invalid_action="raise", **agent.env_kwargs)
    gen = th.Generator().manual_seed(int(seed))
    obs, _ = venv.reset(seed=seed)
    done = np.zeros(samples, dtype=bool)
    routes: list[list[int]] = []
    try:
        for _ in range(instance.n + 1):
            with th.no_grad():
                t = {k: th.as_tensor(np.asarray(obs[k])) for k in REQUIRED_KEYS}
                logits, _, idx, mask = agent.policy.candidate_scores(t)
                logits = th.where(mask, logits, th.full_like(logits, NEG))
                k = th.multinomial(th.softmax(logits.double(), dim=1), 1, generator=gen).squeeze(1)
                actions = idx.gather(1, k[:, None]).squeeze(1).numpy()
            obs, _, term, trunc, info = venv.step(actions)
            ended = (term | trunc) & ~done
            for e in np.flatnonzero(ended):
                if bool(info["is_success"][e]):
                    routes.append(list(info["route"][e]))
            done |= ended
            if done.all():
                break
    finally:
        venv.close()
    return routes


def solve_agent(instance: Instance, agent: Agent, samples: int = 0, seed: int = 0, method: str = "agent") -> Plan:
    """The best of the deterministic rollout and ``samples`` stochastic ones (see the module docstring)."""
    t0 = time.perf_counter()
    ep = run_agent(agent, instance)
    candidates: list[list[int]] = [list(ep.route)] if ep.success else []
    candidates += sample_routes(agent, instance, samples, seed)
    extra: dict[str, Any] = {"samples": int(samples), "routes_reaching_b": len(candidates)}
    if not candidates:
        return make_plan(instance, None, "infeasible", method, time.perf_counter() - t0, stats=extra)
    plans = [make_plan(instance, r, "feasible", method, 0.0, ids=True) for r in candidates]
    best = min(plans, key=lambda p: (p.count, p.length))
    return make_plan(instance, best.route, "feasible", method, time.perf_counter() - t0, ids=True, stats=extra)
