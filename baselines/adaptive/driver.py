"""Solving: :class:`AdaptiveResult`, the budget loop, :func:`solve_adaptive`, and the
comparison with the best fixed route."""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import numpy as np

from uavgbs_env.errors import ArgumentError
from uavgbs_env.instance import Instance

from ..plan import EXACT_STATUSES
from .evaluation import Evaluation, evaluate_policy
from .policy import AdaptivePolicy, PolicyNode
from .search import EPS_P, Search, _Entry, _Timeout

STATUSES = EXACT_STATUSES  # baselines.plan's definition


class AdaptiveResult:
    """The answer of :func:`solve_adaptive`. ``expected_length``: the expected total length
    flown over all outcomes (a failed branch counts what it flew before aborting);
    ``expected_length_given_success``: the expected length conditional on reaching B."""

    def __init__(self, status: str, budget: int | None, policy: AdaptivePolicy | None, seconds: float,
                 instance: str = "", p_min: float | None = None, stats: dict[str, Any] | None = None,
                 evaluation: Evaluation | None = None, levels: list[dict[str, Any]] | None = None) -> None:
        self.status, self.budget, self.policy, self.seconds = status, budget, policy, seconds
        self.instance, self.p_min = instance, p_min
        self.stats = stats or {}
        self.levels = levels or []  # p_min mode: the optimum of every budget tried
        ev = evaluation
        self.success_probability = ev.success_probability if ev else (0.0 if status == "infeasible" else None)
        self.expected_length = ev.expected_length if ev else None
        self.expected_length_given_success = ev.expected_length_given_success if ev else None
        self.branches = ev.branches if ev else 0

    def to_dict(self) -> dict[str, Any]:
        return {"status": self.status, "success_probability": self.success_probability, "budget": self.budget,
                "expected_length": self.expected_length,
                "expected_length_given_success": self.expected_length_given_success,
                "branches": self.branches, "seconds": self.seconds, "instance": self.instance,
                "p_min": self.p_min, "levels": self.levels, "stats": self.stats,
                "policy": self.policy.to_dict() if self.policy else None}

    def summary(self) -> str:
        head = f"adaptive optimum on {self.instance}"
        head += f" (p_min = {self.p_min:g})" if self.p_min is not None else ""
        head += f": {self.status}, budget {self.budget} stations per branch, {self.seconds:.3f} s"
        if self.policy is None or self.success_probability is None:
            return head
        elg = self.expected_length_given_success
        return "\n".join([head, f"  success probability: {self.success_probability:.6g}",
                          f"  expected length: {self.expected_length:.2f} m (all outcomes, failed branches "
                          f"up to their abort)",
                          f"  expected length given success: {elg:.2f} m" if elg is not None else
                          "  expected length given success: -",
                          f"  branches: {self.branches}"])


class AdaptiveSolver:
    """Budget loop with decremental state-space relaxation around :class:`Search`."""

    def __init__(self, instance: Instance, deadline: float, seed_problem: bool = False) -> None:
        self.instance, self.deadline = instance, deadline
        self.critical: dict[int, int] = {}
        if seed_problem:
            # forbid revisiting problem stations from the start (a relaxed policy likes to retry a
            # failed correction by flying out and back); off by default: carrying every visited
            # problem station splits the memo (ds2, budget 18: 569 285 states instead of 2 299)
            for j in np.flatnonzero(instance.rules.problem).tolist():
                if instance.rules.can_fail(j):
                    self.critical[j] = len(self.critical)
        self.seeded = len(self.critical)
        self.search = Search(instance, self.critical, deadline)
        self.reach = self.search.reach
        self.stats: dict[str, Any] = {"dssr_iterations": 0, "states": 0, "labels": 0}

    def solve(self, K: int) -> tuple[AdaptivePolicy, Evaluation]:
        """The optimum for budget ``K``. The search, the policy's construction and its evaluation
        recurse once per station of a branch (a few frames each), so the interpreter's recursion
        limit is raised for the call to what ``K`` needs (a budget capped at the station count of
        dataset 1 is 611 levels: past Python's default of 1 000 frames) and restored after."""
        need = 4 * int(K) + 1_000
        old = sys.getrecursionlimit()
        if need > old:
            sys.setrecursionlimit(need)
        try:
            return self._solve(K)
        finally:
            if need > old:
                sys.setrecursionlimit(old)

    def _solve(self, K: int) -> tuple[AdaptivePolicy, Evaluation]:
        inst = self.instance
        if len(self.critical) > self.seeded:
            # a critical set grown for another budget would split this budget's memo for
            # nothing (measured on ds2, budgets 12-21: 28 s kept, 13.5 s restarted)
            self._fold_stats()
            self.critical = {c: b for c, b in self.critical.items() if b < self.seeded}
            self.search = Search(inst, self.critical, self.deadline, self.reach)
        while True:
            self.stats["dssr_iterations"] += 1
            entry = self.search.value(inst.start, 0.0, 0.0, K, 0)
            policy = to_policy(inst, self.search, entry, K)
            ev = evaluate_policy(inst, policy, allow_repeats=True)
            if not ev.repeats:
                break
            # the relaxed optimum revisits: forbid those revisits exactly and solve again
            for j in sorted(ev.repeats):
                self.critical[j] = len(self.critical)
            self._fold_stats()
            self.search = Search(inst, self.critical, self.deadline, self.reach, prev=self.search)
        if abs(ev.success_probability - entry.P) > 1e-9 or abs(ev.expected_length - entry.L) > 1e-6 * max(1, entry.L):
            from ..plan import SolverBug

            raise SolverBug(f"adaptive search claims P={entry.P}, E[L]={entry.L} but the policy flies "
                            f"P={ev.success_probability}, E[L]={ev.expected_length}")
        return policy, ev

    def _fold_stats(self) -> None:
        self.stats["states"] += self.search.stats["states"]
        self.stats["labels"] += self.search.stats["labels"]
        self.search.stats["states"] = self.search.stats["labels"] = 0

    def final_stats(self) -> dict[str, Any]:
        self._fold_stats()
        out = dict(self.stats)
        out["critical"] = self.instance.ids_of(sorted(c for c, b in self.critical.items() if b >= self.seeded))
        return out


