"""Exact closed-loop (adaptive) optimum under correction failures.

The decision process (PROBLEM.md, rules 1-6)
--------------------------------------------
State: the node the UAV is at, its errors ``(v, h)``, the stations used so far and the
visited set. The UAV picks the next node; only legs whose arrival condition holds in the
*true* state are flown (a violated arrival is a failed mission, never optimal). At a
problem station the correction succeeds with probability ``p`` (errors after it:
``rules.correct(j, v, h, failed)``) and the outcome is known before the next choice.
A branch ends at B (success) or when B can no longer be reached within the budget: the
policy then *aborts* (the mission has failed where it stands).

Questions. ``budget K``: among policies that visit at most K stations on every branch,
maximise P(success); among those, minimise the **expected length** ``E[L]``, the
expected total length flown over all outcomes, a failed branch counting what it flew up
to its abort. Also reported: ``E[L | success]`` = E[L * 1{success}] / P(success), the
mean length of the successful flights. ``p_min``: the smallest K whose optimum reaches
``p_min`` (then as above).

Structure
---------
Outcomes are revealed only at problem stations, so between two reveals the flight is
deterministic: a policy is, for every revealed history, a path (a *segment*) through
stations that cannot fail, ending at B or at the next problem station. With
``Val(s) = (P, E[L])`` ordered lexicographically (P up, then E[L] down),

    Val(s) = best of: abort (0, 0); a segment to B of length l: (1, l); a segment of
             length l to a problem station q: (p P_S + (1-p) P_F, l + p L_S + (1-p) L_F)

where S and F are the states after success and failure at q (Bellman's principle holds
lexicographically because both outcome weights are positive: a combination is
lexicographically optimal only if both parts are, or a part's weight is 0).

Why the search is exact
-----------------------
1. *Monotonicity.* If ``(v', h') >= (v, h)`` componentwise (same node, budget, visited),
   any policy from the larger state is valid from the smaller one (rule 6's ``min(e, cap)``
   is monotone, arrival tests are upper limits), with the same branches, so
   ``Val(v, h) >=lex Val(v', h')``; more budget never hurts either.
2. *Segments by label setting.* From a state, every segment is enumerated by a layered
   label search (layer = stations used). A label at a station that cannot fail is
   (node, error on the uncorrected axis, stations used, length, visited critical set) and
   is dropped when another label at that node is <= in all of them; a label at a problem
   station q keeps (residual of the corrected axis, other error, stations, length,
   critical set): by 1 the dominating label's two outcomes are at least as good and its
   segment no longer. Labels from which B is out of reach in the relaxed reachability
   table below are dropped (their P is 0).
3. *Memo with validity boxes.* An optimal policy computed at ``(v, h)`` stays feasible on
   every branch for ``(v + a, h + b)`` while ``a, b`` are within its *slack* (the smallest
   margin to an arrival limit while that axis's offset is alive: a successful correction
   of the axis kills it, a failed one passes on at most the offset). On that box it is
   optimal too (1 gives ``<=``, the policy gives ``>=``), so the memo stores the box and
   answers every state inside it. Keys are ``(node, remaining budget, critical set)``, so
   one memo serves all budgets.
4. *Bounds that only cut what cannot win.* (a) Relaxed reachability: ``T[r][q]``, the
   largest uncorrected-axis error after a correction at q from which B is reachable with
   <= r more stations when every correction succeeds (backward recursion, one n x n
   vectorised pass per r); a state failing it has P = 0 (the all-success outcome is the
   best one by 1). (b) Upper bounds on P of a state: memo entries at smaller errors (1),
   the previous, more relaxed DSSR round (below), and (a). An option at q is skipped when
   ``p UB(S) + (1-p) min(UB(S), UB(F))`` is below the incumbent's P, or can only tie it
   while ``l + P_inc d(q, B) >= L_inc`` (every successful branch flies at least ``d(q, B)``
   more). (c) Length cap: once the incumbent's P equals the state's upper bound (e.g. a
   sure path to B exists, found by an A* over stations that cannot fail), only shorter
   options can win, so segment labels with ``l + P_inc d(m, B) >= L_inc`` are dropped.
   Incumbents also come from the same node with a smaller budget (1: still valid).
5. *Elementary branches (rule 5), by decremental state-space relaxation.* Carrying the
   whole visited set would make states almost never repeat, so the search forbids
   revisits only of a *critical set* (initially empty): a relaxation containing every
   elementary policy, whose optimum is therefore >=lex the true one. The optimal policy of
   the relaxation is flown through the rules on every branch (:func:`evaluate_policy`);
   if no branch visits a station twice it is feasible, hence optimal. Otherwise the
   repeated stations join the critical set and the search runs again (the previous
   round's values serve as upper bounds). The set only grows and is bounded by the
   station count, so this ends with a proven elementary optimum. On the contest data the
   relaxation does revisit (it "retries" a failed correction by flying out and back to the
   station), so this step is not optional. A critical station that no path from a state
   can reach again within the budget (relaxed hop counts) is dropped from its key.
6. *Re-check.* The final policy is flown on every branch by :func:`evaluate_policy` with
   the rules module; its P and E[L] must equal the search's, else :class:`SolverBug`.

Cost: exponential in the worst case (the policy tree itself can have ``2^m`` leaves for
``m`` reveals per branch). In practice the work is (states solved) x (labels per
segment search); measured on the contest data (``benchmarks/bench_adaptive.py``): ds1
budgets 8-12 and ds2 budgets 12-21 in seconds each, ds2 up to 24 in about a minute.

A consequence worth knowing: the fewest stations for P = 1 is the same for adaptive and
fixed routes. The all-failures branch of a P = 1 policy is a route that survives every
failure at once, hence (by 1) every failure pattern: a P = 1 fixed route with <= K
stations. Adaptivity buys probability at smaller budgets and length, not a smaller
budget for certainty.
"""

