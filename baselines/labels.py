"""Exact lexicographic route optimum by label setting (A* over labels with dominance).

What is solved
--------------
Among elementary routes A -> stations -> B that satisfy rules 1-5 of PROBLEM.md (and,
optionally, ``P(success) >= p_min`` under the ``exact`` or ``paper`` model), find the
lexicographic optimum of (station count, length) (``count-first``, the seed paper's
hierarchy) or of (length, station count) (``length-first``).

Why it is exact
---------------
*Labels.* A label is a partial route ending at a node, summarised by what its future
depends on: the nominal errors ``(v, h)`` after the correction there (one of them is 0
at a station), the probability state of the chance-constraint model, and the set of
*critical* stations it has visited (see below). Its partial objective is ``(k, L)``
(count, length) or ``(L, k)``.

*Search order.* Labels are popped from a priority queue by ``g + h`` where ``g`` is the
partial objective and ``h`` is a componentwise lower bound on what is still to come: a
hop bound (fewest stations from the node to B in a relaxed leg graph, by BFS) and the
straight-line distance to B. Both bounds are consistent (they satisfy the triangle
inequality along every leg), so ``g + h`` never decreases along a route, in the
lexicographic order too; hence the first label at B that is popped is optimal for the
search space (A* with a consistent heuristic). Count-first under a chance constraint the
count bound of a label at a station is the larger of the hop bound and the chance-aware
stations-to-go of its state (:mod:`baselines.chance_bounds`: the failure patterns the
constraint forces to survive, its own and those of the later stations whose failure it
cannot afford, must be flown too; rule 5 relaxed in full, so a lower bound for every walk
of the relaxed search space, revisits included; tested by brute force; a state from which
no completion meets the constraint is dropped; where its tables cost too much, the plain
error-aware bound :meth:`~uavgbs_env.leggraph.LegGraph.stations_to_go` without its
2-cycle elimination); admissible, so the first label popped at B is still optimal.

*Dominance.* A label ``a`` at a node dominates ``b`` at the same node when (i) ``a`` was
popped first and ``g(a) <=_lex g(b)`` (implied by the order when the bound depends on the
node only, compared explicitly when it reads the error state), which the lexicographic
sum preserves under any common completion; (ii) ``a``'s nominal errors are <= ``b``'s on both axes, so every
completion feasible for ``b`` is feasible for ``a``; (iii) ``a``'s probability state is at
least as good under every completion (exact model: with ``r_x`` the smallest ratio over
``t`` of ``a``'s to ``b``'s mass on errors ``[0, t]`` of axis ``x``
(:func:`~uavgbs_env.probability.atoms_ratio`), ``r_v r_h >= 1``: the future success of an
axis is a non-increasing function of its error, so ``a``'s expected future success on axis
``x`` is at least ``r_x`` times ``b``'s under every completion, and the two axes are
independent, so the route's success probability multiplies them; per-axis stochastic
dominance is the case ``r_v, r_h >= 1``, and a shortfall on one axis may be made up on the
other, which with per-station ``p_j`` (masses rarely tie) is what keeps the fronts small; paper model: no smaller log-probability of the stations already counted as
breaking, each pending lone-failure scenario has no larger error, and under every set of
pending scenarios that may still break, ``a`` keeps at least ``b``'s log-probability); and (iv) ``a``'s
visited critical stations are a subset of ``b``'s. A dominated label is discarded: some
optimal route survives.

*Elementarity (rule 5), by decremental state-space relaxation.* Carrying the full
visited set would make dominance almost never apply. Instead the search forbids
revisits only of a *critical set* Theta (initially empty), so its space is a relaxation
that contains every elementary route. If the optimum it returns is elementary, it is
optimal for the elementary problem; if it revisits stations, those stations join Theta
and the search runs again. Theta only grows and is bounded by the station count, so
this terminates with a proven elementary optimum (or a proof of infeasibility, since an
infeasible relaxation means an infeasible problem). Revisits are never "hoped away":
they are detected on the returned route and excluded exactly.

Chance constraint
-----------------
The success probability can only fall along a route (failure patterns only die), so a
label below ``p_min`` is pruned. A failure pattern whose error on leaving a node is above
:meth:`~uavgbs_env.leggraph.LegGraph.survival_limits` there breaks on every route from that
node (an upper bound over the leg graph, rule 5 relaxed, tested by brute force): the exact
model drops its atom at once and the paper model counts its lone failure as breaking at
once, so the pruning and the dominance see the probability that can still be had. Exact model: per axis the distribution of the current
error over surviving failure patterns, as atoms (:mod:`uavgbs_env.probability`). Paper
model: the sum of ``log p_j`` over the stations whose lone failure already broke the
route (``b log p`` with one scalar ``p``), and per axis the error (and ``log p_j``) of the
pending lone-failure scenario of the last correction on that axis
(after the next successful correction of that axis the scenario coincides with the
nominal one, so only one pending scenario per axis exists).
"""