def to_policy(instance: Instance, search: Search, entry: _Entry, K: int) -> AdaptivePolicy:
    ids = instance.ids

    def build(e: _Entry) -> PolicyNode:
        if not e.seg:
            return PolicyNode([])
        node = PolicyNode([int(ids[q]) for q in e.seg])
        if e.seg[-1] != instance.dest:
            node.success, node.failure = build(e.succ), build(e.fail)
        return node

    own = {int(ids[j]): float(instance.reliability[j]) for j in np.flatnonzero(instance.problem)
           if instance.reliability[j] != instance.params.p}  # per-station p_j where it differs from p
    return AdaptivePolicy(build(entry), ids.tolist(), int(ids[instance.start]), int(ids[instance.dest]), K,
                          instance.name, instance.params.p, own)


def deterministic_minimum(instance: Instance, time_limit: float | None = None) -> int | None:
    """The fewest stations of any feasible route (no failures), by the exact label solver."""
    from ..labels import solve

    plan = solve(instance, time_limit=time_limit)
    return plan.count if plan.found else None


def solve_adaptive(instance: Instance, budget: int | None = None, p_min: float | None = None,
                   time_limit: float | None = None, max_budget: int | None = None,
                   progress=None) -> AdaptiveResult:
    """The optimal closed-loop policy (see the module docstring).

    Exactly one of ``budget`` (at most that many stations on every branch: maximise
    P(success), then minimise the expected length) or ``p_min`` (the smallest budget whose
    optimum reaches ``p_min``, then as above; budgets are tried from the deterministic
    minimum up to ``max_budget``, default the station count, stopping early when P = 1).
    """
    if (budget is None) == (p_min is None):
        raise ArgumentError("give exactly one of budget=K or p_min=P")
    if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 0):
        raise ArgumentError(f"budget={budget!r} must be a non-negative integer (stations per branch)")
    if p_min is not None and (isinstance(p_min, bool) or not isinstance(p_min, (int, float))
                              or not 0.0 <= p_min <= 1.0):
        raise ArgumentError(f"p_min={p_min!r} must be a probability in [0, 1]")
    if max_budget is not None and (not isinstance(max_budget, (int, np.integer)) or max_budget < 0):
        raise ArgumentError(f"max_budget={max_budget!r} must be a non-negative integer")
    t0 = time.perf_counter()
    deadline = t0 + time_limit if time_limit is not None else math.inf
    solver = AdaptiveSolver(instance, deadline)
    name = instance.name

    def done(status, K, policy=None, ev=None, levels=None):
        return AdaptiveResult(status, K, policy, time.perf_counter() - t0, name, p_min, solver.final_stats(),
                              ev, levels)

    if budget is not None:
        budget = min(int(budget), instance.n_stations)  # no branch visits a station twice: more changes nothing
        try:
            policy, ev = solver.solve(int(budget))
        except _Timeout:
            return done("time_limit", int(budget))
        if ev.success_probability <= 0:
            return done("infeasible", int(budget), policy, ev)
        return done("optimal", int(budget), policy, ev)
    assert p_min is not None  # exactly one of budget, p_min (checked above)

    top = instance.n_stations if max_budget is None else min(int(max_budget), instance.n_stations)
    from ..labels import solve

    levels: list[dict[str, Any]] = []
    det = solve(instance, time_limit=None if time_limit is None else max(1e-3, deadline - time.perf_counter()))
    if det.status == "time_limit":
        return done("time_limit", None, levels=levels)
    if not det.found:
        return done("infeasible", None, levels=levels)
    k0 = det.count
    assert k0 is not None  # a found plan has a count
    last = None
    K: int | None
    for K in range(k0, top + 1):
        try:
            policy, ev = solver.solve(K)
        except _Timeout:
            return done("time_limit", K, levels=levels)
        levels.append({"budget": K, "success_probability": ev.success_probability,
                       "expected_length": ev.expected_length, "seconds": time.perf_counter() - t0})
        if progress is not None:  # e.g. the CLI's progress line after each budget
            progress(levels[-1])
        last = (K, policy, ev)
        if ev.success_probability >= p_min - EPS_P and ev.success_probability > 0:
            return done("optimal", K, policy, ev, levels)
        if ev.success_probability >= 1.0 - EPS_P:
            break
    K = last[0] if last else None
    return done("infeasible", K, levels=levels)