from __future__ import annotations

import math
import time
from typing import Any, Sequence

import numpy as np

from uavgbs_env.errors import ArgumentError, UAVGBSError
from uavgbs_env.instance import Instance
from uavgbs_env.rules import H_AXIS, V_AXIS

EPS_P = 1e-12  # probability ties: 0.8 * 0.8 + 0.2 * 0.8 is not exactly 0.8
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
        from .labels import hop_lower_bounds

        self.hop = hop_lower_bounds(rules)
        lim = np.minimum(rules.lim_v, rules.lim_h)
        self._edge = (rules.growth <= lim[None, :]) & rules.target[None, :]  # relaxed leg graph
        np.fill_diagonal(self._edge, False)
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


class _Search:
    """One exact solve of the relaxation that forbids revisiting the ``critical`` stations
    (see the module docstring); the memo is keyed by the remaining budget, so it serves
    every budget. ``prev`` is the search of the previous, more relaxed DSSR round: its
    values are upper bounds here."""

    def __init__(self, instance: Instance, critical: dict[int, int], deadline: float,
                 reach: _Reach | None = None, prev: "_Search | None" = None) -> None:
        r = instance.rules
        self.rules = r
        self.n, self.A, self.B = r.n, r.start, r.dest
        self.growth, self.dist = r.growth, r.dist
        self.lim_v, self.lim_h, self.corr = r.lim_v, r.lim_h, r.corr_axis
        self.p = r.p
        self.reach = reach if reach is not None else _Reach(r)
        self.risky = self.reach.risky
        self.is_station = self.corr >= 0
        self.is_vst = self.corr == V_AXIS
        self.safe_station = self.is_station & ~self.risky
        self.d_to_b = self.dist[:, self.B]
        self.critical = dict(critical)
        self.crit_list = sorted(self.critical, key=self.critical.get)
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
        self._tick = 0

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
        self._tick += 1
        if self._tick & 63 == 0 and time.perf_counter() > self.deadline:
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
        rules, p = self.rules, self.p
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
            cands.append((-(p * ub_s + (1 - p) * ub_f), ln, q, rr, m, path, S, F, ub_f))
        cands.sort(key=lambda c: (c[0], c[1]))
        for negub, ln, q, rr, m, path, S, F, ub_f in cands:
            if self._prune(-negub, ln, q, inc):
                continue
            self.stats["options"] += 1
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
                v, alive_v = 0.0, False
            elif self.corr[q] == H_AXIS:
                h, alive_h = 0.0, False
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
            _, _, lid = heapq.heappop(heap)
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
            for q in np.flatnonzero(cand).tolist():
                d = ln + dist[node, q]
                if q == B:
                    nv = nh = 0.0
                    nu = used
                else:
                    nv = 0.0 if is_vst[q] else float(va[q])
                    nh = float(ha[q]) if is_vst[q] else 0.0
                    nu = used + 1
                L_node.append(q); L_v.append(nv); L_h.append(nh); L_used.append(nu); L_len.append(d)
                L_mask.append(lm | (1 << critical[q]) if crit_nodes[q] else lm); L_par.append(lid)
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
        corr, risky, B = self.corr, self.risky, self.B
        is_vst, is_station = self.is_vst, self.is_station
        crit_list, crit_nodes, critical = self.crit_list, self.crit_nodes, self.critical
        L_node, L_v, L_h, L_len, L_mask, L_par = [j], [v0], [h0], [0.0], [mask0], [-1]
        best_b: tuple[float, int] | None = None
        term: dict[int, list] = {}
        settled: dict[int, list[tuple[float, float, int]]] = {}  # node -> (other, len, mask)
        layer = [0]
        for t in range(r + 1):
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
                        L_node.append(B); L_v.append(0.0); L_h.append(0.0); L_len.append(lb)
                        L_mask.append(lm); L_par.append(lid)
                        best_b = (lb, len(L_node) - 1)
                if T is None:
                    continue
                other = np.where(is_vst, ha, va)
                cand &= is_station & (other <= T + MARGIN)
                js = np.flatnonzero(cand)
                if cap is not None and js.size:
                    js = js[ln + dist[node, js] + cap[0] * self.d_to_b[js] < cap[1] - EPS_L]
                for q in js.tolist():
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
                        L_node.append(q); L_v.append(float(va[q])); L_h.append(float(ha[q])); L_len.append(d)
                        L_mask.append(m); L_par.append(lid)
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
                        nv = 0.0 if is_vst[q] else float(va[q])
                        nh = float(ha[q]) if is_vst[q] else 0.0
                        L_node.append(q); L_v.append(nv); L_h.append(nh); L_len.append(d)
                        L_mask.append(m); L_par.append(lid)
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
            for (res, x, used, d, m, lid) in lst:
                terms.append((q, L_v[lid], L_h[lid], used, d, m, path(lid)))
        bb = (best_b[0], path(best_b[1])) if best_b is not None else None
        return bb, terms