from __future__ import annotations

import heapq
import math
import time
from typing import Any

import numpy as np

from uavgbs_env.errors import ArgumentError
from uavgbs_env.instance import Instance
from uavgbs_env.probability import (
    EPS_P,
    atoms_correct,
    atoms_dominate,
    atoms_leg,
    atoms_mass,
    atoms_ratio,
    log_p,
    paper_log_floor,
)
from uavgbs_env.rules import H_AXIS, V_AXIS, Rules

from .chance_bounds import ChanceCount
from .plan import Plan, check_solve_args, check_time_limit, make_plan

SURVIVAL_SLACK = 1e-9  # on LegGraph.survival_limits: rounding never drops an atom that may survive
STATE_COUNT_BOUND = True  # count-first chance-constrained searches: the error-aware count bound (see _search)
# its tables (LegGraph.to_go_tables) cost a pass over the legs per level, about one level per leg
# of the route: 65 ns per leg and level measured (30 000 stations at the contest's density, 1.66 M
# legs, 40 hops: 4.3 s CPU; 100 000: ~60 s, past a 10 s --time-limit, as nothing stops them), so the
# bound is used only where that estimate is at most a fifth of the time left and 2 s
STATE_COUNT_NS_PER_LEG_LEVEL = 65.0


def hop_lower_bounds(rules: Rules) -> np.ndarray:
    """Fewest stations still to visit after each node before B (``inf``: B unreachable).

    Relaxed leg graph: ``i -> j`` whenever the leg's own growth fits ``j``'s arrival limits
    (both errors are at least ``delta * d(i, j)`` on arrival, whatever the state at ``i``):
    exactly the sparse leg graph, so this is its hop count
    (:meth:`uavgbs_env.leggraph.LegGraph.hop_bounds`, the one definition) minus the leg into B.
    """
    hop = np.maximum(rules.graph.hop_bounds() - 1.0, 0.0)
    hop[rules.dest] = 0.0
    return hop


class _Deterministic:
    """No chance constraint: no probability state."""

    initial = None

    def step(self, extra, i, j, g, va, ha, nv, nh):
        return None, True

    def dominates(self, a, b, nva, nha, nvb, nhb) -> bool:
        return True


def _surviving(atoms, limit: float):
    """The atoms (sorted by error) at most ``limit``: the others break on every route from here."""
    if atoms and atoms[-1][0] > limit:
        return tuple(x for x in atoms if x[0] <= limit)
    return atoms


