"""The sparse leg graph: every leg that any state can ever fly.

Both errors start at ``>= 0`` and a leg adds the same growth ``delta * d(i, j)`` to
both, so a leg ``i -> j`` can be flown from *some* state only if
``delta * d(i, j) <= min(lim_v[j], lim_h[j])`` (the rules' limits, tolerance folded
in), ``j != A`` and ``j != i``. :class:`LegGraph` holds exactly those legs in CSR form,
built with k-d trees (``O(n log n)`` plus the legs; no ``n x n`` matrix), each row's
targets listed closest to B first (B first of all, then ascending ``d(j, B)``, ties in
index order): the order in which the env lists candidates, so "the first K feasible
targets of a row" is the env's candidate list.

This is the one representation of which legs exist: the rules, the route checker, the
solvers, the heuristics and both envs read it; nothing on those paths builds an ``n x n``
matrix. Distances are :func:`uavgbs_env.geometry.norms`, the dense matrices' bits (tested).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

# scipy (about 0.35 s to import) is imported where a graph is built, so a command that fails on its input answers at once
from .errors import TooLargeError
from .geometry import norms

if TYPE_CHECKING:  # annotations only: imports point instance -> rules -> leggraph, never back
    from .instance import Instance
    from .rules import Rules

TO_GO_LEVELS = 32  # stations-to-go levels kept (the count saturates there; dead ends stay exact)
LENGTH_GRID = 16  # error grid points per station of the length-to-go relaxation (LegGraph.length_to_go)
ROBUST_GRID = 64  # the same for the failure-robust relaxation (LegGraph.robust_length_to_go): coarser grids
#                   admit routes that are not there (measured, robust_length_greedy: with 16 dataset 2 drops to
#                   0.19 success; with 32, 736 of 800 held-out failure episodes against 766 with 64)


# bytes held per candidate pair while the graph is built (113 measured: generated:20000, 31.7 M
# pairs, 3.6 GB peak); an estimate over 1.5 GiB is refused (density-preserving 10^5 stations fit)
BYTES_PER_CANDIDATE, MAX_GRAPH_BYTES = 120, 3 * 2**29
ESTIMATE_SAMPLE = 1024  # source nodes sampled (evenly spaced) for the estimate; all of them below that


def length_bins(e: np.ndarray, inv_step: np.ndarray, grid: int = LENGTH_GRID) -> np.ndarray:
    """Grid points (rounded down, so a relaxation) of the errors ``e`` left by corrections at
    nodes whose ``1 / step`` (:meth:`LegGraph.length_to_go`) is ``inv_step``: the one reader
    of the grid, used in float64 by the heuristic and on float32 copies by both envs."""
    b = np.floor(e * inv_step)
    np.clip(b, 0, grid - 1, out=b)
    return b.astype(np.int64)


def to_go_counts(t: np.ndarray, e: np.ndarray, levels: int = TO_GO_LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """Stations to go (saturated at ``levels``, also at dead ends) and the dead-end flags of
    the legs whose thresholds (:meth:`LegGraph.to_go_thresholds`, (k, levels + 1)) are ``t``
    when the error a correction at their targets leaves is ``e`` (k,). The one reader of the
    thresholds: :meth:`LegGraph.stations_to_go` in float64 and both envs on their float32
    copies / E (bit for bit between them)."""
    n_go = np.count_nonzero(t[:, :levels] < e[:, None], axis=1)
    dead = e > t[:, levels]
    n_go[dead] = levels
    return n_go, dead


def gather_to_go(best: np.ndarray, via: np.ndarray, second: np.ndarray, prev, nodes) -> np.ndarray:
    """(k, levels + 1) thresholds of the legs ``prev -> nodes`` (``nodes`` (k,) indices into the
    tables' rows, or ``None`` for every row; ``prev`` a scalar or (k,) in the numbering of
    ``via``) from the per-node tables of :meth:`LegGraph.to_go_tables`: ``second`` where the
    node's best leg goes back to ``prev``, else ``best``. The one reader of the tables: the
    graph in float64 and both envs on their float32 copies / E."""
    if nodes is not None:
        nodes = np.asarray(nodes, dtype=np.int64)
        best, via, second = best[nodes], via[nodes], second[nodes]
    prev = np.asarray(prev)
    back = via == (prev[:, None] if prev.ndim else prev)
    return np.where(back, second, best)


def order_to_b(instance: Instance) -> np.ndarray:
    """Node indices closest to B first: B, then ascending ``d(j, B)`` (stable)."""
    db = norms(instance.xyz - instance.xyz[instance.dest])
    order = np.argsort(db, kind="stable")
    return np.concatenate([[instance.dest], order[order != instance.dest]]).astype(np.int64)


def _compiled():
    """:mod:`uavgbs_env.gridgraph` if compiled, else None (imported on first use: numba's 0.3 s)."""
    from . import gridgraph

    return gridgraph if gridgraph.ENABLED else None


def _check_size(instance: Instance, xyz: np.ndarray, queries) -> None:
    """Refuse (:class:`TooLargeError`) a graph whose candidate pairs, counted on up to
    :data:`ESTIMATE_SAMPLE` evenly spaced sources and scaled to ``n``, need over :data:`MAX_GRAPH_BYTES`."""
    n = len(xyz)
    sample = np.unique(np.linspace(0, n - 1, min(n, ESTIMATE_SAMPLE)).astype(np.int64))
    per = sum(int(t_tree.query_ball_point(xyz[sample], radius, return_length=True).sum())
              for _, t_tree, radius in queries)
    est = per * n / max(len(sample), 1)
    need = est * BYTES_PER_CANDIDATE
    if need > MAX_GRAPH_BYTES:
        raise TooLargeError(f"{instance.name}: {n:,} nodes with about {est / 1e6:,.1f} M candidate legs need about "
                            f"{need / 2**30:.1f} GiB to build the leg graph (limit {MAX_GRAPH_BYTES / 2**30:g} GiB): too "
                            f"dense (a larger box or fewer stations; generated:N:SEED:contest keeps the contest's density)")


class LegGraph:
    """CSR arrays of the flyable legs of ``rules.instance`` under ``rules`` (given the rules,
    so this module imports neither :mod:`uavgbs_env.rules` nor :mod:`uavgbs_env.instance`).

    - ``indptr`` (n + 1,) int64, ``indices`` (m,) int64: row ``i`` targets are
      ``indices[indptr[i]:indptr[i + 1]]``, closest to B first;
    - ``dist`` (m,) float64 metres, ``growth`` (m,) float64 ``= delta * dist``;
    - ``out_degree`` (n,), ``max_leg`` (longest leg, 0 without legs), ``rank_b``
      (position of each node in the B-first order).
    """

    def __init__(self, rules: Rules) -> None:
        instance = rules.instance
        n = instance.n
        self.rules, self.instance, self.n = rules, instance, n
        self.delta = float(rules.delta)
        reach = np.minimum(rules.lim_v, rules.lim_h)  # growth limit of a leg into each node
        reach = np.where(rules.target, reach, -np.inf)  # A: never a target
        order = order_to_b(instance)
        rank = np.empty(n, dtype=np.int64)
        rank[order] = np.arange(n)
        self.rank_b = rank
        xyz = instance.xyz
        finite = reach[np.isfinite(reach)]
        top = float(finite.max()) if finite.size else -np.inf
        if n == 0 or top < 0:
            src = dst = np.zeros(0, dtype=np.int64)
        elif self.delta > 0:
            # candidate pairs from k-d trees, one query per distinct reach (one per node kind:
            # V, H, B), each with its own radius; generous radii, the exact test below decides
            from scipy.spatial import cKDTree
            tree = cKDTree(xyz)
            queries = []
            for r in np.unique(reach[np.isfinite(reach) & (reach >= 0)]):
                targets = np.flatnonzero(reach == r)
                queries.append((targets, cKDTree(xyz[targets]), float(r) / self.delta * (1 + 1e-9) + 1e-6))
            _check_size(instance, xyz, queries)
            srcs, dsts = [], []
            for targets, t_tree, radius in queries:
                pairs = tree.sparse_distance_matrix(t_tree, radius, output_type="ndarray")
                srcs.append(pairs["i"].astype(np.int64))
                dsts.append(targets[pairs["j"]])
            src = np.concatenate(srcs) if srcs else np.zeros(0, dtype=np.int64)
            dst = np.concatenate(dsts) if dsts else np.zeros(0, dtype=np.int64)
        else:  # delta = 0: every pair is a leg (no drift); only then is the graph dense
            src = np.repeat(np.arange(n, dtype=np.int64), n)
            dst = np.tile(np.arange(n, dtype=np.int64), n)
        keep = (src != dst) & rules.target[dst]
        src, dst = src[keep], dst[keep]
        dist = norms(xyz[src] - xyz[dst])
        growth = self.delta * dist
        ok = growth <= reach[dst]
        src, dst, dist, growth = src[ok], dst[ok], dist[ok], growth[ok]
        perm = np.argsort(src * max(n, 1) + rank[dst])  # (src, rank of dst): unique keys
        src, dst, dist, growth = src[perm], dst[perm], dist[perm], growth[perm]
        self.out_degree = np.bincount(src, minlength=n).astype(np.int64)
        self.indptr = np.concatenate([[0], np.cumsum(self.out_degree)]).astype(np.int64)
        self.indices, self.dist, self.growth = dst, dist, growth
        self.sources = src
        self.max_leg = float(dist.max()) if dist.size else 0.0
        for a in (self.indptr, self.indices, self.dist, self.growth, self.sources, self.out_degree, self.rank_b):
            a.setflags(write=False)

    @property
    def n_legs(self) -> int:
        return int(self.indices.size)

    @property
    def max_degree(self) -> int:
        return int(self.out_degree.max()) if self.n else 0

    def row(self, i: int) -> np.ndarray:
        return self.indices[self.indptr[i]:self.indptr[i + 1]]

    def padded(self, k: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(targets, growth, dist)`` as (n, k) arrays (``k`` defaults to the largest
        out-degree and may not be below it): targets padded with ``-1``, growth with
        ``inf`` and dist with ``0``. Row order as in the CSR rows (closest to B first)."""
        D = self.max_degree
        k = D if k is None else int(k)
        if k < D:
            raise ValueError(f"padded(k={k}): the largest out-degree is {D}")
        targets = np.full((self.n, k), -1, dtype=np.int64)
        growth = np.full((self.n, k), np.inf)
        dist = np.zeros((self.n, k))
        col = np.arange(self.n_legs) - self.indptr[self.sources]
        targets[self.sources, col] = self.indices
        growth[self.sources, col] = self.growth
        dist[self.sources, col] = self.dist
        return targets, growth, dist

    def hop_bounds(self) -> np.ndarray:
        """(n,) float: the fewest legs from each node to B in the leg graph (a lower bound
        on the legs of any route from there; ``inf`` where B is unreachable). A breadth-first
        search from B over the reversed legs (``scipy.sparse.csgraph``, unweighted), computed
        once per graph: the one definition of the hop bound (the label solver, the beam
        search and the adaptive solver use it through ``baselines.labels.hop_lower_bounds``)."""
        hops = self.__dict__.get("_hops")
        if hops is None:
            n = self.n
            from scipy.sparse import csgraph, csr_matrix  # reversed legs j -> i, unit weights: legs to B
            rev = csr_matrix((np.ones(self.n_legs), (self.indices, self.sources)), shape=(n, n))
            hops = csgraph.shortest_path(rev, method="D", directed=True, unweighted=True, indices=self.instance.dest)
            hops = np.asarray(hops, dtype=float).reshape(n)
            hops[self.instance.dest] = 0.0
            hops.setflags(write=False)
            self.__dict__["_hops"] = hops
        return hops

    def survival_limits(self) -> np.ndarray:
        """(2, n) float: ``T[x, j]``, an upper bound on the error on axis ``x`` (0 = v, 1 = h)
        that any failure pattern can carry *on leaving* node ``j`` and still pass the next
        arrival that corrects ``x`` or is B (``-inf``: none can; ``inf`` at B). A failure pattern
        whose error on ``x`` exceeds ``T[x, j]`` breaks at some later arrival on every route
        from ``j``: a chance-constrained search may count it as lost at ``j`` already.

        Why it is an upper bound: a route from ``j`` flies legs ``j -> k1 -> ... -> km`` up to
        the first ``km`` that corrects ``x`` or is B; the error on ``x`` only grows on the way
        (nothing corrects it) and must pass every arrival limit, so
        ``e <= min over t of (lim_x(k_t) - growth(j..k_t))``. With ``U(k) = lim_x(k)`` at a node
        correcting ``x`` or at B, else ``min(lim_x(k), T[x, k])``, the recursion
        ``T[x, j] = max over legs j -> k of U(k) - growth(j, k)`` (legs outside the leg graph
        exist for no state) is iterated downward from ``inf``: every iterate bounds the true
        value from above (rule 5 relaxed), so stopping after a fixed number of rounds is safe.
        Failures (rule 6) only add to the errors and the correction at a node it corrects is
        not needed to succeed: the bound holds for every pattern. Computed once (cached)."""
        hit = self.__dict__.get("_survival")
        if hit is not None:
            return hit
        rules = self.rules
        n, dest = self.n, self.instance.dest
        dst, g = self.indices, self.growth
        has = self.out_degree > 0
        rows = self.indptr[:-1][has]
        live = np.isfinite(self.hop_bounds())[dst]  # legs into nodes from which B is reachable
        out = np.full((2, n), -np.inf)
        for x, lim in enumerate((rules.lim_v, rules.lim_h)):
            ends = (rules.corr_axis == x) | (np.arange(n) == dest)
            t = np.full(n, np.inf)
            t[~has] = -np.inf
            t[dest] = np.inf
            for _ in range(max(n, 64)):  # a round follows one more leg; every iterate is a bound
                u = np.where(ends, lim, np.minimum(lim, t))
                new = np.full(n, -np.inf)
                if dst.size:
                    new[has] = np.maximum.reduceat(np.where(live, u[dst] - g, -np.inf), rows)
                new[dest] = np.inf
                if np.array_equal(new, t):
                    break
                t = new
            out[x] = t
        out.setflags(write=False)
        self.__dict__["_survival"] = out
        return out

    def to_go_tables(self, levels: int = TO_GO_LEVELS, safe: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(best, via, second)``, each (n, levels + 1): the stations-to-go thresholds of
        every leg into every node, stored per node (:func:`gather_to_go` reads them; the
        thresholds of the leg ``i -> j`` are ``second[j]`` where ``via[j] == i``, else
        ``best[j]``). Column ``c < levels`` of the thresholds of ``i -> j`` is
        ``tau_c(i, j)``, the largest error ``e`` such that B can be reached with at most ``c``
        more stations after a successful correction at ``j``, reached from ``i``, that leaves
        ``e`` on the axis ``j`` does not correct (``-inf``: none); column ``levels`` is the
        limit ``tau_inf`` over any number of stations. ``inf`` at B (0 more stations).
        ``via[j]``: the target of ``j``'s best leg at that level (-1 where ``j`` has none).
        Computed once per graph (cached; compiled: :func:`uavgbs_env.gridgraph.to_go_levels`).

        Why one number per leg suffices: after a correction at station ``j`` the corrected
        axis is 0, so the state is ``(j, e)``; a leg ``j -> k`` of growth ``g`` arrives with
        ``g`` on the corrected axis and ``e + g`` on the other. It is admissible iff
        ``g <= lim_o(k)`` and ``e + g <= lim_u(k)`` (``o``/``u``: the axis ``j`` corrects /
        leaves), and the state after ``k``'s correction is ``(k, e + g)`` if ``k`` corrects
        the same axis as ``j``, else ``(k, g)``. Every condition is monotone in ``e``, so
        the states from which B is reachable within ``c`` stations are ``e <= tau_c``, with
        ``tau_0`` from the legs into B and the Bellman recursion over the legs ``j -> k``,
        ``k != i``, of

            val_c(j -> k) = lim_u(k) - g                        (k = B, or k corrects the other axis and g <= tau_{c-1}(j, k))
                            min(lim_u(k), tau_{c-1}(j, k)) - g  (k corrects the same axis)

        (only where ``g <= lim_o(k)``): ``tau_c(i, j) = max over k != i of val_c(j -> k)``,
        which is ``j``'s largest value unless that leg goes back to ``i``, then its second
        largest (``best``, ``via``, ``second``: one ``reduceat`` pass over the CSR legs per
        level, ``O(legs)``), iterated until nothing changes (then ``tau_c = tau_inf`` for
        every larger ``c``). ``val_c`` grows with ``c`` (``tau_{c-1}`` does, by induction),
        so each level's thresholds are at least the last's.

        It relaxes rule 5 (a station at most once) only partly: a route may not fly straight
        back to the station it came from (2-cycle elimination, as in the ng-route and
        2-cycle relaxations of vehicle routing), but may return later. A real route does
        neither, so :meth:`stations_to_go` is a *lower bound* on the stations any real route
        needs, and ``e > tau_inf`` proves a dead end. Without the elimination the bound let
        a route shed its error by flying back and forth between a V and an H station: on
        the held-out long missions of ``benchmarks/bench_generalist.py`` the to-go greedy
        then dead-ended on 3 of 100 and missed the optimal count on 5; with it, none of 400
        held-out instances (four families) is missed (measured with ``to_go_length_greedy``).
        Failures (rule 6) are not modelled: the bound assumes the corrections succeed.

        ``safe=True``: the same over the legs into B and into stations that cannot fail
        only (problem stations are never flown to; the station ``j`` itself may be one):
        a lower bound on the stations a route needs from ``(j, e)`` when every later
        correction must be certain, ``e > tau_inf`` proving that none is."""
        key = f"_to_go_{levels}_{'safe' if safe else 'all'}"
        if (hit := self.__dict__.get(key)) is not None:
            return hit
        rules, n, dest = self.rules, self.n, self.instance.dest
        src, dst, g = self.sources, self.indices, self.growth
        corr = rules.corr_axis
        lim = np.stack([rules.lim_v, rules.lim_h])  # (2, n), tolerance folded in
        u = np.where(corr[src] == 0, 1, 0)  # the axis j leaves uncorrected: h at V, v at H
        to_b = dst == dest
        same = (corr[dst] == corr[src]) & ~to_b
        # legs out of stations whose arrival holds on the corrected axis (A's legs: no (j, e) state)
        usable = (corr[src] >= 0) & (g <= lim[1 - u, dst])
        if safe:
            usable &= ~rules.problem[dst].astype(bool) | to_b
        base = np.where(usable, lim[u, dst] - g, -np.inf)
        has = self.out_degree > 0
        rows, pos = self.indptr[:-1][has], np.arange(dst.size)

        def tops(val: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            best, via, second = np.full(n, -np.inf), np.full(n, -1, np.int64), np.full(n, -np.inf)
            if val.size:
                top = np.maximum.reduceat(val, rows)
                best[has] = top
                # the first leg of each row at its best value (every row has legs here)
                first = np.minimum.reduceat(np.where(val == best[src], pos, dst.size), rows)
                live = np.isfinite(top)
                via[np.flatnonzero(has)[live]] = dst[first[live]]
                rest = val.copy()
                rest[first[live]] = -np.inf
                second[has] = np.maximum.reduceat(rest, rows)
            best[dest] = second[dest] = np.inf
            via[dest] = -1
            return best, via, second

        def leg_tau(t: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
            return np.where(t[1][dst] == src, t[2][dst], t[0][dst])  # (best, via, second)

        rounds = max(4 * n, 64)  # a level adds a station: it settles within n levels
        gridgraph = _compiled()  # the same levels, compiled (uavgbs_env.gridgraph.to_go_levels)
        if gridgraph is not None:
            out = gridgraph.to_go_levels(self.indptr, dst, g, base, same, to_b, dest, int(levels), rounds)
        else:
            level = tops(np.where(to_b, base, -np.inf))
            cols = [level]
            for _ in range(rounds):
                tk = leg_tau(level)
                val = np.where(same, np.minimum(base, tk - g), np.where(to_b | (g <= tk), base, -np.inf))
                new = tops(val)
                if all(np.array_equal(a, b) for a, b in zip(new, level)):
                    break
                cols.append(new)
                level = new
            out = tuple(np.empty((n, levels + 1), dtype=a.dtype) for a in level)
            for c in range(levels + 1):
                for a, b in zip(out, cols[min(c, len(cols) - 1)] if c < levels else level):
                    a[:, c] = b
        for a in out:
            a.setflags(write=False)
        self.__dict__[key] = out
        return out  # type: ignore[return-value]

    def to_go_thresholds(self, prev, nodes, levels: int = TO_GO_LEVELS, safe: bool = False) -> np.ndarray:
        """(k, levels + 1) float: the thresholds of the legs ``prev -> nodes`` (``prev`` a node
        or an array broadcasting with ``nodes``; see :meth:`to_go_tables`)."""
        best, via, second = self.to_go_tables(levels, safe)
        return gather_to_go(best, via, second, prev, nodes)

    def length_to_go(self, grid: int = LENGTH_GRID) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(length, count, step)``: the lexicographic optimum (fewest stations, then the
        shortest length) from each post-correction state to B in a relaxation, on a grid of
        errors; ``length`` (n, grid) metres (``inf``: B unreachable in the relaxation; 0 at B),
        ``count`` (n, grid) its stations (-1 where unreachable and at B), ``step`` (n,) the
        grid spacing: state ``(j, b)`` is "corrected at station ``j``, error ``b * step[j]``
        left on the other axis", ``b = 0 .. grid - 1``, ``step[j] = limit(j) / (grid - 1)``
        with ``limit(j)`` the arrival limit of ``j`` on that axis (the error left cannot
        exceed it). Computed once per graph (cached).

        The relaxation: rule 5 ignored (as in :meth:`to_go_thresholds`) and, after each
        correction, the error left is rounded *down* to its station's grid
        (:func:`length_bins`). Rounding down only admits more legs (every condition is
        monotone in the error), so for a real state ``(j, e)`` the value at
        ``(j, floor(e / step[j]))`` is a lexicographic lower bound on the real optimum from
        ``(j, e)``: its count is no larger, and with the same count its length is no
        longer (tested against the label solver). Failures (rule 6) are not modelled.

        Algorithm: one Dijkstra (``scipy.sparse.csgraph``) from B over the reversed state
        graph, ``(legs, grid)`` transitions (the leg ``j -> k`` of growth ``g`` admissible from
        ``(j, e_b)`` iff ``g <= lim_o(k)`` and ``e_b + g <= lim_u(k)``; next state
        ``(k, e_b + g)`` if ``k`` corrects the same axis, else ``(k, g)``), each weighing
        ``M + metres`` with ``M`` a power of two above the longest path the states allow
        (``(n grid + 1)`` longest legs): the key ``legs * M + metres`` orders paths
        lexicographically, and the lengths come back within about 1e-4 m (float64 rounding of
        the key; the test allows 1e-3 m). ``O(E log V)`` for ``E <= legs * grid`` pairs.
        """
        cache = f"_len_to_go_{grid}"
        hit = self.__dict__.get(cache)
        if hit is not None:
            return hit
        n, dest, G = self.n, self.instance.dest, int(grid)
        S = n * G
        M = 2.0 ** max(32, int(np.ceil(np.log2((S + 1) * max(self.max_leg, 1.0) + 1))))
        step, key = self._from_b(G, False, M)
        key = key[:S].reshape(n, G)
        legs = np.floor(key / M)
        reach = np.isfinite(key)
        length = np.where(reach, key - np.where(reach, legs, 0) * M, np.inf)
        count = np.where(reach, legs - 1, -1).astype(np.int64)
        length[dest], count[dest] = 0.0, -1
        out = (length, count, step)
        for a in out:
            a.setflags(write=False)
        self.__dict__[cache] = out
        return out

    def _grid_inputs(self, G: int, robust: bool):
        """The grid relaxation's state graph (see :meth:`length_to_go`) per leg out of a station:
        ``(step, src, dst, g, g_o, lim_o, lim_u, same, to_b, d, S)``; state ``j G + b`` is
        "corrected at ``j``, ``b step[j]`` left on the other axis", ``S = n G`` is B. The leg
        ``j -> k`` is admissible from grid point ``b`` iff ``g_o <= lim_o`` (the axis ``j``
        corrects, ``k``'s limit) and ``b step[j] + g <= lim_u`` (the other axis); with ``robust``
        (and ``p < 1``) a leg out of a problem station carries ``cap`` on the axis that station
        corrects (``g_o``: its worst residual after a failure, :meth:`robust_length_to_go`)."""
        if G < 2:
            raise ValueError(f"the error grid needs at least 2 points, got {G}")
        rules = self.rules
        n, dest = self.n, self.instance.dest
        corr = rules.corr_axis
        lim = np.stack([rules.lim_v, rules.lim_h])  # (2, n), tolerance folded in
        stn = np.flatnonzero(corr >= 0)
        top = np.zeros(n)
        top[stn] = lim[1 - corr[stn], stn]
        top = np.where(np.isfinite(top) & (top > 0), top, 0.0)
        step = np.where(top > 0, top / (G - 1), 1.0)
        keep = corr[self.sources] >= 0  # legs out of stations (A has no (j, e) state)
        src, dst, g, d = self.sources[keep], self.indices[keep], self.growth[keep], self.dist[keep]
        o = corr[src]
        g_o = g  # growth on the axis the source corrects, plus its residual
        if robust and rules.risky.any():
            g_o = g + np.where(rules.risky[src], float(rules.cap), 0.0)
        to_b = dst == dest
        same = (corr[dst] == o) & ~to_b
        return step, src, dst, g, g_o, lim[o, dst], lim[1 - o, dst], same, to_b, d, n * G

    def _grid_legs(self, G: int, robust: bool):
        """:meth:`_grid_inputs` as (legs, G) arrays (the numpy path): ``(step, src, d, ok, nxt, at,
        S)``, ``ok`` the admissible (leg, grid point) pairs, ``at`` / ``nxt`` their state indices
        before / after."""
        step, src, dst, g, g_o, lim_o, lim_u, same, to_b, d, S = self._grid_inputs(G, robust)
        e = np.arange(G) * step[src][:, None]  # (m, G) the grid errors at each leg's source
        ok = (g_o <= lim_o)[:, None] & (e + g[:, None] <= lim_u[:, None])
        e_next = np.where(same[:, None], e + g[:, None], g_o[:, None])
        b_next = length_bins(e_next, 1.0 / step[dst][:, None], G)
        nxt = np.where(to_b[:, None], S, dst[:, None] * G + b_next)
        at = src[:, None] * G + np.arange(G)
        return step, src, d, ok, nxt, at, S

    def _from_b(self, G: int, robust: bool, offset: float = 0.0):
        """``(step, dist)``: ``dist`` (S + 1,) the shortest distance from B (state ``S``) to every
        state of the grid graph, each admissible (leg, grid point) pair weighing the leg's
        metres plus ``offset``, by one Dijkstra over the reversed edges (state after -> state
        before). The reversed CSR comes from :func:`uavgbs_env.gridgraph.reversed_edges` when
        compiled, else from :meth:`_grid_legs`: the same edges and weights."""
        from scipy.sparse import csgraph, csr_matrix
        gridgraph = _compiled()
        if gridgraph is not None:
            step, src, dst, g, g_o, lim_o, lim_u, same, to_b, d, S = self._grid_inputs(G, robust)
            indptr, idx, w = gridgraph.reversed_edges(G, step, src, dst, g, g_o, lim_o, lim_u, same, to_b,
                                                      d + offset, S)
            rev = csr_matrix((w, idx, indptr), shape=(S + 1, S + 1))
        else:
            step, _, d, ok, nxt, at, S = self._grid_legs(G, robust)
            w = np.broadcast_to((d + offset)[:, None], ok.shape)[ok]
            rev = csr_matrix((w, (nxt[ok], at[ok])), shape=(S + 1, S + 1))
        return step, np.asarray(csgraph.dijkstra(rev, directed=True, indices=S), dtype=float)

    def robust_length_to_go(self, grid: int = ROBUST_GRID) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(after_failure, after_success, step)``, (n, grid) metres each: the shortest length
        to B (any number of stations) of a *failure-robust* relaxation, from a correction at
        station ``j`` that leaves ``b * step[j]`` on the other axis (``b = 0 .. grid - 1``, as
        in :meth:`length_to_go`; ``inf``: no route; 0 at B). Computed once per graph (cached).

        Robust: every later correction at a problem station is taken to leave ``cap`` (the
        largest residual a failure can leave, rule 6) on the axis it corrects, so a route of
        the relaxation survives any pattern of failures; ``after_failure[j]`` also charges
        ``j``'s own residual (the state after a failed correction there, or any correction at
        a station that cannot fail), ``after_success[j]`` starts from a successful one (0 on
        ``j``'s axis: one leg out of ``j``, then ``after_failure`` of the next station).
        Relaxed as :meth:`length_to_go` (rule 5 ignored, the error left rounded down to the
        grid) and pessimistic in the residual (``cap``, not ``min(e, cap)``): an estimate of
        what a closed-loop policy that may need any correction to fail still has to fly, not
        a bound either way. With ``p = 1`` (nothing fails) both equal the plain shortest length.

        One metres-weighted Dijkstra (``scipy.sparse.csgraph``) from B over the reversed state
        graph of :meth:`_grid_legs`, then one vectorised pass over the legs for
        ``after_success``. The heuristic :class:`baselines.heuristics.RobustLengthChoice` and
        the observation's ``robust_length`` columns read it."""
        cache = f"_robust_{grid}"
        hit = self.__dict__.get(cache)
        if hit is not None:
            return hit
        n, dest, G = self.n, self.instance.dest, int(grid)
        step, fail = self._from_b(G, True)  # (S + 1,): B last, 0
        S = n * G
        # a successful correction at j: the legs out of j without j's residual, then ``fail``
        gridgraph = _compiled()
        if gridgraph is not None:
            _, src0, dst0, g0, _, lim_o, lim_u, same, to_b, d0, _ = self._grid_inputs(G, robust=False)
            succ = gridgraph.success_min(G, step, src0, dst0, g0, lim_o, lim_u, same, to_b, d0, fail, S)
        else:
            _, src0, d0, ok0, nxt0, at0, _ = self._grid_legs(G, robust=False)
            val = np.where(ok0, d0[:, None] + fail[nxt0], np.inf).ravel()
            succ = fail[:S].copy()
            np.minimum.at(succ, at0.ravel(), val)
        after_failure, after_success = fail[:S].reshape(n, G), succ.reshape(n, G)
        after_failure[dest] = after_success[dest] = 0.0
        out = (after_failure, after_success, step)
        for a in out:
            a.setflags(write=False)
        self.__dict__[cache] = out
        return out

    def robust_length_at(self, nodes, e, d, grid: int = ROBUST_GRID) -> np.ndarray:
        """(k,) metres: the failure-aware estimate of flying ``d`` (k,) metres to each of
        ``nodes`` and on to B, its correction leaving ``e`` on the other axis:
        ``d + p_j after_success + (1 - p_j) after_failure`` at a problem station (``p_j < 1``: the
        expected robust completion once the outcome there is known), ``d + after_failure``
        elsewhere (see :meth:`robust_length_to_go`; ``inf`` where the failure branch has no
        robust route: such a move may lose the mission)."""
        fail, succ, step = self.robust_length_to_go(grid)
        rules = self.rules
        js = np.asarray(nodes, dtype=np.int64)
        b = length_bins(np.asarray(e, dtype=float).reshape(-1), 1.0 / step[js], grid)
        f, s = fail[js, b], succ[js, b]
        risky = rules.risky[js]
        p = rules.p_success[js]  # each station's own p_j
        with np.errstate(invalid="ignore"):  # inf * 0 never taken: f = inf gives inf
            mix = np.where(np.isfinite(f), p * s + (1.0 - p) * f, np.inf)
        return np.asarray(d, dtype=float).reshape(-1) + np.where(risky, mix, f)

    def length_to_go_at(self, nodes, e, grid: int = LENGTH_GRID) -> np.ndarray:
        """(k,) metres: :meth:`length_to_go`'s length from a successful correction at each of
        ``nodes`` leaving error ``e`` on the other axis (a lexicographic lower bound with its
        count; ``inf``: B unreachable in the relaxation; 0 at B)."""
        length, _, step = self.length_to_go(grid)
        js = np.asarray(nodes, dtype=np.int64)
        b = length_bins(np.asarray(e, dtype=float).reshape(-1), 1.0 / step[js], grid)
        return length[js, b]

    def stations_to_go(self, prev, nodes, e, levels: int = TO_GO_LEVELS) -> np.ndarray:
        """(k,) float: the fewest stations still needed after a successful correction at each
        of ``nodes``, flown to from ``prev``, that leaves error ``e`` on its other axis (see
        :meth:`to_go_tables`: a lower bound, rule 5 relaxed); ``levels`` where ``levels`` or
        more would be needed, ``inf`` where B cannot be reached at all. 0 at B."""
        t = self.to_go_thresholds(prev, nodes, levels)
        n_go, dead = to_go_counts(t, np.asarray(e, dtype=float).reshape(-1), levels)
        return np.where(dead, np.inf, n_go.astype(float))

    def stations_lower_bound(self, levels: int = TO_GO_LEVELS) -> float:
        """The fewest stations any route from A can have (:meth:`stations_to_go` over A's legs,
        which arrive with the leg's growth on both axes): a lower bound on the optimum's
        count, ``inf`` when B is unreachable even with rule 5 relaxed."""
        a, dest = self.instance.start, self.instance.dest
        lo, hi = self.indptr[a], self.indptr[a + 1]
        js, g = self.indices[lo:hi], self.growth[lo:hi]
        if js.size == 0:
            return float("inf")
        go = np.where(js == dest, -1.0, self.stations_to_go(a, js, g, levels))
        return float(go.min() + 1.0)

    def by_index(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(indices, dist, growth)`` of the same CSR rows (same ``indptr``) with each row's
        targets in ascending index order (the order ``np.flatnonzero`` lists a dense row)."""
        hit = self.__dict__.get("_by_index")
        if hit is None:
            perm = np.argsort(self.sources * max(self.n, 1) + self.indices)  # unique keys
            hit = tuple(np.ascontiguousarray(a[perm]) for a in (self.indices, self.dist, self.growth))
            for a in hit:
                a.setflags(write=False)
            self.__dict__["_by_index"] = hit
        return hit

    def dense(self) -> np.ndarray:
        """(n, n) bool adjacency, for tests and small instances only."""
        m = np.zeros((self.n, self.n), dtype=bool)
        m[self.sources, self.indices] = True
        return m


def leg_graph(instance: Instance) -> LegGraph:
    """The leg graph of ``instance`` (built once, kept by ``instance.rules``)."""
    return instance.rules.graph