# =============================================================================================
# The policy: a decision tree over revealed outcomes
# =============================================================================================
class PolicyError(UAVGBSError, ValueError):
    """A policy does not fit the instance, or the route flown has left the policy."""


class PolicyNode:
    """One revealed history: fly ``segment`` (node ids; it ends at B or at a problem station),
    then, at a problem station, continue with ``success`` or ``failure``. An empty segment
    means *abort*: B cannot be reached any more (within the budget), the mission has failed.
    ``probability`` and ``expected_length`` are this subtree's values from here on
    (computed by re-simulating it, see :func:`evaluate_policy`)."""

    __slots__ = ("segment", "success", "failure", "probability", "expected_length")

    def __init__(self, segment: list[int], success: "PolicyNode | None" = None,
                 failure: "PolicyNode | None" = None, probability: float = 0.0,
                 expected_length: float = 0.0) -> None:
        self.segment = list(segment)
        self.success, self.failure = success, failure
        self.probability, self.expected_length = probability, expected_length

    @property
    def is_abort(self) -> bool:
        return not self.segment

    @property
    def reveals(self) -> bool:
        return self.success is not None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"segment": self.segment, "probability": self.probability,
                             "expected_length": self.expected_length}
        if self.reveals:
            d["success"] = self.success.to_dict()
            d["failure"] = self.failure.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Any, where: str = "tree") -> "PolicyNode":
        if not isinstance(d, dict) or not isinstance(d.get("segment"), list):
            raise PolicyError(f"{where}: expected an object with a 'segment' list")
        try:
            seg = [int(x) for x in d["segment"]]
        except (TypeError, ValueError):
            raise PolicyError(f"{where}.segment: node ids must be integers") from None
        has_s, has_f = "success" in d, "failure" in d
        if has_s != has_f:
            raise PolicyError(f"{where}: a reveal needs both 'success' and 'failure'")
        node = cls(seg, probability=float(d.get("probability", 0.0)),
                   expected_length=float(d.get("expected_length", 0.0)))
        if has_s:
            node.success = cls.from_dict(d["success"], where + ".success")
            node.failure = cls.from_dict(d["failure"], where + ".failure")
        return node