class _Exact:
    """Probability state ``(atoms_v, atoms_h, mass_v, mass_h)``: per-axis atoms of the current
    error and their total masses (exact model)."""

    def __init__(self, rules: Rules, p_min: float):
        self.rules, self.p_min = rules, p_min
        self.initial = (((0.0, 1.0),), ((0.0, 1.0),), 1.0, 1.0)
        self.log_need = math.log(p_min - EPS_P) if p_min > EPS_P else -math.inf
        # Python scalars of the per-node limits and axes (the same values; faster per label)
        self.lim_v, self.lim_h, self.corr = rules.lim_v.tolist(), rules.lim_h.tolist(), rules.corr_axis.tolist()
        # atoms above these on leaving a node break on every route from there: dropped at once
        # (slack: a kept atom is only ever one that might survive)
        surv = rules.graph.survival_limits() + SURVIVAL_SLACK
        self.surv_v, self.surv_h = surv[0].tolist(), surv[1].tolist()

    def step(self, extra, i, j, g, va, ha, nv, nh):
        r = self.rules
        av = atoms_leg(extra[0], g, self.lim_v[j])
        ah = atoms_leg(extra[1], g, self.lim_h[j])
        axis = self.corr[j]
        if axis == V_AXIS:
            av = atoms_correct(av, r, j)
        elif axis == H_AXIS:
            ah = atoms_correct(ah, r, j)
        av, ah = _surviving(av, self.surv_v[j]), _surviving(ah, self.surv_h[j])
        mv, mh = atoms_mass(av), atoms_mass(ah)
        if mv * mh < self.p_min - EPS_P:
            return None, False
        return (av, ah, mv, mh), True

    def dominates(self, a, b, nva, nha, nvb, nhb) -> bool:
        # the total masses first: a cheap necessary condition of the dominance (its last step)
        if (a[2] >= b[2] - 1e-12 and a[3] >= b[3] - 1e-12
                and atoms_dominate(a[0], b[0]) and atoms_dominate(a[1], b[1])):
            return True
        # across the axes: success is the product of the two axes' futures, so a shortfall on
        # one axis may be made up on the other (the product of the masses: necessary)
        if a[2] * a[3] < b[2] * b[3] - 1e-12:
            return False
        rv = atoms_ratio(a[0], b[0])
        return rv > 0 and rv * atoms_ratio(a[1], b[1]) >= 1.0 - 1e-12

    def probability(self, extra) -> float:
        return extra[2] * extra[3]

    def chance_state(self, extra, axis: int) -> tuple[float, float, float]:
        """After a correction of ``axis`` (:mod:`baselines.chance_bounds`): per axis the smallest
        atom ``e`` with (the other axis' mass) x (this axis' mass on [0, e]) ``>= p_min``, which
        every completion meeting the constraint flies (this axis' corrected one first), and the
        budget ``log M - log p_min`` a later failure that surely breaks may not exceed."""
        mv, mh = extra[2], extra[3]
        need = self.p_min - EPS_P
        out = []
        for atoms, other in ((extra[0], mh), (extra[1], mv)):
            c, at = 0.0, 0.0
            for e, m in atoms:
                c += m
                if other * c >= need:
                    at = e
                    break
            out.append(at)
        own, far = (out[0], out[1]) if axis == V_AXIS else (out[1], out[0])
        if self.log_need == -math.inf:  # p_min within EPS_P of 0: nothing is ever short of it
            return own, far, math.inf
        return own, far, math.log(mv * mh) - self.log_need  # mv mh >= p_min - EPS_P > 0 (else pruned)


