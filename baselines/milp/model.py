"""The Pyomo model on a pruned arc set (the formulation in :mod:`baselines.milp`), the
variable values of a given route (warm start) and the route of a solution."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from uavgbs_env.instance import Instance
from uavgbs_env.probability import breaking_stations, paper_log_floor
from uavgbs_env.rules import H_AXIS, V_AXIS, Rules

from ..plan import SolverBug
from .pruning import ArcSet


@dataclass
class _Built:
    """A Pyomo model and the index maps needed to read and seed it."""

    model: Any
    arcs: ArcSet
    arc_index: dict[tuple[int, int], int]
    w_arcs: np.ndarray  # arc ids with a carried-error / count flow (tail is a station)
    emit_arcs: np.ndarray  # arc ids with rho_emit (tail is a problem station)
    pass_arcs: np.ndarray  # arc ids with rho_pass
    problem_nodes: list[int]
    z_nodes: list[int]
    objective: str
    chance: bool


def _chance_active(rules: Rules, p_min: float | None) -> bool:
    return p_min is not None and p_min > 0 and bool(rules.risky.any())


def build_model(instance: Instance, arcs: ArcSet, objective: str, p_min: float | None = None,
                fix_count: int | None = None, max_length: float | None = None,
                max_count: float | None = None, min_count: float | None = None,
                min_length: float | None = None) -> _Built:
    """The Pyomo model on ``arcs``: minimise ``objective`` (``count`` or ``length``),
    optionally with ``count == fix_count``, ``min_count <= count <= max_count`` and
    ``min_length <= length <= max_length``; the paper chance constraint when ``p_min`` is
    in (0, 1] (see the module docstring)."""
    import pyomo.environ as pyo

    rules = instance.rules
    n, s, b = rules.n, rules.start, rules.dest
    corr = rules.corr_axis.astype(int)
    station = corr >= 0
    carried = np.where(station, 1 - corr, -1)
    lim = np.stack([rules.lim_v, rules.lim_h], axis=1)
    tail, head = arcs.tail, arcs.head
    E = arcs.size
    g = rules.growth[tail, head]
    d = rules.dist[tail, head]
    is_st_head = station[head]
    chance = _chance_active(rules, p_min)
    cap = float(rules.cap)

    out_arcs: list[list[int]] = [[] for _ in range(n)]
    in_arcs: list[list[int]] = [[] for _ in range(n)]
    for e in range(E):
        out_arcs[tail[e]].append(e)
        in_arcs[head[e]].append(e)
    nodes = [j for j in range(n) if station[j] and (out_arcs[j] or in_arcs[j])]
    if any(not (out_arcs[j] and in_arcs[j]) for j in nodes):
        raise SolverBug("milp: the pruned arc set has a station with arcs on one side only")
    kmax = arcs.max_count if math.isfinite(arcs.max_count) else float(len(nodes))
    if fix_count is not None:
        kmax = min(kmax, float(fix_count))

    w_arcs = np.flatnonzero(station[tail])
    problem_nodes = [j for j in nodes if chance and rules.can_fail(j)]
    emit_arcs = np.flatnonzero(rules.risky[tail] & station[tail]) if chance else np.zeros(0, dtype=int)
    pass_arcs = w_arcs if chance else np.zeros(0, dtype=int)

    m = pyo.ConcreteModel(name=f"uavgbs_milp_{instance.name}")
    m.x = pyo.Var(range(E), domain=pyo.Binary)
    m.w = pyo.Var([int(e) for e in w_arcs], domain=pyo.NonNegativeReals)
    m.q = pyo.Var([int(e) for e in w_arcs], domain=pyo.NonNegativeReals)
    x, w, q = m.x, m.w, m.q

    m.infeasible = pyo.Var(bounds=(0, 0))  # target of a constant constraint that does not hold

    def scalar(expr):
        """A scalar constraint; one whose variables all vanished is checked here instead."""
        if isinstance(expr, (bool, np.bool_)):
            return pyo.Constraint.Feasible if expr else m.infeasible >= 1
        return expr

    def lin(coefs: Sequence[float], vars_: Sequence[Any], const: float = 0.0):
        return pyo.quicksum((c * v for c, v in zip(coefs, vars_)), start=const)

    # flow: A left once, B entered once, stations in = out <= 1
    m.leave_a = pyo.Constraint(expr=scalar(lin([1.0] * len(out_arcs[s]), [x[e] for e in out_arcs[s]]) == 1))
    m.enter_b = pyo.Constraint(expr=scalar(lin([1.0] * len(in_arcs[b]), [x[e] for e in in_arcs[b]]) == 1))
    m.flow = pyo.Constraint(nodes, rule=lambda _m, j: lin([1.0] * len(in_arcs[j]) + [-1.0] * len(out_arcs[j]),
                                                          [x[e] for e in in_arcs[j]] + [x[e] for e in out_arcs[j]]) == 0)
    m.once = pyo.Constraint(nodes, rule=lambda _m, j: lin([1.0] * len(in_arcs[j]), [x[e] for e in in_arcs[j]]) <= 1)

    # errors: per-arc limits (tight per-arc big-M) and propagation through each station
    w_hi = {int(e): float(min(arcs.carry_hi[tail[e]], lim[head[e], carried[tail[e]]] - g[e])) for e in w_arcs}
    w_lo = {int(e): float(arcs.carry_lo[tail[e]]) for e in w_arcs}
    m.w_ub = pyo.Constraint([int(e) for e in w_arcs], rule=lambda _m, e: w[e] - w_hi[e] * x[e] <= 0)
    m.w_lb = pyo.Constraint([int(e) for e in w_arcs if w_lo[int(e)] > 0],
                            rule=lambda _m, e: w[e] - w_lo[e] * x[e] >= 0)

    def arrival(j: int, axis: int):
        """Arrival error on ``axis`` at ``j`` as a linear expression of the arc variables."""
        coefs, vars_ = [], []
        for e in in_arcs[j]:
            coefs.append(float(g[e]))
            vars_.append(x[e])
            if station[tail[e]] and carried[tail[e]] == axis:
                coefs.append(1.0)
                vars_.append(w[e])
        return lin(coefs, vars_)

    def carried_out(j: int):
        return lin([1.0] * len(out_arcs[j]), [w[e] for e in out_arcs[j]])

    m.carry = pyo.Constraint(nodes, rule=lambda _m, j: carried_out(j) - arrival(j, int(carried[j])) == 0)
    m.arr_v = pyo.Expression(range(n), rule=lambda _m, j: arrival(j, V_AXIS) if in_arcs[j] else 0.0)
    m.arr_h = pyo.Expression(range(n), rule=lambda _m, j: arrival(j, H_AXIS) if in_arcs[j] else 0.0)
    m.out_v = pyo.Expression(range(n), rule=lambda _m, j: carried_out(j) if station[j] and carried[j] == V_AXIS
                             else (m.arr_v[j] if j == b else 0.0))
    m.out_h = pyo.Expression(range(n), rule=lambda _m, j: carried_out(j) if station[j] and carried[j] == H_AXIS
                             else (m.arr_h[j] if j == b else 0.0))

    # no subtours: station-count flow (Gavish-Graves), bounded by hops
    q_hi = {int(e): float(kmax - arcs.hops_to_b[head[e]]) for e in w_arcs}
    q_lo = {int(e): float(arcs.hops_from_a[tail[e]]) for e in w_arcs}
    m.q_ub = pyo.Constraint([int(e) for e in w_arcs], rule=lambda _m, e: q[e] - q_hi[e] * x[e] <= 0)
    m.q_lb = pyo.Constraint([int(e) for e in w_arcs], rule=lambda _m, e: q[e] - q_lo[e] * x[e] >= 0)
    m.order = pyo.Constraint(nodes, rule=lambda _m, j: lin(
        [1.0] * len(out_arcs[j]) + [-1.0] * sum(1 for e in in_arcs[j] if station[tail[e]]) + [-1.0] * len(in_arcs[j]),
        [q[e] for e in out_arcs[j]] + [q[e] for e in in_arcs[j] if station[tail[e]]] + [x[e] for e in in_arcs[j]]) == 0)

    count_expr = lin([1.0] * int(is_st_head.sum()), [x[int(e)] for e in np.flatnonzero(is_st_head)])
    length_expr = lin([float(v) for v in d], [x[e] for e in range(E)])
    m.count = pyo.Expression(expr=count_expr)
    m.length = pyo.Expression(expr=length_expr)
    # valid inequalities: the pruning's bounds and what earlier rounds proved infeasible
    m.count_lb = pyo.Constraint(expr=scalar(count_expr >= max(float(arcs.hops_from_a[b]), float(min_count or 0.0))))
    if objective == "length" or min_length is not None:
        lb = max(float(arcs.length_lb) * (1 - 1e-9), float(min_length or 0.0))
        m.length_lb = pyo.Constraint(expr=scalar(length_expr >= lb))
    if fix_count is not None:
        m.count_fix = pyo.Constraint(expr=scalar(count_expr == float(fix_count)))
    if max_count is not None and math.isfinite(max_count):
        m.count_max = pyo.Constraint(expr=scalar(count_expr <= float(max_count)))
    if max_length is not None and math.isfinite(max_length):
        m.length_max = pyo.Constraint(expr=scalar(length_expr <= float(max_length)))

    z_nodes: list[int] = []
    if chance:
        m.t = pyo.Var(problem_nodes, domain=pyo.Binary)
        m.rho_emit = pyo.Var([int(e) for e in emit_arcs], domain=pyo.NonNegativeReals)
        m.rho_pass = pyo.Var([int(e) for e in pass_arcs], domain=pyo.NonNegativeReals)
        re, rp = m.rho_emit, m.rho_pass
        emit_hi = {int(e): float(min(cap, lim[head[e], corr[tail[e]]] - g[e])) for e in emit_arcs}
        pass_hi = {int(e): float(min(cap, lim[head[e], carried[tail[e]]] - g[e] - w_lo[int(e)])) for e in pass_arcs}
        pass_lim = {int(e): float(lim[head[e], carried[tail[e]]] - g[e]) for e in pass_arcs}
        m.emit_ub = pyo.Constraint([int(e) for e in emit_arcs], rule=lambda _m, e: re[e] - emit_hi[e] * x[e] <= 0)
        m.pass_cap = pyo.Constraint([int(e) for e in pass_arcs], rule=lambda _m, e: rp[e] - pass_hi[e] * x[e] <= 0)
        m.pass_lim = pyo.Constraint([int(e) for e in pass_arcs],
                                    rule=lambda _m, e: rp[e] + w[e] - pass_lim[e] * x[e] <= 0)

        def pass_in(j: int):
            terms_c, terms_v = [], []
            for e in in_arcs[j]:
                i = tail[e]
                if not station[i]:
                    continue
                if carried[i] == carried[j]:
                    terms_c.append(1.0)
                    terms_v.append(rp[e])
                elif rules.risky[i]:  # i corrected the axis j carries: its pending residual arrives
                    terms_c.append(1.0)
                    terms_v.append(re[e])
            return lin(terms_c, terms_v)

        m.pass_flow = pyo.Constraint(nodes, rule=lambda _m, j: lin([1.0] * len(out_arcs[j]),
                                                                    [rp[e] for e in out_arcs[j]]) - pass_in(j) >= 0)
        m.tol_visit = pyo.Constraint(problem_nodes, rule=lambda _m, j: m.t[j] - lin(
            [1.0] * len(in_arcs[j]), [x[e] for e in in_arcs[j]]) <= 0)
        # rule 7's verdicts per arc: tolerated only when flying an arc that allows it, and
        # flying an arc that needs it forces it; seen from the out-arcs and from the in-arcs
        def tol_cuts(arcs_of, forbidden, required):
            forbid = forbidden if forbidden is not None else np.zeros(E, dtype=bool)
            require = required if required is not None else np.zeros(E, dtype=bool)

            def allowed(_m, j):
                xs = [x[e] for e in arcs_of[j] if not forbid[e]]
                return m.t[j] - lin([1.0] * len(xs), xs) <= 0

            def needed(_m, j):
                xs = [x[e] for e in arcs_of[j] if require[e]]
                return lin([1.0] * len(xs), xs) - m.t[j] <= 0

            return (pyo.Constraint([j for j in problem_nodes if any(forbid[e] for e in arcs_of[j])], rule=allowed),
                    pyo.Constraint([j for j in problem_nodes if any(require[e] for e in arcs_of[j])], rule=needed))

        m.tol_allowed, m.tol_needed = tol_cuts(out_arcs, arcs.tol_forbidden, arcs.tol_required)
        m.tol_allowed_in, m.tol_needed_in = tol_cuts(in_arcs, arcs.head_tol_forbidden, arcs.head_tol_required)
        # the residual min(e, cap) of a tolerated failure, exactly
        e_hi, e_lo = {}, {}
        for j in problem_nodes:
            a = int(corr[j])
            e_hi[j] = float(lim[j, a])
            e_lo[j] = min(float(rules.growth[tail[e], j] + (arcs.carry_lo[tail[e]] if station[tail[e]]
                                                            and carried[tail[e]] == a else 0.0))
                          for e in in_arcs[j])
        z_nodes = [j for j in problem_nodes if e_hi[j] > cap and e_lo[j] < cap]
        m.z = pyo.Var(z_nodes, domain=pyo.Binary)

        def emitted(j: int):
            return lin([1.0] * len(out_arcs[j]), [re[e] for e in out_arcs[j]])

        def res_e(_m, j):
            a = int(corr[j])
            rhs = arrival(j, a) - e_hi[j] * (1 - m.t[j])
            if j in m.z:
                rhs = rhs - (e_hi[j] - cap) * m.z[j]
            return emitted(j) - rhs >= 0

        def res_cap(_m, j):
            if j in m.z:
                return emitted(j) - cap * (m.t[j] + m.z[j] - 1) >= 0
            if e_lo[j] >= cap:
                return emitted(j) - cap * m.t[j] >= 0
            return pyo.Constraint.Skip

        m.residual_e = pyo.Constraint([j for j in problem_nodes if not e_lo[j] >= cap], rule=res_e)
        m.residual_cap = pyo.Constraint(problem_nodes, rule=res_cap)
        m.z_t = pyo.Constraint(z_nodes, rule=lambda _m, j: m.z[j] - m.t[j] <= 0)
        # per-station weights log p_j: a visited station j that is not tolerated breaks the route
        logp = {j: math.log(rules.p_list[j]) if rules.p_list[j] > 0 else -1e6 for j in problem_nodes}  # p = 0: never
        assert p_min is not None  # chance is active only with a p_min
        m.chance = pyo.Constraint(expr=scalar(lin(
            [logp[j] for j in problem_nodes for _ in in_arcs[j]] + [-logp[j] for j in problem_nodes],
            [x[e] for j in problem_nodes for e in in_arcs[j]] + [m.t[j] for j in problem_nodes])
            >= paper_log_floor(p_min)))

    m.obj = pyo.Objective(expr=m.count if objective == "count" else m.length, sense=pyo.minimize)
    arc_index = {(int(tail[e]), int(head[e])): e for e in range(E)}
    return _Built(m, arcs, arc_index, w_arcs, emit_arcs, pass_arcs, problem_nodes, z_nodes, objective, chance)


# -- values of a given route (warm start, and the tests' "the optimum fits the model") --
def route_values(built: _Built, instance: Instance, route: Sequence[int]) -> dict[str, dict[Any, float]]:
    """The value of every model variable for ``route`` (node indices): the route's arcs,
    carried errors, station counts, and under the chance constraint its tolerated
    failures and pending residuals. Raises :class:`SolverBug` if an arc was pruned."""
    rules = instance.rules
    corr = rules.corr_axis.astype(int)
    station = corr >= 0
    carried = np.where(station, 1 - corr, -1)
    m = built.model
    vals: dict[str, dict[Any, float]] = {"x": {}, "w": {}, "q": {}, "t": {}, "z": {}, "rho_emit": {}, "rho_pass": {}}
    breaking = set(breaking_stations(instance, list(route), ids=False)) if built.chance else set()
    v = h = 0.0
    count = 0
    pending = [0.0, 0.0]  # pending residual per axis (0: none or not tolerated)
    for i, j in zip(route, route[1:]):
        e = built.arc_index.get((int(i), int(j)))
        if e is None:
            raise SolverBug(f"milp: arc {instance.ids[i]} -> {instance.ids[j]} of a feasible route was pruned")
        vals["x"][e] = 1.0
        if station[i]:
            count += 1
            vals["w"][e] = v if carried[i] == V_AXIS else h
            vals["q"][e] = float(count)
            if built.chance:
                vals["rho_pass"][e] = pending[carried[i]]
                if e in m.rho_emit:
                    vals["rho_emit"][e] = pending[corr[i]]
        va, ha, v, h, bad = rules.step(int(i), int(j), v, h)
        if bad is not None:
            raise ValueError(f"milp: the warm-start route is infeasible: {bad.describe(int(instance.ids[j]))}")
        if built.chance and station[j]:
            a = int(corr[j])
            pending[a] = 0.0
            if j in m.t:
                tol = j not in breaking
                vals["t"][j] = float(tol)
                e_arr = va if a == V_AXIS else ha
                if tol:
                    pending[a] = float(rules.residual(e_arr))
                if j in m.z:
                    vals["z"][j] = float(tol and e_arr > rules.cap)
    return vals


def set_values(built: _Built, vals: dict[str, dict[Any, float]]) -> None:
    """Load ``vals`` (from :func:`route_values`) into the model, every other variable 0."""
    m = built.model
    for name in ("x", "w", "q", "t", "z", "rho_emit", "rho_pass"):
        comp = getattr(m, name, None)
        if comp is None:
            continue
        given = vals.get(name, {})
        for k in comp:
            comp[k].set_value(given.get(k, 0.0), skip_validation=True)


def max_violation(built: _Built) -> float:
    """The largest violation of any constraint at the model's current values."""
    import pyomo.environ as pyo

    worst = 0.0
    for c in built.model.component_data_objects(pyo.Constraint, active=True):
        body = pyo.value(c.body)
        if c.has_lb():
            worst = max(worst, pyo.value(c.lower) - body)
        if c.has_ub():
            worst = max(worst, body - pyo.value(c.upper))
    return worst


def extract_route(built: _Built, instance: Instance) -> list[int]:
    """The A-B path of the model's values (node indices); every used arc must be on it."""
    x = built.model.x
    tail, head = built.arcs.tail, built.arcs.head
    used = [e for e in range(built.arcs.size) if (x[e].value or 0.0) > 0.5]
    nxt = {int(tail[e]): int(head[e]) for e in used}
    route = [instance.start]
    while route[-1] != instance.dest and route[-1] in nxt and len(route) <= instance.n:
        route.append(nxt[route[-1]])
    if route[-1] != instance.dest or len(route) - 1 != len(used):
        raise SolverBug(f"milp: the solution is not one A-B path ({len(used)} arcs, path {instance.ids_of(route)})")
    return route

