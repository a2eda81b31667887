"""The lexicographic deepening driver of the MILP: :func:`solve_milp` (see :mod:`baselines.milp`)."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from uavgbs_env.errors import ArgumentError
from uavgbs_env.instance import Instance
from uavgbs_env.rules import Rules

from ..plan import Plan, SolverBug, check_solve_args, check_time_limit, make_plan
from .backends import HIGHS_NAMES, StageResult, _gap, check_solver, export_model, run_highs, run_pyomo
from .model import _Built, build_model, extract_route, route_values, set_values
from .pruning import ArcSet, max_breaks, prune_arcs

MILP_MAX_NODES = 3000  # beyond: refused (the model's (n, n) arc data and pruning cannot fit); use --method labels
LENGTH_TOL = 1e-9  # stage 2 of length-first: length <= L* (1 + LENGTH_TOL)
DEEPEN_EPS = 0.005  # length rounds: L = LB (1 + DEEPEN_EPS t) for t <= 10, then doubling
SLICE_SECONDS = 8.0  # time slice of a round; then prune by the incumbent found, or run the round out


def route_length(rules: Rules, route: Sequence[int]) -> float:
    return float(sum(rules.dist[i, j] for i, j in zip(route, route[1:])))


class _Stage:
    """One lexicographic stage, solved by rounds of growing objective limits (deepening).

    A round with limit ``c`` (count) or ``l`` (length) prunes with it (rules 4-5) and
    minimises the objective over the routes within the limit; an infeasible round proves
    that no route has an objective within the limit, a feasible one is the stage's
    optimum (every better route is within the limit, hence in the round's model). The
    last round has no limit of its own (or the incumbent's, which it contains), so the
    rounds together are exact. ``deepen=False``: that last round only (the plain model).
    """

    def __init__(self, instance: Instance, number: int, objective: str, p_min: float | None,
                 fix_count: int | None, max_length: float | None, incumbent: list[int] | None,
                 deepen: bool, run, remaining, export: str | None, state: bool = True):
        self.instance, self.number, self.objective = instance, number, objective
        self.p_min, self.fix_count, self.max_length = p_min, fix_count, max_length
        self.incumbent, self.deepen, self.run, self.remaining, self.export = incumbent, deepen, run, remaining, export
        self.state = state
        self.rounds: list[dict[str, Any]] = []
        self._last_size = -1  # arcs left by the last round's pruning

    def _prune(self, max_count, max_length) -> ArcSet:
        return prune_arcs(self.instance.rules, max_count=max_count, max_length=max_length, state=self.state,
                          breaks=max_breaks(self.instance.rules, self.p_min))

    def _limits(self, base: ArcSet, cap: float):
        """The round limits, increasing, the last one ``cap`` (``inf``: unlimited)."""
        dest = self.instance.dest
        if not self.deepen:
            yield cap
            return
        if self.objective == "count":
            k = base.hops_from_a[dest]
            while k < cap and k < self.instance.n_stations:
                yield float(k)
                k += 1
        else:
            lb = base.length_lb
            # no elementary route is longer than one leg per station plus one, each at most the longest arc
            longest = float(self.instance.dist[base.tail, base.head].max()) * (self.instance.n_stations + 1)
            t = 1
            while True:
                # steps of DEEPEN_EPS up to 10 of them, then doubling: infeasible rounds are cheap,
                # a feasible round is cheaper the closer its limit is to the optimum
                lim = lb * (1 + DEEPEN_EPS * (t if t <= 10 else 10 * 2 ** (t - 10)))
                if lim >= cap or lim >= longest:
                    break
                yield float(lim)
                if self._last_size == base.size:
                    break  # the limit pruned nothing more: the next round is the unlimited one
                t += 1
        yield cap

    def solve(self) -> tuple[StageResult, list[int] | None]:
        rules, dest = self.instance.rules, self.instance.dest
        inc = self.incumbent
        count_obj = self.objective == "count"
        if inc is not None:
            cap = float(len(inc) - 2) if count_obj else route_length(rules, inc) * (1 + LENGTH_TOL)
        else:
            cap = math.inf
        tb = time.perf_counter()
        base = self._prune(cap if count_obj else self.fix_count, self.max_length if count_obj else cap)
        base_s = time.perf_counter() - tb
        if self.export:
            export_model(build_model(self.instance, base, self.objective, self.p_min, fix_count=self.fix_count,
                                     max_length=self.max_length), self.export)
        if base.size == 0 or not math.isfinite(base.hops_from_a[dest]):
            if inc is not None:
                raise SolverBug("milp: pruning removed every route although a feasible route is known")
            self.rounds.append({"limit": None, "arcs": 0, "status": "infeasible", "seconds": 0.0,
                                "build_seconds": base_s, "termination": "pruning"})
            return StageResult("infeasible", None, None, None, 0.0, False, "pruning"), None
        prev_limit: float | None = None
        for limit in self._limits(base, cap):
            lim = None if not math.isfinite(limit) else float(limit)
            slice_s = SLICE_SECONDS if self.deepen else None
            while True:  # attempts at this limit: a time slice, then a tighter limit or a longer slice
                rem = self.remaining()
                if rem is not None and rem <= 0:
                    return self._timeout(prev_limit, None, inc), inc
                tb = time.perf_counter()
                if lim is None:
                    arcs = base
                else:
                    arcs = self._prune(lim, self.max_length) if count_obj else self._prune(self.fix_count, lim)
                entry: dict[str, Any] = {"limit": lim, "arcs": arcs.size}
                self._last_size = arcs.size
                if arcs.size == 0 or not math.isfinite(arcs.hops_from_a[dest]):
                    if inc is not None and (lim is None or self._objective_of(inc) <= lim):
                        raise SolverBug("milp: pruning removed a known feasible route")
                    entry.update(status="infeasible", seconds=0.0, build_seconds=time.perf_counter() - tb,
                                 termination="pruning")
                    self.rounds.append(entry)
                    break
                # earlier rounds proved that nothing lies within their limit: say so to the solver
                floor_count = prev_limit + 1 if count_obj and prev_limit is not None else None
                floor_length = prev_limit * (1 - 1e-9) if not count_obj and prev_limit is not None else None
                built = build_model(self.instance, arcs, self.objective, self.p_min, fix_count=self.fix_count,
                                    max_length=self.max_length if count_obj else lim,
                                    max_count=lim if count_obj else None, min_count=floor_count,
                                    min_length=floor_length)
                seeded = False
                if inc is not None and (lim is None or self._objective_of(inc) <= lim):
                    set_values(built, route_values(built, self.instance, inc))
                    seeded = True
                entry["build_seconds"] = time.perf_counter() - tb
                budget = rem if slice_s is None else (slice_s if rem is None else min(slice_s, rem))
                r = self.run(built, seeded, budget)
                entry.update(status=r.status, objective=r.objective, bound=r.bound, seconds=r.seconds,
                             termination=r.termination)
                self.rounds.append(entry)
                if r.status == "infeasible":
                    if seeded:
                        raise SolverBug("milp: a round containing the incumbent route is infeasible")
                    break
                route = extract_route(built, self.instance) if r.has_solution else None
                if r.status == "time_limit":
                    out_of_time = self.remaining() is not None and self.remaining() <= 0.05
                    if route is not None and (inc is None or self._objective_of(route) < self._objective_of(inc)):
                        inc = route
                    if out_of_time or slice_s is None:
                        return self._timeout(prev_limit, r, inc, lim), inc
                    if inc is not None:  # every better route is within the incumbent's objective: prune by it
                        tighter = self._objective_of(inc) * (1 if count_obj else 1 + LENGTH_TOL)
                        if lim is None or tighter < lim * (1 - 1e-12):
                            lim = tighter
                            continue
                    slice_s = None  # nothing to tighten: a restart would only repeat the work, so run it out
                    continue
                assert route is not None
                bound = r.bound if lim is None or r.bound is None else min(r.bound, lim)
                return StageResult(r.status, r.objective, bound, _gap(r.objective, bound), self.seconds(), True,
                                   r.termination), route
            if lim is not None:
                prev_limit = lim
        return StageResult("infeasible", None, None, None, self.seconds(), False, "all rounds infeasible"), None

    def _objective_of(self, route: Sequence[int]) -> float:
        return float(len(route) - 2) if self.objective == "count" else route_length(self.instance.rules, route)

    def _timeout(self, prev_limit, r: StageResult | None, inc, lim=None) -> StageResult:
        obj = r.objective if r is not None and r.has_solution else (
            None if inc is None else (len(inc) - 2 if self.objective == "count"
                                      else route_length(self.instance.rules, inc)))
        bound = r.bound if r is not None else None
        if lim is not None and bound is not None:
            bound = min(bound, lim)
        if prev_limit is not None:  # the rounds below proved nothing lies within prev_limit
            bound = prev_limit if bound is None else max(bound, prev_limit)
        return StageResult("time_limit", obj, bound, _gap(obj, bound), self.seconds(),
                           obj is not None, r.termination if r is not None else "time limit")

    def seconds(self) -> float:
        return float(sum(e.get("seconds", 0.0) + e.get("build_seconds", 0.0) for e in self.rounds))

    def report(self, r: StageResult) -> dict[str, Any]:
        return {"stage": self.number, "objective_name": self.objective, "status": r.status,
                "objective": r.objective, "bound": r.bound, "gap": r.gap, "seconds": self.seconds(),
                "termination": r.termination, "rounds": self.rounds}


def solve_milp(instance: Instance, order: str = "count-first", p_min: float | None = None,
               prob_model: str = "paper", solver: str = "highs", time_limit: float | None = None,
               mip_gap: float | None = None, threads: int | None = None, warm_start: bool = False,
               log: bool = False, export: str | None = None, deepen: bool = True,
               state_pruning: bool = True) -> Plan:
    """The lexicographic optimum by the MILP (two stages, see the module docstring).

    ``solver``: ``highs`` (default, via Pyomo's APPSI HiGHS interface) or any Pyomo solver
    name. ``time_limit`` (s) covers the whole call; ``mip_gap`` (default 0: proven optimum);
    ``warm_start``: seed stage 1 with the label solver's route (and prune by its
    objective); ``export``: write the stage-1 model (``.lp`` / ``.mps``; stage 2 goes to
    ``<stem>.stage2.<ext>``); ``deepen=False`` solves each stage as one model instead of
    rounds of growing objective limits; ``state_pruning=False`` drops pruning rules 6 and 7. Returns a :class:`~baselines.plan.Plan` with
    ``method="milp"``, the last stage's ``bound`` and ``gap``, and ``stats["stages"]``.
    """
    check_solve_args(order, prob_model, p_min)
    if instance.n > MILP_MAX_NODES:
        raise ArgumentError(f"{instance.name}: {instance.n} nodes; the MILP is limited to {MILP_MAX_NODES} nodes "
                            f"(dense n x n arc data); use --method labels")
    if prob_model == "exact" and p_min is not None and p_min > 0:
        raise ArgumentError("the MILP models the paper probability only (use --prob-model paper); "
                         "--method labels handles the exact model")
    if mip_gap is not None and not mip_gap >= 0:
        raise ArgumentError(f"mip_gap={mip_gap!r} must be >= 0")
    if threads is not None and threads < 1:
        raise ArgumentError(f"threads={threads!r} must be >= 1")
    time_limit = check_time_limit(time_limit)
    if export is not None and not (export.endswith(".lp") or export.endswith(".mps")):
        raise ArgumentError(f"export={export!r}: the file name must end in .lp or .mps")
    check_solver(solver)
    t0 = time.perf_counter()
    deadline = t0 + time_limit if time_limit is not None else math.inf
    rules = instance.rules
    chance_p = p_min if p_min is not None and p_min > 0 else None
    count_first = order == "count-first"
    common: dict[str, Any] = dict(order=order, p_min=p_min, prob_model=prob_model)
    stats: dict[str, Any] = {"solver": solver, "stages": [], "warm_start": bool(warm_start), "deepen": deepen,
                             "state_pruning": state_pruning}

    def remaining() -> float | None:
        return None if not math.isfinite(deadline) else deadline - time.perf_counter()

    def run(built: _Built, warm: bool, budget: float | None) -> StageResult:
        if solver not in HIGHS_NAMES:
            return run_pyomo(built, solver, budget, mip_gap, threads, warm, log)
        r = run_highs(built, budget, mip_gap, threads, warm, log)
        if r.reported_objective is not None:  # the solver contradicted its own solution: ask again, unseeded
            stats.setdefault("solver_objective_mismatch", []).append(
                {"reported": r.reported_objective, "computed": r.objective, "warm": warm})
            if warm:
                left = None if budget is None else max(0.01, budget - r.seconds)
                r2 = run_highs(built, left, mip_gap, threads, False, log)
                r2.seconds += r.seconds
                return r2
            return StageResult("feasible" if r.status == "optimal" else r.status, r.objective, None, None,
                               r.seconds, r.has_solution, r.termination, r.reported_objective)
        return r

    def finish(route, status, r: StageResult | None = None) -> Plan:
        stats["seconds_total"] = time.perf_counter() - t0
        return make_plan(instance, route, status, "milp", time.perf_counter() - t0,
                         bound=None if r is None else r.bound, gap=None if r is None else r.gap,
                         stats=stats, **common)

    incumbent: list[int] | None = None
    if warm_start:
        from ..labels import solve as labels_solve

        tw = time.perf_counter()
        rem = remaining()
        lab = labels_solve(instance, order=order, p_min=chance_p, prob_model="paper",
                           time_limit=None if rem is None else max(1e-3, rem))
        stats["warm_start_seconds"] = time.perf_counter() - tw
        stats["warm_start_status"] = lab.status
        if lab.found:
            incumbent = instance.indices_of(lab.route)

    # stage 1: the first objective alone
    obj1, obj2 = ("count", "length") if count_first else ("length", "count")
    st1 = _Stage(instance, 1, obj1, chance_p, None, None, incumbent, deepen, run, remaining, export, state_pruning)
    r1, route1 = st1.solve()
    stats["stages"].append(st1.report(r1))
    if r1.status == "infeasible":
        return finish(None, "infeasible", r1)
    if r1.status == "time_limit" or route1 is None:
        return finish(route1, "time_limit", r1)
    proven = r1.status == "optimal"  # "feasible": a user's mip_gap left a gap; stage 2 still runs
    k1, l1 = len(route1) - 2, route_length(rules, route1)
    best = route1
    if incumbent is not None:  # the labels route may already be stage-2 optimal: seed with the better one
        ki, li = len(incumbent) - 2, route_length(rules, incumbent)
        if count_first and ki == k1 and li < l1:
            best = incumbent
        if not count_first and li <= l1 * (1 + LENGTH_TOL) and ki < k1:
            best = incumbent

    # stage 2: the second objective with the first one held at its optimum
    export2 = None
    if export:
        stem, ext = export.rsplit(".", 1)
        export2 = f"{stem}.stage2.{ext}"
    fix_count, max_length = (k1, None) if count_first else (None, l1 * (1 + LENGTH_TOL))
    st2 = _Stage(instance, 2, obj2, chance_p, fix_count, max_length, best, deepen, run, remaining, export2,
                 state_pruning)
    r2, route2 = st2.solve()
    stats["stages"].append(st2.report(r2))
    if r2.status == "infeasible":
        raise SolverBug("milp: stage 2 infeasible although stage 1's route satisfies it")
    status = r2.status if r2.status in ("optimal", "time_limit") else "feasible"
    if status == "optimal" and not proven:
        status = "feasible"
    return finish(route2 or best, status, r2)
