"""The seed paper's method: a mixed-integer linear programme, solved lexicographically.

The model (Pyomo, any MILP solver; HiGHS by default) finds the same optimum as the
label solver (:mod:`baselines.labels`) and is kept as the paper's reference formulation
and an independent certificate. Every constant comes from ``instance.rules``.

Variables (on a pruned arc set ``E``, see below)
------------------------------------------------
``x[e]`` binary: arc ``e = (i, j)`` is flown. Every station is entered and left at most
once (``in(j) = out(j) = y(j) <= 1``), A is left once, B entered once.

Errors, as arc flows. A station corrects one axis (``corr``: v at V, h at H) and
*carries* the other (``carried``): after a correction the corrected axis is 0 and the
carried one keeps its arrival value. ``w[e]`` (arcs out of a station) is the carried
error of the tail times ``x[e]``; arcs out of A carry nothing. The arrival errors per
axis at a node ``j`` are then linear (the ``arr_v``/``arr_h`` expressions)::

    arr_a(j) = sum_{e=(i,j): carried(i)=a} w[e] + sum_{e=(i,j)} g[e] x[e]

because the tail either carries axis ``a`` (its carried error arrives plus the leg's
growth ``g = rules.growth``) or has just corrected it (only the growth arrives). The
carried error leaves ``j`` on its out-arc: ``sum_out w = arr_carried(j)(j)``
(the ``out_v``/``out_h`` expressions are the errors after correction). Arrival limits
are per arc, which is the tightest big-M the limits allow (one constant per arc, no
blanket M): ``lo(i) x[e] <= w[e] <= (min(hi(i), lim_a(j)) - g[e]) x[e]`` with ``a =
carried(i)``; the other axis arrives with ``g[e]`` alone, checked once in the pruning.
``lo``/``hi`` are bounds on the carried error at ``i`` (below).

Elementary routes, no subtours. A second flow ``q[e]`` counts the stations flown so
far (Gavish-Graves): ``sum_out q - sum_in q = y(j)`` at every station, ``q = 0`` out of
A, ``hopsA(i) x[e] <= q[e] <= (K - hopsB(j)) x[e]``. A disconnected cycle ``C`` would
need ``sum_{j in C} (out - in) = |C| > 0``, but every arc with ``x = 1`` touching ``C``
lies inside ``C`` (in = out = 1 at each of its nodes, and arcs with ``x = 0`` carry
``q = 0``), so the left side sums to 0: no integer solution has a cycle. (The error
flow alone does not suffice: it rules out cycles of one kind of station only, since
a V-H-V cycle resets each axis on the way round.)

Chance constraint (``paper`` model)
-----------------------------------
For every problem station ``s`` (corrected axis ``a``): binary ``t[s]`` "its lone
failure is tolerated" (``t <= y``). The failed correction leaves ``r(s) = min(e, cap)``
where ``e = arr_a(s)``; exactly, with a binary ``z[s]`` choosing the branch of the min:
``R(s) >= e - E(1 - t) - (E - cap) z`` and ``R(s) >= cap (t + z - 1)`` with ``E`` the
arrival limit of ``a`` at ``s`` (both branches are lower bounds on ``r``, and the
solver may take the smaller; ``z`` is dropped when ``E <= cap`` or the arrival error
is provably ``>= cap``). ``R(s) = sum_out rho_emit`` is the *pending residual* sent on
axis ``a``; it is passed on (``rho_pass``, conservation ``out >= in``) through the
stations carrying ``a`` and absorbed by the next station correcting ``a``, and on every
arc it sits on, the nominal error plus it must fit the head's limit:
``rho_pass + w + g x <= lim_a(j) x`` and ``rho_emit + g x <= lim_a(j) x``, with
``rho <= cap x``. Between two corrections of an axis there is one pending scenario at
most, so one pair of flows suffices. Then ``sum_s (y(s) - t(s)) log p >= log p_min``
is the log of ``prod p >= p_min`` over the stations whose lone failure breaks the
route. The ``exact`` model is not linear in this form: ``--method labels`` handles it.

Rule-7 verdicts also give two families of cuts per problem station ``s``: ``t(s) <=
sum of x`` over the out-arcs that allow its failure to be tolerated, and ``sum of x <=
t(s)`` over the out-arcs that are only usable with it tolerated.

Lexicographic solve
-------------------
``count-first``: stage 1 minimises the station count (``K*``), stage 2 fixes ``count =
K*`` and minimises the length. ``length-first``: stage 1 minimises the length ``L*``,
stage 2 requires ``length <= L* (1 + 1e-9)`` and minimises the count. Stage 2 is
warm-started from stage 1's route, which also bounds it (rules 4-5). Every route goes
through :func:`baselines.plan.make_plan` (re-simulated by the route checker).

*Deepening.* A stage is solved by rounds of growing objective limits: ``count <= K``
for ``K = K0, K0 + 1, ...`` or ``length <= LB (1 + 0.005 t)`` (then doubling steps),
starting at the pruning's lower bound. Each round prunes with its limit (rules 4-7) and
minimises over the routes within it. An infeasible round proves that no route is within
its limit, so the next round also gets ``count >= K + 1`` / ``length >= limit``; the
first feasible round's optimum is the stage's optimum, because every better route is
within that limit and hence in that round's model. The last round has no limit (or the
incumbent's, which contains the incumbent), so the rounds together are exact. A round
gets a time slice (8 s); if the solver found a route better than the limit by then, the
round restarts with that route's objective as its limit (again a valid bound, and a
smaller model), seeded with it; otherwise it runs to the end. ``deepen=False`` solves each stage as one model (the plain
formulation). ``stats["stages"][k]["rounds"]`` records every round.

*Trust.* Counts are integers, so "optimal" needs ``ceil(bound) >= count``; lengths need
the gap below 1e-6 (the default MIP gap is 0, not HiGHS's 1e-4). The objective of the
loaded solution is recomputed (``c x``): HiGHS 1.16 was seen to report a wrong objective
and bound after a MIP start that is already optimal; then the round is re-solved
without the start and the mismatch is kept in ``stats["solver_objective_mismatch"]``.

Arc pruning (each rule removes only arcs no feasible route of the stage can use)
------------------------------------------------------------------------------
1. *Leg limits*: on arrival at ``j`` both errors are at least ``g(i, j)``, so an arc
   with ``g(i, j)`` above either arrival limit of ``j`` is infeasible. No arc enters A
   or leaves B; no self-loops.
2. *Carried error*: the carried error at a station ``i`` is its arrival error on that
   axis, at least ``lo(i) = min over in-arcs (k, i) of g(k, i) + [k carries the same
   axis] lo(k)`` and at most ``hi(i) = min(lim(i), max over in-arcs of g(k, i) + [same]
   hi(k))`` (fixed-point iterations from 0 and from the limit; every iterate is a valid
   bound by induction along the route). Arc ``(i, j)`` needs ``lo(i) + g(i, j) <=
   lim_carried(i)(j)``.
3. *A-B paths*: an arc lies on a route only if its tail is reachable from A and B is
   reachable from its head in the pruned graph (forward and backward BFS; the BFS levels
   give ``hopsA(i)``, the fewest stations from A to ``i`` with ``i``, and ``hopsB(j)``,
   the fewest from ``j`` to B with ``j``, as ``baselines.labels.hop_lower_bounds``).
4. *Count bound* ``K``: a route using ``(i, j)`` has at least ``hopsA(i) + hopsB(j)``
   stations, so with ``count <= K`` (a round's limit; stage 2 of count-first: ``K*``; a
   stage with an incumbent: its count, since a worse route cannot be optimal) arcs
   above ``K`` go.
5. *Length bound* ``L``: a route using ``(i, j)`` is at least ``dA(i) + d(i, j) + dB(j)``
   long (shortest-path distances in the pruned graph, Dijkstra); with ``length <= L``
   (a round's limit; stage 2 of length-first: ``L* (1 + 1e-9)``; a stage with an
   incumbent: its length, e.g. stage 1's route in stage 2 of count-first) longer arcs go.
6. *Count bound over error states* (:func:`_state_keep_arcs`): the relaxation that forgets
   elementarity (rule 5 of PROBLEM.md) but follows the errors. After a correction the
   state is one number, the effective carried error, plus (paper model) the station's
   own pending residual and the breaks used; smaller is never worse in each, so "the
   largest carried error from which B is reachable with ``t`` more stations" and "the
   least carried error at ``i`` after ``t`` stations" are exact max/min recursions. An
   arc is kept only if some split of the ``K`` stations (and of the allowed breaks)
   connects the two through it. Residuals are rounded down (a relaxation).
7. *Length bound over error states* (:func:`_state_length_lb`): the same relaxation with
   the carried error rounded down to a grid; a Bellman-Ford iteration gives the least
   length from each state to B, so an arc costs at least ``dA(i) + d(i, j) +
   D(state at j)``. Split by the tail's tolerance, it says which out-arcs of a problem
   station allow or need its lone failure tolerated (the cuts above).
Removing arcs changes the bounds, so rules 2-7 repeat until nothing changes. Every
route the label solver finds must survive them; the tests check that on many instances.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from uavgbs_env.errors import ArgumentError, UAVGBSError
from uavgbs_env.instance import Instance
from uavgbs_env.probability import breaking_stations, paper_breaks_allowed
from uavgbs_env.rules import H_AXIS, V_AXIS, Rules

from .plan import Plan, SolverBug, check_solve_args, make_plan

LENGTH_TOL = 1e-9  # stage 2 of length-first: length <= L* (1 + LENGTH_TOL)
HIGHS_NAMES = ("highs", "appsi_highs")
LOG_P_TOL = 1e-9  # 0.8 ** 2 is 0.6400000000000001: log-space comparisons get this slack
MILP_MAX_NODES = 3000  # beyond: refused (the model's (n, n) arc data and pruning cannot fit); use --method labels

# Option names of other Pyomo solvers for the time limit, relative MIP gap and threads.
_OPTION_NAMES: dict[str, tuple[str | None, str | None, str | None]] = {
    "gurobi": ("TimeLimit", "MIPGap", "Threads"),
    "gurobi_direct": ("TimeLimit", "MIPGap", "Threads"),
    "gurobi_persistent": ("TimeLimit", "MIPGap", "Threads"),
    "cplex": ("timelimit", "mip_tolerances_mipgap", "threads"),
    "cplex_direct": ("timelimit", "mip_tolerances_mipgap", "threads"),
    "cplex_persistent": ("timelimit", "mip_tolerances_mipgap", "threads"),
    "cbc": ("sec", "ratio", "threads"),
    "scip": ("limits/time", "limits/gap", "parallel/maxnthreads"),
    "glpk": ("tmlim", "mipgap", None),
    "xpress": ("maxtime", "miprelstop", "threads"),
}


class SolverUnavailable(UAVGBSError, ValueError):
    """The requested MILP solver is not installed or not known to Pyomo."""


# -- arc pruning ------------------------------------------------------------------------
@dataclass(frozen=True)
class ArcSet:
    """The pruned arcs of one stage and the bounds the pruning proved (indices, not ids)."""

    tail: np.ndarray  # (E,)
    head: np.ndarray  # (E,)
    carry_lo: np.ndarray  # (n,) lower bound of the carried error at each station
    carry_hi: np.ndarray  # (n,) upper bound of the carried error at each station
    hops_from_a: np.ndarray  # (n,) fewest stations from A to the node, the node included
    hops_to_b: np.ndarray  # (n,) fewest stations from the node to B, the node included
    dist_from_a: np.ndarray  # (n,) shortest route length from A
    dist_to_b: np.ndarray  # (n,) shortest route length to B
    max_count: float
    max_length: float
    length_lb: float  # a lower bound on any route's length (rule 7, or the shortest path)
    removed: dict[str, int] = field(default_factory=dict)
    # per arc out of a problem station: no route within the length bound uses it with the
    # tail's lone failure tolerated / not tolerated (rule 7, chance constraint only)
    tol_forbidden: np.ndarray | None = None
    tol_required: np.ndarray | None = None
    # the same for the head's lone failure (arcs into a problem station)
    head_tol_forbidden: np.ndarray | None = None
    head_tol_required: np.ndarray | None = None

    @property
    def size(self) -> int:
        return len(self.tail)


def _bfs_levels(adj: np.ndarray, source: int, weight: np.ndarray) -> np.ndarray:
    """Fewest-weight (0/1 node weights) path levels from ``source`` along ``adj[i, j]``."""
    n = len(adj)
    level = np.full(n, np.inf)
    level[source] = 0.0
    # 0-1 BFS: weights are 0 or 1 per entered node; a deque-free version by repeated relaxation
    frontier = np.zeros(n, dtype=bool)
    frontier[source] = True
    while frontier.any():
        cand = np.where(adj[frontier], level[frontier][:, None] + weight[None, :], np.inf).min(axis=0)
        better = cand < level
        level[better] = cand[better]
        frontier = better
    return level


def _dijkstra(adj: np.ndarray, dist: np.ndarray, source: int) -> np.ndarray:
    """Shortest path lengths from ``source`` along ``adj`` (dense, O(n^2))."""
    n = len(adj)
    d = np.full(n, np.inf)
    d[source] = 0.0
    done = np.zeros(n, dtype=bool)
    for _ in range(n):
        masked = np.where(done, np.inf, d)
        u = int(np.argmin(masked))
        if not math.isfinite(masked[u]):
            break
        done[u] = True
        row = np.where(adj[u], d[u] + dist[u], np.inf)
        np.minimum(d, row, out=d)
    return d


RHO_LEVELS = 6  # pending residuals rounded down to this many levels in [0, cap] (rule 6)


def max_breaks(rules: Rules, p_min: float | None) -> int | None:
    """How many stations whose lone failure breaks the route ``p ** b >= p_min`` allows
    (``None``: no chance constraint to model), as in the label solver."""
    if p_min is None or not rules.problem.any():
        return None
    b = paper_breaks_allowed(rules.p, p_min)
    return None if b == math.inf else int(b)



def _axes(rules):
    """Per node: the corrected axis (``corr``, -1 at A/B), is a station, its carried and
    corrected axis (0 = v, 1 = h; 0 at A/B), the (n, 2) arrival limits and those on the
    carried and corrected axes (the state space of pruning rules 6-7)."""
    n = rules.n
    corr = rules.corr_axis.astype(int)
    st = corr >= 0
    car = np.where(st, 1 - corr, 0)
    cor = np.where(st, corr, 0)
    lim = np.stack([rules.lim_v, rules.lim_h], axis=1)
    return corr, st, car, cor, lim, lim[np.arange(n), car], lim[np.arange(n), cor]

def _state_keep_arcs(rules: Rules, ok: np.ndarray, k_max: float, carry_lo: np.ndarray,
                     breaks: int | None = None) -> np.ndarray:
    """Rule 6: the arcs of ``ok`` on some walk A -> B with at most ``k_max`` stations (and,
    with ``breaks``, at most that many stations whose lone failure breaks it, paper model)
    in a relaxation that forgets elementarity but follows the errors.

    After a successful correction a station's state is its *effective carried error* ``c``
    (the carried axis's nominal error plus the pending residual of the last tolerated
    failure on that axis; the nominal checks follow from the checks on ``c``), its own
    pending residual ``rho`` on the corrected axis (0 unless it is a tolerated problem
    station), and the breaks used. Less ``c``, less ``rho`` and fewer breaks are never
    worse. ``rho`` is rounded *down* to ``RHO_LEVELS`` levels and a residual
    ``min(e, cap)`` is replaced by a lower bound (``min(g + lo, cap)``), both relaxations.
    ``C[t, b, l, j]``: the largest ``c`` at ``j`` (level ``l``) from which B is reachable
    with at most ``t`` more stations and ``b`` more breaks; ``F[t, b, l, i]``: the least
    ``c`` at ``i`` reachable from A with at most ``t`` stations (``i`` included), ``b``
    breaks, level ``<= l``. An arc is kept when some split of the budgets fits: ``F`` at
    its tail, flown over the arc, arrives within the limits and lands at or below ``C``.
    """
    n, s, b = rules.n, rules.start, rules.dest
    corr, st, car, cor, lim, lim_car, lim_cor = _axes(rules)
    K = max(int(math.floor(k_max + 1e-9)), 0)
    keep = np.zeros_like(ok)
    keep[s, b] = ok[s, b]
    if K == 0:
        return keep
    chance = breaks is not None
    B = int(breaks) if chance else 0
    cap = float(rules.cap)
    levels = np.linspace(0.0, cap, RHO_LEVELS) if chance and cap > 0 else np.zeros(1)
    Lr = len(levels)
    prob = (rules.problem & st) if chance else np.zeros(n, dtype=bool)

    def lvl(x: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(levels, x, side="right") - 1, 0, Lr - 1)

    tail, head = np.nonzero(ok)
    g = rules.growth[tail, head]
    ss = st[tail] & st[head]
    same = ss & (corr[tail] == corr[head])
    other = ss & ~same
    from_a = tail == s
    to_b = (head == b) & st[tail]
    eS, eO = np.flatnonzero(same), np.flatnonzero(other)
    hS, hO, tS, tO = head[eS], head[eO], tail[eS], tail[eO]
    gS, gO = g[eS], g[eO]
    r_same = lvl(np.minimum(gS, cap))  # the head's residual: its corrected axis arrived with g
    r_other_lo = lvl(np.minimum(gO + carry_lo[tO], cap))

    def threshold(Cp: np.ndarray, beta: int, hk: np.ndarray, lv: np.ndarray) -> np.ndarray:
        """Best acceptance level of ``c`` at heads ``hk`` (residual level ``lv`` if tolerated)."""
        out = np.where(prob[hk], Cp[beta, lv, hk], Cp[beta, 0, hk])
        if beta > 0:
            out = np.where(prob[hk], np.maximum(out, Cp[beta - 1, 0, hk]), out)
        return out

    # backward: C[t] for t = 0..K-1 more stations after the node
    C = np.full((K, B + 1, Lr, n), -np.inf)
    eB = np.flatnonzero(to_b)
    jB, gB = tail[eB], g[eB]
    for li in range(Lr):
        fits = (gB <= lim[b, cor[jB]]) & (levels[li] + gB <= lim[b, cor[jB]])
        val = np.where(fits, lim[b, car[jB]] - gB, -np.inf)
        for beta in range(B + 1):
            np.maximum.at(C[0, beta, li], jB, val)
    for t in range(1, K):
        Cp = C[t - 1]
        Ct = C[t]
        Ct[...] = Cp
        for beta in range(B + 1):
            thS = threshold(Cp, beta, hS, r_same)
            thO = threshold(Cp, beta, hO, r_other_lo)
            for li in range(Lr):
                rho = levels[li]
                vS = np.where(rho + gS <= lim_cor[hS], np.minimum(lim_car[hS], thS) - gS, -np.inf)
                np.maximum.at(Ct[beta, li], tS, vS)
                vO = np.where((rho + gO <= lim_car[hO]) & (gO + rho <= thO), lim_cor[hO] - gO, -np.inf)
                np.maximum.at(Ct[beta, li], tO, vO)
        Ct[:] = np.maximum.accumulate(Ct, axis=0)  # more breaks allowed: never worse
        Ct[:] = np.maximum.accumulate(Ct[:, ::-1], axis=1)[:, ::-1]  # less pending: never worse
        Ct[:, :, ~st] = -np.inf

    def land(Fn: np.ndarray, beta: int, hk: np.ndarray, c_new: np.ndarray, r_lv: np.ndarray) -> None:
        """Record arrivals at heads ``hk`` with carried ``c_new`` and tolerated residual level ``r_lv``."""
        pk = prob[hk]
        np.minimum.at(Fn[beta, 0], hk[~pk], c_new[~pk])
        np.minimum.at(Fn[beta], (r_lv[pk], hk[pk]), c_new[pk])
        if beta + 1 <= B:
            np.minimum.at(Fn[beta + 1, 0], hk[pk], c_new[pk])

    # forward: F[t] for t = 1..K stations so far, the node included
    F = np.full((K + 1, B + 1, Lr, n), np.inf)
    eA = np.flatnonzero(from_a & st[head])
    land(F[1], 0, head[eA], g[eA], lvl(np.minimum(g[eA], cap)))

    def settle(Ft: np.ndarray) -> None:
        Ft[:] = np.minimum.accumulate(Ft, axis=0)
        Ft[:] = np.minimum.accumulate(Ft, axis=1)

    settle(F[1])
    for t in range(2, K + 1):
        Fp, Ft = F[t - 1], F[t]
        Ft[...] = Fp
        for beta in range(B + 1):
            for li in range(Lr):
                rho = levels[li]
                c = Fp[beta, li, tS]
                okS = np.isfinite(c) & (c + gS <= lim_car[hS]) & (rho + gS <= lim_cor[hS])
                land(Ft, beta, hS[okS], (c + gS)[okS], r_same[okS])
                c = Fp[beta, li, tO]
                okO = np.isfinite(c) & (c + gO <= lim_cor[hO]) & (rho + gO <= lim_car[hO])
                r_lv = lvl(np.minimum(gO + np.maximum(carry_lo[tO], c - cap), cap))
                land(Ft, beta, hO[okO], (gO + rho)[okO], r_lv[okO])
        settle(Ft)

    # arcs out of A: the head starts with c = g and K - 1 stations to go
    hA_, gA_ = head[eA], g[eA]
    thA = threshold(C[K - 1], B, hA_, lvl(np.minimum(gA_, cap)))
    keep[s, hA_] |= gA_ <= thA
    # arcs into B: some state at the tail reaches B
    fin = F[K, B]  # (Lr, n)
    okB = np.zeros(len(eB), dtype=bool)
    for li in range(Lr):
        c = fin[li, jB]
        okB |= np.isfinite(c) & (c + gB <= lim[b, car[jB]]) & (levels[li] + gB <= lim[b, cor[jB]])
    keep[jB, b] |= okB
    # station -> station: a split s1 + 1 + t = K of the stations and b1 + b2 = B of the breaks
    keepS = np.zeros(len(eS), dtype=bool)
    keepO = np.zeros(len(eO), dtype=bool)
    for s1 in range(1, K):
        Ct = C[K - s1 - 1]
        for b1 in range(B + 1):
            thS = threshold(Ct, B - b1, hS, r_same)
            for li in range(Lr):
                rho = levels[li]
                c = F[s1, b1, li, tS]
                keepS |= (np.isfinite(c) & (c + gS <= lim_car[hS]) & (rho + gS <= lim_cor[hS])
                          & (c + gS <= thS))
                c = F[s1, b1, li, tO]
                r_lv = lvl(np.minimum(gO + np.maximum(carry_lo[tO], np.where(np.isfinite(c), c, 0.0) - cap), cap))
                thO = threshold(Ct, B - b1, hO, r_lv)
                keepO |= (np.isfinite(c) & (c + gO <= lim_cor[hO]) & (rho + gO <= lim_car[hO])
                          & (gO + rho <= thO))
    keep[tS[keepS], hS[keepS]] = True
    keep[tO[keepO], hO[keepO]] = True
    return keep & ok


C_LEVELS = 24  # carried errors rounded down to this many levels in the length bound (rule 7)


def _state_length_lb(rules: Rules, ok: np.ndarray, carry_lo: np.ndarray, dist_from_a: np.ndarray,
                     breaks: int | None = None) -> tuple[np.ndarray, float, tuple | None]:
    """Rule 7: a lower bound on the length of any route through each arc of ``ok``
    ((n, n), ``inf`` off ``ok``) and on the optimum's length, from the error states.

    ``D[b, l, m, j]``: the least length from station ``j`` to B over walks of the
    relaxation of :func:`_state_keep_arcs` (no elementarity, residuals bounded below,
    at most ``b`` more breaks), leaving ``j`` with own pending residual at level ``l``
    and effective carried error at level ``m`` of a grid over ``[0, max limit]``. The
    state is taken at the bottom of its bucket, so rounding down only relaxes; the
    Bellman-Ford iteration over this finite state graph with non-negative leg lengths
    converges to the exact relaxed distances. An arc ``(i, j)`` then costs at least
    ``dA(i) + d(i, j) + D(state at j)``, with the least state the arc allows at ``j``
    (``c = g`` after a node of the other kind, ``c >= lo(i) + g`` after one of the same).
    """
    n, s, b = rules.n, rules.start, rules.dest
    corr, st, car, cor, lim, lim_car, lim_cor = _axes(rules)
    chance = breaks is not None
    B = int(breaks) if chance else 0
    cap = float(rules.cap)
    rl = np.linspace(0.0, cap, RHO_LEVELS) if chance and cap > 0 else np.zeros(1)
    Lr = len(rl)
    cmax = float(np.max(np.where(st, lim_car, 0.0))) if st.any() else 0.0
    step = cmax / (C_LEVELS - 1) if cmax > 0 else 1.0
    Lc = C_LEVELS
    cl = np.arange(Lc) * step
    prob = (rules.problem & st) if chance else np.zeros(n, dtype=bool)

    def lv_r(x):
        return np.clip(np.searchsorted(rl, x, side="right") - 1, 0, Lr - 1)

    def lv_c(x):
        return np.clip(np.floor(x / step + 1e-12).astype(int), 0, Lc - 1)

    tail, head = np.nonzero(ok)
    g = rules.growth[tail, head]
    d = rules.dist[tail, head]
    ss = st[tail] & st[head]
    same = ss & (corr[tail] == corr[head])
    D = np.full((B + 1, Lr, Lc, n), np.inf)
    # last leg to B
    eB = np.flatnonzero((head == b) & st[tail])
    jB = tail[eB]
    for r in range(Lr):
        fits = ((cl[:, None] + g[eB][None, :] <= lim[b, car[jB]][None, :])
                & (rl[r] + g[eB][None, :] <= lim[b, cor[jB]][None, :])
                & (g[eB][None, :] <= lim[b, cor[jB]][None, :]))
        val = np.where(fits, d[eB][None, :], np.inf)  # (Lc, |eB|)
        for m in range(Lc):
            np.minimum.at(D[:, r, m, :], (slice(None), jB), val[m][None, :].repeat(B + 1, axis=0))
    # station -> station legs, grouped by tail for reduceat
    order = np.argsort(tail, kind="stable")
    es = order[ss[order]]
    t_, h_, g_, d_ = tail[es], head[es], g[es], d[es]
    sm = same[es]
    starts = np.flatnonzero(np.r_[True, t_[1:] != t_[:-1]]) if len(es) else np.zeros(0, dtype=int)
    tails_u = t_[starts] if len(es) else np.zeros(0, dtype=int)
    lo_t = carry_lo[t_]
    # per (m, r, e): feasibility, next carried level, head residual level (if tolerated)
    c_m = cl[:, None]
    fit_c = np.where(sm[None, :], c_m + g_ <= lim_car[h_], c_m + g_ <= lim_cor[h_])  # (Lc, E)
    fit_r = np.where(sm[None, :], rl[:, None] + g_ <= lim_cor[h_], rl[:, None] + g_ <= lim_car[h_])  # (Lr, E)
    nxt_c_same = lv_c(c_m + g_)  # (Lc, E)
    nxt_c_other = lv_c(rl[:, None] + g_)  # (Lr, E)
    res_same = lv_r(np.minimum(g_, cap))  # (E,)
    res_other = lv_r(np.minimum(g_ + np.maximum(lo_t, c_m - cap), cap))  # (Lc, E)
    pk = prob[h_]
    E = len(es)
    # flat indices into D[beta] (Lr, Lc, n) of the head's state, per pending level r of the tail
    hh = np.broadcast_to(h_, (Lc, E))
    nr = np.where(sm[None, :], res_same[None, :], res_other)
    idx_main, idx_untol, leg = [], [], []
    for r in range(Lr):
        nc = np.where(sm[None, :], nxt_c_same, nxt_c_other[r][None, :])
        i0 = ((0 * Lc + nc) * n + hh).astype(np.int64)
        it = ((nr * Lc + nc) * n + hh).astype(np.int64)
        idx_main.append(np.where(pk[None, :], it, i0))
        idx_untol.append(i0)
        leg.append(np.where(fit_c & fit_r[r][None, :], d_[None, :], np.inf))
    for _ in range(4 * n + 10):
        newD = D.copy()
        if E:
            for beta in range(B + 1):
                flat = D[beta].ravel()
                flat_u = D[beta - 1].ravel() if beta > 0 else None
                for r in range(Lr):
                    cont = np.take(flat, idx_main[r])
                    if flat_u is not None:
                        cont = np.where(pk[None, :], np.minimum(cont, np.take(flat_u, idx_untol[r])), cont)
                    red = np.minimum.reduceat(leg[r] + cont, starts, axis=1)  # (Lc, tails)
                    newD[beta, r][:, tails_u] = np.minimum(newD[beta, r][:, tails_u], red)
        newD = np.minimum.accumulate(newD, axis=0)  # more breaks allowed: never longer
        if np.array_equal(newD, D):
            break
        D = newD
    # per-arc bound: the least state the arc allows at its head
    lb = np.full((n, n), np.inf)
    def head_cost(hk, c_lv, r_lv, budget=B):
        if budget < 0:
            return np.full(len(hk), np.inf)
        out = np.where(prob[hk], D[budget, r_lv, c_lv, hk], D[budget, 0, c_lv, hk])
        if budget > 0:
            out = np.where(prob[hk], np.minimum(out, D[budget - 1, 0, c_lv, hk]), out)
        return out

    eA = np.flatnonzero((tail == s) & st[head])
    hA = head[eA]
    lb[s, hA] = d[eA] + head_cost(hA, lv_c(g[eA]), lv_r(np.minimum(g[eA], cap)))
    if ok[s, b]:
        lb[s, b] = rules.dist[s, b]
    lb[jB, b] = dist_from_a[jB] + d[eB]
    c_in = np.where(sm, lv_c(lo_t + g_), lv_c(g_))
    r_in = np.where(sm, res_same, lv_r(np.minimum(g_ + lo_t, cap)))
    lb[t_, h_] = dist_from_a[t_] + d_ + head_cost(h_, c_in, r_in)
    best = float(lb[s].min()) if ok[s].any() else math.inf
    if not chance:
        return lb, best, None
    # the same bound split by the tail's tolerance (problem tails): tolerated, the tail
    # leaves with its residual pending (at least min(arrival lower bound, cap)); not
    # tolerated, it has used one break
    arr_lo = np.full(n, np.inf)  # lower bound of the arrival error on the corrected axis
    eI = np.flatnonzero(st[head])
    carries = st[tail[eI]] & (corr[tail[eI]] != corr[head[eI]])
    np.minimum.at(arr_lo, head[eI], g[eI] + np.where(carries, carry_lo[tail[eI]], 0.0))
    rho_t = rl[lv_r(np.minimum(arr_lo, cap))]
    lb_tol = np.full((n, n), np.inf)
    lb_untol = np.full((n, n), np.inf)
    pt = prob[t_]
    rt = rho_t[t_]
    fits_t = np.where(sm, rt + g_ <= lim_cor[h_], rt + g_ <= lim_car[h_])
    c_tol = np.where(sm, lv_c(lo_t + g_), lv_c(g_ + rt))
    tol = dist_from_a[t_] + d_ + head_cost(h_, c_tol, r_in)
    lb_tol[t_[pt], h_[pt]] = np.where(fits_t, tol, np.inf)[pt]
    lb_untol[t_[pt], h_[pt]] = (dist_from_a[t_] + d_ + head_cost(h_, c_in, r_in, B - 1))[pt]
    pB = prob[jB]
    fitsB = rho_t[jB] + g[eB] <= lim[b, cor[jB]]
    lb_tol[jB[pB], b] = np.where(fitsB, dist_from_a[jB] + d[eB], np.inf)[pB]
    lb_untol[jB[pB], b] = (dist_from_a[jB] + d[eB])[pB] if B >= 1 else np.inf
    # and by the head's tolerance (problem heads): tolerated it keeps its residual pending,
    # not tolerated it uses one break
    lb_htol = np.full((n, n), np.inf)
    lb_huntol = np.full((n, n), np.inf)
    for tt, hh, dd, cc, rr, base in ((t_, h_, d_, c_in, r_in, dist_from_a[t_]),
                                     (np.full(len(hA), s), hA, d[eA], lv_c(g[eA]), lv_r(np.minimum(g[eA], cap)),
                                      np.zeros(len(hA)))):
        ph = prob[hh]
        lb_htol[tt[ph], hh[ph]] = (base + dd + D[B, rr, cc, hh])[ph]
        if B >= 1:
            lb_huntol[tt[ph], hh[ph]] = (base + dd + D[B - 1, 0, cc, hh])[ph]
    return lb, best, (lb_tol, lb_untol, lb_htol, lb_huntol)


def prune_arcs(rules: Rules, max_count: float | None = None, max_length: float | None = None,
               state: bool = True, breaks: int | None = None) -> ArcSet:
    """The arcs that can lie on a feasible route with ``count <= max_count`` and
    ``length <= max_length`` (rules 1-7 of the module docstring; ``state=False``: 1-5 only;
    ``breaks``: the paper chance constraint's allowance for rules 6-7)."""
    n, s, b = rules.n, rules.start, rules.dest
    g, dist = rules.growth, rules.dist
    corr = rules.corr_axis.astype(int)
    station = corr >= 0
    carried = np.where(station, 1 - corr, -1)
    lim = np.stack([rules.lim_v, rules.lim_h], axis=1)  # tolerance included
    kmax = math.inf if max_count is None else float(max_count)
    lmax = math.inf if max_length is None else float(max_length)
    removed: dict[str, int] = {}

    ok = (g <= rules.lim_v[None, :]) & (g <= rules.lim_h[None, :])
    ok[:, s] = False
    ok[b, :] = False
    np.fill_diagonal(ok, False)
    removed["leg limits"] = int(n * (n - 1) - ok.sum())
    # same[k, i]: k carries the axis i carries (k and i are stations of the same kind)
    same = station[:, None] & station[None, :] & (corr[:, None] == corr[None, :])
    lim_carried_head = np.where(station[:, None], lim[:, np.clip(carried, 0, 1)].T, np.inf)  # [i, j]
    node_w = station.astype(float)
    lo = np.zeros(n)
    hi = np.where(station, lim[np.arange(n), np.clip(carried, 0, 1)], 0.0)
    tol_forbidden = tol_required = htol_forbidden = htol_required = None
    while True:
        before = int(ok.sum())
        pass_lb = None  # this pass's _state_length_lb, valid while the pass removes nothing
        for _ in range(100):  # carried-error bounds, fixed point (each iterate is valid)
            lo_new = np.where(ok, g + np.where(same, lo[:, None], 0.0), np.inf).min(axis=0)
            lo_new = np.where(station, np.maximum(lo, lo_new), 0.0)
            hi_new = np.where(ok, g + np.where(same, hi[:, None], 0.0), -np.inf).max(axis=0)
            hi_new = np.where(station, np.minimum(hi, hi_new), 0.0)
            if np.array_equal(lo_new, lo) and np.array_equal(hi_new, hi):
                break
            lo, hi = lo_new, hi_new
        bad = ok & (lo[:, None] + g > lim_carried_head)
        removed["carried error"] = removed.get("carried error", 0) + int(bad.sum())
        ok &= ~bad
        hops_a = _bfs_levels(ok, s, node_w)
        hops_b = _bfs_levels(ok.T, b, node_w)
        bad = ok & ~(np.isfinite(hops_a)[:, None] & np.isfinite(hops_b)[None, :])
        removed["not on an A-B path"] = removed.get("not on an A-B path", 0) + int(bad.sum())
        ok &= ~bad
        if math.isfinite(kmax):
            bad = ok & (hops_a[:, None] + hops_b[None, :] > kmax + 1e-9)
            removed["count bound"] = removed.get("count bound", 0) + int(bad.sum())
            ok &= ~bad
            if state:
                bad = ok & ~_state_keep_arcs(rules, ok, kmax, lo, breaks)
                removed["count bound, error states"] = removed.get("count bound, error states", 0) + int(bad.sum())
                ok &= ~bad
        dist_a = _dijkstra(ok, dist, s)
        dist_b = _dijkstra(ok.T, dist.T, b)
        if math.isfinite(lmax):
            bad = ok & (dist_a[:, None] + dist + dist_b[None, :] > lmax * (1 + 1e-12))
            removed["length bound"] = removed.get("length bound", 0) + int(bad.sum())
            ok &= ~bad
            if state:
                pass_lb = _state_length_lb(rules, ok, lo, dist_a, breaks)
                arc_lb, _, split = pass_lb
                if split is not None:
                    lb_tol, lb_untol, lb_htol, lb_huntol = split
                    over = lmax * (1 + 1e-12)
                    tol_forbidden, tol_required = lb_tol > over, lb_untol > over
                    htol_forbidden, htol_required = lb_htol > over, lb_huntol > over
                    arc_lb = np.where(rules.problem[:, None], np.maximum(arc_lb, np.minimum(lb_tol, lb_untol)),
                                      arc_lb)
                    arc_lb = np.where(rules.problem[None, :], np.maximum(arc_lb, np.minimum(lb_htol, lb_huntol)),
                                      arc_lb)
                bad = ok & (arc_lb > lmax * (1 + 1e-12))
                removed["length bound, error states"] = (removed.get("length bound, error states", 0)
                                                         + int(bad.sum()))
                ok &= ~bad
        if int(ok.sum()) == before:
            if not state or not ok.any():
                break
            # once the cheap rules are stable: drop the arcs no relaxed walk uses (with or
            # without a length limit), or all of them when not even the relaxation reaches B;
            # then the other rules run again on what is left
            if pass_lb is None:  # no length limit this round (else the pass computed it on this ok)
                pass_lb = _state_length_lb(rules, ok, lo, dist_a, breaks)
            arc_lb, relaxed_lb, _ = pass_lb
            bad = ok & (~np.isfinite(arc_lb) | (not math.isfinite(relaxed_lb)))
            removed["length bound, error states"] = removed.get("length bound, error states", 0) + int(bad.sum())
            ok &= ~bad
            if not bad.any():
                break
    length_lb = float(dist_a[b]) if ok.any() else math.inf
    if state and ok.any():
        length_lb = max(length_lb, relaxed_lb)
    tail, head = np.nonzero(ok)

    def per_arc(mat):
        return mat[tail, head] if mat is not None else np.zeros(len(tail), dtype=bool)

    return ArcSet(tail, head, lo, hi, hops_a, hops_b, dist_a, dist_b, kmax, lmax, length_lb, removed,
                  per_arc(tol_forbidden), per_arc(tol_required), per_arc(htol_forbidden), per_arc(htol_required))


# -- the model ----------------------------------------------------------------------------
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
    return p_min is not None and p_min > 0 and rules.p < 1.0 and bool(rules.problem.any())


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
    emit_arcs = np.flatnonzero(rules.problem[tail] & station[tail]) if chance else np.zeros(0, dtype=int)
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
                elif rules.problem[i]:  # i corrected the axis j carries: its pending residual arrives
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
        logp = math.log(rules.p) if rules.p > 0 else -1e6  # p = 0: no breaking station allowed
        m.chance = pyo.Constraint(expr=scalar(lin(
            [logp] * sum(len(in_arcs[j]) for j in problem_nodes) + [-logp] * len(problem_nodes),
            [x[e] for j in problem_nodes for e in in_arcs[j]] + [m.t[j] for j in problem_nodes])
            >= math.log(p_min) - LOG_P_TOL))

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


def _extract_route(built: _Built, instance: Instance) -> list[int]:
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


# -- solvers -------------------------------------------------------------------------------
@dataclass
class StageResult:
    status: str  # optimal, infeasible, time_limit, feasible (gap left)
    objective: float | None
    bound: float | None
    gap: float | None
    seconds: float
    has_solution: bool
    termination: str
    reported_objective: float | None = None  # what the solver said, when it differs from c x


def _quiet_pyomo():
    """Pyomo logs a warning before we can say the solver is missing: silence it briefly."""
    logger = logging.getLogger("pyomo")

    class _Ctx:
        def __enter__(self):
            self.level = logger.level
            logger.setLevel(logging.CRITICAL)

        def __exit__(self, *a):
            logger.setLevel(self.level)

    return _Ctx()


def check_solver(solver: str) -> None:
    """Raise :class:`SolverUnavailable` with a clear message unless ``solver`` can run."""
    if solver in HIGHS_NAMES:
        from pyomo.contrib.appsi.solvers import Highs

        if not Highs().available():
            raise SolverUnavailable("MILP solver 'highs' is not available: pip install highspy")
        return
    from pyomo.environ import SolverFactory

    with _quiet_pyomo():
        try:
            opt = SolverFactory(solver)
            ok = opt is not None and bool(opt.available(exception_flag=False))
        except Exception:  # noqa: BLE001 - any failure here means "cannot run it"
            ok = False
    if not ok:
        raise SolverUnavailable(f"MILP solver {solver!r} is not available to Pyomo (not installed, not on PATH, "
                                f"or no licence); the default 'highs' needs only `pip install highspy`")


def _gap(obj: float | None, bound: float | None) -> float | None:
    if obj is None or bound is None or not math.isfinite(bound):
        return None
    return max(0.0, obj - bound) / max(abs(obj), 1e-10)


def _proven(objective: str, obj: float | None, bound: float | None) -> bool:
    """Optimality claimed only when the bound meets the incumbent (counts are integers)."""
    if obj is None or bound is None:
        return False
    if objective == "count":
        return math.ceil(bound - 1e-6) >= round(obj)
    return obj - bound <= 1e-6 * max(1.0, abs(obj))


_HIGHS_THREADS: int | None = None  # the thread count HiGHS's scheduler runs with (0: its default)


def _run_highs(built: _Built, time_limit: float | None, mip_gap: float | None, threads: int | None,
               warm: bool, log: bool) -> StageResult:
    from pyomo.contrib.appsi.base import TerminationCondition as TC
    from pyomo.contrib.appsi.solvers import Highs

    opt = Highs()
    opt.config.stream_solver = bool(log)
    opt.config.load_solution = False
    opt.config.warmstart = bool(warm)
    if time_limit is not None:
        opt.config.time_limit = max(0.01, float(time_limit))
    opt.config.mip_gap = 0.0 if mip_gap is None else float(mip_gap)
    opts: dict[str, Any] = {}
    global _HIGHS_THREADS
    if threads is not None:
        opts["threads"] = int(threads)
    if _HIGHS_THREADS != opts.get("threads", 0):
        # HiGHS keeps one thread scheduler per process: another thread count needs a reset
        import highspy

        highspy.Highs.resetGlobalScheduler(True)
        _HIGHS_THREADS = opts.get("threads", 0)
    opt.highs_options = opts
    t0 = time.perf_counter()
    res = opt.solve(built.model)
    secs = time.perf_counter() - t0
    tc = res.termination_condition
    obj, bound = res.best_feasible_objective, res.best_objective_bound
    has = obj is not None
    reported = None
    if has:
        from pyomo.environ import value

        res.solution_loader.load_vars()
        # HiGHS 1.16 can report a wrong objective (and bound) after a MIP start whose value is
        # already optimal (seen on dataset 2, length-first, p_min 0.64): trust c x, and let the
        # caller re-solve without the start when they disagree
        computed = float(value(built.model.obj))
        if abs(computed - obj) > 1e-6 * max(1.0, abs(computed)):
            reported, obj = obj, computed
    if bound is not None and not math.isfinite(bound):
        bound = None
    if tc == TC.optimal:
        status = "optimal" if _proven(built.objective, obj, bound) else "feasible"
    elif tc in (TC.infeasible, TC.infeasibleOrUnbounded):
        status = "infeasible"
    elif tc in (TC.maxTimeLimit, TC.interrupted, TC.maxIterations):
        status = "time_limit"
    else:
        raise RuntimeError(f"milp: HiGHS stopped with {tc.name}")
    return StageResult(status, obj, bound, _gap(obj, bound), secs, has, tc.name, reported)


def _run_pyomo(built: _Built, solver: str, time_limit: float | None, mip_gap: float | None,
               threads: int | None, warm: bool, log: bool) -> StageResult:
    """Any solver Pyomo's ``SolverFactory`` knows (legacy interface)."""
    from pyomo.environ import SolverFactory, value
    from pyomo.opt import SolutionStatus
    from pyomo.opt import TerminationCondition as TC

    with _quiet_pyomo():
        opt = SolverFactory(solver)
    names = _OPTION_NAMES.get(solver, (None, None, None))
    options: dict[str, Any] = {}
    for key, val in zip(names, (time_limit, 0.0 if mip_gap is None else mip_gap, threads)):
        if key is not None and val is not None:
            options[key] = val
    kw: dict[str, Any] = {"tee": bool(log), "load_solutions": False}
    from pyomo.solvers.plugins.solvers.persistent_solver import PersistentSolver

    if isinstance(opt, PersistentSolver):  # gurobi_persistent, cplex_persistent, ...
        opt.set_instance(built.model)
    if warm and getattr(opt, "warm_start_capable", lambda: False)():
        kw["warmstart"] = True
    if options:
        kw["options"] = options
    t0 = time.perf_counter()
    res = opt.solve(built.model, **kw)
    secs = time.perf_counter() - t0
    tc = res.solver.termination_condition
    has = len(getattr(res, "solution", [])) > 0 and res.solution(0).status in (
        SolutionStatus.optimal, SolutionStatus.feasible, SolutionStatus.stoppedByLimit, SolutionStatus.locallyOptimal)
    if has:
        built.model.solutions.load_from(res)
    obj = float(value(built.model.obj)) if has else None
    lb = getattr(res.problem, "lower_bound", None)
    bound = float(lb) if lb is not None and math.isfinite(float(lb)) else None
    if tc == TC.optimal:
        status = "optimal" if bound is None or _proven(built.objective, obj, bound) else "feasible"
    elif tc in (TC.infeasible, TC.infeasibleOrUnbounded):
        status = "infeasible"
    elif tc in (TC.maxTimeLimit, TC.maxIterations, TC.maxEvaluations, TC.userInterrupt):
        status = "time_limit"
    else:
        raise RuntimeError(f"milp: solver {solver!r} stopped with {tc}")
    return StageResult(status, obj, bound, _gap(obj, bound), secs, has, str(tc))


def export_model(built: _Built, path: str) -> None:
    """Write the model as ``.lp`` or ``.mps`` with readable names."""
    if not (path.endswith(".lp") or path.endswith(".mps")):
        raise ArgumentError(f"--export {path!r}: the file name must end in .lp or .mps")
    built.model.write(path, io_options={"symbolic_solver_labels": True})


# -- the lexicographic solve -----------------------------------------------------------------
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
        prev_limit = None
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
                route = _extract_route(built, self.instance) if r.has_solution else None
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
        raise ArgumentError(f"{instance.name}: {instance.n} nodes; the MILP is limited to {MILP_MAX_NODES} nodes (dense n x n arc data); use --method labels")
    if prob_model == "exact" and p_min is not None and p_min > 0:
        raise ArgumentError("the MILP models the paper probability only (use --prob-model paper); "
                         "--method labels handles the exact model")
    if mip_gap is not None and not mip_gap >= 0:
        raise ArgumentError(f"mip_gap={mip_gap!r} must be >= 0")
    if threads is not None and threads < 1:
        raise ArgumentError(f"threads={threads!r} must be >= 1")
    if time_limit is not None and not time_limit > 0:
        raise ArgumentError(f"time_limit={time_limit!r} must be > 0 seconds")
    if export is not None and not (export.endswith(".lp") or export.endswith(".mps")):
        raise ArgumentError(f"export={export!r}: the file name must end in .lp or .mps")
    check_solver(solver)
    t0 = time.perf_counter()
    deadline = t0 + time_limit if time_limit is not None else math.inf
    rules = instance.rules
    chance_p = p_min if p_min is not None and p_min > 0 else None
    count_first = order == "count-first"
    common = dict(order=order, p_min=p_min, prob_model=prob_model)
    stats: dict[str, Any] = {"solver": solver, "stages": [], "warm_start": bool(warm_start), "deepen": deepen,
                             "state_pruning": state_pruning}

    def remaining() -> float | None:
        return None if not math.isfinite(deadline) else deadline - time.perf_counter()

    def run(built: _Built, warm: bool, budget: float | None) -> StageResult:
        if solver not in HIGHS_NAMES:
            return _run_pyomo(built, solver, budget, mip_gap, threads, warm, log)
        r = _run_highs(built, budget, mip_gap, threads, warm, log)
        if r.reported_objective is not None:  # the solver contradicted its own solution: ask again, unseeded
            stats.setdefault("solver_objective_mismatch", []).append(
                {"reported": r.reported_objective, "computed": r.objective, "warm": warm})
            if warm:
                left = None if budget is None else max(0.01, budget - r.seconds)
                r2 = _run_highs(built, left, mip_gap, threads, False, log)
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
        from .labels import solve as labels_solve

        tw = time.perf_counter()
        lab = labels_solve(instance, order=order, p_min=chance_p, prob_model="paper", time_limit=remaining())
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
