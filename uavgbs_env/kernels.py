"""Compiled form of the env core's candidate kernel (numba, an optional dependency).

:func:`candidates` computes, per slot, what :meth:`uavgbs_env.observe.Observer._observe`'s
numpy path computes for the candidates (the mask scatter, the feasible legs' feature rows,
the stations-to-go and length planes, the relaxed ranking, the cut to K) in one call, with
the same float32 operations in the same order, so the two paths are bit for bit equal
(``tests/test_vector_env.py`` checks it). The one step left to numpy is the signed log2
scale of planes 25 and 29 (:func:`uavgbs_env.features._length_planes`): numpy's SIMD
``log2`` and libm's differ in the last bit, so the kernel leaves ``1e4 (est - best)`` there.

Without numba (or with ``UAVGBS_NUMBA=0``) the core runs its numpy path.
"""

from __future__ import annotations

import os

import numpy as np

try:  # pragma: no cover - which branch runs depends on the installation
    import numba
except ImportError:  # pragma: no cover
    numba = None  # type: ignore[assignment]

AVAILABLE = numba is not None
ENABLED = AVAILABLE and os.environ.get("UAVGBS_NUMBA", "1") != "0"

_ONE = np.float32(1.0)
_E4 = np.float32(1e4)
_CAP_LEN = np.float32(4.0)
_CAP_EXCESS = np.float32(10.0)
_BOUND = np.float32(1000.0)
_INF = np.float32(np.inf)


def _njit(f):
    return numba.njit(cache=True, nogil=True)(f) if numba is not None else f


