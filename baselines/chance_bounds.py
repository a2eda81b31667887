"""A chance-aware count bound for the label solver: the fewest stations still to come when
the chance constraint forces failure patterns to survive.

Why more stations
-----------------
A chance-constrained label at station ``j`` (correcting axis ``x``, ``o`` the other axis)
has ``M``, the probability it can still have (the total mass of its surviving failure
patterns, exact model; the paper model likewise in log space), and ``M >= p_min``.

*Its own patterns.* The patterns that survive a completion are, per axis, those whose
error is at most some ``t`` (flying is monotone in the error), so when all of axis ``x``'s
mass at errors ``<= P`` but the smallest such ``P`` times the other axis' mass is short of
``p_min``, the pattern at ``P`` must survive: the completion is flyable with ``P`` on ``x``
(and its corrections succeeding). Likewise ``W`` on ``o``. (Paper model: a pending
lone-failure scenario whose break alone takes the route below the floor.)

*The patterns still to come.* A later problem station ``k`` correcting an axis ``y`` that
fails leaves ``min(e, cap) >= min(g, cap)`` on ``y`` (``e`` the error on arrival, at least
the growth ``g`` of the leg into ``k``), the least for the pattern with every other later
correction succeeding; if the completion cannot fly that pattern until its next correction
of ``y``, then every pattern failing at ``k`` breaks (more error: also broken), so the
probability is at most ``M p_k`` (each such station multiplies it by its ``p_k`` at most).
Hence every station ``k`` with ``M p_k < p_min`` (``-log p_k`` above the label's budget
``log M - log p_min``) is *required*: its failure must be survivable.

The relaxation
--------------
These conditions, per axis (the two axes' tests are independent), on a state
``(j, P, W)``: ``P`` the error the completion must carry on ``j``'s axis until its next
correction, ``W`` on the other. A leg ``j -> k`` of growth ``g`` needs ``P + g`` and ``W + g``
within ``k``'s arrival limits; then at ``k`` correcting ``x``: ``(k, P', W + g)``, at ``k``
correcting ``o``: ``(k, P', P + g)``, with ``P' = min(g, cap)`` if ``k`` is required, else 0.
Thresholds ``tau_c(j, P)``: the largest ``W`` from which B is reached within ``c`` more
stations, by Bellman levels over the legs as :meth:`uavgbs_env.leggraph.LegGraph.to_go_tables`
(rule 5 relaxed in full), ``P`` on a grid of ``GRID`` points over ``[0, cap]``, rounded
*down* (every condition is monotone in the errors, so a smaller ``P`` only admits more:
a relaxation). The count ``#{c < levels : tau_c(j, P) < W}`` is then a lower bound on the
stations any completion meeting the constraint needs (``inf`` above ``tau_inf``: none).
With nothing required and ``P = 0`` it is the plain error-aware count bound.

One table per *budget level* (the stations costing at least some threshold required; a
label uses the smallest threshold above its budget, so its table requires a subset of its
required stations: still a bound), all levels in one vectorised pass over the legs, kept
per leg graph (weakly) and built on first use.
"""

from __future__ import annotations

import bisect
import math
import weakref

import numpy as np

from uavgbs_env.leggraph import TO_GO_LEVELS, LegGraph
from uavgbs_env.rules import Rules

GRID = 8  # grid points over [0, cap] for the error carried on the corrected axis (16: 0.3% fewer labels
#           on the benchmark cases of dataset 2, measured, for twice the table time)
MAX_LEVELS = 8  # budget thresholds per solve (their tables are built together)
BUDGET_TOL = 1e-9  # on the budget: a station is required only if its failure surely breaks the constraint
# the tables' cost: a pass over the legs per level and count level, about 4 count levels per hop
# of A's hop bound until they settle (dataset 2, 4 527 legs, 10 levels, 26 passes: 41 ms CPU;
# dataset 1, 29 491 legs: 176 ms, i.e. 30-35 ns per leg and pass), and 8 bytes per cell; above
# the time a solve allows or MAX_TABLE_BYTES the plain count bound (LegGraph.to_go_tables) is used
NS_PER_LEG_PASS = 40.0
MAX_TABLE_BYTES = 2**28
_TABLES: weakref.WeakKeyDictionary[LegGraph, dict] = weakref.WeakKeyDictionary()


