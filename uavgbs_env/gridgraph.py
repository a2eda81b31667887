"""Compiled form of the leg graph's error-grid relaxations (numba, optional, as
:mod:`uavgbs_env.kernels`): :func:`reversed_edges` builds the reversed state graph of
:meth:`uavgbs_env.leggraph.LegGraph._grid_legs` straight into CSR arrays, and
:func:`success_min` is :meth:`~uavgbs_env.leggraph.LegGraph.robust_length_to_go`'s pass for
``after_success``, each one loop over the legs and grid points with the same float64
operations as the numpy path (so the Dijkstra runs on the same edges with the same weights
and every table is bit for bit the same: ``tests/test_to_go.py`` checks it). The numpy path
materialises several (legs, grid) arrays per table, which was most of a new instance's cost
in ``train.py --distribution`` (``benchmarks/results/mixture_speed.md``). :func:`to_go_levels`
is :meth:`~uavgbs_env.leggraph.LegGraph.to_go_tables`' Bellman levels (the stations-to-go
thresholds), one pass over the legs per level where the numpy path makes several ``reduceat``
passes and (legs,) temporaries; max, min and one subtraction per leg, so the tables are the
same bits (``tests/test_to_go.py``).

:data:`ENABLED` follows :data:`uavgbs_env.kernels.ENABLED` (numba installed and
``UAVGBS_NUMBA`` not 0).
"""

from __future__ import annotations

import numpy as np

from .kernels import ENABLED, numba

__all__ = ["ENABLED", "reversed_edges", "success_min", "to_go_levels"]


def _njit(f):
    return numba.njit(cache=True, nogil=True)(f) if numba is not None else f


@_njit
def _next_state(e, g, g_o, inv, same, to_b, dst, G, S):
    """The state index after the leg (``LegGraph._grid_legs``'s ``nxt``): B, or the grid point
    (rounded down, clipped) of the error left at ``dst``."""
    if to_b:
        return S
    x = np.floor((e + g if same else g_o) * inv)
    x = min(max(x, 0.0), G - 1.0)
    return dst * G + np.int64(x)


@_njit
def _edges(G, step, src, dst, g, g_o, lim_o, lim_u, same, to_b, w, S, indptr, indices, data, fill):
    """One pass over the admissible (leg, grid point) pairs: counts per row into ``indptr[r + 1]``
    when ``indices`` is empty, else fills the rows from their ``fill`` positions."""
    count = indices.size == 0
    for k in range(src.size):
        if not g_o[k] <= lim_o[k]:
            continue
        s, inv = step[src[k]], 1.0 / step[dst[k]]
        for b in range(G):
            e = b * s
            if not e + g[k] <= lim_u[k]:
                break  # e grows with b (and so does e + g, rounded): no later grid point is admissible
            r = _next_state(e, g[k], g_o[k], inv, same[k], to_b[k], dst[k], G, S)
            if count:
                indptr[r + 1] += 1
            else:
                q = fill[r]
                indices[q] = src[k] * G + b
                data[q] = w[k]
                fill[r] = q + 1


@_njit
def reversed_edges(G, step, src, dst, g, g_o, lim_o, lim_u, same, to_b, w, S):
    """CSR ``(indptr, indices, data)`` of the (S + 1, S + 1) reversed state graph: row = the
    state after a leg, column = the state before, weight ``w[leg]``, over the admissible
    (leg, grid point) pairs (``g_o <= lim_o`` and ``b step[src] + g <= lim_u``)."""
    indptr = np.zeros(S + 2, np.int64)
    none_i, none_f = np.empty(0, np.int64), np.empty(0, np.float64)
    _edges(G, step, src, dst, g, g_o, lim_o, lim_u, same, to_b, w, S, indptr, none_i, none_f, none_i)
    indptr = np.cumsum(indptr)
    indices, data = np.empty(indptr[-1], np.int64), np.empty(indptr[-1], np.float64)
    if indices.size:
        _edges(G, step, src, dst, g, g_o, lim_o, lim_u, same, to_b, w, S, indptr, indices, data,
               indptr[:-1].copy())
    return indptr, indices, data


