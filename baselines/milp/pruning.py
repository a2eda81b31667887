"""Arc pruning of the MILP (rules 1-7 of :mod:`baselines.milp`): each rule removes only
arcs that no feasible route of the stage can use."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from uavgbs_env.probability import paper_breaks_allowed
from uavgbs_env.rules import Rules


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
    """How many stations whose lone failure breaks the route the paper constraint allows
    (``p ** b >= p_min`` with one ``p``; with per-station ``p_j``, the most reliable stations
    counted first: an upper bound), as in the label solver (``None``: no chance constraint
    to model)."""
    if p_min is None or not rules.risky.any():
        return None
    ps = rules.p_success[rules.risky]
    b = paper_breaks_allowed(float(ps[0]) if (ps == ps[0]).all() else ps.tolist(), p_min)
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

def state_keep_arcs(rules: Rules, ok: np.ndarray, k_max: float, carry_lo: np.ndarray,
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
    B = int(breaks) if breaks is not None else 0
    cap = float(rules.cap)
    levels = np.linspace(0.0, cap, RHO_LEVELS) if chance and cap > 0 else np.zeros(1)
    Lr = len(levels)
    prob = (rules.risky & st) if chance else np.zeros(n, dtype=bool)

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


def state_length_lb(rules: Rules, ok: np.ndarray, carry_lo: np.ndarray, dist_from_a: np.ndarray,
                     breaks: int | None = None) -> tuple[np.ndarray, float, tuple | None]:
    """Rule 7: a lower bound on the length of any route through each arc of ``ok``
    ((n, n), ``inf`` off ``ok``) and on the optimum's length, from the error states.

    ``D[b, l, m, j]``: the least length from station ``j`` to B over walks of the
    relaxation of :func:`state_keep_arcs` (no elementarity, residuals bounded below,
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
    B = int(breaks) if breaks is not None else 0
    cap = float(rules.cap)
    rl = np.linspace(0.0, cap, RHO_LEVELS) if chance and cap > 0 else np.zeros(1)
    Lr = len(rl)
    cmax = float(np.max(np.where(st, lim_car, 0.0))) if st.any() else 0.0
    step = cmax / (C_LEVELS - 1) if cmax > 0 else 1.0
    Lc = C_LEVELS
    cl = np.arange(Lc) * step
    prob = (rules.risky & st) if chance else np.zeros(n, dtype=bool)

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
            # numpy's stub types ufunc.at's indices as int arrays only; a tuple index is valid at run time
            np.minimum.at(D[:, r, m, :], (slice(None), jB), val[m][None, :].repeat(B + 1, axis=0))  # type: ignore[arg-type]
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

    ok = rules.graph.dense()  # the leg graph's legs: growth <= both limits, not into A, no loops
    ok[b, :] = False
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
        pass_lb = None  # this pass's state_length_lb, valid while the pass removes nothing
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
                bad = ok & ~state_keep_arcs(rules, ok, kmax, lo, breaks)
                removed["count bound, error states"] = removed.get("count bound, error states", 0) + int(bad.sum())
                ok &= ~bad
        dist_a = _dijkstra(ok, dist, s)
        dist_b = _dijkstra(ok.T, dist.T, b)
        if math.isfinite(lmax):
            bad = ok & (dist_a[:, None] + dist + dist_b[None, :] > lmax * (1 + 1e-12))
            removed["length bound"] = removed.get("length bound", 0) + int(bad.sum())
            ok &= ~bad
            if state:
                pass_lb = state_length_lb(rules, ok, lo, dist_a, breaks)
                arc_lb, _, split = pass_lb
                if split is not None:
                    lb_tol, lb_untol, lb_htol, lb_huntol = split
                    over = lmax * (1 + 1e-12)
                    tol_forbidden, tol_required = lb_tol > over, lb_untol > over
                    htol_forbidden, htol_required = lb_htol > over, lb_huntol > over
                    arc_lb = np.where(rules.risky[:, None], np.maximum(arc_lb, np.minimum(lb_tol, lb_untol)),
                                      arc_lb)
                    arc_lb = np.where(rules.risky[None, :], np.maximum(arc_lb, np.minimum(lb_htol, lb_huntol)),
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
                pass_lb = state_length_lb(rules, ok, lo, dist_a, breaks)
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

