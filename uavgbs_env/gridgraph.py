"""Compiled form of the leg graph's error-grid relaxations (numba, optional, as
:mod:`uavgbs_env.kernels`): :func:`reversed_edges` builds the reversed state graph of
:meth:`uavgbs_env.leggraph.LegGraph._grid_legs` straight into CSR arrays, and
:func:`success_min` is :meth:`~uavgbs_env.leggraph.LegGraph.robust_length_to_go`'s pass for
``after_success``, each one loop over the legs and grid points with the same float64
operations as the numpy path (so the Dijkstra runs on the same edges with the same weights
and every table is bit for bit the same: ``tests/test_to_go.py`` checks it). The numpy path
materialises several (legs, grid) arrays per table, which was most of a new instance's cost
in ``train.py --distribution`` (``benchmarks/results/mixture_speed.md``).

:data:`ENABLED` follows :data:`uavgbs_env.kernels.ENABLED` (numba installed and
``UAVGBS_NUMBA`` not 0).
"""

from __future__ import annotations

import numpy as np

from .kernels import ENABLED, numba

__all__ = ["ENABLED", "reversed_edges", "success_min"]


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