def robust_tables(rules: Rules, required: np.ndarray, grid: int = GRID,
                  levels: int = TO_GO_LEVELS) -> tuple[np.ndarray, float]:
    """``(tau, step)``: ``tau`` (L, n, G, levels + 1) the thresholds of the relaxation above
    for each of the L required sets ``required`` (L, n) bool, ``tau[l, j, b, c]`` at
    ``P = b step`` (``c = levels``: the limit over any number of stations; ``inf`` at B,
    ``-inf``: B unreachable). Cached per leg graph and required sets."""
    graph = rules.graph
    key = (required.tobytes(), required.shape, int(grid), int(levels))
    cache = _TABLES.setdefault(graph, {})
    if (hit := cache.get(key)) is not None:
        return hit
    n, dest, nl = graph.n, rules.dest, required.shape[0]
    corr = rules.corr_axis
    cap = float(rules.cap)
    G = int(grid) if cap > 0 else 1
    step = cap / (G - 1) if G > 1 else 1.0
    lim = np.stack([rules.lim_v, rules.lim_h])  # (2, n), tolerance folded in
    keep = corr[graph.sources] >= 0  # legs out of stations (A has no (j, P, W) state)
    src, dst, g = graph.sources[keep], graph.indices[keep], graph.growth[keep]
    x = corr[src]
    to_b = dst == dest
    same = (corr[dst] == x) & ~to_b
    lim_x, lim_o = lim[x, dst], lim[1 - x, dst]
    # the grid point of P' at each leg's target, per level (rounded down)
    bk = np.where(required[:, dst], np.clip(np.floor(np.minimum(g, cap) / step - 1e-9), 0, G - 1), 0).astype(np.int64)

    def last_point(room: np.ndarray) -> np.ndarray:
        """The largest grid point ``b`` with ``b step <= room`` (rounded up: admits more; < 0: none)."""
        return np.minimum(np.floor(room / step + 1e-9), G - 1)

    bx = last_point(lim_x - g)  # P + g within the target's limit on x
    base = lim_o - g  # W + g within the target's limit on o
    # flat indices into the (L, n, G) thresholds: each leg's source row, the state after its target
    at = (np.arange(nl)[:, None] * n + src[None, :]) * G  # (L, m), plus the grid point
    after = ((np.arange(nl)[:, None] * n + dst[None, :]) * G + bk).ravel()
    fixed = same | to_b  # P + g is tested on arrival only (a target correcting the other axis: also after)

    def reduce(val: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Per (level, node, grid point): the largest value over the legs admissible there
        (a leg admissible at ``b`` is admissible at every smaller grid point; ``b < 0``: nowhere)."""
        t = np.full(nl * n * G, -np.inf)
        np.maximum.at(t, (at + np.maximum(b, 0).astype(np.int64)).ravel(), np.where(b >= 0, val, -np.inf).ravel())
        t = np.maximum.accumulate(t.reshape(nl, n, G)[:, :, ::-1], axis=2)[:, :, ::-1]
        t[:, dest] = np.inf
        return t

    tau = reduce(np.broadcast_to(np.where(to_b, base, -np.inf), (nl, src.size)), np.broadcast_to(bx, (nl, src.size)))
    cols = [tau]
    # legs into a station correcting the same axis / the other one (each level's copy)
    leg_s, leg_o = np.flatnonzero(same), np.flatnonzero(~fixed)
    val, b = np.tile(base, (nl, 1)), np.tile(bx, (nl, 1))
    after_s, after_o = after.reshape(nl, -1)[:, leg_s], after.reshape(nl, -1)[:, leg_o]
    lim_s, g_s, g_o, bx_o = lim_o[leg_s], g[leg_s], g[leg_o], bx[leg_o]
    for _ in range(4 * n + 64):  # a level adds a station: settles within n levels per grid point
        # tau_{c-1} at the state after each leg's target
        val[:, leg_s] = np.minimum(lim_s, np.take(tau, after_s)) - g_s
        with np.errstate(invalid="ignore"):  # -inf - g: no grid point
            b[:, leg_o] = np.minimum(bx_o, last_point(np.take(tau, after_o) - g_o))
        new = reduce(val, b)
        if np.array_equal(new, tau):
            break
        cols.append(new)
        tau = new
    out = np.empty((nl, n, G, levels + 1))
    for c in range(levels):
        out[..., c] = cols[min(c, len(cols) - 1)]
    out[..., levels] = tau
    out.setflags(write=False)
    cache[key] = (out, step)
    return out, step


class ChanceCount:
    """The bound for one chance-constrained solve: its budget thresholds (at most
    :data:`MAX_LEVELS` of the stations' failure costs ``-log p_k`` up to ``-log p_min``, and the
    least cost above it, ``inf`` if none) and their tables (built on the first :meth:`bound`)."""

    def __init__(self, rules: Rules, p_min: float, seconds: float = math.inf, max_levels: int = MAX_LEVELS):
        self.rules = rules
        p = rules.p_success
        risky = rules.risky
        with np.errstate(divide="ignore"):
            self.cost = np.where(risky, -np.log(np.where(risky, p, 1.0)), 0.0)  # inf where p = 0
        top = -math.log(p_min) if p_min > 0 else math.inf
        costs = np.unique(self.cost[risky])
        low, high = costs[costs <= top + BUDGET_TOL], costs[costs > top + BUDGET_TOL]
        if low.size > max_levels:
            low = low[np.unique(np.linspace(0, low.size - 1, max_levels).round().astype(np.int64))]
        self.thresholds = low.tolist() + ([float(high[0])] if high.size else []) + [math.inf]
        self.tables: np.ndarray | None = None
        self.step, self.grid_top = 1.0, 0
        self.rows: dict[tuple[int, int, int], list[float]] = {}
        graph, nl = rules.graph, len(self.thresholds)
        passes = 4 * max(float(graph.hop_bounds()[rules.instance.start]), 1.0)
        self.plain = (NS_PER_LEG_PASS * 1e-9 * graph.n_legs * nl * passes > seconds
                      or 8 * nl * rules.n * GRID * (TO_GO_LEVELS + 1) > MAX_TABLE_BYTES)

    def _build(self) -> None:
        rules = self.rules
        if self.plain:  # the plain bound: nothing required, no error carried (one level, one grid point)
            self.thresholds = [math.inf]
            self.tables = rules.graph.to_go_tables()[0][None, :, None, :]
        else:
            req = np.stack([rules.risky & (self.cost >= s) for s in self.thresholds])
            self.tables, self.step = robust_tables(rules, req)
        self.grid_top = self.tables.shape[2] - 1

    def bound(self, budget: float, node: int, p_err: float, w_err: float) -> float:
        """The fewest stations still needed after station ``node`` by a completion that carries
        ``p_err`` on its corrected axis and ``w_err`` on the other (slack already taken), the
        stations whose failure would cost more than ``budget`` required (``inf``: none suffices)."""
        if self.tables is None:
            self._build()
        assert self.tables is not None  # built above
        level = min(bisect.bisect_right(self.thresholds, budget + BUDGET_TOL), len(self.thresholds) - 1)
        b = min(int(p_err / self.step), self.grid_top) if p_err > 0 else 0
        row = self.rows.get((level, node, b))
        if row is None:  # thresholds over c at that state, as Python floats (the search reads a few)
            row = self.rows[level, node, b] = self.tables[level, node, b].tolist()
        if w_err > row[-1]:
            return math.inf
        return float(bisect.bisect_left(row, w_err, 0, len(row) - 1))  # #{c < levels: tau_c < w}