@_njit
def _counts(thr, via, k, node, prev, e, levels):
    """:func:`leggraph.to_go_counts` of :func:`leggraph.gather_to_go` for one leg."""
    best, second, back = thr[k, node], thr[k + 1, node], via[k // 2, node]
    n_go = 0
    for lv in range(levels):
        t = second[lv] if back[lv] == prev else best[lv]
        n_go += t < e
    t = second[levels] if back[levels] == prev else best[levels]
    dead = e > t
    return (levels if dead else n_go), dead


@_njit
def _bin(x, grid):
    """:func:`leggraph.length_bins` of one float32 product."""
    b = np.floor(x)
    if b < 0:
        return 0
    if b > grid - 1:
        return grid - 1
    return int(b)


@_njit
def _before(rows, a, b, failures):
    """Whether leg row ``a`` ranks strictly before ``b`` in the relaxed order
    (:func:`uavgbs_env.features.relaxed_keys`, most significant key first)."""
    ka, kb = _ONE - rows[a, 7], _ONE - rows[b, 7]
    if ka != kb:
        return ka < kb
    if failures and rows[a, 28] != rows[b, 28]:
        return rows[a, 28] < rows[b, 28]
    for f in (23, 21, 24):
        if rows[a, f] != rows[b, f]:
            return rows[a, f] < rows[b, f]
    return False


@_njit
def candidates(feas, cur, err32, base, pool, T, LF, nodef, thr, via, len_t, rob, pool32, cfg,
               cand, cm, cf, outi, outf, mask, col, prev, lg):
    """See the module docstring. ``cfg``: (relaxed, failures, to_go, levels, length grid,
    robust grid); outputs ``cand, cm, cf`` (zeroed by the caller), ``outi`` (fewest, number
    feasible), ``outf`` (best relaxed length, best robust length) per slot; ``mask``/``col``
    are the (N, n) mask and columns, ``prev`` (N, D) last step's feasible targets (-1 pad);
    ``lg`` (N, K, 2): ``1 + |x|`` of the raw planes 25 and 29 (ones elsewhere), for
    :func:`log_scale`."""
    N, D = feas.shape
    K = cand.shape[1]
    F = cf.shape[2]
    relaxed, failures, to_go = cfg[0] != 0, cfg[1] != 0, cfg[2] != 0
    levels, lgrid, rgrid = cfg[3], cfg[4], cfg[5]
    cap = pool32[3, 0]
    rows = np.zeros((D, F), np.float32)
    tgts = np.zeros(D, np.int64)
    ngo = np.zeros(D, np.int64)
    est = np.zeros(D, np.float32)
    estr = np.zeros(D, np.float32)
    order = np.zeros(D, np.int64)
    for e in range(N):
        for q in range(D):
            t = prev[e, q]
            if t < 0:
                break
            mask[e, t] = False
            prev[e, q] = -1
        fi = base[e] + cur[e]
        pl = pool[e]
        loab, scale, clip = pool32[0, pl], pool32[1, pl], pool32[2, pl] != 0
        ve, he = err32[0, e], err32[1, e]
        m = 0
        nf = 0
        for c in range(D):
            if not feas[e, c]:
                continue
            t = T[fi, c]
            mask[e, t] = True
            col[e, t] = c
            prev[e, nf] = t
            nf += 1
            if m >= K and not relaxed:
                continue
            row = rows[m]
            leg = fi * D + c
            for f in range(F):
                row[f] = LF[leg, f]
            node = base[e] + t
            g = row[10]
            av = ve + g
            ah = he + g
            row[10] = av * nodef[0, node]
            row[11] = ah * nodef[1, node]
            row[12] = nodef[2, node] - av
            row[13] = nodef[3, node] - ah
            row[14] = av * nodef[4, node]
            row[15] = ah * nodef[5, node]
            row[16] = nodef[8, node] - max(row[14], row[15])
            row[17] = min(av, cap) * nodef[6, node] + min(ah, cap) * nodef[7, node]
            tgts[m] = t
            if to_go:
                ea = max(row[14], row[15])
                ngo[m], dead = _counts(thr, via, 0, node, cur[e], ea, levels)
                row[21] = np.float32(ngo[m]) * scale
                row[23] = np.float32(1.0) if dead else np.float32(0.0)
                est[m] = len_t[node, _bin(ea * nodef[9, node], lgrid)] + row[3] * loab
                s_go, s_dead = _counts(thr, via, 2, node, cur[e], ea, levels)
                row[26] = np.float32(s_go) * scale
                row[27] = np.float32(1.0) if s_dead else np.float32(0.0)
                if failures:
                    rb = _bin(ea * nodef[10, node], rgrid)
                    fr, sr, pr = rob[0, node, rb], rob[1, node, rb], nodef[11, node]
                    x = pr * sr + (_ONE - pr) * fr if pr > 0 else fr
                    estr[m] = (_INF if dead else x) + row[3] * loab
            m += 1
        outi[1, e] = nf
        fewest = levels + 1
        best = _INF
        best_r = _INF
        if to_go:
            for q in range(m):
                fewest = min(fewest, ngo[q])
            for q in range(m):
                if ngo[q] == fewest:
                    best = min(best, est[q])
                best_r = min(best_r, estr[q])
            for q in range(m):
                row = rows[q]
                row[22] = np.float32(min(max(ngo[q] - fewest, 0), 4))
                row[24] = min(est[q], _CAP_LEN)
                row[25] = (est[q] - best) * _E4
                if failures:
                    row[28] = min(estr[q], _CAP_LEN)
                    row[29] = (estr[q] - best_r) * _E4
                else:
                    row[28] = np.float32(0.0)
                    row[29] = np.float32(0.0)
        outi[0, e] = 0 if fewest == levels + 1 else fewest
        outf[0, e] = best
        outf[1, e] = best_r
        if clip:  # planes 25 and 29 are raw here; the log scale keeps them within +-10
            for q in range(m):
                for f in range(F):
                    if f != 25 and f != 29:
                        rows[q, f] = min(max(rows[q, f], -_BOUND), _BOUND)
        for q in range(m):
            order[q] = q
        if relaxed:  # np.lexsort(relaxed_keys(...)): a stable insertion sort on the same keys
            for q in range(1, m):
                o = order[q]
                p = q
                while p > 0 and _before(rows, o, order[p - 1], failures):
                    order[p] = order[p - 1]
                    p -= 1
                order[p] = o
        for q in range(min(m, K)):
            o = order[q]
            cand[e, q] = tgts[o]
            cm[e, q] = 1
            for f in range(F):
                cf[e, q, f] = rows[o, f]
            lg[e, q, 0] = abs(rows[o, 25]) + _ONE
            lg[e, q, 1] = abs(rows[o, 29]) + _ONE


@_njit
def log_scale(cf, lg):
    """Planes 25 and 29 of ``cf`` from ``lg = log2(1 + |x|)`` (numpy's ``log2``, see the module
    docstring) and the raw ``x`` in ``cf``: :func:`uavgbs_env.features._length_planes`'s
    ``sign(x) log2(1 + |x|)``, non-finite -> the cap, clipped to +-cap."""
    N, K = lg.shape[0], lg.shape[1]
    for e in range(N):
        for q in range(K):
            for k in range(2):
                f = 25 + 4 * k
                y = np.float32(np.copysign(lg[e, q, k], cf[e, q, f]))
                if not np.isfinite(y):
                    y = _CAP_EXCESS
                cf[e, q, f] = min(max(y, -_CAP_EXCESS), _CAP_EXCESS)


@_njit
def global_features(ve, he, fi, pool, steps, count, length, last_failed, n_feas, dist_b, b_reach, per_pool,
                    consts, max_steps, K, out):
    """:meth:`uavgbs_env.observe.Observer._global` (float64, cast once): ``per_pool`` (3, P):
    legs needed, |AB| and the clip flag; ``consts`` the six limits / E (alpha1, alpha2, beta1,
    beta2, theta, theta), ``p`` (1 without failures) and cap / E."""
    for e in range(ve.size):
        v, h, pl = ve[e], he[e], pool[e]
        g = (v, h, dist_b[fi[e]], b_reach[fi[e]] - max(v, h), steps[e] / max_steps, count[e] / per_pool[0, pl],
             length[e] / per_pool[1, pl], min(n_feas[e], K) / K, 1.0 if n_feas[e] > K else 0.0,
             consts[0] - v, consts[1] - h, consts[2] - v, consts[3] - h, consts[4] - v, consts[5] - h,
             consts[6], consts[7], 1.0 if last_failed[e] else 0.0)
        clip = per_pool[2, pl] != 0
        for k in range(18):
            x = np.float32(g[k])
            out[e, k] = min(max(x, -_BOUND), _BOUND) if clip else x


@_njit
def move(e, j, fj, failed, col, Gr, Dm, base, cur, v, h, length, steps, visited, last_failed, count, corr_axis,
         cap, is_station, dist_b, length_w, ab, pool, weights, v_axis, h_axis, r_out):
    """:meth:`uavgbs_env.core.EnvCore._move`'s arithmetic for the slots ``e`` flying to ``j``
    (``fj``: flat node indices; ``failed``: drawn by the caller): rule 1, the correction
    (:meth:`Rules.correct_batch`), the counters and the reward so far into ``r_out``.
    ``weights``: (station, shaping, success)."""
    D = Gr.shape[1]
    for q in range(e.size):
        s, t, ft = e[q], j[q], fj[q]
        row = base[s] + cur[s]
        leg_c = col[s, t]
        g, d = Gr[row, leg_c], Dm[row, leg_c]
        va, ha = v[s] + g, h[s] + g
        ax = corr_axis[ft]
        if ax == v_axis:
            va = min(va, cap) if failed[q] else 0.0
        elif ax == h_axis:
            ha = min(ha, cap) if failed[q] else 0.0
        v[s], h[s] = va, ha
        length[s] += d
        steps[s] += 1
        cur[s] = t
        visited[s, t] = True
        last_failed[s] = failed[q]
        pl = pool[s]
        r = -length_w[pl] * d
        if is_station[ft]:
            count[s] += 1
            r = r - weights[0]
        if weights[1] != 0.0:
            r = r + weights[1] * (dist_b[row] - dist_b[ft]) / ab[pl]
        r_out[q] = r
    return D


@_njit
def feasible(GL, TV, visited, base, cur, v, h, idx, dest, clear_dest, feas):
    """:meth:`uavgbs_env.core.EnvCore._update_feasible` for the slots ``idx``: the exact
    comparison of :func:`rules.leg_ok_gathered` (``g <= min(lim_v - v, lim_h - h)``) and
    rule 5 through ``visited`` (padding legs point at A, always visited)."""
    D = feas.shape[1]
    for e in idx:
        row = base[e] + cur[e]
        at_dest = clear_dest and cur[e] == dest
        for c in range(D):
            ok = GL[row, 0, c] <= min(GL[row, 1, c] - v[e], GL[row, 2, c] - h[e])
            feas[e, c] = ok and not visited[e, TV[row, c]] and not at_dest


@_njit
def finish(e, r, at_b, feas, steps, max_steps, penalty, per_step_left, success, reason, done, rewards, term,
           trunc):
    """:meth:`uavgbs_env.core.EnvCore._finish`: dead ends (no feasible leg, not at B) pay the
    failure cost, ``max_steps`` truncates; the exclusive reason codes 1, 2, 4."""
    for q in range(e.size):
        s = e[q]
        dead = not at_b[q]
        if dead:
            for c in range(feas.shape[1]):
                if feas[s, c]:
                    dead = False
                    break
        x = r[q]
        if dead:
            x = x - (penalty + per_step_left * float(max(max_steps - steps[s], 0)))
        maxed = steps[s] >= max_steps and not at_b[q] and not dead
        success[s] = at_b[q]
        reason[s] = (1 if at_b[q] else 0) + (2 if dead else 0) + (4 if maxed else 0)
        rewards[s] = x
        term[s] = at_b[q] or dead
        trunc[s] = maxed
        done[s] = at_b[q] or dead or maxed