class AdaptivePolicy:
    """An optimal closed-loop policy: a decision tree over correction outcomes.

    ``act(info)`` gives the next node *index* (the env's action) from the env's ``info``
    (``route``: node ids flown, A first; ``failed``: ids of the failed corrections), or
    ``None`` when the policy aborts (B is out of reach: the mission has failed).
    ``str(policy)`` / :meth:`render` print the tree; :meth:`save` / :meth:`load` use JSON.
    """

    FORMAT = "uavgbs-adaptive-policy"

    def __init__(self, root: PolicyNode, node_ids: list[int], start_id: int, dest_id: int, budget: int,
                 instance: str = "", p: float = 0.8) -> None:
        self.root = root
        self.node_ids = [int(x) for x in node_ids]
        self._index = {x: k for k, x in enumerate(self.node_ids)}
        self.start_id, self.dest_id = int(start_id), int(dest_id)
        self.budget, self.instance, self.p = int(budget), instance, float(p)

    # -- values ------------------------------------------------------------------------------
    @property
    def success_probability(self) -> float:
        return self.root.probability

    @property
    def expected_length(self) -> float:
        return self.root.expected_length

    def leaves(self) -> list[tuple[list[int], list[int], PolicyNode, float]]:
        """Every branch: (route ids flown, failed ids, leaf node, probability of the branch)."""
        out = []

        def walk(node: PolicyNode, route: list[int], failed: list[int], prob: float) -> None:
            route = route + node.segment
            if node.reveals:
                q = node.segment[-1]
                walk(node.success, route, failed, prob * self.p)
                walk(node.failure, route, failed + [q], prob * (1 - self.p))
            else:
                out.append((route, failed, node, prob))

        walk(self.root, [self.start_id], [], 1.0)
        return out

    @property
    def branches(self) -> int:
        return len(self.leaves())

    # -- acting --------------------------------------------------------------------------------
    def next_id(self, route: list[int], failed: list[int] | set[int] = ()) -> int | None:
        """The next node id after flying ``route`` (ids, A first) with ``failed`` corrections."""
        route = [int(x) for x in route]
        failed = {int(x) for x in failed}
        if not route or route[0] != self.start_id:
            raise PolicyError(f"route must start at A (id {self.start_id}), got {route[:1]}")
        node, pos = self.root, 1
        while True:
            if node.is_abort:
                return None
            for t, m in enumerate(node.segment):
                if pos + t >= len(route):
                    return m
                if route[pos + t] != m:
                    raise PolicyError(f"the route {route} left the policy at position {pos + t} "
                                      f"(policy: {m}, flown: {route[pos + t]})")
            pos += len(node.segment)
            q = node.segment[-1]
            if not node.reveals:
                raise PolicyError(f"the route {route} has already reached B (id {q})")
            node = node.failure if q in failed else node.success

    def act(self, info: dict[str, Any]) -> int | None:
        """The env action (node index) for the env's ``info``; ``None``: abort (mission lost)."""
        try:
            route, failed = info["route"], info.get("failed", ())
        except (KeyError, TypeError):
            raise PolicyError("act(info) needs the env's info dict with 'route' and 'failed'") from None
        nxt = self.next_id(list(route), failed)
        return None if nxt is None else self._index[nxt]

    # -- text ------------------------------------------------------------------------------------
    def render(self, max_depth: int | None = None) -> str:
        """The tree as text: each line is one revealed history (route so far, outcome) and the
        stations flown next, with the probability and expected length from there on."""
        lines = [f"adaptive policy on {self.instance or 'instance'} (at most {self.budget} stations per branch): "
                 f"P(success) = {self.success_probability:.6g}, E[length] = {self.expected_length:.2f} m, "
                 f"{self.branches} branches"]

        def fly(node: PolicyNode) -> str:
            if node.is_abort:
                return "abort (B out of reach)"
            names = [("B" if m == self.dest_id else str(m)) + ("?" if (node.reveals and k == len(node.segment) - 1)
                                                                 else "") for k, m in enumerate(node.segment)]
            tail = "" if node.reveals else "  success"
            return "fly " + " -> ".join(names) + tail

        def walk(node: PolicyNode, route: list[int], prefix: str, depth: int) -> None:
            route = route + node.segment
            if not node.reveals or (max_depth is not None and depth >= max_depth):
                if node.reveals:
                    lines.append(prefix + "   ...")
                return
            q = node.segment[-1]
            for k, (label, child) in enumerate((("ok", node.success), ("FAILED", node.failure))):
                last = k == 1
                branch = "`-- " if last else "|-- "
                so_far = " ".join(map(str, route))
                lines.append(f"{prefix}{branch}{q} {label} [P={child.probability:.4g}, "
                             f"E[L]={child.expected_length:.0f} m] {fly(child)}   (so far: {so_far})")
                walk(child, route, prefix + ("    " if last else "|   "), depth + 1)

        lines.append(f"start at {self.start_id}: {fly(self.root)}")
        walk(self.root, [self.start_id], "", 0)
        lines.append("(? = problem station: the outcome of its correction is revealed there)")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.render()

    # -- JSON --------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"format": self.FORMAT, "version": 1, "instance": self.instance, "budget": self.budget,
                "p": self.p, "start": self.start_id, "dest": self.dest_id, "node_ids": self.node_ids,
                "success_probability": self.success_probability, "expected_length": self.expected_length,
                "tree": self.root.to_dict()}

    @classmethod
    def from_dict(cls, d: Any) -> "AdaptivePolicy":
        if not isinstance(d, dict) or d.get("format") != cls.FORMAT:
            raise PolicyError(f"not an adaptive policy (expected \"format\": \"{cls.FORMAT}\")")
        try:
            return cls(PolicyNode.from_dict(d["tree"]), d["node_ids"], d["start"], d["dest"], d["budget"],
                       d.get("instance", ""), d.get("p", 0.8))
        except KeyError as exc:
            raise PolicyError(f"adaptive policy: missing key {exc.args[0]!r}") from None

    def save(self, path) -> None:
        import json
        from pathlib import Path

        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path) -> "AdaptivePolicy":
        import json
        from pathlib import Path

        try:
            d = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise PolicyError(f"{path}: not JSON ({exc})") from None
        return cls.from_dict(d)


# =============================================================================================
# Re-checking a policy with the rules
# =============================================================================================
class Evaluation:
    """What a policy achieves, computed by flying every branch through the rules."""

    __slots__ = ("success_probability", "expected_length", "expected_length_success", "branches",
                 "max_stations", "repeats")

    def __init__(self) -> None:
        self.success_probability = self.expected_length = self.expected_length_success = 0.0
        self.branches = self.max_stations = 0
        self.repeats: set[int] = set()

    @property
    def expected_length_given_success(self) -> float | None:
        p = self.success_probability
        return self.expected_length_success / p if p > 0 else None