class _Paper:
    """Probability state ``(pending_v, pending_h, logp, lp_v, lp_h)`` of the paper model:
    per axis the error of the pending lone-failure scenario (< 0: none) and ``log p_j`` of
    the station ``j`` whose failure it is, and ``logp``, the sum of ``log p_j`` over the
    stations whose lone failure already broke the route (``b log p`` with one scalar ``p``)."""

    def __init__(self, rules: Rules, p_min: float):
        self.rules, self.p_min = rules, p_min
        self.floor = paper_log_floor(p_min)
        self.log_p = [log_p(q) for q in rules.p_list]
        self.risky = rules.risky.tolist()
        self.initial = (-1.0, -1.0, 0.0, 0.0, 0.0)
        # a pending scenario above these on leaving a node breaks on every route from there
        surv = rules.graph.survival_limits() + SURVIVAL_SLACK
        self.surv_v, self.surv_h = surv[0].tolist(), surv[1].tolist()

    def step(self, extra, i, j, g, va, ha, nv, nh):
        r = self.rules
        pv, ph, lp, lv, lh = extra
        if pv >= 0:
            pv += g
            if pv > r.lim_v[j]:
                lp, pv, lv = lp + lv, -1.0, 0.0
        if ph >= 0:
            ph += g
            if ph > r.lim_h[j]:
                lp, ph, lh = lp + lh, -1.0, 0.0
        if lp < self.floor:
            return None, False
        axis = r.corr_axis[j]
        if axis == V_AXIS:
            pv, lv = (float(r.residual(va)), self.log_p[j]) if self.risky[j] else (-1.0, 0.0)
        elif axis == H_AXIS:
            ph, lh = (float(r.residual(ha)), self.log_p[j]) if self.risky[j] else (-1.0, 0.0)
        if pv > self.surv_v[j]:  # broken whatever follows: counted now
            lp, pv, lv = lp + lv, -1.0, 0.0
        if ph > self.surv_h[j]:
            lp, ph, lh = lp + lh, -1.0, 0.0
        if lp < self.floor:
            return None, False
        return (pv, ph, lp, lv, lh), True

    def dominates(self, a, b, nva, nha, nvb, nhb) -> bool:
        # a's pending scenario breaks only where b's (no smaller error) breaks too; b without one
        # on that axis then breaks outright. So a is no worse under every set of axes whose
        # pending scenarios both break, each costing its station's log p.
        if a[2] < b[2]:
            return False
        if not ((a[0] if a[0] >= 0 else nva) <= (b[0] if b[0] >= 0 else nvb)
                and (a[1] if a[1] >= 0 else nha) <= (b[1] if b[1] >= 0 else nhb)):
            return False
        bv = a[0] >= 0 and b[0] >= 0 and a[3] < b[3]  # a's pending v failure costs more than b's
        bh = a[1] >= 0 and b[1] >= 0 and a[4] < b[4]
        if bv and a[2] + a[3] < b[2] + b[3]:
            return False
        if bh and a[2] + a[4] < b[2] + b[4]:
            return False
        if (a[0] >= 0 and b[0] >= 0) and (a[1] >= 0 and b[1] >= 0) and (bv or bh):
            return a[2] + a[3] + a[4] >= b[2] + b[3] + b[4]
        return True

    def chance_state(self, extra, axis: int) -> tuple[float, float, float]:
        """After a correction of ``axis`` (:mod:`baselines.chance_bounds`): per axis the error of
        the pending scenario when its break alone would take the route below the floor (it must
        survive; 0: none must), the corrected axis first, and the budget ``logp - floor``."""
        pv, ph, lp, lv, lh = extra
        ev = pv if pv >= 0 and lp + lv < self.floor else 0.0
        eh = ph if ph >= 0 and lp + lh < self.floor else 0.0
        return (ev, eh, lp - self.floor) if axis == V_AXIS else (eh, ev, lp - self.floor)


