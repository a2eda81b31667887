"""The exact closed-loop search of :mod:`baselines.adaptive`: the state values, the
relaxed-reachability prune and the memoised search over error states."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from uavgbs_env.instance import Instance
from uavgbs_env.probability import EPS_P
from uavgbs_env.rules import H_AXIS, V_AXIS

EPS_L = 1e-6  # metres: lengths closer than this are a tie
MARGIN = 1e-7  # slack on the relaxed-reachability prune, so rounding never cuts a feasible state
INF = math.inf


class _Timeout(Exception):
    pass


class _Entry:
    """The optimal value of one state ``(node, v, h, r, mask)`` and the first move of an optimal
    policy there. ``seg`` is the deterministic path flown before the next revealed outcome
    (node indices, ending at B or at a problem station), ``()`` = abort. ``succ``/``fail`` are
    the entries of the two outcomes at the problem station ending ``seg``. The value and the
    policy hold for every state ``(v', h')`` with ``v <= v' <= v + sv`` and ``h <= h' <= h + sh``."""

    __slots__ = ("P", "L", "LS", "v", "h", "seg", "succ", "fail", "sv", "sh")

    def __init__(self, P, L, LS, v, h, seg=(), succ=None, fail=None, sv=INF, sh=INF):
        self.P, self.L, self.LS = P, L, LS
        self.v, self.h = v, h
        self.seg, self.succ, self.fail = seg, succ, fail
        self.sv, self.sh = sv, sh


def _better(P, L, inc: _Entry) -> bool:
    if P > inc.P + EPS_P:
        return True
    return P >= inc.P - EPS_P and L < inc.L - EPS_L


class _Reach:
    """Relaxed deterministic reachability tables of one instance (shared by the DSSR rounds).

    ``table(rest)[q]`` is the largest error on the axis station ``q`` does not correct, right
    after a successful correction at ``q``, from which B is reachable with at most ``rest``
    more stations when every correction succeeds and revisits are allowed (-inf: none).
    ``table(rest, safe=True)``: the same through stations that cannot fail only. Built by a
    backward recursion over ``rest``, one vectorised (n x n) pass per level."""

    def __init__(self, rules) -> None:
        self.rules = rules
        self.corr = rules.corr_axis
        self.is_station = self.corr >= 0
        self.risky = np.array([rules.can_fail(j) for j in range(rules.n)], dtype=bool)
        self._tables: dict[bool, list[np.ndarray]] = {False: [], True: []}
        from ..labels import hop_lower_bounds

        self.hop = hop_lower_bounds(rules)
        self._edge = rules.graph.dense()  # the relaxed leg graph (the leg graph's legs, dense)
        self._legs: dict[int, np.ndarray] = {}

    def legs_to(self, c: int) -> np.ndarray:
        """Fewest legs from every node to ``c`` in the relaxed leg graph (at ``c``: the shortest
        cycle back to it; inf: never)."""
        out = self._legs.get(c)
        if out is None:
            out = np.full(self.rules.n, INF)
            frontier = np.zeros(self.rules.n, dtype=bool)
            frontier[c] = True
            level = 0
            seen = frontier.copy()
            while frontier.any():
                level += 1
                pred = self._edge[:, frontier].any(axis=1)
                new = pred & np.isinf(out)
                out[new] = level
                frontier = pred & ~seen
                seen |= pred
            self._legs[c] = out
        return out

    def table(self, rest: int, safe: bool = False) -> np.ndarray:
        tabs = self._tables[safe]
        r = self.rules
        allowed = self.is_station & ~self.risky if safe else self.is_station
        while len(tabs) <= rest:
            if len(tabs) >= 2 and np.array_equal(tabs[-1], tabs[-2]):
                return tabs[-1]  # a fixpoint: one more station changes nothing (so no level past it does)
            prev = tabs[-1] if tabs else None
            T = np.full(r.n, -INF)
            for axis in (V_AXIS, H_AXIS):
                rows = np.flatnonzero(self.corr == axis)
                if rows.size == 0:
                    continue
                lim_a = r.lim_v if axis == V_AXIS else r.lim_h  # the corrected (zero) axis
                lim_b = r.lim_h if axis == V_AXIS else r.lim_v  # the carried axis
                G = r.growth[rows]
                best = np.where(G[:, r.dest] <= lim_a[r.dest], lim_b[r.dest] - G[:, r.dest], -INF)
                if prev is not None:
                    same = allowed & (self.corr == axis)
                    other = allowed & (self.corr != axis)
                    # next station corrects the same axis: the carried error grows on; the other
                    # axis: the carried error is reset there and this leg's growth is carried on
                    b_same = np.where((G <= lim_a) & same, np.minimum(lim_b, prev) - G, -INF)
                    b_other = np.where((G <= np.minimum(lim_a, prev)) & other, lim_b - G, -INF)
                    cand = np.maximum(b_same, b_other)
                    cand[np.arange(rows.size), rows] = -INF  # no self-loop
                    best = np.maximum(best, cand.max(axis=1))
                    best = np.maximum(best, prev[rows])
                T[rows] = best
            T.setflags(write=False)
            tabs.append(T)
        return tabs[rest]


def _drop_visited(cand: np.ndarray, mask: int, crit_list: Sequence[int]) -> None:
    """Rule 5 for the critical stations: clear ``cand`` at every station whose bit is set in
    ``mask`` (bit ``b`` = ``crit_list[b]`` visited)."""
    while mask:
        low = mask & -mask
        cand[crit_list[low.bit_length() - 1]] = False
        mask ^= low


class Search:
    """One exact solve of the relaxation that forbids revisiting the ``critical`` stations
    (see the module docstring); the memo is keyed by the remaining budget, so it serves
    every budget. ``prev`` is the search of the previous, more relaxed DSSR round: its
    values are upper bounds here."""

    def __init__(self, instance: Instance, critical: dict[int, int], deadline: float,
                 reach: _Reach | None = None, prev: Search | None = None) -> None:
        r = instance.rules
        self.rules = r
        self.n, self.A, self.B = r.n, r.start, r.dest
        self.growth, self.dist = r.growth, r.dist
        self.lim_v, self.lim_h, self.corr = r.lim_v, r.lim_h, r.corr_axis
        self.p_of = r.p_list  # each station's success probability p_j
        self.reach = reach if reach is not None else _Reach(r)
        self.risky = self.reach.risky
        self.is_station = self.corr >= 0
        self.is_vst = self.corr == V_AXIS
        self.safe_station = self.is_station & ~self.risky
        self.d_to_b = self.dist[:, self.B]
        self.critical = dict(critical)
        self.crit_list = sorted(self.critical, key=self.critical.__getitem__)
        self.crit_nodes = np.zeros(self.n, dtype=bool)
        self.crit_nodes[self.crit_list] = True
        self.deadline = deadline
        self._legs_to = [self.reach.legs_to(c) for c in self.crit_list]
        self._hop = self.reach.hop
        self._rel: dict[tuple[int, int], int] = {}
        self.memo: dict[tuple[int, int, int], list[_Entry]] = {}
        self.prev_memo = prev.memo if prev is not None else None
        self.prev_bits = (1 << len(prev.critical)) - 1 if prev is not None else 0
        self.stats = {"states": 0, "hits": 0, "labels": 0, "options": 0, "pruned": 0}
        self._reachable: dict[tuple[int, float, float, int, bool], bool] = {}

    def thresholds(self, rest: int, safe: bool = False) -> np.ndarray:
        return self.reach.table(rest, safe)

    def relevant(self, j: int, r: int, mask: int) -> int:
        """``mask`` without the critical stations that no path from ``j`` with at most ``r`` more
        stations can visit and still reach B (relaxed hop counts): forbidding them changes
        nothing, and dropping them lets states share memo entries."""
        if not mask:
            return 0
        key = (j, r)
        rel = self._rel.get(key)
        if rel is None:
            rel = 0
            for b, c in enumerate(self.crit_list):
                if self._legs_to[b][j] + self._hop[c] <= r:
                    rel |= 1 << b
            self._rel[key] = rel
        return mask & rel

    def reachable(self, j: int, v: float, h: float, r: int, safe: bool = False) -> bool:
        """Whether B can be reached from ``(j, v, h)`` with at most ``r`` stations in the relaxation
        (all corrections succeed, revisits allowed; ``safe``: through stations that cannot fail):
        without it, P = 0 (``safe``: no path to B avoids problem stations). Memoised: the same
        state is asked from ``value`` and again from ``ub``."""
        key = (j, v, h, r, safe)
        hit = self._reachable.get(key)
        if hit is None:
            hit = self._reachable[key] = self._reachable_now(j, v, h, r, safe)
        return hit

    def _reachable_now(self, j: int, v: float, h: float, r: int, safe: bool) -> bool:
        va, ha = self.rules.arrival_errors(j, v, h)
        ok = self.rules.next_mask(j, v, h)
        if ok[self.B]:
            return True
        if r <= 0:
            return False
        other = np.where(self.is_vst, ha, va)
        st = self.safe_station if safe else self.is_station
        return bool((ok & st & (other <= self.thresholds(r - 1, safe) + MARGIN)).any())

    # -- memo ------------------------------------------------------------------------------
    def ub(self, j: int, v: float, h: float, r: int, mask: int) -> float:
        """An upper bound on P at a state: values are non-increasing in the errors, and a
        more relaxed round's value bounds this round's (0 when B is out of reach)."""
        best = 1.0
        mask = self.relevant(j, r, mask)
        for e in self.memo.get((j, r, mask), ()):
            if e.v <= v and e.h <= h and e.P < best:
                best = e.P
                if e.v + e.sv >= v and e.h + e.sh >= h:
                    return best
        if self.prev_memo is not None:
            for e in self.prev_memo.get((j, r, mask & self.prev_bits), ()):
                if e.v <= v and e.h <= h and e.P < best:
                    best = e.P
        if best > 0 and not self.reachable(j, v, h, r):
            return 0.0
        return best

    def incumbent(self, j: int, v: float, h: float, r: int, mask: int) -> _Entry:
        """A feasible policy to start from: one solved with a smaller budget whose validity box
        holds this state (it uses at most that many stations), else abort."""
        for rr in range(r - 1, -1, -1):
            for e in self.memo.get((j, rr, self.relevant(j, rr, mask)), ()):
                if e.v <= v <= e.v + e.sv and e.h <= h <= e.h + e.sh:
                    return _Entry(e.P, e.L, e.LS, v, h, e.seg, e.succ, e.fail)
        return _Entry(0.0, 0.0, 0.0, v, h)

    def value(self, j: int, v: float, h: float, r: int, mask: int) -> _Entry:
        mask = self.relevant(j, r, mask)
        key = (j, r, mask)
        lst = self.memo.get(key)
        if lst is None:
            lst = self.memo[key] = []
        for e in lst:
            if e.v <= v <= e.v + e.sv and e.h <= h <= e.h + e.sh:
                self.stats["hits"] += 1
                return e
        if time.perf_counter() > self.deadline:  # every new state: one can take 0.1 s on 600 stations
            raise _Timeout
        self.stats["states"] += 1
        if not self.reachable(j, v, h, r):
            e = _Entry(0.0, 0.0, 0.0, v, h)
        else:
            e = self._solve(j, v, h, r, mask)
        lst.append(e)
        return e

    # -- one state -------------------------------------------------------------------------
    def _solve(self, j: int, v: float, h: float, r: int, mask: int) -> _Entry:
        rules, p_of = self.rules, self.p_of
        inc = self.incumbent(j, v, h, r, mask)
        if inc.P < 1.0 - EPS_P and self.reachable(j, v, h, r, safe=True):
            pure = self.pure_path(j, v, h, r, mask)
            if pure is not None and _better(1.0, pure[0], inc):
                inc = _Entry(1.0, pure[0], pure[0], v, h, pure[1])
        # once the incumbent's P cannot be beaten, only shorter options matter: cap the search
        ub_state = self.ub(j, v, h, r, mask) if inc.P < 1.0 - EPS_P else 1.0
        cap = (inc.P, inc.L) if inc.P > 0 and inc.P >= ub_state - EPS_P else None
        best_b, terms = self.segments(j, v, h, r, mask, cap)
        if best_b is not None and _better(1.0, best_b[0], inc):
            inc = _Entry(1.0, best_b[0], best_b[0], v, h, best_b[1])
        cands = []
        for q, va, ha, used, ln, m, path in terms:
            rr = r - used
            S = rules.correct(q, va, ha, False)
            F = rules.correct(q, va, ha, True)
            ub_s = self.ub(q, float(S[0]), float(S[1]), rr, m)
            if ub_s <= 0:
                continue
            ub_f = min(ub_s, self.ub(q, float(F[0]), float(F[1]), rr, m))
            p = p_of[q]
            cands.append((-(p * ub_s + (1 - p) * ub_f), ln, q, rr, m, path, S, F, ub_f))
        cands.sort(key=lambda c: (c[0], c[1]))
        for negub, ln, q, rr, m, path, S, F, ub_f in cands:
            if self._prune(-negub, ln, q, inc):
                continue
            self.stats["options"] += 1
            p = p_of[q]
            es = self.value(q, float(S[0]), float(S[1]), rr, m)
            if self._prune(p * es.P + (1 - p) * min(es.P, ub_f), ln, q, inc):
                continue
            ef = self.value(q, float(F[0]), float(F[1]), rr, m)
            P = p * es.P + (1 - p) * ef.P
            L = ln + p * es.L + (1 - p) * ef.L
            if P > 0 and _better(P, L, inc):
                LS = ln * P + p * es.LS + (1 - p) * ef.LS
                inc = _Entry(P, L, LS, v, h, path, es, ef)
        if inc.seg:
            inc.sv, inc.sh = self._slack(j, v, h, inc)
        return inc

    def _prune(self, ub: float, ln: float, q: int, inc: _Entry) -> bool:
        if ub < inc.P - EPS_P or ub <= 0:
            self.stats["pruned"] += 1
            return True
        # a tie on P at best: the option flies ln, then every successful branch reaches B
        if ub <= inc.P + EPS_P and ln + inc.P * self.d_to_b[q] >= inc.L - EPS_L:
            self.stats["pruned"] += 1
            return True
        return False

    def _slack(self, j: int, v: float, h: float, e: _Entry) -> tuple[float, float]:
        """How much larger ``v`` and ``h`` may be at this state while ``e``'s policy stays
        feasible on every branch (then it is optimal there too: values are monotone)."""
        sv = sh = INF
        alive_v = alive_h = True
        i = j
        seg = e.seg
        for t, q in enumerate(seg):
            g = self.growth[i, q]
            v, h = v + g, h + g
            if alive_v:
                sv = min(sv, self.lim_v[q] - v)
            if alive_h:
                sh = min(sh, self.lim_h[q] - h)
            last = t == len(seg) - 1
            if last and q != self.B:
                es, ef = e.succ, e.fail
                S = self.rules.correct(q, v, h, False)
                F = self.rules.correct(q, v, h, True)
                # an offset on the corrected axis survives a failure (shrunk by the cap), the
                # offset on the other axis reaches both outcomes
                if self.corr[q] == V_AXIS:
                    if alive_v:
                        sv = min(sv, ef.v + ef.sv - F[0])
                    if alive_h:
                        sh = min(sh, es.h + es.sh - S[1], ef.h + ef.sh - F[1])
                else:
                    if alive_h:
                        sh = min(sh, ef.h + ef.sh - F[1])
                    if alive_v:
                        sv = min(sv, es.v + es.sv - S[0], ef.v + ef.sv - F[0])
                break
            if self.corr[q] == V_AXIS:
                alive_v = False
            elif self.corr[q] == H_AXIS:
                alive_h = False
            v, h = self.rules.correct(q, v, h, False)
            i = q
        return max(0.0, sv - 1e-12), max(0.0, sh - 1e-12)

    def pure_path(self, j: int, v0: float, h0: float, r: int, mask0: int):
        """The shortest path from ``(j, v0, h0)`` to B with at most ``r`` stations, none of which
        can fail (a sure success), by A* on length with the straight line to B as the
        (consistent) heuristic and dominance on (carried error, stations, length, critical
        visited). Returns ``(length, path)`` or ``None``."""
        import heapq

        dist, arrival, next_mask = self.dist, self.rules.arrival_errors, self.rules.next_mask
        is_vst, B, d_to_b = self.is_vst, self.B, self.d_to_b
        ok_next = self.safe_station.copy()
        ok_next[B] = True
        crit_list, crit_nodes, critical = self.crit_list, self.crit_nodes, self.critical
        L_node, L_v, L_h, L_used, L_len, L_mask, L_par = [j], [v0], [h0], [0], [0.0], [mask0], [-1]
        heap = [(d_to_b[j], 0, 0)]
        seq = 0
        settled: dict[int, list[tuple[float, int, float, int]]] = {}
        while heap:
            _, seq_k, lid = heapq.heappop(heap)
            if seq_k & 255 == 0 and time.perf_counter() > self.deadline:
                raise _Timeout
            node, lv, lh, used, ln, lm = L_node[lid], L_v[lid], L_h[lid], L_used[lid], L_len[lid], L_mask[lid]
            if node == B:
                out = []
                while lid > 0:
                    out.append(L_node[lid])
                    lid = L_par[lid]
                self.stats["labels"] += len(L_node)
                return ln, tuple(reversed(out))
            if lid > 0:
                x = lh if is_vst[node] else lv
                lst = settled.setdefault(node, [])
                if any(xo <= x and uo <= used and lo <= ln and (mo & ~lm) == 0 for xo, uo, lo, mo in lst):
                    continue
                lst.append((x, used, ln, lm))
            va, ha = arrival(node, lv, lh)
            cand = next_mask(node, lv, lh) & ok_next
            _drop_visited(cand, lm, crit_list)
            rest = r - used - 1
            if rest >= 0:
                other = np.where(is_vst, ha, va)
                cand &= (other <= self.thresholds(rest, safe=True) + MARGIN) | (np.arange(self.n) == B)
            else:
                only_b = cand[B]
                cand[:] = False
                cand[B] = only_b
            qs = np.flatnonzero(cand)
            vo, ho = self.rules.correct_batch(qs, va[qs], ha[qs])  # successful corrections
            for q, nv, nh in zip(qs.tolist(), vo.tolist(), ho.tolist()):
                d = ln + dist[node, q]
                if q == B:
                    nv = nh = 0.0
                    nu = used
                else:
                    nu = used + 1
                L_node.append(q)
                L_v.append(nv)
                L_h.append(nh)
                L_used.append(nu)
                L_len.append(d)
                L_mask.append(lm | (1 << critical[q]) if crit_nodes[q] else lm)
                L_par.append(lid)
                seq += 1
                heapq.heappush(heap, (d + d_to_b[q], seq, len(L_node) - 1))
        self.stats["labels"] += len(L_node)
        return None

    # -- the deterministic paths to the next reveal ----------------------------------------------
    def segments(self, j: int, v0: float, h0: float, r: int, mask0: int, cap=None):
        """Pareto-optimal deterministic paths from ``(j, v0, h0)`` through stations that cannot
        fail, to B (the shortest one) or to a problem station (every label not dominated in
        (corrected-axis residual, other error, stations, length, critical visited)).
        ``cap = (P, L)``: only options that could tie P with a length below L are wanted, so a
        label of length ``l`` at node ``m`` with ``l + P * d(m, B) >= L`` is dropped (every
        successful branch through it flies at least ``d(m, B)`` more)."""
        dist, arrival, next_mask = self.dist, self.rules.arrival_errors, self.rules.next_mask
        risky, B = self.risky, self.B
        is_vst, is_station = self.is_vst, self.is_station
        crit_list, crit_nodes, critical = self.crit_list, self.crit_nodes, self.critical
        L_node, L_v, L_h, L_len, L_mask, L_par = [j], [v0], [h0], [0.0], [mask0], [-1]
        best_b: tuple[float, int] | None = None
        term: dict[int, list] = {}
        settled: dict[int, list[tuple[float, float, int]]] = {}  # node -> (other, len, mask)
        layer = [0]
        for t in range(r + 1):
            if time.perf_counter() > self.deadline:  # a layer of a large instance: milliseconds
                raise _Timeout
            nxt: list[int] = []
            rest = r - t - 1
            T = self.thresholds(rest) if rest >= 0 else None
            for lid in layer:
                node, lv, lh, ln, lm = L_node[lid], L_v[lid], L_h[lid], L_len[lid], L_mask[lid]
                va, ha = arrival(node, lv, lh)
                cand = next_mask(node, lv, lh)
                _drop_visited(cand, lm, crit_list)
                if cand[B]:
                    lb = ln + dist[node, B]
                    if (best_b is None or lb < best_b[0] - EPS_L) and (cap is None or lb < cap[1] - EPS_L):
                        L_node.append(B)
                        L_v.append(0.0)
                        L_h.append(0.0)
                        L_len.append(lb)
                        L_mask.append(lm)
                        L_par.append(lid)
                        best_b = (lb, len(L_node) - 1)
                if T is None:
                    continue
                other = np.where(is_vst, ha, va)
                cand &= is_station & (other <= T + MARGIN)
                js = np.flatnonzero(cand)
                if cap is not None and js.size:
                    js = js[ln + dist[node, js] + cap[0] * self.d_to_b[js] < cap[1] - EPS_L]
                vo, ho = self.rules.correct_batch(js, va[js], ha[js])  # successful corrections
                for q, nv, nh in zip(js.tolist(), vo.tolist(), ho.tolist()):
                    d = ln + dist[node, q]
                    m = lm | (1 << critical[q]) if crit_nodes[q] else lm
                    x = float(other[q])
                    if risky[q]:
                        # terminal: the children depend on the residual of the corrected axis
                        res = float(self.rules.residual(va[q] if is_vst[q] else ha[q]))
                        lst = term.get(q)
                        if lst is None:
                            lst = term[q] = []
                        dom = False
                        for (rs, xo, tu, lo, mo, _) in lst:
                            if rs <= res and xo <= x and tu <= t + 1 and lo <= d and (mo & ~m) == 0:
                                dom = True
                                break
                        if dom:
                            continue
                        L_node.append(q)
                        L_v.append(float(va[q]))
                        L_h.append(float(ha[q]))
                        L_len.append(d)
                        L_mask.append(m)
                        L_par.append(lid)
                        lst.append((res, x, t + 1, d, m, len(L_node) - 1))
                    else:
                        lst = settled.get(q)
                        if lst is None:
                            lst = settled[q] = []
                        dom = False
                        for (xo, lo, mo) in lst:
                            if xo <= x and lo <= d and (mo & ~m) == 0:
                                dom = True
                                break
                        if dom:
                            continue
                        lst.append((x, d, m))
                        L_node.append(q)
                        L_v.append(nv)
                        L_h.append(nh)
                        L_len.append(d)
                        L_mask.append(m)
                        L_par.append(lid)
                        nxt.append(len(L_node) - 1)
            layer = nxt
            if not layer:
                break
        self.stats["labels"] += len(L_node)

        def path(lid: int) -> tuple[int, ...]:
            out = []
            while lid > 0:
                out.append(L_node[lid])
                lid = L_par[lid]
            return tuple(reversed(out))

        terms = []
        for q, lst in term.items():
            for (_res, _x, used, d, m, lid) in lst:
                terms.append((q, L_v[lid], L_h[lid], used, d, m, path(lid)))
        bb = (best_b[0], path(best_b[1])) if best_b is not None else None
        return bb, terms

