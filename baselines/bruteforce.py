"""Brute-force references for tiny instances: every elementary route, every failure pattern.

Slow by design and independent of the solvers' cleverness (no dominance, no bounds, no
atoms): the tests compare the exact solvers and evaluators against these.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from uavgbs_env.flight import fly
from uavgbs_env.instance import Instance
from uavgbs_env.route import simulate, simulate_batch


def enumerate_routes(instance: Instance, max_stations: int | None = None, max_length: float = math.inf,
                     max_routes: int = 2_000_000) -> list[list[int]]:
    """Every feasible elementary route (node indices, A first, B last) with at most
    ``max_stations`` stations and length at most ``max_length``, by depth-first search that
    follows the rules (``rules.next_mask`` at every step) and nothing else."""
    rules = instance.rules
    start, dest, n = instance.start, instance.dest, instance.n
    cap = n if max_stations is None else max_stations
    dist, is_station = instance.dist, instance.is_station
    routes: list[list[int]] = []
    path = [start]
    visited = np.zeros(n, dtype=bool)
    visited[start] = True
    # explicit stack of (candidates, position) frames; path[-1] is the frame's node
    state = [(0.0, 0.0, 0.0)]  # (v, h, length) at each path node

    def candidates(i: int, v: float, h: float, k: int) -> list[int]:
        nxt = rules.next_mask(i, v, h, visited)  # rules 1-5 for every node at once
        if k + 1 > cap:
            nxt &= ~is_station
        return np.flatnonzero(nxt).tolist()

    stack = [candidates(start, 0.0, 0.0, 0)]
    while stack:
        cands = stack[-1]
        if not cands:
            stack.pop()
            j = path.pop()
            visited[j] = False
            state.pop()
            continue
        j = cands.pop()
        i = path[-1]
        v, h, length = state[-1]
        step_len = length + float(dist[i, j])
        if step_len > max_length:
            continue
        if j == dest:
            routes.append(path + [j])
            if len(routes) > max_routes:
                raise RuntimeError(f"more than {max_routes} routes: instance too large for brute force")
            continue
        leg = fly(rules, i, j, v, h, check=False)  # next_mask held the arrival
        path.append(j)
        visited[j] = True
        state.append((leg.v_out, leg.h_out, step_len))
        stack.append(candidates(j, leg.v_out, leg.h_out, len(path) - 1))
    visited[start] = False
    return routes


def exact_probability_bruteforce(instance: Instance, route: Sequence[int], ids: bool = False) -> float:
    """Sum of the probabilities of the failure patterns (every subset of the route's problem
    stations) under which the route still succeeds, all patterns flown at once."""
    idx = instance.indices_of(route) if ids else list(route)
    if not simulate(instance, idx, ids=False).feasible:
        return 0.0
    risky = [pos for pos, k in enumerate(idx) if instance.problem[k]]
    p = np.array([instance.reliability[idx[pos]] for pos in risky])  # each station's own p_j
    patterns = np.array(list(itertools.product((False, True), repeat=len(risky))), dtype=bool)
    patterns = patterns.reshape(2 ** len(risky), len(risky))
    failed = np.zeros((len(patterns), len(idx)), dtype=bool)
    failed[:, risky] = patterns
    ok = simulate_batch(instance, idx, failed, ids=False)
    weights = np.where(patterns, 1 - p[None, :], p[None, :]).prod(axis=1)
    return float(weights[ok].sum())


def paper_probability_bruteforce(instance: Instance, route: Sequence[int], ids: bool = False) -> float:
    idx = instance.indices_of(route) if ids else list(route)
    if not simulate(instance, idx, ids=False).feasible:
        return 0.0
    ps = [instance.reliability[k] for k in idx
          if instance.problem[k] and not simulate(instance, idx, failed=[k], ids=False).feasible]
    return float(np.prod(ps)) if ps else 1.0