def _search(rules: Rules, order: str, model, critical: dict[int, int], hop: np.ndarray,
            deadline: float, stats: dict[str, int], max_stations: float = math.inf,
            origin: tuple[int, float, float, np.ndarray] | None = None) -> list[int] | None | str:
    """One A* run over the relaxation that forbids revisiting ``critical`` stations.
    Returns the optimal node-index route, ``None`` if there is none, ``"time"`` on timeout.
    ``origin = (node, v, h, banned)``: search from that state instead of A (errors on
    leaving ``node``; ``banned`` (n,) bool: nodes never to enter, the route flown so far)."""
    n, dest = rules.n, rules.dest
    start = rules.start if origin is None else int(origin[0])
    # the sparse leg graph, rows in ascending target index (the order a dense row's
    # np.flatnonzero gives: same labels, same tie-breaks as a dense expansion)
    graph = rules.graph
    indptr = graph.indptr
    g_idx, g_dist, g_growth = graph.by_index()
    lim_v, lim_h, corr = rules.lim_v, rules.lim_h, rules.corr_axis
    d_to_b = rules.instance.distances(dest)  # == dist[:, dest] bit for bit
    usable = np.isfinite(hop) & rules.target  # nodes from which B is reachable at all
    if origin is not None:
        usable = usable & ~origin[3]
    is_station = corr >= 0
    count_first = order == "count-first"
    budgeted = math.isfinite(max_stations)
    # with a station budget under length-first, a label with more stations must not
    # dominate one with fewer: the count becomes a resource of the dominance test
    check_k = budgeted and not count_first
    deterministic = isinstance(model, _Deterministic) and not critical and not check_k
    crit_list = sorted(critical, key=critical.__getitem__)
    # per-leg copies of the target's data (O(legs) once per search): a row's slices are
    # then views, not gathers
    e_limv, e_limh = lim_v[g_idx], lim_h[g_idx]
    e_usable, e_corr, e_station = usable[g_idx], corr[g_idx], is_station[g_idx]
    e_hop = hop[g_idx] if budgeted else None

    # label store: parallel lists indexed by label id
    L_node, L_k, L_len, L_v, L_h, L_extra, L_mask, L_parent = [], [], [], [], [], [], [], []

    def add(node, k, length, v, h, extra, mask, parent):
        L_node.append(node)
        L_k.append(k)
        L_len.append(length)
        L_v.append(v)
        L_h.append(h)
        L_extra.append(extra)
        L_mask.append(mask)
        L_parent.append(parent)
        return len(L_node) - 1

    # Python floats in the heap keys (the same values: comparing numpy scalars is slower)
    hop_l, d_to_b_l = hop.tolist(), d_to_b.tolist()
    is_station_l = is_station.tolist()
    model_steps = not isinstance(model, _Deterministic)
    # count-first under a chance constraint: the count bound of each new label reads its state
    # too (chance_bounds.ChanceCount, rule 5 relaxed in full: admissible for every walk the
    # relaxation searches); labels then leave a node in key order, not g order, so the
    # dominance test compares g itself
    use_stg = STATE_COUNT_BOUND and model_steps and count_first and not budgeted and origin is None
    allow = min(2.0, 0.2 * (deadline - time.perf_counter()))  # what the bounds' tables may cost
    if use_stg:  # the plain tables' cost (see STATE_COUNT_NS_PER_LEG_LEVEL): ChanceCount's fallback
        est = STATE_COUNT_NS_PER_LEG_LEVEL * 1e-9 * rules.graph.n_legs * max(float(hop[rules.instance.start]), 1.0)
        use_stg = est <= allow
    # the chance-aware tables against the same allowance (ChanceCount falls back to the plain bound)
    chance = ChanceCount(rules, model.p_min, allow) if use_stg else None

    def key(node, k, length):
        hk = 0 if node == dest else hop_l[node]
        return (k + hk, length + d_to_b_l[node]) if count_first else (length + d_to_b_l[node], k + hk)

    settled: list[list[int]] = [[] for _ in range(n)]  # label ids popped and kept, per node
    best_other = np.full(n, np.inf)  # deterministic fast path: least "other" error settled per node
    heap: list = []
    seq = 0
    v0, h0 = (0.0, 0.0) if origin is None else (float(origin[1]), float(origin[2]))
    root = add(start, 0, 0.0, v0, h0, model.initial, 0, -1)
    heapq.heappush(heap, (*key(start, 0, 0.0), seq, root))
    pops = 0
    while heap:
        _, _, _, lid = heapq.heappop(heap)
        node = L_node[lid]
        pops += 1
        if pops & 1023 == 1 and time.perf_counter() > deadline:  # from the first pop on
            stats["pops"] = stats.get("pops", 0) + pops
            return "time"
        if node == dest:
            route = []
            while lid >= 0:
                route.append(L_node[lid])
                lid = L_parent[lid]
            stats["pops"] = stats.get("pops", 0) + pops
            stats["labels"] = stats.get("labels", 0) + len(L_node)
            return route[::-1]
        v, h, extra, mask = L_v[lid], L_h[lid], L_extra[lid], L_mask[lid]
        k0 = L_k[lid]
        if deterministic:
            if node != start:
                other = h if corr[node] == V_AXIS else v
                if other >= best_other[node]:
                    continue
                best_other[node] = other
        else:
            dominated = False
            for sid in reversed(settled[node]):
                if (L_v[sid] <= v and L_h[sid] <= h and (L_mask[sid] & ~mask) == 0
                        and (not check_k or L_k[sid] <= k0)
                        and (not use_stg or L_k[sid] < k0 or (L_k[sid] == k0 and L_len[sid] <= L_len[lid]))
                        and model.dominates(L_extra[sid], extra, L_v[sid], L_h[sid], v, h)):
                    dominated = True
                    break
            if dominated:
                continue
            settled[node].append(lid)
        # expand: every leg of the node's leg-graph row whose arrival condition holds
        # (rules 1-4), vectorised; a node outside the row fails it for any state (v, h >= 0)
        a, z = indptr[node], indptr[node + 1]
        row = g_idx[a:z]
        g = g_growth[a:z]
        va = v + g
        ha = h + g
        cand = (va <= e_limv[a:z]) & (ha <= e_limh[a:z]) & e_usable[a:z]
        if budgeted:  # only stations from which B still fits in the budget (hop is a lower bound)
            assert e_hop is not None  # set whenever budgeted
            cand &= ~e_station[a:z] | (k0 + 1 + e_hop[a:z] <= max_stations)
        if mask:
            for b, c in enumerate(crit_list):
                if mask >> b & 1:
                    cand &= row != c
        pos = np.flatnonzero(cand)
        if pos.size == 0:
            continue
        js = row[pos]
        g, va, ha = g[pos], va[pos], ha[pos]
        # nominal errors after a successful correction at each candidate (rules 2-3)
        cj = e_corr[a:z][pos]
        nv = np.where(cj == V_AXIS, 0.0, va)
        nh = np.where(cj == H_AXIS, 0.0, ha)
        dl = g_dist[a:z][pos]
        if deterministic:
            other = np.where(cj == V_AXIS, nh, nv)
            keep = (other < best_other[js]) | ~e_station[a:z][pos]
            js, nv, nh, dl = js[keep], nv[keep], nh[keep], dl[keep]
            g, va, ha = g[keep], va[keep], ha[keep]
        len0 = L_len[lid]
        if use_stg:
            hk_l = hop[js].tolist()
            cj_l = cj.tolist()
        js_l, nv_l, nh_l, dl_l = js.tolist(), nv.tolist(), nh.tolist(), dl.tolist()
        if model_steps:
            g_l, va_l, ha_l = g.tolist(), va.tolist(), ha.tolist()
        new_extra = None
        for t in range(len(js_l)):
            j = js_l[t]
            vj, hj = nv_l[t], nh_l[t]
            if model_steps:
                new_extra, ok = model.step(extra, node, j, g_l[t], va_l[t], ha_l[t], vj, hj)
                if not ok:
                    continue
            kj = k0 + (1 if is_station_l[j] else 0)
            lj = len0 + dl_l[t]
            m = mask
            if j in critical:
                m |= 1 << critical[j]
            nid = add(j, kj, lj, vj, hj, new_extra, m, lid)
            seq += 1
            if use_stg:
                hk = hk_l[t]
                if cj_l[t] >= 0:  # a station: the count bound reads the label's state (see chance_bounds)
                    assert chance is not None  # set whenever use_stg
                    pe, we, budget = model.chance_state(new_extra, cj_l[t])
                    we = max(we, hj if cj_l[t] == V_AXIS else vj)
                    # slack: rounding never lifts the bound
                    hk = max(hk, chance.bound(budget, j, pe - SURVIVAL_SLACK, we - SURVIVAL_SLACK))
                if hk == math.inf:  # B unreachable from this state (meeting p_min) even with revisits
                    continue
                heapq.heappush(heap, (kj + hk, lj + d_to_b_l[j], seq, nid))
            else:
                heapq.heappush(heap, (*key(j, kj, lj), seq, nid))
    stats["pops"] = stats.get("pops", 0) + pops
    stats["labels"] = stats.get("labels", 0) + len(L_node)
    return None