def evaluate_policy(instance: Instance, policy: AdaptivePolicy, allow_repeats: bool = False,
                    annotate: bool = True) -> Evaluation:
    """Fly every branch of ``policy`` with :class:`uavgbs_env.rules.Rules` (rules 1-6) and return
    its success probability, expected length and expected length on successful branches.

    Raises :class:`PolicyError` when a leg breaks an arrival condition in the true state, a
    branch uses more than ``policy.budget`` stations, a segment ends at a station that cannot
    fail or passes a problem station without branching on its outcome, or (unless ``allow_repeats``: then they are collected in ``.repeats``) a branch
    visits a station twice. With ``annotate`` the nodes' ``probability`` and
    ``expected_length`` are set from this evaluation."""
    rules = instance.rules
    if policy.node_ids != [int(x) for x in instance.ids]:
        raise PolicyError(f"the policy was made for another instance ({policy.instance!r})")
    p = rules.p
    ev = Evaluation()
    start, dest = instance.start, instance.dest

    def walk(node: PolicyNode, i: int, v: float, h: float, seen: set[int], count: int) -> tuple[float, float, float]:
        if node.is_abort:
            ev.branches += 1
            ev.max_stations = max(ev.max_stations, count)
            out = (0.0, 0.0, 0.0)
        else:
            ln = 0.0
            seen = set(seen)
            idx = [instance.index_of(m) for m in node.segment]
            for t, j in enumerate(idx):
                last = t == len(idx) - 1
                if j == start:
                    raise PolicyError("a policy cannot return to A")
                if j in seen:
                    if not allow_repeats:
                        raise PolicyError(f"a branch visits node {instance.ids[j]} twice (rule 5)")
                    ev.repeats.add(j)
                seen.add(j)
                if j == dest and not last:
                    raise PolicyError("a segment continues after B")
                if instance.is_station[j]:
                    count += 1
                    if count > policy.budget:
                        raise PolicyError(f"a branch visits more than {policy.budget} stations")
                ln += float(instance.dist[i, j])
                if last and j != dest:
                    if not rules.can_fail(j):
                        raise PolicyError(f"segment ends at station {instance.ids[j]}, which cannot fail")
                    if not node.reveals:
                        raise PolicyError(f"segment ends at problem station {instance.ids[j]} without outcomes")
                    va, ha = rules.leg(i, j, v, h)
                    bad = rules.violation(j, va, ha)
                    if bad is not None:
                        raise PolicyError("policy flies an infeasible leg: " + bad.describe(int(instance.ids[j])))
                    vs, hs = rules.correct(j, va, ha, False)
                    vf, hf = rules.correct(j, va, ha, True)
                    Ps, Ls, LSs = walk(node.success, j, float(vs), float(hs), seen, count)
                    Pf, Lf, LSf = walk(node.failure, j, float(vf), float(hf), seen, count)
                    P = p * Ps + (1 - p) * Pf
                    out = (P, ln + p * Ls + (1 - p) * Lf, ln * P + p * LSs + (1 - p) * LSf)
                    break
                if rules.can_fail(j):
                    raise PolicyError(f"a segment passes problem station {instance.ids[j]} without branching "
                                      f"on its outcome")
                _, _, v, h, bad = rules.step(i, j, v, h, False)
                if bad is not None:
                    raise PolicyError("policy flies an infeasible leg: " + bad.describe(int(instance.ids[j])))
                i = j
            else:
                if node.reveals or idx[-1] != dest:
                    raise PolicyError("a segment without outcomes must end at B")
                ev.branches += 1
                ev.max_stations = max(ev.max_stations, count)
                out = (1.0, ln, ln)
        if annotate:
            node.probability, node.expected_length = out[0], out[1]
        return out

    P, L, LS = walk(policy.root, start, 0.0, 0.0, {start}, 0)
    ev.success_probability, ev.expected_length, ev.expected_length_success = P, L, LS
    return ev


def monte_carlo_policy(instance: Instance, policy: AdaptivePolicy, episodes: int = 10_000, seed: int = 0,
                       confidence: float = 0.95):
    """Fly the policy with failures drawn by :meth:`Rules.draw_failure` (the env's convention)
    and return the success rate as a Wilson interval (:class:`uavgbs_env.probability.Estimate`)
    and the mean length flown."""
    from uavgbs_env.probability import wilson_interval

    rules = instance.rules
    rng = np.random.default_rng(seed)
    wins, total = 0, 0.0
    for _ in range(episodes):
        route, failed = [int(instance.ids[instance.start])], []
        i, v, h = instance.start, 0.0, 0.0
        while True:
            nxt = policy.next_id(route, failed)
            if nxt is None:
                break
            j = instance.index_of(nxt)
            fail = bool(rules.draw_failure(j, rng.random()))
            _, _, v, h, bad = rules.step(i, j, v, h, fail)
            total += float(instance.dist[i, j])
            if bad is not None:
                break
            route.append(nxt)
            if fail:
                failed.append(nxt)
            if j == instance.dest:
                wins += 1
                break
            i = j
    return wilson_interval(wins, episodes, confidence), total / episodes


# =============================================================================================
# Solving
# =============================================================================================
STATUSES = ("optimal", "infeasible", "time_limit")