@_njit
def success_min(G, step, src, dst, g, lim_o, lim_u, same, to_b, d, fail, S):
    """``after_success`` (S,): ``fail[:S]`` lowered, per state before a leg, to ``d + fail`` of
    the state after it over the admissible (leg, grid point) pairs without the residual."""
    out = fail[:S].copy()
    for k in range(src.size):
        if not g[k] <= lim_o[k]:
            continue
        s, inv = step[src[k]], 1.0 / step[dst[k]]
        for b in range(G):
            e = b * s
            if not e + g[k] <= lim_u[k]:
                break  # e grows with b (and so does e + g, rounded): no later grid point is admissible
            v = d[k] + fail[_next_state(e, g[k], g[k], inv, same[k], to_b[k], dst[k], G, S)]
            a = src[k] * G + b
            if v < out[a]:
                out[a] = v
    return out



@_njit
def _level(indptr, dst, g, base, same, to_b, dest, first, cb, cv, cs, nb, nv, ns):
    """One level of :meth:`~uavgbs_env.leggraph.LegGraph.to_go_tables` into ``(nb, nv, ns)``,
    in one pass over the legs: each leg's value (level 0 when ``first``: ``base`` on the legs
    into B; else from the last level ``(cb, cv, cs)`` of its target, the second best where the
    target's best leg comes back), then per node its largest value, the target of the first
    leg at it (where finite, else -1) and the largest of the others (the top itself where it
    is not finite). Returns whether the level differs from the last."""
    changed = False
    for r in range(nb.size):  # the legs of row r are the legs out of r (CSR)
        t, f, s = -np.inf, -1, -np.inf
        for q in range(indptr[r], indptr[r + 1]):
            if first:
                x = base[q] if to_b[q] else -np.inf
            else:
                j = dst[q]
                tk = cs[j] if cv[j] == r else cb[j]
                if same[q]:
                    x = np.minimum(base[q], tk - g[q])
                else:
                    x = base[q] if (to_b[q] or g[q] <= tk) else -np.inf
            if f < 0:
                t, f = x, q
            elif x > t:
                s, t, f = t, x, q
            elif x > s:
                s = x
        v = dst[f] if f >= 0 and np.isfinite(t) else -1
        if v < 0:
            s = t
        if r == dest:
            t, v, s = np.inf, -1, np.inf
        changed = changed or t != cb[r] or v != cv[r] or s != cs[r]
        nb[r], nv[r], ns[r] = t, v, s
    return changed


@_njit
def to_go_levels(indptr, dst, g, base, same, to_b, dest, levels, rounds):
    """``LegGraph.to_go_tables``' Bellman levels, (n, levels + 1) ``(best, via, second)``: level
    0 from the legs into B, then one :func:`_level` per round until a level repeats (at most
    ``rounds``); column ``levels`` is the last level, the columns after the levels found
    repeat it."""
    n = indptr.size - 1
    out_b, out_s = np.empty((n, levels + 1)), np.empty((n, levels + 1))
    out_v = np.empty((n, levels + 1), np.int64)
    cb, cs, cv = np.empty(n), np.empty(n), np.empty(n, np.int64)
    nb, ns, nv = np.empty(n), np.empty(n), np.empty(n, np.int64)
    _level(indptr, dst, g, base, same, to_b, dest, True, nb, nv, ns, cb, cv, cs)
    found = 1
    if levels > 0:
        out_b[:, 0], out_v[:, 0], out_s[:, 0] = cb, cv, cs
    for _ in range(rounds):
        if not _level(indptr, dst, g, base, same, to_b, dest, False, cb, cv, cs, nb, nv, ns):
            break
        cb, nb, cs, ns, cv, nv = nb, cb, ns, cs, nv, cv
        if found < levels:
            out_b[:, found], out_v[:, found], out_s[:, found] = cb, cv, cs
        found += 1
    for c in range(min(found, levels), levels + 1):
        out_b[:, c], out_v[:, c], out_s[:, c] = cb, cv, cs
    return out_b, out_v, out_s