def solve(instance: Instance, order: str = "count-first", p_min: float | None = None,
          prob_model: str = "exact", time_limit: float | None = None, max_stations: int | None = None) -> Plan:
    """The exact lexicographic optimum (see the module docstring).

    ``order``: ``count-first`` (fewest stations, then shortest) or ``length-first``.
    ``p_min``: optional chance constraint on the success probability under
    ``prob_model`` (``exact`` or ``paper``). ``time_limit`` in seconds (``None``: none).
    ``max_stations``: optional station budget (with ``length-first``: the shortest route
    with at most that many stations; labels that cannot finish within it are pruned with
    the hop bound, and under length-first the count joins the dominance test).
    """
    check_solve_args(order, prob_model, p_min)
    time_limit = check_time_limit(time_limit)
    if max_stations is not None and (int(max_stations) != max_stations or max_stations < 0):
        raise ArgumentError(f"max_stations={max_stations!r} must be a non-negative integer")
    budget = math.inf if max_stations is None else int(max_stations)
    t0 = time.perf_counter()
    deadline = t0 + time_limit if time_limit is not None else math.inf
    rules = instance.rules
    if p_min is None or p_min <= 0:
        model: Any = _Deterministic()
    elif prob_model == "exact":
        model = _Exact(rules, float(p_min))
    else:
        model = _Paper(rules, float(p_min))
    hop = hop_lower_bounds(rules)
    critical: dict[int, int] = {}
    stats: dict[str, Any] = {"dssr_iterations": 0}
    common: dict[str, Any] = dict(order=order, p_min=p_min, prob_model=prob_model)
    if max_stations is not None:
        stats["max_stations"] = int(max_stations)
    result = _dssr(rules, order, model, critical, hop, deadline, stats, budget)
    stats["critical"] = instance.ids_of(sorted(critical))
    if isinstance(result, str):
        return make_plan(instance, None, "time_limit", "labels", time.perf_counter() - t0, stats=stats, **common)
    if result is None:
        return make_plan(instance, None, "infeasible", "labels", time.perf_counter() - t0, stats=stats, **common)
    return make_plan(instance, result, "optimal", "labels", time.perf_counter() - t0, stats=stats, **common)


