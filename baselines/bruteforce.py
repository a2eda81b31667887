"""Brute-force references for tiny instances: every elementary route, every failure pattern.

Slow by design and independent of the solvers' cleverness (no dominance, no bounds, no
atoms): the tests compare the exact solvers and evaluators against these.
"""

from __future__ import annotations

import itertools
import math
from typing import Iterator, Sequence

from uavgbs_env.instance import Instance
from uavgbs_env.route import simulate


def enumerate_routes(instance: Instance, max_stations: int | None = None, max_length: float = math.inf,
                     max_routes: int = 2_000_000) -> Iterator[list[int]]:
    """Every feasible elementary route (node indices, A first, B last) with at most
    ``max_stations`` stations and length at most ``max_length``, by depth-first search that
    follows the rules step by step (rules.step) and nothing else."""
    rules = instance.rules
    start, dest, n = instance.start, instance.dest, instance.n
    found = 0
    path = [start]
    on_path = [False] * n
    on_path[start] = True

    cap = n if max_stations is None else max_stations

    def dfs(i: int, v: float, h: float, k: int, length: float) -> Iterator[list[int]]:
        nonlocal found
        for j in range(n):
            if on_path[j] or j == start:
                continue
            if j != dest and k + 1 > cap:
                continue
            step_len = length + float(instance.dist[i, j])
            if step_len > max_length:
                continue
            _, _, vo, ho, bad = rules.step(i, j, v, h)
            if bad is not None:
                continue
            path.append(j)
            if j == dest:
                found += 1
                if found > max_routes:
                    raise RuntimeError(f"more than {max_routes} routes: instance too large for brute force")
                yield list(path)
            else:
                on_path[j] = True
                yield from dfs(j, vo, ho, k + 1, step_len)
                on_path[j] = False
            path.pop()

    yield from dfs(start, 0.0, 0.0, 0, 0.0)


def exact_probability_bruteforce(instance: Instance, route: Sequence[int], ids: bool = False) -> float:
    """Sum of the probabilities of the failure patterns (every subset of the route's problem
    stations) under which the route still succeeds."""
    idx = instance.indices_of(route) if ids else list(route)
    if not simulate(instance, idx, ids=False).feasible:
        return 0.0
    p = instance.params.p
    risky = [k for k in idx if instance.problem[k]]
    total = 0.0
    for pattern in itertools.product((False, True), repeat=len(risky)):
        failed = [k for k, f in zip(risky, pattern) if f]
        if simulate(instance, idx, failed=failed, ids=False).feasible:
            total += (1 - p) ** len(failed) * p ** (len(risky) - len(failed))
    return total


def paper_probability_bruteforce(instance: Instance, route: Sequence[int], ids: bool = False) -> float:
    idx = instance.indices_of(route) if ids else list(route)
    if not simulate(instance, idx, ids=False).feasible:
        return 0.0
    b = sum(1 for k in idx if instance.problem[k] and not simulate(instance, idx, failed=[k], ids=False).feasible)
    return instance.params.p ** b


def brute_force_optimum(instance: Instance, order: str = "count-first", p_min: float | None = None,
                        prob_model: str = "exact") -> tuple[int, float, list[int]] | None:
    """(count, length, route) of the lexicographic optimum over all elementary routes, or None.

    Count-first: all routes with at most K stations for K = 0, 1, ... until one qualifies
    (iterative deepening). Length-first: all routes no longer than the best found so far.
    Either way every route that could be optimal is enumerated and compared."""
    prob = exact_probability_bruteforce if prob_model == "exact" else paper_probability_bruteforce

    def ok(route: list[int]) -> bool:
        return p_min is None or prob(instance, route) >= p_min - 1e-12

    if order == "count-first":
        for cap in range(instance.n_stations + 1):
            best = None
            for route in enumerate_routes(instance, max_stations=cap):
                tr = simulate(instance, route, ids=False)
                if tr.count == cap and (best is None or tr.length < best[1]) and ok(route):
                    best = (tr.count, tr.length, route)
            if best is not None:
                return best
        return None
    best, best_len = None, math.inf
    for route in enumerate_routes(instance, max_length=math.inf):
        tr = simulate(instance, route, ids=False)
        key = (tr.length, tr.count)
        if best is not None and key >= (best[1], best[0]):
            continue
        if ok(route):
            best = (tr.count, tr.length, route)
    return best