def closed_loop_ceiling(instance: Instance, extra: int = 10, time_limit: float | None = None,
                        k0: int | None = None, keep_policy: bool = False) -> dict[str, Any]:
    """The exact closed-loop ceiling: the best adaptive optimum over the budgets from the
    deterministic optimum's count ``k0`` up to ``k0 + extra`` (at most the station count):
    the highest success probability, then the least expected length ``E[L]`` (ties in P within
    ``EPS_P``). One memo serves every budget. Returns ``status`` (``optimal``: every budget
    solved; ``time_limit``: the limit ran out, ``reason`` says at which budget, and the best of
    the budgets solved before it is kept, a lower bound on the ceiling; ``infeasible``: no
    deterministic route), ``budget``, ``success_probability``, ``expected_length``,
    ``expected_length_given_success``, ``budgets`` (``[k0, last]`` asked), ``levels`` (each
    budget's P and E[L]), ``seconds``; with ``keep_policy`` also ``policy`` (the best budget's
    :class:`AdaptivePolicy`)."""
    if isinstance(extra, bool) or not isinstance(extra, (int, np.integer)) or extra < 0:
        raise ArgumentError(f"extra={extra!r} must be a non-negative integer (budgets above the optimal count)")
    t0 = time.perf_counter()
    deadline = t0 + time_limit if time_limit is not None else math.inf
    out: dict[str, Any] = {"status": "infeasible", "budget": None, "success_probability": 0.0, "expected_length": None,
                           "expected_length_given_success": None, "budgets": None, "levels": [], "reason": ""}
    if k0 is None:
        from ..labels import solve

        det = solve(instance, time_limit=time_limit)
        if det.status == "time_limit":
            out.update(status="time_limit", success_probability=None, seconds=time.perf_counter() - t0,
                       reason=f"the {time_limit:g} s limit ran out before the optimal count was known")
            return out
        k0 = det.count
    if k0 is None:
        out.update(reason="no deterministic route", seconds=time.perf_counter() - t0)
        return out
    top = min(int(k0) + int(extra), instance.n_stations)
    out["budgets"] = [int(k0), top]
    solver = AdaptiveSolver(instance, deadline)
    best: tuple[float, float, int, AdaptivePolicy, Evaluation] | None = None
    status = "optimal"
    for K in range(int(k0), top + 1):
        try:
            policy, ev = solver.solve(K)
        except _Timeout:
            status = "time_limit"
            out["reason"] = (f"the {time_limit:g} s limit ran out at budget {K}"
                             + (f"; the best of budgets {k0}-{K - 1} is kept (a lower bound)" if K > k0 else ""))
            break
        out["levels"].append({"budget": K, "success_probability": ev.success_probability,
                              "expected_length": ev.expected_length})
        P, L = ev.success_probability, ev.expected_length
        if best is None or P > best[0] + EPS_P or (P >= best[0] - EPS_P and L < best[1] - 1e-6 * max(1.0, L)):
            best = (P, L, K, policy, ev)
    out["status"] = status
    if best is not None and best[0] > 0:
        P, L, K, policy, ev = best
        out.update(budget=K, success_probability=P, expected_length=L,
                   expected_length_given_success=ev.expected_length_given_success)
        if keep_policy:
            out["policy"] = policy
    elif status == "optimal":
        out["reason"] = f"no closed-loop policy reaches B within {top} stations"
    else:
        out["success_probability"] = None
    out["seconds"] = time.perf_counter() - t0
    return out


# =============================================================================================
# Comparison with the best fixed route
# =============================================================================================
_LEVELS: dict[int, tuple[Instance, list]] = {}