def _dssr(rules: Rules, order: str, model, critical: dict[int, int], hop: np.ndarray, deadline: float,
          stats: dict[str, Any], budget: float = math.inf,
          origin: tuple[int, float, float, np.ndarray] | None = None) -> list[int] | None | str:
    """Decremental state-space relaxation (see the module docstring): :func:`_search` until its
    optimum visits no station twice, the stations it repeats joining ``critical`` (updated in
    place) after each run. The elementary optimum, ``None`` (infeasible) or ``"time"``."""
    stats.setdefault("dssr_iterations", 0)
    while True:
        stats["dssr_iterations"] += 1
        result = _search(rules, order, model, critical, hop, deadline, stats, budget, origin)
        if result is None or isinstance(result, str):
            return result
        seen: set[int] = set()
        repeated: set[int] = set()
        for j in result:
            if j in seen:
                repeated.add(j)
            seen.add(j)
        if not repeated:
            return result
        for j in sorted(repeated):
            critical[j] = len(critical)


def optimal_continuation(instance: Instance, node: int, v: float, h: float, visited,
                         time_limit: float | None = None) -> list[int] | None | str:
    """The lexicographic optimum (fewest stations, then shortest) *from a state* of a flight
    already under way: at node index ``node`` with errors ``(v, h)`` on leaving it (after its
    correction, successful or not) and the nodes ``visited`` (any iterable of node indices,
    ``node`` among them) never to be entered again. Returns the node-index route from
    ``node`` to B, ``None`` when B cannot be reached from there (a proof), ``"time"`` when
    ``time_limit`` seconds ran out. Failures off (the continuation's corrections succeed).

    Exact for the same reasons as :func:`solve`: the same A* over labels, rooted at the state
    instead of A (the hop bound and the distance to B stay consistent lower bounds, the
    visited nodes are removed from the graph), with rule 5 enforced on the rest by the same
    decremental state-space relaxation. The teacher ``train.py --bc optimum`` calls it."""
    deadline = time.perf_counter() + time_limit if time_limit is not None else math.inf
    rules = instance.rules
    banned = np.zeros(instance.n, dtype=bool)
    banned[np.fromiter((int(j) for j in visited), dtype=np.int64)] = True
    if node == rules.dest:
        return [int(node)]
    return _dssr(rules, "count-first", _Deterministic(), {}, hop_lower_bounds(rules), deadline, {},
                 origin=(int(node), float(v), float(h), banned))


def is_feasible(instance: Instance) -> bool:
    """Whether a deterministic route A -> B exists (the exact solver decides): the
    predicate :func:`uavgbs_env.generator.generate` takes as ``require_feasible``."""
    return solve(instance).status == "optimal"