class AdaptiveResult:
    """The answer of :func:`solve_adaptive`. ``expected_length``: the expected total length
    flown over all outcomes (a failed branch counts what it flew before aborting);
    ``expected_length_given_success``: the expected length conditional on reaching B."""

    def __init__(self, status: str, budget: int | None, policy: AdaptivePolicy | None, seconds: float,
                 instance: str = "", p_min: float | None = None, stats: dict[str, Any] | None = None,
                 evaluation: Evaluation | None = None, levels: list[dict[str, Any]] | None = None) -> None:
        self.status, self.budget, self.policy, self.seconds = status, budget, policy, seconds
        self.instance, self.p_min = instance, p_min
        self.stats = stats or {}
        self.levels = levels or []  # p_min mode: the optimum of every budget tried
        ev = evaluation
        self.success_probability = ev.success_probability if ev else (0.0 if status == "infeasible" else None)
        self.expected_length = ev.expected_length if ev else None
        self.expected_length_given_success = ev.expected_length_given_success if ev else None
        self.branches = ev.branches if ev else 0

    def to_dict(self) -> dict[str, Any]:
        return {"status": self.status, "success_probability": self.success_probability, "budget": self.budget,
                "expected_length": self.expected_length,
                "expected_length_given_success": self.expected_length_given_success,
                "branches": self.branches, "seconds": self.seconds, "instance": self.instance,
                "p_min": self.p_min, "levels": self.levels, "stats": self.stats,
                "policy": self.policy.to_dict() if self.policy else None}

    def summary(self) -> str:
        head = f"adaptive optimum on {self.instance}"
        head += f" (p_min = {self.p_min:g})" if self.p_min is not None else ""
        head += f": {self.status}, budget {self.budget} stations per branch, {self.seconds:.3f} s"
        if self.policy is None or self.success_probability is None:
            return head
        elg = self.expected_length_given_success
        return "\n".join([head, f"  success probability: {self.success_probability:.6g}",
                          f"  expected length: {self.expected_length:.2f} m (all outcomes, failed branches "
                          f"up to their abort)",
                          f"  expected length given success: {elg:.2f} m" if elg is not None else
                          "  expected length given success: -",
                          f"  branches: {self.branches}"])


class _Solver:
    """Budget loop with decremental state-space relaxation around :class:`_Search`."""

    def __init__(self, instance: Instance, deadline: float, seed_problem: bool = False) -> None:
        self.instance, self.deadline = instance, deadline
        self.critical: dict[int, int] = {}
        if seed_problem:
            # forbid revisiting problem stations from the start (a relaxed policy likes to retry a
            # failed correction by flying out and back); off by default: carrying every visited
            # problem station splits the memo (ds2, budget 18: 569 285 states instead of 2 299)
            for j in np.flatnonzero(instance.rules.problem).tolist():
                if instance.rules.can_fail(j):
                    self.critical[j] = len(self.critical)
        self.seeded = len(self.critical)
        self.search = _Search(instance, self.critical, deadline)
        self.reach = self.search.reach
        self.stats: dict[str, Any] = {"dssr_iterations": 0, "states": 0, "labels": 0}

    def solve(self, K: int) -> tuple[AdaptivePolicy, Evaluation]:
        inst = self.instance
        if len(self.critical) > self.seeded:
            # a critical set grown for another budget would split this budget's memo for
            # nothing (measured on ds2, budgets 12-21: 28 s kept, 13.5 s restarted)
            self._fold_stats()
            self.critical = {c: b for c, b in self.critical.items() if b < self.seeded}
            self.search = _Search(inst, self.critical, self.deadline, self.reach)
        while True:
            self.stats["dssr_iterations"] += 1
            entry = self.search.value(inst.start, 0.0, 0.0, K, 0)
            policy = _to_policy(inst, self.search, entry, K)
            ev = evaluate_policy(inst, policy, allow_repeats=True)
            if not ev.repeats:
                break
            # the relaxed optimum revisits: forbid those revisits exactly and solve again
            for j in sorted(ev.repeats):
                self.critical[j] = len(self.critical)
            self._fold_stats()
            self.search = _Search(inst, self.critical, self.deadline, self.reach, prev=self.search)
        if abs(ev.success_probability - entry.P) > 1e-9 or abs(ev.expected_length - entry.L) > 1e-6 * max(1, entry.L):
            from .plan import SolverBug

            raise SolverBug(f"adaptive search claims P={entry.P}, E[L]={entry.L} but the policy flies "
                            f"P={ev.success_probability}, E[L]={ev.expected_length}")
        return policy, ev

    def _fold_stats(self) -> None:
        self.stats["states"] += self.search.stats["states"]
        self.stats["labels"] += self.search.stats["labels"]
        self.search.stats["states"] = self.search.stats["labels"] = 0

    def final_stats(self) -> dict[str, Any]:
        self._fold_stats()
        out = dict(self.stats)
        out["critical"] = self.instance.ids_of(sorted(c for c, b in self.critical.items() if b >= self.seeded))
        return out


def _to_policy(instance: Instance, search: _Search, entry: _Entry, K: int) -> AdaptivePolicy:
    ids = instance.ids

    def build(e: _Entry) -> PolicyNode:
        if not e.seg:
            return PolicyNode([])
        node = PolicyNode([int(ids[q]) for q in e.seg])
        if e.seg[-1] != instance.dest:
            node.success, node.failure = build(e.succ), build(e.fail)
        return node

    return AdaptivePolicy(build(entry), ids.tolist(), int(ids[instance.start]), int(ids[instance.dest]), K,
                          instance.name, instance.params.p)


def deterministic_minimum(instance: Instance, time_limit: float | None = None) -> int | None:
    """The fewest stations of any feasible route (no failures), by the exact label solver."""
    from .labels import solve

    plan = solve(instance, time_limit=time_limit)
    return plan.count if plan.found else None


