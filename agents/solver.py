"""The agent as a solver: a route from the policy, re-checked like every other method's.

:func:`solve_agent` flies the deterministic (greedy-decoded) policy once and, with
``samples = K``, K stochastic rollouts at once in the batched
:class:`~uavgbs_env.vector_env.UAVGBSVectorEnv` (one network call per step for all K),
and keeps the lexicographically best route (fewest stations, then shortest); with
``sampling="distinct"`` the K rollouts are drawn *without replacement*
(:func:`distinct_routes`: stochastic beam search, Kool, van Hoof and Welling, ICML 2019), so
none is a repeat of another; ``multistart = K``
adds POMO-style multi-start greedy decoding (one greedy rollout forced through each of
the first K candidates at A, also batched: deterministic). The plan
comes from :func:`baselines.plan.make_plan`, which re-simulates the route through the
rules; its status is ``feasible`` (a route, not proven optimal) or ``no_route`` (the
policy found none: *not* a proof that none exists; exit status 4 on the command line).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch as th

from baselines.heuristics import Episode
from baselines.plan import Plan, make_plan
from uavgbs_env.instance import Instance

from .policy import candidate_logits
from .rollout import Agent, run_agent


def sample_routes(agent: Agent, instance: Instance, samples: int, seed: int = 0,
                  temperature: float = 1.0) -> list[list[int]]:
    """``samples`` stochastic rollouts (failures off) stepped together, each move drawn from
    ``softmax(logits / temperature)``; the routes (ids) that reach B."""
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    if samples <= 0:
        return []
    venv = UAVGBSVectorEnv(num_envs=samples, instance=instance, failures=False, observation="compact",
                           invalid_action="raise", **agent.env_kwargs)
    gen = th.Generator().manual_seed(int(seed))
    obs, _ = venv.reset(seed=seed)
    return _decode(agent, instance, venv, obs,
                   lambda logits: th.multinomial(th.softmax(logits.double() / temperature, dim=1), 1,
                                                 generator=gen).squeeze(1))


def _gumbel_below(g: np.ndarray, top: float) -> np.ndarray:
    """Gumbel perturbations ``g`` of one node's children shifted so that their maximum is
    ``top`` (the parent's perturbed score), the truncated-Gumbel step of stochastic beam
    search, in Kool et al.'s numerically stable form."""
    z = float(g.max())
    with np.errstate(divide="ignore"):
        v = top - g + np.log1p(-np.exp(g - z))
    out = top - np.maximum(v, 0.0) - np.log1p(np.exp(-np.abs(v)))
    out[g == z] = top
    return out


def distinct_routes(agent: Agent, instance: Instance, samples: int, seed: int = 0,
                    temperature: float = 1.0) -> list[list[int]]:
    """The routes (ids) reaching B among :func:`stochastic_beam`'s ``samples`` episodes."""
    return [r for _, _, r in stochastic_beam(agent, instance, samples, seed, temperature) if r is not None]


def stochastic_beam(agent: Agent, instance: Instance, samples: int, seed: int = 0,
                    temperature: float = 1.0) -> list[tuple[float, float, list[int] | None]]:
    """``samples`` episodes (failures off) sampled from the policy *without replacement*: no
    two are the same (fewer when the policy can fly fewer episodes).

    Stochastic beam search (Kool, van Hoof and Welling, "Stochastic Beams and Where to Find
    Them", ICML 2019): every partial route ``r`` carries its log-probability ``phi(r)`` under
    the policy and a perturbed score ``G(r)``, Gumbel(``phi(r)``) conditioned on being the
    maximum of its children's scores; keeping the ``samples`` largest scores at every depth
    draws ``samples`` complete episodes without replacement from the policy's
    distribution over episodes (an episode ends at B, at a dead end or at the step limit; the
    beam keeps finished ones until the end, as the sampled set must). With ``samples`` at
    least the number of episodes the policy can fly, it returns each of them once. One network
    call and one batched env step per depth: each depth starts every slot at its chosen child's
    parent, copied from the slot that holds it (the vector env's ``copy_from`` reset option:
    nothing is flown again), and steps it to the child.

    Returns ``(G, phi, route)`` per sampled episode, largest ``G`` first; ``route`` is the
    route's ids, ``None`` for an episode that does not reach B.

    ``temperature`` T draws from the policy's moves at ``softmax(logits / T)`` (``phi`` is the
    log-probability under that distribution): T < 1 concentrates the samples on the routes the
    policy rates highest, and as T -> 0 the draw becomes the policy's deterministic beam search of
    width ``samples`` (the largest ``phi``)."""
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    if samples <= 0:
        return []
    if not temperature > 0:  # also refuses nan
        raise ValueError(f"temperature={temperature}: must be > 0")
    rng = np.random.default_rng(int(seed))
    venv = UAVGBSVectorEnv(num_envs=samples, instance=instance, failures=False, observation="compact",
                           invalid_action="raise", **agent.env_kwargs)
    finished: list[tuple[float, float, list[int] | None]] = []
    try:
        obs, _ = venv.reset(seed=0)
        obs = {k: np.asarray(v)[:1] for k, v in obs.items()}  # one live episode at A: score its row only
        # (score G, log-probability phi, the slot holding it: None at A) of the live episodes, row e
        active: list[tuple[float, float, int | None]] = [(0.0, 0.0, None)]
        for _ in range(instance.n + 1):
            if not active:
                break
            logits, idx, mask = candidate_logits(agent.policy, obs)
            logp = th.log_softmax(logits.double() / temperature, dim=1).numpy()
            idx_np, mask_np = idx.numpy(), mask.numpy()
            children: list[tuple[float, float, int | None, int]] = []  # (G, phi, parent's slot, node)
            for e, (top, phi, slot) in enumerate(active):
                real = np.flatnonzero(mask_np[e])
                phis = phi + logp[e, real]
                gs = _gumbel_below(phis + rng.gumbel(size=real.size), top)
                children += [(float(g), float(f), slot, int(j))
                             for g, f, j in zip(gs, phis, idx_np[e, real].tolist())]
            # the beam: the `samples` best scores among the finished episodes and the children
            pool: list[tuple[float, bool, int]] = ([(f[0], True, i) for i, f in enumerate(finished)]
                                                   + [(c[0], False, k) for k, c in enumerate(children)])
            keep = sorted(pool, key=lambda t: -t[0])[:samples]  # (score, finished?, index in its list)
            finished = [finished[i] for _, done, i in keep if done]
            chosen = [children[k] for _, done, k in keep if not done]
            if not chosen:
                break
            pad = chosen + [chosen[0]] * (samples - len(chosen))  # unused slots repeat the first child
            # every slot starts at its child's parent, copied from the slot that holds it (A needs no copy)
            obs, _ = venv.reset(seed=0, options={"copy_from": {e: c[2] for e, c in enumerate(pad) if c[2] is not None}})
            actions = np.array([c[3] for c in pad], dtype=np.int64)
            obs, _, term, trunc, info = venv.step(actions)
            active = []
            rows = []
            for e, (g, phi, _slot, _j) in enumerate(chosen):
                if term[e] or trunc[e]:
                    finished.append((g, phi, list(info["route"][e]) if bool(info["is_success"][e]) else None))
                else:
                    active.append((g, phi, e))
                    rows.append(e)
            if active:
                obs = {k: np.asarray(v)[rows] for k, v in obs.items()}
    finally:
        venv.close()
    return sorted(finished, key=lambda f: -f[0])


def multistart_routes(agent: Agent, instance: Instance, starts: int) -> list[list[int]]:
    """POMO-style multi-start greedy decoding: one greedy rollout (failures off) from each of
    the first ``starts`` of the agent's candidates at A (in its env's candidate order; those after
    which no move is left are skipped), all stepped together through the vector env's ``start_routes``
    reset option; the routes (ids) that reach B. Deterministic."""
    from uavgbs_env.flight import start_from
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    from .envs import eval_env

    rules = instance.rules
    obs, _ = eval_env(instance, **agent.env_kwargs).reset(seed=0)
    first = obs["candidates"][obs["candidate_mask"] > 0][:starts]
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


MEMORY_BUDGET = 2 << 30  # bytes the batched rollouts of solve_agent may hold
# measured: 4 096 distinct samples on dataset 1 (613 nodes) peaked at 417 MiB more resident memory, 174 bytes
# per sample and node (1 024: 142 MiB); 256 keeps a margin for the network's activations
SAMPLE_BYTES_PER_NODE = 256


def max_samples(instance: Instance) -> int:
    """The most ``samples`` whose batched rollouts fit :data:`MEMORY_BUDGET` on ``instance``."""
    return max(1, MEMORY_BUDGET // (SAMPLE_BYTES_PER_NODE * max(1, instance.n)))


def check_samples(instance: Instance, samples: int, option: str = "--samples") -> None:
    """``samples`` rollouts are stepped together: refuse, before any allocation, a count whose
    estimated memory exceeds :data:`MEMORY_BUDGET`."""
    from uavgbs_env.errors import ArgumentError

    top = max_samples(instance)
    if samples > top:
        est = samples * SAMPLE_BYTES_PER_NODE * instance.n / 2**30
        raise ArgumentError(f"{option} {samples}: about {est:,.1f} GiB for {instance.n} nodes; at most {top:,} "
                            f"samples fit the {MEMORY_BUDGET / 2**30:g} GiB budget on this instance")


def fly_episodes(agent: Agent, instance: Instance, u: np.ndarray | None, episodes: int = 1,
                 batch: int = 1024, envs: dict | None = None) -> list[Episode]:
    """Deterministic episodes of ``agent`` flown together in the batched env, ``batch`` at a time:
    episode ``e`` draws its failures from ``u[e]`` (``u`` (E, n): common random numbers with
    :func:`baselines.heuristics.fly_closed_loop`; ``None``: ``episodes`` episodes, failures off).
    The same episodes as :func:`run_agent` one at a time (one network call per step for the
    batch; tested). ``envs``: a dict the caller keeps to reuse the batched envs (keyed by the
    instance, the batch size and the failures flag) across calls; without it each call builds
    its own and closes it."""
    from uavgbs_env.vector_env import UAVGBSVectorEnv

    from .policy import REQUIRED_KEYS

    E = len(u) if u is not None else int(episodes)
    out: list[Episode] = []
    for lo in range(0, E, batch):
        N = min(batch, E - lo)
        key = (id(instance), N, u is not None)
        venv = envs.get(key) if envs is not None else None
        if venv is None or venv.instance is not instance:
            venv = UAVGBSVectorEnv(num_envs=N, instance=instance, failures=u is not None, observation="compact",
                                   **agent.env_kwargs)
            if envs is not None:
                for k in [k for k, v in envs.items() if v.instance is not instance]:
                    envs.pop(k).close()  # another instance's envs: not needed again
                envs[key] = venv
        obs, _ = venv.reset(seed=0, options={"failure_draws": u[lo:lo + N]} if u is not None else None)
        ends: list[Episode | None] = [None] * N
        live = np.ones(N, dtype=bool)
        for _ in range(instance.n + 1):
            rows = np.flatnonzero(live)
            logits, idx, _ = candidate_logits(agent.policy, {k: obs[k][rows] for k in REQUIRED_KEYS})
            actions = np.zeros(N, dtype=np.int64)  # the finished slots' actions are ignored (autoreset)
            actions[rows] = idx.gather(1, th.argmax(logits, dim=1)[:, None]).squeeze(1).numpy()
            obs, _, term, trunc, info = venv.step(actions)
            for e in np.flatnonzero((term | trunc) & live).tolist():
                ends[e] = Episode(bool(info["is_success"][e]), list(info["route"][e]), float(info["length"][e]),
                                  int(info["count"][e]), list(info["failed"][e]), str(info["reason"][e]))
            live &= ~(term | trunc)
            if not live.any():
                break
        if envs is None:
            venv.close()
        assert all(x is not None for x in ends)  # max_steps <= n_stations + 1 legs: every episode ends
        out += [x for x in ends if x is not None]
    return out


SAMPLING = ("distinct", "iid")
# the default T of the --samples rollouts, per sampling: distinct samples at 0.25 (chosen on validation seeds,
# benchmarks/results/sampling_temperature.md); iid samples at T < 1 mostly repeat the greedy route (held out, 64
# samples at 0.25: uniform length gap 0.80 % against 0.11 % at T = 1), so they keep the policy's own distribution
TEMPERATURE = {"distinct": 0.25, "iid": 1.0}


def solve_agent(instance: Instance, agent: Agent, samples: int = 0, seed: int = 0, method: str = "agent",
                multistart: int = 0, sampling: str = "distinct", temperature: float | None = None) -> Plan:
    """The best of the deterministic rollout, ``samples`` stochastic ones (``sampling``:
    ``"distinct"``, without replacement, :func:`distinct_routes`; ``"iid"``, independent,
    :func:`sample_routes`; each move at ``softmax(logits / temperature)``) and, with
    ``multistart = K``, the greedy rollouts from each of the first K candidates at A
    (:func:`multistart_routes`); see the module docstring. The sampling functions default to
    the policy's own distribution (T = 1); ``temperature=None``, the solver's, to
    :data:`TEMPERATURE` of ``sampling``: 0.25 for distinct samples (on 200 validation
    instances 64 of them lost to beam 16 on 13 against 18 at T = 1,
    ``benchmarks/sampling_temperature.py``; T = 0.03, in effect the policy's deterministic
    beam search of width K, 10: within the noise of 0.25, and no longer samples), 1 for iid."""
    if sampling not in SAMPLING:
        raise ValueError(f"sampling={sampling!r}: expected one of {', '.join(SAMPLING)}")
    if temperature is None:
        temperature = TEMPERATURE[sampling]
    if not temperature > 0:
        raise ValueError(f"temperature={temperature}: must be > 0")
    check_samples(instance, samples)
    t0 = time.perf_counter()
    ep = run_agent(agent, instance)
    candidates: list[list[int]] = [list(ep.route)] if ep.success else []
    draw = distinct_routes if sampling == "distinct" else sample_routes
    candidates += draw(agent, instance, samples, seed, temperature)
    if multistart > 0:
        candidates += multistart_routes(agent, instance, multistart)
    extra: dict[str, Any] = {"samples": int(samples), "sampling": sampling, "temperature": float(temperature),
                             "multistart": int(multistart),
                             "routes_reaching_b": len(candidates)}
    if not candidates:
        return make_plan(instance, None, "no_route", method, time.perf_counter() - t0, stats=extra)
    plans = [make_plan(instance, r, "feasible", method, 0.0, ids=True) for r in candidates]
    best = min(plans, key=lambda p: (p.count, p.length))
    return make_plan(instance, best.route, "feasible", method, time.perf_counter() - t0, ids=True, stats=extra)
