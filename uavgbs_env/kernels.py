"""Compiled form of the env core's step and observation (numba, an optional dependency).

:func:`step` does, in one call, what the core's numpy path does in a step for every slot
(:meth:`EnvCore._move`, ``_update_feasible``, ``_finish``), then :func:`observe`: the mask
scatter, the candidates' feature rows, the stations-to-go and length planes, the relaxed
ranking, the cut to K and the global features (``Observer._observe``), with the same
float64 / float32 operations in the same order, so the two paths are bit for bit equal
(``tests/test_vector_env.py`` checks it). Left to numpy: the log2 of planes 25 and 29
(:func:`uavgbs_env.features._length_planes`; numpy's SIMD ``log2`` and libm's differ in the
last bit): the kernel leaves ``1 + |x|``, :func:`log_scale` finishes. Without numba (or with
``UAVGBS_NUMBA=0``) the core runs its numpy path.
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
_ZERO = np.float32(0.0)
_E4 = np.float32(1e4)
_CAP_LEN = np.float32(4.0)
_CAP_EXCESS = np.float32(10.0)
_BOUND = np.float32(1000.0)
_INF = np.float32(np.inf)


def _njit(f):
    return numba.njit(cache=True, nogil=True)(f) if numba is not None else f


def _njit_inline(f):  # the array views below: inlined, first-use compile of the kernels 33 -> 24 CPU s
    return numba.njit(cache=True, nogil=True, inline="always")(f) if numba is not None else f


# The kernels' arrays, each in one of two byte buffers (:func:`arena`; numba unboxes every array
# argument on each call, ~0.1 us each and more inside tuples: at N = 1 that was most of a step):
# (attribute of EnvCore, dtype, ndim), in the order :func:`_state` and :func:`_tables` read them.
_B, _I8, _I32, _I64, _F32, _F64 = np.bool_, np.int8, np.int32, np.int64, np.float32, np.float64
STATE = (("_cur", _I64, 1), ("_v", _F64, 1), ("_h", _F64, 1), ("_length", _F64, 1), ("_count", _I64, 1),
         ("_steps", _I64, 1), ("_last_failed", _B, 1), ("_visited", _B, 2), ("_feas", _B, 2), ("_mask", _B, 2),
         ("_prev", _I64, 2), ("_done", _B, 1), ("_success", _B, 1), ("_reason", _I8, 1), ("_last_invalid", _I64, 1), ("_dbuf", _F64, 2), ("_dptr", _I64, 1), ("_crn", _F64, 2), ("_crn_on", _B, 1),
         ("_need", _B, 1), ("_rew", _F64, 1), ("_term", _B, 1), ("_trunc", _B, 1), ("_fl", _I8, 1),
         ("_mid", _I64, 1), ("_cand_trunc", _B, 1), ("_lg", _F32, 3), ("_outi", _I64, 2), ("_outf", _F32, 2),
         ("_krows", _F32, 2), ("_kest", _F32, 2), ("_kint", _I64, 2), ("_kbits", _F32, 1))  # observe()'s scratch
TABLES = (("_GL", _F64, 3), ("_TV", _I64, 2), ("_T", _I64, 2), ("_LF", _F32, 2), ("_nodef", _F32, 2),
          ("_thr", _F32, 3), ("_via", _I32, 3), ("_len_t", _F32, 2), ("_rob", _F32, 3), ("_pool32", _F32, 2),
          ("_node64", _F64, 2), ("_pool64", _F64, 2), ("_gconst", _F64, 1), ("_base", _I64, 1), ("_pool", _I64, 1),
          ("_Dm", _F64, 2), ("_length_w", _F64, 1), ("_pos01", _F32, 2), ("_ids", _I64, 2), ("_kcfg", _I64, 1),
          ("_kcfgf", _F64, 1))
# the observations of S steps (S, N, ...): candidates, their mask and features, global, position, errors
OBS = (("cand", _I64, 3), ("cm", _I8, 3), ("cf", _F32, 4), ("glob", _F32, 3), ("pos", _F32, 3), ("err", _F32, 3))


def arena(layout: tuple, specs: dict) -> tuple[tuple[np.ndarray, np.ndarray], dict[str, np.ndarray]]:
    """One zeroed byte buffer holding the arrays ``specs`` (name: (shape, fill)) of ``layout``
    (:data:`STATE`, :data:`TABLES` or :data:`OBS`, every name, in order), each 64-byte aligned:
    ``((buffer, lay), views)``, ``lay`` (k, 6): byte offset, bytes, shape (padded with 1). The views are
    the arrays (``EnvCore`` keeps them as attributes and writes them in place)."""
    lay = np.ones((len(layout), 6), np.int64)
    off = 0
    for k, (name, dt, nd) in enumerate(layout):
        shape = specs[name][0]
        assert len(shape) == nd, name
        lay[k, :2] = off, int(np.prod(shape)) * np.dtype(dt).itemsize
        lay[k, 2:2 + nd] = shape
        off += -(-int(lay[k, 1]) // 64) * 64
    buf = np.zeros(max(off, 64), np.uint8)
    views = {}
    for k, (name, dt, _) in enumerate(layout):
        v = views[name] = buf[lay[k, 0]:lay[k, 0] + lay[k, 1]].view(dt).reshape(specs[name][0])
        if specs[name][1]:
            v[...] = specs[name][1]
    return (buf, lay), views


if numba is not None:  # pragma: no branch
    from numba.core import cgutils, types
    from numba.extending import intrinsic

    @intrinsic
    def _ptr(typingctx, addr):
        """An address (int) as a pointer, for ``numba.carray``: a view that costs nothing (a
        sliced, viewed and reshaped buffer costs ~0.1 us per array, most of a small step)."""
        def codegen(context, builder, sig, args):
            return builder.inttoptr(args[0], cgutils.voidptr_t)
        return types.voidptr(addr), codegen


@_njit_inline
def _v1(p, lay, k, dt):
    return numba.carray(_ptr(p + lay[k, 0]), lay[k, 2], dt)


@_njit_inline
def _v2(p, lay, k, dt):
    return numba.carray(_ptr(p + lay[k, 0]), (lay[k, 2], lay[k, 3]), dt)


@_njit_inline
def _v3(p, lay, k, dt):
    return numba.carray(_ptr(p + lay[k, 0]), (lay[k, 2], lay[k, 3], lay[k, 4]), dt)


@_njit_inline
def _v4(p, lay, k, dt):
    return numba.carray(_ptr(p + lay[k, 0]), (lay[k, 2], lay[k, 3], lay[k, 4], lay[k, 5]), dt)


@_njit
def _obs(buf, lay, k):
    """Step ``k``'s arrays of :data:`OBS`."""
    b = buf.ctypes.data
    return (_v3(b, lay, 0, _I64)[k], _v3(b, lay, 1, _I8)[k], _v4(b, lay, 2, _F32)[k], _v3(b, lay, 3, _F32)[k],
            _v3(b, lay, 4, _F32)[k], _v3(b, lay, 5, _F32)[k])