def solve_adaptive(instance: Instance, budget: int | None = None, p_min: float | None = None,
                   time_limit: float | None = None, max_budget: int | None = None,
                   progress=None) -> AdaptiveResult:
    """The optimal closed-loop policy (see the module docstring).

    Exactly one of ``budget`` (at most that many stations on every branch: maximise
    P(success), then minimise the expected length) or ``p_min`` (the smallest budget whose
    optimum reaches ``p_min``, then as above; budgets are tried from the deterministic
    minimum up to ``max_budget``, default the station count, stopping early when P = 1).
    """
    if (budget is None) == (p_min is None):
        raise ArgumentError("give exactly one of budget=K or p_min=P")
    if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 0):
        raise ArgumentError(f"budget={budget!r} must be a non-negative integer (stations per branch)")
    if p_min is not None and (isinstance(p_min, bool) or not isinstance(p_min, (int, float))
                              or not 0.0 <= p_min <= 1.0):
        raise ArgumentError(f"p_min={p_min!r} must be a probability in [0, 1]")
    if max_budget is not None and (not isinstance(max_budget, (int, np.integer)) or max_budget < 0):
        raise ArgumentError(f"max_budget={max_budget!r} must be a non-negative integer")
    t0 = time.perf_counter()
    deadline = t0 + time_limit if time_limit is not None else math.inf
    solver = _Solver(instance, deadline)
    name = instance.name

    def done(status, K, policy=None, ev=None, levels=None):
        return AdaptiveResult(status, K, policy, time.perf_counter() - t0, name, p_min, solver.final_stats(),
                              ev, levels)

    if budget is not None:
        try:
            policy, ev = solver.solve(int(budget))
        except _Timeout:
            return done("time_limit", int(budget))
        if ev.success_probability <= 0:
            return done("infeasible", int(budget), policy, ev)
        return done("optimal", int(budget), policy, ev)

    top = instance.n_stations if max_budget is None else min(int(max_budget), instance.n_stations)
    from .labels import solve

    levels: list[dict[str, Any]] = []
    det = solve(instance, time_limit=None if time_limit is None else max(1e-3, deadline - time.perf_counter()))
    if det.status == "time_limit":
        return done("time_limit", None, levels=levels)
    if not det.found:
        return done("infeasible", None, levels=levels)
    k0 = det.count
    last = None
    for K in range(k0, top + 1):
        try:
            policy, ev = solver.solve(K)
        except _Timeout:
            return done("time_limit", K, levels=levels)
        levels.append({"budget": K, "success_probability": ev.success_probability,
                       "expected_length": ev.expected_length, "seconds": time.perf_counter() - t0})
        if progress is not None:  # e.g. the CLI's progress line after each budget
            progress(levels[-1])
        last = (K, policy, ev)
        if ev.success_probability >= p_min - EPS_P and ev.success_probability > 0:
            return done("optimal", K, policy, ev, levels)
        if ev.success_probability >= 1.0 - EPS_P:
            break
    K = last[0] if last else None
    return done("infeasible", K, levels=levels)


# =============================================================================================
# Comparison with the best fixed route
# =============================================================================================
_LEVELS: dict[int, tuple[Instance, list]] = {}


def fixed_route_levels(instance: Instance, time_limit: float | None = None) -> list:
    """The exact label solver's count-first optima for rising ``p_min``: plan ``i`` is the
    fewest-station (then shortest) route with P >= P(plan ``i-1``) + 1e-9, until P = 1 or no
    route qualifies. Every budget's best fixed-route probability is among them (cached per
    instance object)."""
    from .labels import solve

    hit = _LEVELS.get(id(instance))
    if hit is not None and hit[0] is instance:
        return hit[1]
    plans, q = [], 0.0
    while True:
        plan = solve(instance, order="count-first", p_min=q if q > 0 else None, prob_model="exact",
                     time_limit=time_limit)
        if plan.status != "optimal":
            if plan.status == "time_limit":
                raise TimeoutError(f"{instance.name}: the label solver hit its time limit at p_min={q:g}")
            break
        plans.append(plan)
        if plan.success_probability >= 1.0 - EPS_P:
            break
        q = plan.success_probability + 1e-9
    _LEVELS[id(instance)] = (instance, plans)
    return plans


def best_fixed_route(instance: Instance, budget: int, time_limit: float | None = None) -> dict[str, Any]:
    """The best fixed (open-loop) route with at most ``budget`` stations: maximum exact success
    probability, then the shortest such route.

    The probability is exact (see :func:`fixed_route_levels`); the length is the label
    solver's length-first optimum with that ``p_min`` and ``max_stations=budget``, exact too
    (``length_exact`` is kept in the result for callers that print it).
    """
    from .labels import solve

    t0 = time.perf_counter()
    levels = [pl for pl in fixed_route_levels(instance, time_limit) if pl.count <= budget]
    if not levels:
        return {"status": "infeasible", "probability": 0.0, "length": None, "count": None, "route": [],
                "length_exact": True, "seconds": time.perf_counter() - t0}
    best = levels[-1]
    plan = solve(instance, order="length-first", p_min=best.success_probability - 1e-9, prob_model="exact",
                 time_limit=time_limit, max_stations=budget)
    exact = plan.status == "optimal"
    if not exact:  # time limit: fall back to the count-first route of that level
        plan = best
    return {"status": "optimal", "probability": plan.success_probability, "length": plan.length,
            "count": plan.count, "route": plan.route, "length_exact": exact,
            "seconds": time.perf_counter() - t0}


