"""The seed paper's method: a mixed-integer linear programme, solved lexicographically.

The model (Pyomo, any MILP solver; HiGHS by default) finds the same optimum as the
label solver (:mod:`baselines.labels`) and is kept as the paper's reference formulation
and an independent certificate. Every constant comes from ``instance.rules``.

Variables (on a pruned arc set ``E``, see below)
------------------------------------------------
``x[e]`` binary: arc ``e = (i, j)`` is flown. Every station is entered and left at most
once (``in(j) = out(j) = y(j) <= 1``), A is left once, B entered once.

Errors, as arc flows. A station corrects one axis (``corr``: v at V, h at H) and
*carries* the other (``carried``): after a correction the corrected axis is 0 and the
carried one keeps its arrival value. ``w[e]`` (arcs out of a station) is the carried
error of the tail times ``x[e]``; arcs out of A carry nothing. The arrival errors per
axis at a node ``j`` are then linear (the ``arr_v``/``arr_h`` expressions)::

    arr_a(j) = sum_{e=(i,j): carried(i)=a} w[e] + sum_{e=(i,j)} g[e] x[e]

because the tail either carries axis ``a`` (its carried error arrives plus the leg's
growth ``g = rules.growth``) or has just corrected it (only the growth arrives). The
carried error leaves ``j`` on its out-arc: ``sum_out w = arr_carried(j)(j)``
(the ``out_v``/``out_h`` expressions are the errors after correction). Arrival limits
are per arc, which is the tightest big-M the limits allow (one constant per arc, no
blanket M): ``lo(i) x[e] <= w[e] <= (min(hi(i), lim_a(j)) - g[e]) x[e]`` with ``a =
carried(i)``; the other axis arrives with ``g[e]`` alone, checked once in the pruning.
``lo``/``hi`` are bounds on the carried error at ``i`` (below).

Elementary routes, no subtours. A second flow ``q[e]`` counts the stations flown so
far (Gavish-Graves): ``sum_out q - sum_in q = y(j)`` at every station, ``q = 0`` out of
A, ``hopsA(i) x[e] <= q[e] <= (K - hopsB(j)) x[e]``. A disconnected cycle ``C`` would
need ``sum_{j in C} (out - in) = |C| > 0``, but every arc with ``x = 1`` touching ``C``
lies inside ``C`` (in = out = 1 at each of its nodes, and arcs with ``x = 0`` carry
``q = 0``), so the left side sums to 0: no integer solution has a cycle. (The error
flow alone does not suffice: it rules out cycles of one kind of station only, since
a V-H-V cycle resets each axis on the way round.)

Chance constraint (``paper`` model)
-----------------------------------
For every problem station ``s`` (corrected axis ``a``): binary ``t[s]`` "its lone
failure is tolerated" (``t <= y``). The failed correction leaves ``r(s) = min(e, cap)``
where ``e = arr_a(s)``; exactly, with a binary ``z[s]`` choosing the branch of the min:
``R(s) >= e - E(1 - t) - (E - cap) z`` and ``R(s) >= cap (t + z - 1)`` with ``E`` the
arrival limit of ``a`` at ``s`` (both branches are lower bounds on ``r``, and the
solver may take the smaller; ``z`` is dropped when ``E <= cap`` or the arrival error
is provably ``>= cap``). ``R(s) = sum_out rho_emit`` is the *pending residual* sent on
axis ``a``; it is passed on (``rho_pass``, conservation ``out >= in``) through the
stations carrying ``a`` and absorbed by the next station correcting ``a``, and on every
arc it sits on, the nominal error plus it must fit the head's limit:
``rho_pass + w + g x <= lim_a(j) x`` and ``rho_emit + g x <= lim_a(j) x``, with
``rho <= cap x``. Between two corrections of an axis there is one pending scenario at
most, so one pair of flows suffices. Then ``sum_s (y(s) - t(s)) log p >= log p_min``
is the log of ``prod p >= p_min`` over the stations whose lone failure breaks the
route. The ``exact`` model is not linear in this form: ``--method labels`` handles it.

Rule-7 verdicts also give two families of cuts per problem station ``s``: ``t(s) <=
sum of x`` over the out-arcs that allow its failure to be tolerated, and ``sum of x <=
t(s)`` over the out-arcs that are only usable with it tolerated.

Lexicographic solve
-------------------
``count-first``: stage 1 minimises the station count (``K*``), stage 2 fixes ``count =
K*`` and minimises the length. ``length-first``: stage 1 minimises the length ``L*``,
stage 2 requires ``length <= L* (1 + 1e-9)`` and minimises the count. Stage 2 is
warm-started from stage 1's route, which also bounds it (rules 4-5). Every route goes
through :func:`baselines.plan.make_plan` (re-simulated by the route checker).

*Deepening.* A stage is solved by rounds of growing objective limits: ``count <= K``
for ``K = K0, K0 + 1, ...`` or ``length <= LB (1 + 0.005 t)`` (then doubling steps),
starting at the pruning's lower bound. Each round prunes with its limit (rules 4-7) and
minimises over the routes within it. An infeasible round proves that no route is within
its limit, so the next round also gets ``count >= K + 1`` / ``length >= limit``; the
first feasible round's optimum is the stage's optimum, because every better route is
within that limit and hence in that round's model. The last round has no limit (or the
incumbent's, which contains the incumbent), so the rounds together are exact. A round
gets a time slice (8 s); if the solver found a route better than the limit by then, the
round restarts with that route's objective as its limit (again a valid bound, and a
smaller model), seeded with it; otherwise it runs to the end. ``deepen=False`` solves each stage as one model (the plain
formulation). ``stats["stages"][k]["rounds"]`` records every round.

*Trust.* Counts are integers, so "optimal" needs ``ceil(bound) >= count``; lengths need
the gap below 1e-6 (the default MIP gap is 0, not HiGHS's 1e-4). The objective of the
loaded solution is recomputed (``c x``): HiGHS 1.16 was seen to report a wrong objective
and bound after a MIP start that is already optimal; then the round is re-solved
without the start and the mismatch is kept in ``stats["solver_objective_mismatch"]``.

Arc pruning (each rule removes only arcs no feasible route of the stage can use)
------------------------------------------------------------------------------
1. *Leg limits*: on arrival at ``j`` both errors are at least ``g(i, j)``, so an arc
   with ``g(i, j)`` above either arrival limit of ``j`` is infeasible. No arc enters A
   or leaves B; no self-loops.
2. *Carried error*: the carried error at a station ``i`` is its arrival error on that
   axis, at least ``lo(i) = min over in-arcs (k, i) of g(k, i) + [k carries the same
   axis] lo(k)`` and at most ``hi(i) = min(lim(i), max over in-arcs of g(k, i) + [same]
   hi(k))`` (fixed-point iterations from 0 and from the limit; every iterate is a valid
   bound by induction along the route). Arc ``(i, j)`` needs ``lo(i) + g(i, j) <=
   lim_carried(i)(j)``.
3. *A-B paths*: an arc lies on a route only if its tail is reachable from A and B is
   reachable from its head in the pruned graph (forward and backward BFS; the BFS levels
   give ``hopsA(i)``, the fewest stations from A to ``i`` with ``i``, and ``hopsB(j)``,
   the fewest from ``j`` to B with ``j``, as ``baselines.labels.hop_lower_bounds``).
4. *Count bound* ``K``: a route using ``(i, j)`` has at least ``hopsA(i) + hopsB(j)``
   stations, so with ``count <= K`` (a round's limit; stage 2 of count-first: ``K*``; a
   stage with an incumbent: its count, since a worse route cannot be optimal) arcs
   above ``K`` go.
5. *Length bound* ``L``: a route using ``(i, j)`` is at least ``dA(i) + d(i, j) + dB(j)``
   long (shortest-path distances in the pruned graph, Dijkstra); with ``length <= L``
   (a round's limit; stage 2 of length-first: ``L* (1 + 1e-9)``; a stage with an
   incumbent: its length, e.g. stage 1's route in stage 2 of count-first) longer arcs go.
6. *Count bound over error states* (:func:`state_keep_arcs`): the relaxation that forgets
   elementarity (rule 5 of PROBLEM.md) but follows the errors. After a correction the
   state is one number, the effective carried error, plus (paper model) the station's
   own pending residual and the breaks used; smaller is never worse in each, so "the
   largest carried error from which B is reachable with ``t`` more stations" and "the
   least carried error at ``i`` after ``t`` stations" are exact max/min recursions. An
   arc is kept only if some split of the ``K`` stations (and of the allowed breaks)
   connects the two through it. Residuals are rounded down (a relaxation).
7. *Length bound over error states* (:func:`state_length_lb`): the same relaxation with
   the carried error rounded down to a grid; a Bellman-Ford iteration gives the least
   length from each state to B, so an arc costs at least ``dA(i) + d(i, j) +
   D(state at j)``. Split by the tail's tolerance, it says which out-arcs of a problem
   station allow or need its lone failure tolerated (the cuts above).
Removing arcs changes the bounds, so rules 2-7 repeat until nothing changes. Every
route the label solver finds must survive them; the tests check that on many instances.
"""

from uavgbs_env.probability import LOG_P_TOL

from .backends import (
    HIGHS_NAMES,
    SolverUnavailable,
    StageResult,
    check_solver,
    export_model,
    run_highs,
    run_pyomo,
)
from .driver import DEEPEN_EPS, LENGTH_TOL, MILP_MAX_NODES, SLICE_SECONDS, route_length, solve_milp
from .model import build_model, extract_route, max_violation, route_values, set_values
from .pruning import C_LEVELS, RHO_LEVELS, ArcSet, max_breaks, prune_arcs, state_keep_arcs, state_length_lb

__all__ = [
    "C_LEVELS", "DEEPEN_EPS", "HIGHS_NAMES", "LENGTH_TOL", "MILP_MAX_NODES", "LOG_P_TOL", "RHO_LEVELS", "SLICE_SECONDS", "ArcSet",
    "SolverUnavailable", "StageResult", "build_model", "check_solver", "export_model", "extract_route",
    "max_breaks", "max_violation", "prune_arcs", "route_length", "route_values", "run_highs", "run_pyomo",
    "set_values", "solve_milp", "state_keep_arcs", "state_length_lb",
]