@_njit
def _state(buf, lay):
    """The views of :data:`STATE` (the same order; ``buf`` is alive for the whole call)."""
    b = buf.ctypes.data
    return (_v1(b, lay, 0, _I64), _v1(b, lay, 1, _F64), _v1(b, lay, 2, _F64), _v1(b, lay, 3, _F64),
            _v1(b, lay, 4, _I64), _v1(b, lay, 5, _I64), _v1(b, lay, 6, _B), _v2(b, lay, 7, _B), _v2(b, lay, 8, _B),
            _v2(b, lay, 9, _B), _v2(b, lay, 10, _I64), _v1(b, lay, 11, _B), _v1(b, lay, 12, _B),
            _v1(b, lay, 13, _I8), _v1(b, lay, 14, _I64), _v2(b, lay, 15, _F64), _v1(b, lay, 16, _I64),
            _v2(b, lay, 17, _F64), _v1(b, lay, 18, _B), _v1(b, lay, 19, _B), _v1(b, lay, 20, _F64),
            _v1(b, lay, 21, _B), _v1(b, lay, 22, _B), _v1(b, lay, 23, _I8), _v1(b, lay, 24, _I64),
            _v1(b, lay, 25, _B), _v3(b, lay, 26, _F32), _v2(b, lay, 27, _I64), _v2(b, lay, 28, _F32),
            _v2(b, lay, 29, _F32), _v2(b, lay, 30, _F32), _v2(b, lay, 31, _I64), _v1(b, lay, 32, _F32))


@_njit
def _tables(buf, lay):
    """The views of :data:`TABLES` (the same order)."""
    b = buf.ctypes.data
    return (_v3(b, lay, 0, _F64), _v2(b, lay, 1, _I64), _v2(b, lay, 2, _I64), _v2(b, lay, 3, _F32),
            _v2(b, lay, 4, _F32), _v3(b, lay, 5, _F32), _v3(b, lay, 6, _I32), _v2(b, lay, 7, _F32),
            _v3(b, lay, 8, _F32), _v2(b, lay, 9, _F32), _v2(b, lay, 10, _F64), _v2(b, lay, 11, _F64),
            _v1(b, lay, 12, _F64), _v1(b, lay, 13, _I64), _v1(b, lay, 14, _I64), _v2(b, lay, 15, _F64),
            _v1(b, lay, 16, _F64), _v2(b, lay, 17, _F32), _v2(b, lay, 18, _I64), _v1(b, lay, 19, _I64),
            _v1(b, lay, 20, _F64))