def adaptive_vs_fixed_table(instance: Instance, budgets, time_limit: float | None = None,
                            cold: bool = True) -> list[dict[str, Any]]:
    """One row per budget K: the adaptive optimum (:func:`solve_adaptive`) beside the best
    fixed route (:func:`best_fixed_route`). Keys: ``budget``, ``adaptive_status``,
    ``adaptive_probability``, ``adaptive_expected_length``, ``adaptive_length_given_success``,
    ``adaptive_branches``, ``adaptive_seconds``, ``adaptive_states`` (states solved),
    ``adaptive_dssr_rounds``, ``adaptive_critical``, ``fixed_probability``, ``fixed_length``,
    ``fixed_count``, ``fixed_length_exact``, ``fixed_route``, ``fixed_seconds``.
    ``cold``: solve every budget from scratch (honest per-budget times); otherwise the memo
    is shared across budgets and ``adaptive_seconds`` is the incremental time."""
    rows = []
    shared = None if cold else _Solver(instance, math.inf)
    for K in budgets:
        K = int(K)
        t0 = time.perf_counter()
        solver = shared if shared is not None else _Solver(instance,
                                                           math.inf if time_limit is None else t0 + time_limit)
        try:
            policy, ev = solver.solve(K)
            status = "optimal" if ev.success_probability > 0 else "infeasible"
        except _Timeout:
            policy, ev, status = None, None, "time_limit"
        secs = time.perf_counter() - t0
        fx = best_fixed_route(instance, K, time_limit)
        fs = solver.final_stats()
        rows.append({"budget": K, "adaptive_status": status,
                     "adaptive_probability": ev.success_probability if ev else None,
                     "adaptive_expected_length": ev.expected_length if ev else None,
                     "adaptive_length_given_success": ev.expected_length_given_success if ev else None,
                     "adaptive_branches": ev.branches if ev else None, "adaptive_seconds": secs,
                     "adaptive_states": fs["states"], "adaptive_dssr_rounds": fs["dssr_iterations"],
                     "adaptive_critical": fs["critical"],
                     "fixed_probability": fx["probability"], "fixed_length": fx["length"],
                     "fixed_count": fx["count"], "fixed_length_exact": fx["length_exact"],
                     "fixed_route": fx["route"], "fixed_seconds": fx["seconds"]})
    return rows


# =============================================================================================
# Command line (``uavgbs solve --adaptive``)
# =============================================================================================
TEXT_TREE_BRANCHES, TEXT_TREE_DEPTH = 64, 3  # the text tree is cut for policies larger than this


def solve_adaptive_cli(instance: Instance, args) -> int:
    """Run ``uavgbs solve --adaptive (--budget K | --p-min P) [--json] [--time-limit S] [--plot F]``.
    Exit status 0: optimal; 1: infeasible or time limit without an answer."""
    import json

    from uavgbs_env.errors import UsageError

    budget, p_min = getattr(args, "budget", None), getattr(args, "p_min", None)
    if (budget is None) == (p_min is None):
        raise UsageError("--adaptive needs exactly one of --budget K or --p-min P")
    if budget is not None and budget < 0:
        raise UsageError(f"--budget {budget}: must be a non-negative integer (stations per branch)")
    if getattr(args, "method", "labels") != "labels":
        raise UsageError("--adaptive has its own exact solver; drop --method")
    if getattr(args, "prob_model", "exact") != "exact":
        raise UsageError("--adaptive uses the true failure model (rule 6); drop --prob-model paper")
    if getattr(args, "order", "count-first") != "count-first":
        raise UsageError("--adaptive maximises P(success), then minimises the expected length; drop --order")
    tl = getattr(args, "time_limit", None)
    if tl is not None and tl <= 0:
        raise UsageError(f"--time-limit {tl}: must be positive")
    res = solve_adaptive(instance, budget=budget, p_min=p_min, time_limit=tl)
    plot = getattr(args, "plot", None)
    if getattr(args, "json", False):
        print(json.dumps(res.to_dict()))
    else:
        print(res.summary())
        if res.levels and p_min is not None:
            print("  budgets tried: " + ", ".join(f"{lv['budget']}: P={lv['success_probability']:.6g}"
                                                  for lv in res.levels))
        if res.policy is not None and res.success_probability:
            print()
            big = res.branches > TEXT_TREE_BRANCHES
            print(res.policy.render(max_depth=TEXT_TREE_DEPTH if big else None))
            if big:
                print(f"(tree cut at depth {TEXT_TREE_DEPTH} of {res.branches} branches; --json prints all of it)")
    if plot and res.policy is not None and res.success_probability:
        from uavgbs_env.render import save_route_figure

        route, failed, _, prob = max((lf for lf in res.policy.leaves() if not lf[2].is_abort), key=lambda lf: lf[3])
        save_route_figure(instance, route, plot, failed=failed,
                          title=f"{instance.name}: adaptive, most likely branch (prob {prob:.3g})")
        if not getattr(args, "json", False):
            print(f"figure of the most likely branch written to {plot}")
    return 0 if res.status == "optimal" else 1
