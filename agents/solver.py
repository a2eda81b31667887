"""The agent as a solver: a route from the policy, re-checked like every other method's.

:func:`solve_agent` flies the deterministic (greedy-decoded) policy once and, with
``samples = K``, K stochastic rollouts at once in the batched
:class:`~uavgbs_env.vector_env.UAVGBSVectorEnv` (one network call per step for all K),
and keeps the lexicographically best route (fewest stations, then shortest); ``multistart = K``
adds POMO-style multi-start greedy decoding (one greedy rollout forced through each of
the first K candidates at A, also batched: deterministic). The plan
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

from .policy import candidate_logits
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
    return _decode(agent, instance, venv, obs,
                   lambda logits: th.multinomial(th.softmax(logits.double(), dim=1), 1, generator=gen).squeeze(1))


def multistart_routes(agent: Agent, instance: Instance, starts: int) -> list[list[int]]:
    """POMO-style multi-start greedy decoding: one greedy rollout (failures off) from each of
    the first ``starts`` candidates at A (closest to B first; those after which no move is
    left are skipped), all stepped together through the vector env's ``start_routes``
    reset option; the routes (ids) that reach B. Deterministic."""
    from uavgbs_env.flight import start_from
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    rules = instance.rules
    first = rules.next_targets(rules.start, 0.0, 0.0, None, order="b")[:min(starts, agent.max_candidates)]
    routes: list[list[int]] = []
    heads = []
    for j in first.tolist():
        if j == rules.dest:
            routes.append([int(instance.ids[rules.start]), int(instance.ids[j])])
            continue
        try:
            start_from(rules, [rules.start, j])
        except ValueError:  # a dead end after the first leg
            continue
        heads.append(j)
    if not heads:
        return routes
    venv = UAVGBSVectorEnv(num_envs=len(heads), instance=instance, failures=False, observation="compact",
                           invalid_action="raise", **agent.env_kwargs)
    obs, _ = venv.reset(seed=0, options={"start_routes": {e: [rules.start, j] for e, j in enumerate(heads)}})
    return routes + _decode(agent, instance, venv, obs, lambda logits: th.argmax(logits, dim=1))


def _decode(agent: Agent, instance: Instance, venv, obs, pick) -> list[list[int]]:
    """Step every slot of ``venv`` with the candidate chosen by ``pick(logits)`` until each
    episode ends; the routes (ids) that reach B. Closes ``venv``."""
    n = venv.num_envs
    done = np.zeros(n, dtype=bool)
    routes: list[list[int]] = []
    try:
        for _ in range(instance.n + 1):
            logits, idx, _ = candidate_logits(agent.policy, obs)
            with th.no_grad():
                actions = idx.gather(1, pick(logits)[:, None]).squeeze(1).numpy()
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


def solve_agent(instance: Instance, agent: Agent, samples: int = 0, seed: int = 0, method: str = "agent",
                multistart: int = 0) -> Plan:
    """The best of the deterministic rollout, ``samples`` stochastic ones and, with
    ``multistart = K``, the greedy rollouts from each of the first K candidates at A
    (:func:`multistart_routes`); see the module docstring."""
    t0 = time.perf_counter()
    ep = run_agent(agent, instance)
    candidates: list[list[int]] = [list(ep.route)] if ep.success else []
    candidates += sample_routes(agent, instance, samples, seed)
    if multistart > 0:
        candidates += multistart_routes(agent, instance, multistart)
    extra: dict[str, Any] = {"samples": int(samples), "multistart": int(multistart),
                             "routes_reaching_b": len(candidates)}
    if not candidates:
        return make_plan(instance, None, "infeasible", method, time.perf_counter() - t0, stats=extra)
    plans = [make_plan(instance, r, "feasible", method, 0.0, ids=True) for r in candidates]
    best = min(plans, key=lambda p: (p.count, p.length))
    return make_plan(instance, best.route, "feasible", method, time.perf_counter() - t0, ids=True, stats=extra)