@_njit
def _counts(thr, via, k, node, prev, e, levels):
    """:func:`leggraph.to_go_counts` of :func:`leggraph.gather_to_go` for one leg: a leg's
    thresholds grow with the level (``LegGraph.to_go_tables``; tests/test_to_go.py checks every
    leg's), so the count of those below ``e`` is the first level at or above it."""
    t, back = thr[node], via[node, :, k // 2]  # (levels + 1, 4): best, second (plain), the same (safe)
    if e > (t[levels, k + 1] if back[levels] == prev else t[levels, k]):
        return levels, True
    n_go = 0
    while n_go < levels and (t[n_go, k + 1] if back[n_go] == prev else t[n_go, k]) < e:
        n_go += 1
    return n_go, False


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
def _feasible(e, GL, TV, visited, base, cur, v, h, dest, clear_dest, feas):
    """``EnvCore._update_feasible`` for slot ``e``: the exact comparison of
    :func:`rules.leg_ok_gathered` (``g <= min(lim_v - v, lim_h - h)``) and rule 5 through
    ``visited`` (padding legs point at A, always visited)."""
    row = base[e] + cur[e]
    at_dest = clear_dest and cur[e] == dest
    for c in range(feas.shape[1]):
        ok = GL[row, 0, c] <= min(GL[row, 1, c] - v[e], GL[row, 2, c] - h[e])
        feas[e, c] = ok and not visited[e, TV[row, c]] and not at_dest


@_njit
def _slot(e, st, tab, cfg, out):
    """The candidates and global features of slot ``e`` (see the module docstring)."""
    cur, v, h, length, count, steps, last_failed, visited, feas, mask, prev = st[:11]
    T, LF, nodef, thr, via, len_t, rob, pool32, node64, pool64, gconst, base, pool = tab[2:15]
    cand, cm, cf, lg, glob, pos, err, outi, outf = out
    rows, (est, estr), (tgts, ngo, order, key0, key1), bits = st[29], st[30], st[31], st[32]
    D = feas.shape[1]
    K = cand.shape[1]
    F = cf.shape[2]
    relaxed, failures, to_go = cfg[0] != 0, cfg[1] != 0, cfg[2] != 0
    levels, lgrid, rgrid, max_steps = cfg[3], cfg[4], cfg[5], cfg[7]
    E = gconst[8]
    cap = pool32[3, 0]
    for q in range(D):
        t = prev[e, q]
        if t < 0:
            break
        mask[e, t] = False
        prev[e, q] = -1
    fi = base[e] + cur[e]
    pl = pool[e]
    loab, scale, clip = pool32[0, pl], pool32[1, pl], pool32[2, pl] != 0
    ve64, he64 = v[e] / E, h[e] / E
    ve, he = np.float32(ve64), np.float32(he64)
    m = 0
    nf = 0
    for c in range(D):
        if not feas[e, c]:
            continue
        t = T[fi, c]
        mask[e, t] = True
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
        row[10] = av * nodef[node, 0]
        row[11] = ah * nodef[node, 1]
        row[12] = nodef[node, 2] - av
        row[13] = nodef[node, 3] - ah
        row[14] = av * nodef[node, 4]
        row[15] = ah * nodef[node, 5]
        row[16] = nodef[node, 8] - max(row[14], row[15])
        row[17] = min(av, cap) * nodef[node, 6] + min(ah, cap) * nodef[node, 7]
        tgts[m] = t
        if to_go:
            ea = max(row[14], row[15])
            ngo[m], dead = _counts(thr, via, 0, node, cur[e], ea, levels)
            row[21] = np.float32(ngo[m]) * scale
            row[23] = np.float32(1.0) if dead else np.float32(0.0)
            est[m] = len_t[node, _bin(ea * nodef[node, 9], lgrid)] + row[3] * loab
            s_go, s_dead = _counts(thr, via, 2, node, cur[e], ea, levels)
            row[26] = np.float32(s_go) * scale
            row[27] = np.float32(1.0) if s_dead else np.float32(0.0)
            if failures:
                rb = _bin(ea * nodef[node, 10], rgrid)
                fr, sr, pr = rob[node, rb, 0], rob[node, rb, 1], nodef[node, 11]
                x = pr * sr + (_ONE - pr) * fr if pr > 0 else fr
                estr[m] = (_INF if dead else x) + row[3] * loab
        m += 1
    outi[1, e] = nf
    st[25][e] = nf > K  # candidates_truncated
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
            row[28] = min(estr[q], _CAP_LEN) if failures else _ZERO
            row[29] = (estr[q] - best_r) * _E4 if failures else _ZERO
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
    if relaxed:  # np.lexsort(relaxed_keys(...)) cut to K: a stable insertion into the best K on the same
        ib = bits.view(np.int32)  # keys, most significant first, in two ints (keys >= +0: their bits order as they do)
        n = 0
        for q in range(m):
            bits[0], bits[1], bits[2] = rows[q, 28] + _ZERO, rows[q, 21] + _ZERO, rows[q, 24] + _ZERO
            k0 = key0[q] = ((0 if rows[q, 7] == _ONE else 1 << 62) + ((np.int64(ib[0]) << 1) if failures else 0)
                            + (1 if rows[q, 23] != 0 else 0))  # B first, [robust_length], dead_end
            k1 = key1[q] = (np.int64(ib[1]) << 31) + ib[2]  # to_go, to_go_length
            p = min(n, K - 1)  # p < n: the best K are in; this one goes in only before the last, which drops out
            if p < n and not (k0 < key0[order[p]] or (k0 == key0[order[p]] and k1 < key1[order[p]])):
                continue
            n = min(n + 1, K)
            while p > 0 and (k0 < key0[order[p - 1]] or (k0 == key0[order[p - 1]] and k1 < key1[order[p - 1]])):
                order[p] = order[p - 1]
                p -= 1
            order[p] = q
    for q in range(min(m, K)):
        o = order[q]
        cand[e, q] = tgts[o]
        cm[e, q] = 1
        for f in range(F):
            cf[e, q, f] = rows[o, f]
        lg[e, q, 0] = abs(rows[o, 25]) + _ONE
        lg[e, q, 1] = abs(rows[o, 29]) + _ONE
    for q in range(min(m, K), K):  # the empty places (the pools are reused: core._obs_buffers)
        cand[e, q] = cm[e, q] = 0
        cf[e, q, :] = _ZERO
        lg[e, q, 0] = lg[e, q, 1] = _ONE
    # the global features (Observer._global: float64, cast once)
    for k in range(3):
        pos[e, k] = tab[17][fi, k]
    err[e, 0], err[e, 1] = ve, he
    gclip = pool64[2, pl] != 0
    g = (ve64, he64, node64[0, fi], node64[1, fi] - max(ve64, he64), steps[e] / max_steps,
         count[e] / pool64[0, pl], length[e] / pool64[1, pl], min(nf, K) / K, 1.0 if nf > K else 0.0,
         gconst[0] - ve64, gconst[1] - he64, gconst[2] - ve64, gconst[3] - he64, gconst[4] - ve64,
         gconst[5] - he64, gconst[6], gconst[7], 1.0 if last_failed[e] else 0.0)
    for k in range(18):
        x = np.float32(g[k])
        glob[e, k] = min(max(x, -_BOUND), _BOUND) if gclip else x


@_njit
def _observe(st, tab, obs):
    cand, cm, cf, glob, pos, err = obs
    out = (cand, cm, cf, st[26], glob, pos, err, st[27], st[28])
    for e in range(st[0].size):
        _slot(e, st, tab, tab[19], out)


@_njit
def observe(sb, sl, tb, tl, ob, ol, k):
    """The observation of every slot (their feasibility is up to date): the candidates,
    their mask and features, the global features, the position and the errors (N, ...) into
    step ``k`` of the :data:`OBS` buffer ``ob``, the log planes, the truncation flags and the
    to-go summaries into the state's ``_lg``, ``_cand_trunc``, ``_outi`` and ``_outf``."""
    _observe(_state(sb, sl), _tables(tb, tl), _obs(ob, ol, k))


@_njit
def step(act, j, sb, sl, tb, tl, ob, ol, k):
    """One step of the slots ``act`` to the nodes ``j`` (in range, live), then the feasibility
    and the observation of every slot (:func:`observe`). Writes the state's ``_rew``, ``_term``,
    ``_trunc`` (every slot) and, per moving slot ``q``, ``_fl`` (1 failed, 0 held, -1 an invalid
    action, ``"terminate"``'s) and ``_mid`` (the node id flown to, -1 if invalid). Returns -1
    (nothing changed) when a slot must draw a failure from an empty buffer (``_need`` marks
    them: refill and call again), else 1 if a correction failed + 2 if an action was invalid."""
    st, tab = _state(sb, sl), _tables(tb, tl)
    cur, v, h, length, count, steps, last_failed, visited, feas, mask, prev = st[:11]
    done, success, reason, last_invalid, buf, ptr, crn, crn_on, need, rewards, term, trunc, failed, mid = st[11:25]
    GL, TV, T, LF, nodef, thr, via, len_t, rob, pool32, node64, pool64, gconst, base, pool, Dm, length_w = tab[:17]
    ids, cfg, cfgf = tab[18], tab[19], tab[20]
    failures, dest, max_steps, v_axis, h_axis = cfg[1] != 0, cfg[6], cfg[7], cfg[8], cfg[9]
    capf, w_station, w_shaping, w_success, penalty, per_left = cfgf[0], cfgf[1], cfgf[2], cfgf[3], cfgf[4], cfgf[5]
    M = act.size
    short = 0
    for q in range(M):
        s, t = act[q], j[q]
        if not mask[s, t]:
            continue
        ft = base[s] + t
        if failures and node64[7, ft] != 0 and not crn_on[s] and ptr[s] >= buf.shape[1]:
            need[s] = True
            short += 1
    if short:
        return -1
    rewards[:] = 0.0
    term[:] = False
    trunc[:] = False
    rc = 0
    for q in range(M):
        s, t = act[q], j[q]
        if not mask[s, t]:  # invalid ("terminate"): the failure penalty, the state kept
            steps[s] += 1
            done[s], reason[s], last_invalid[s], term[s] = True, 8, t, True
            rewards[s] = -(penalty + per_left * float(max(max_steps - steps[s], 0)))
            failed[q] = mid[q] = -1
            rc |= 2
            continue
        ft = base[s] + t
        fl = False
        if failures and node64[7, ft] != 0:  # Rules.draw_failure: a uniform only where it can fail
            if crn_on[s]:
                u = crn[s, t]
            else:
                u = buf[s, ptr[s]]
                ptr[s] += 1
            fl = node64[5, ft] != 0 and u >= node64[6, ft]
        failed[q] = fl
        mid[q] = ids[pool[s], t]
        if fl:
            rc |= 1
        row = base[s] + cur[s]
        c = 0
        while T[row, c] != t:  # the leg to t (t is feasible: it is there)
            c += 1
        g, d = GL[row, 0, c], Dm[row, c]
        va, ha = v[s] + g, h[s] + g
        ax = node64[4, ft]  # Rules.correct_batch
        if ax == v_axis:
            va = min(va, capf) if fl else 0.0
        elif ax == h_axis:
            ha = min(ha, capf) if fl else 0.0
        v[s], h[s], cur[s], visited[s, t], last_failed[s] = va, ha, t, True, fl
        length[s] += d
        steps[s] += 1
        pl = pool[s]
        r = -length_w[pl] * d
        if node64[3, ft] != 0:  # a station
            count[s] += 1
            r = r - w_station
        if w_shaping != 0.0:
            r = r + w_shaping * (node64[2, row] - node64[2, ft]) / pool64[1, pl]
        if t == dest:
            r = r + w_success
        rewards[s] = r
    for e in range(cur.size):
        _feasible(e, GL, TV, visited, base, cur, v, h, dest, True, feas)
    for q in range(M):  # EnvCore._finish: dead ends pay the failure cost, max_steps truncates
        s, t = act[q], j[q]
        if not mask[s, t]:  # the mask is scattered anew only by observe() below
            continue
        at_b = t == dest
        dead = not at_b
        if dead:
            for c in range(feas.shape[1]):
                if feas[s, c]:
                    dead = False
                    break
        if dead:
            rewards[s] -= penalty + per_left * float(max(max_steps - steps[s], 0))
        maxed = steps[s] >= max_steps and not at_b and not dead
        success[s], term[s], trunc[s], done[s] = at_b, at_b or dead, maxed, at_b or dead or maxed
        reason[s] = (1 if at_b else 0) + (2 if dead else 0) + (4 if maxed else 0)
    _observe(st, tab, _obs(ob, ol, k))
    return rc


@_njit
def feasible(idx, sb, sl, tb, tl):
    """``EnvCore._update_feasible`` for the slots ``idx`` (no B check: after a reset)."""
    st, tab = _state(sb, sl), _tables(tb, tl)
    for e in idx:
        _feasible(e, tab[0], tab[1], st[7], tab[13], st[0], st[1], st[2], tab[19][6], False, st[8])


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