def fixed_route_levels(instance: Instance, time_limit: float | None = None) -> list:
    """The exact label solver's count-first optima for rising ``p_min``: plan ``i`` is the
    fewest-station (then shortest) route with P >= P(plan ``i-1``) + 1e-9, until P = 1 or no
    route qualifies. Every budget's best fixed-route probability is among them (cached per
    instance object)."""
    from ..labels import solve

    hit = _LEVELS.get(id(instance))
    if hit is not None and hit[0] is instance:
        return hit[1]
    plans, q = [], 0.0
    while True:
        plan = solve(instance, order="count-first", p_min=q if q > 0 else None, prob_model="exact",
                     time_limit=time_limit)
        if plan.status != "optimal":
            if plan.status == "time_limit":
                raise TimeoutError(f"{instance.name}: the label solver hit its time limit at p_min={q:g}")
            break
        plans.append(plan)
        assert plan.success_probability is not None  # an optimal plan has a route
        if plan.success_probability >= 1.0 - EPS_P:
            break
        q = plan.success_probability + 1e-9
    _LEVELS[id(instance)] = (instance, plans)
    return plans


def best_fixed_route(instance: Instance, budget: int, time_limit: float | None = None) -> dict[str, Any]:
    """The best fixed (open-loop) route with at most ``budget`` stations: maximum exact success
    probability, then the shortest such route.

    The probability is exact (see :func:`fixed_route_levels`); the length is the label
    solver's length-first optimum with that ``p_min`` and ``max_stations=budget``, exact too
    (``length_exact`` is kept in the result for callers that print it).
    """
    from ..labels import solve

    t0 = time.perf_counter()
    levels = [pl for pl in fixed_route_levels(instance, time_limit) if pl.count <= budget]
    if not levels:
        return {"status": "infeasible", "probability": 0.0, "length": None, "count": None, "route": [],
                "length_exact": True, "seconds": time.perf_counter() - t0}
    best = levels[-1]
    plan = solve(instance, order="length-first", p_min=best.success_probability - 1e-9, prob_model="exact",
                 time_limit=time_limit, max_stations=budget)
    exact = plan.status == "optimal"
    if not exact:  # time limit: fall back to the count-first route of that level
        plan = best
    return {"status": "optimal", "probability": plan.success_probability, "length": plan.length,
            "count": plan.count, "route": plan.route, "length_exact": exact,
            "seconds": time.perf_counter() - t0}


def adaptive_vs_fixed_table(instance: Instance, budgets, time_limit: float | None = None,
                            cold: bool = True) -> list[dict[str, Any]]:
    """One row per budget K: the adaptive optimum (:func:`solve_adaptive`) beside the best
    fixed route (:func:`best_fixed_route`). Keys: ``budget``, ``adaptive_status``,
    ``adaptive_probability``, ``adaptive_expected_length``, ``adaptive_length_given_success``,
    ``adaptive_branches``, ``adaptive_seconds``, ``adaptive_states`` (states solved),
    ``adaptive_dssr_rounds``, ``adaptive_critical``, ``fixed_probability``, ``fixed_length``,
    ``fixed_count``, ``fixed_length_exact``, ``fixed_route``, ``fixed_seconds``.
    ``cold``: solve every budget from scratch (honest per-budget times); otherwise the memo
    is shared across budgets and ``adaptive_seconds`` is the incremental time."""
    rows = []
    shared = None if cold else AdaptiveSolver(instance, math.inf)
    for K in budgets:
        K = int(K)
        t0 = time.perf_counter()
        solver = shared if shared is not None else AdaptiveSolver(instance,
                                                           math.inf if time_limit is None else t0 + time_limit)
        try:
            _, ev = solver.solve(K)
            status = "optimal" if ev.success_probability > 0 else "infeasible"
        except _Timeout:
            ev, status = None, "time_limit"
        secs = time.perf_counter() - t0
        fx = best_fixed_route(instance, K, time_limit)
        fs = solver.final_stats()
        rows.append({"budget": K, "adaptive_status": status,
                     "adaptive_probability": ev.success_probability if ev else None,
                     "adaptive_expected_length": ev.expected_length if ev else None,
                     "adaptive_length_given_success": ev.expected_length_given_success if ev else None,
                     "adaptive_branches": ev.branches if ev else None, "adaptive_seconds": secs,
                     "adaptive_states": fs["states"], "adaptive_dssr_rounds": fs["dssr_iterations"],
                     "adaptive_critical": fs["critical"],
                     "fixed_probability": fx["probability"], "fixed_length": fx["length"],
                     "fixed_count": fx["count"], "fixed_length_exact": fx["length_exact"],
                     "fixed_route": fx["route"], "fixed_seconds": fx["seconds"]})
    return rows

