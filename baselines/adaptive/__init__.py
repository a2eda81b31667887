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

from .driver import (
    STATUSES,
    AdaptiveResult,
    AdaptiveSolver,
    adaptive_vs_fixed_table,
    best_fixed_route,
    closed_loop_ceiling,
    deterministic_minimum,
    fixed_route_levels,
    solve_adaptive,
    to_policy,
)
from .evaluation import Evaluation, evaluate_policy, monte_carlo_policy
from .policy import AdaptiveChoice, AdaptivePolicy, PolicyError, PolicyNode
from .search import EPS_L, EPS_P, MARGIN, Search

__all__ = [
    "EPS_L", "EPS_P", "MARGIN", "STATUSES", "AdaptiveChoice", "AdaptivePolicy",
    "AdaptiveResult", "AdaptiveSolver", "Evaluation", "PolicyError", "PolicyNode", "Search",
    "adaptive_vs_fixed_table", "best_fixed_route", "closed_loop_ceiling", "deterministic_minimum", "evaluate_policy", "fixed_route_levels",
    "monte_carlo_policy", "solve_adaptive", "to_policy",
]
