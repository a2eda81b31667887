"""The correction rules of PROBLEM.md (rules 1-6): the single implementation.

Everything that flies a route calls this module: the route checker, the probability
evaluators, the exact solvers, the MILP's pruning, the Gymnasium environment and the
heuristics. Scalar and array arguments are both accepted where it makes sense, so a
batch of Monte Carlo states and a single env state run through the same code.

Rules, for a leg from node ``i`` to node ``j`` with errors ``(v, h)`` on leaving ``i``:

1. the leg adds ``delta * d(i, j)`` to both errors;
2. arriving at a V station needs ``v <= alpha1`` and ``h <= alpha2``; it sets ``v := 0``;
3. arriving at an H station needs ``v <= beta1`` and ``h <= beta2``; it sets ``h := 0``;
4. arriving at B needs ``v <= theta`` and ``h <= theta``;
5. a station is visited at most once (``visited`` masks);
6. at a problem station ``j`` the correction succeeds with probability ``p_j``
   (:attr:`Instance.reliability`: the station's own ``p``, else the instance's); a failed
   correction leaves the corrected axis at ``min(e, cap)``.

Limits are inclusive with a tolerance of ``TOL = 1e-9``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .leggraph import LegGraph

if TYPE_CHECKING:  # for annotations only: instance imports this module (instance -> rules -> leggraph)
    from .instance import Instance

TOL = 1e-9
V_AXIS, H_AXIS = 0, 1
AXIS_NAMES = ("v", "h")
NO_AXIS = -1


class Violation(NamedTuple):
    """An arrival condition that does not hold."""

    node: int  # index
    axis: str  # "v" or "h"
    value: float
    limit: float
    limit_name: str  # alpha1, alpha2, beta1, beta2 or theta

    def describe(self, node_id: int | None = None) -> str:
        where = f"node {node_id if node_id is not None else self.node}"
        return f"{where}: {self.axis} = {self.value:.6g} > {self.limit_name} = {self.limit:g}"


class Rules:
    """The rules bound to one instance: per-node limits, correction axes and leg growth.

    Attributes are read-only arrays indexed by node: ``lim`` (n, 2) arrival limits of
    (v, h) (``inf`` at A, which can never be arrived at), ``corr_axis`` (the axis a
    node corrects: 0 = v at V, 1 = h at H, -1 at A and B), ``problem``, ``target``
    (nodes one may fly to: all but A), ``p_success`` (the success probability of each node's
    correction, rule 6: ``Instance.reliability``; 1 where nothing can fail), ``risky``
    (``p_success < 1``: the corrections that can fail) and ``p_list`` (``p_success`` as
    Python floats, for the per-label loops). ``p`` is the instance's scalar ``params.p``.

    Which legs exist is :attr:`graph` (the sparse leg graph, CSR, built once with a k-d
    tree): :meth:`next_targets` and :meth:`next_mask` read one row of it (``O(degree)``),
    :meth:`leg` computes one leg's growth from the coordinates. The dense (n, n)
    :attr:`growth` and :attr:`dist` are ``O(n^2)`` and built lazily, for the MILP, the
    adaptive solver and tests on small instances only.
    """

    def __init__(self, instance: Instance) -> None:
        pr = instance.params
        n = instance.n
        self.instance = instance
        self.n = n
        self.delta, self.p, self.cap = pr.delta, pr.p, pr.cap
        lim = np.full((n, 2), np.inf)
        names = np.full((n, 2), "", dtype="<U6")
        lim[instance.is_v] = (pr.alpha1, pr.alpha2)
        names[instance.is_v] = ("alpha1", "alpha2")
        lim[instance.is_h] = (pr.beta1, pr.beta2)
        names[instance.is_h] = ("beta1", "beta2")
        lim[instance.dest] = (pr.theta, pr.theta)
        names[instance.dest] = ("theta", "theta")
        self.lim = _ro(lim)
        self.lim_v = _ro(lim[:, 0] + TOL)  # tolerance folded in: compare with <=
        self.lim_h = _ro(lim[:, 1] + TOL)
        self.limit_names = names
        corr = np.full(n, NO_AXIS, dtype=np.int8)
        corr[instance.is_v] = V_AXIS
        corr[instance.is_h] = H_AXIS
        self.corr_axis = _ro(corr)
        self.problem = instance.problem
        self.p_success = instance.reliability
        self.risky = _ro(self.p_success < 1.0)
        self.p_list = self.p_success.tolist()
        self._growth: np.ndarray | None = None
        target = np.ones(n, dtype=bool)
        target[instance.start] = False
        self.target = _ro(target)
        self.start, self.dest = instance.start, instance.dest

    # -- the legs ----------------------------------------------------------------
    @property
    def graph(self) -> LegGraph:
        """The sparse leg graph of this instance under these rules (built on first use)."""
        g = self.__dict__.get("_graph")
        if g is None:
            g = self.__dict__["_graph"] = LegGraph(self)
        return g

    @property
    def dist(self) -> np.ndarray:
        """(n, n) distances: :attr:`Instance.dist`, ``O(n^2)``, small instances only."""
        return self.instance.dist

    @property
    def growth(self) -> np.ndarray:
        """(n, n) ``delta * dist``: ``O(n^2)`` memory, built on first use, for the MILP,
        the adaptive solver and tests on small instances only (at scale, the leg graph's
        per-leg ``growth`` and :meth:`leg_growth`)."""
        if self._growth is None:
            self._growth = _ro(self.delta * self.instance.dist)
        return self._growth

    def distance(self, i, j):
        """``d(i, j)`` from the coordinates (:meth:`Instance.distance`, ``dist[i, j]`` bit for bit)."""
        return self.instance.distance(i, j)

    def leg_growth(self, i, j):
        """``delta * d(i, j)`` (``growth[i, j]`` bit for bit; ``i``, ``j`` scalars or arrays)."""
        return self.delta * self.instance.distance(i, j)

    # -- rule 1 ------------------------------------------------------------------
    def leg(self, i, j, v, h):
        """Errors on arrival at ``j`` after flying from ``i`` with ``(v, h)`` (``i``, ``j``
        node indices or index arrays, broadcasting)."""
        g = self.leg_growth(i, j)
        return v + g, h + g

    # -- rules 2-4 ---------------------------------------------------------------
    def admissible(self, j: int, v, h):
        """Whether arriving at ``j`` with errors ``(v, h)`` is allowed (arrays broadcast)."""
        return (v <= self.lim_v[j]) & (h <= self.lim_h[j]) & self.target[j]

    def violation(self, j: int, v: float, h: float) -> Violation | None:
        """The first arrival condition at ``j`` that ``(v, h)`` breaks, or ``None``."""
        if not self.target[j]:
            return Violation(j, "v", float(v), -np.inf, "start (A cannot be revisited)")
        if v > self.lim_v[j]:
            return Violation(j, "v", float(v), float(self.lim[j, 0]), str(self.limit_names[j, 0]))
        if h > self.lim_h[j]:
            return Violation(j, "h", float(h), float(self.lim[j, 1]), str(self.limit_names[j, 1]))
        return None

    # -- rules 2, 3 and 6 --------------------------------------------------------
    def residual(self, e):
        """Rule 6: the corrected error after a failed correction."""
        if type(e) is float:  # a Python float (the label solver's atoms): the same value, faster
            return min(e, float(self.cap))
        return np.minimum(e, self.cap)

    def correct(self, j: int, v, h, failed=False):
        """Errors after the correction at ``j`` (no-op at A and B; ``failed`` may be an array)."""
        axis = self.corr_axis[j]
        if axis == NO_AXIS:
            return v, h
        e = v if axis == V_AXIS else h
        if np.ndim(failed) == 0:
            out = self.residual(e) if failed else 0.0 * e
        else:
            out = np.where(failed, self.residual(e), 0.0)
        return (out, h) if axis == V_AXIS else (v, out)

    def reach(self, v, h):
        """Metres one can fly from errors ``(v, h)`` before ``v`` passes ``alpha1`` (the limit
        at which a V station corrects it) or ``h`` passes ``beta2`` (likewise at an H station);
        ``inf`` without drift (``delta = 0``). Arrays broadcast."""
        pr = self.instance.params
        if self.delta > 0:
            return np.minimum(pr.alpha1 - v, pr.beta2 - h) / self.delta
        return np.full(np.shape(v), np.inf)

    def can_fail(self, j: int) -> bool:
        """Whether the correction at ``j`` can fail (a problem station with ``p_j < 1``)."""
        return bool(self.risky[j])

    def draw_failure(self, j, u):
        """Rule 6 sampling convention shared by the env and Monte Carlo: with ``u`` uniform
        on [0, 1), the correction at ``j`` fails iff ``j`` is a problem station and ``u >= p_j``
        (``j`` and ``u`` scalars or arrays, broadcasting)."""
        return self.problem[j] & (u >= self.p_success[j])

    # -- one whole leg -----------------------------------------------------------
    def step(self, i: int, j: int, v: float, h: float, failed: bool = False):
        """Fly ``i -> j``, check arrival, correct. Returns ``(v_arr, h_arr, v_out, h_out, violation)``;
        on a violation the errors out are the arrival errors."""
        va, ha = self.leg(i, j, v, h)
        bad = self.violation(j, va, ha)
        if bad is not None:
            return va, ha, va, ha, bad
        vo, ho = self.correct(j, va, ha, failed)
        return va, ha, float(vo), float(ho), None

    def revisit(self, j: int) -> Violation:
        """Rule 5: the violation of flying to ``j`` again (a station already on the route)."""
        return Violation(j, "v", float("nan"), float("nan"), "rule 5 (already visited)")

    # -- batched forms (arrays of target nodes) ---------------------------------
    def leg_ok(self, j, g, v, h):
        """Whether a leg of growth ``g`` into ``j`` (arrays broadcast, ``j`` an index array)
        leaving with ``(v, h)`` meets ``j``'s arrival limits: the exact comparison of
        :meth:`next_mask` (``g <= limit - e``), so masks built from it agree bit for bit."""
        return (g <= self.lim_v[j] - v) & (g <= self.lim_h[j] - h) & self.target[j]

    def correct_batch(self, j, v, h, failed=False):
        """:meth:`correct` for an array of nodes ``j`` (``failed`` broadcasts): the axis
        each ``j`` corrects becomes 0, or ``min(e, cap)`` where ``failed``."""
        axis = self.corr_axis[j]
        failed = np.asarray(failed, dtype=bool)
        v_out = np.where(axis == V_AXIS, np.where(failed, self.residual(v), 0.0), v)
        h_out = np.where(axis == H_AXIS, np.where(failed, self.residual(h), 0.0), h)
        return v_out, h_out

    # -- vectorised next-node mask (rule 5 through ``visited``) ------------------
    def arrival_errors(self, i: int, v: float, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Errors on arrival at every node when leaving ``i`` with ``(v, h)`` (``O(n)``
        per call, from the coordinates)."""
        g = self.delta * self.instance.distances(i)
        return v + g, h + g

    def next_targets(self, i: int, v: float, h: float, visited: np.ndarray | None = None,
                     order: str = "index") -> np.ndarray:
        """Indices of the nodes one may fly to next from ``i`` with errors ``(v, h)``: exactly
        ``np.flatnonzero(next_mask(i, v, h, visited))``, read from row ``i`` of the leg
        graph in ``O(degree)``. ``order="index"``: ascending index; ``order="b"``: closest
        to B first (B first of all), the leg graph's row order (the env's candidates).

        Exact: a node outside the row has ``delta d(i, j) > min(lim_v[j], lim_h[j])`` (or
        is A or ``i``), and since ``v, h >= 0``, ``lim - v <= lim`` in floating point, so
        the comparison below fails for it too."""
        g = self.graph
        a, b = g.indptr[i], g.indptr[i + 1]
        js = g.indices[a:b]
        gr = g.growth[a:b]
        ok = (gr <= self.lim_v[js] - v) & (gr <= self.lim_h[js] - h)
        if visited is not None:
            ok &= ~visited[js]
        js = js[ok]
        if order == "index":
            js = np.sort(js)
        elif order != "b":
            raise ValueError(f"order={order!r}: expected 'index' or 'b'")
        return js

    def next_mask(self, i: int, v: float, h: float, visited: np.ndarray | None = None) -> np.ndarray:
        """Boolean (n,) mask of the nodes one may fly to next from ``i`` with errors ``(v, h)``:
        the arrival condition holds, the node is not A, not ``i`` and not in ``visited``
        (``(g <= lim_v - v) & (g <= lim_h - h)`` on the legs of row ``i`` of the leg graph:
        ``O(degree)`` work plus an (n,) zero fill)."""
        m = np.zeros(self.n, dtype=bool)
        m[self.next_targets(i, v, h, visited, order="b")] = True
        return m


def leg_ok_gathered(g, lim_v, lim_h, v, h):
    """:meth:`Rules.leg_ok` with the targets' limits already gathered (``lim_v[j]``,
    ``lim_h[j]``, tolerance included; ``-inf`` where ``j`` is not a target): a fresh bool
    array. ``g <= a and g <= b`` is ``g <= min(a, b)`` exactly (no rounding in ``min``),
    so the result is :meth:`leg_ok`'s bit for bit. ``lim_v`` and ``lim_h`` are
    overwritten (pass gathered copies)."""
    np.subtract(lim_v, v, out=lim_v)
    np.subtract(lim_h, h, out=lim_h)
    np.minimum(lim_v, lim_h, out=lim_v)
    return np.less_equal(g, lim_v)


class StackedRules(Rules):
    """The rules of several instances with the same parameters, nodes numbered
    ``k * n + j`` for node ``j`` of the k-th instance: the batched methods
    (``leg_ok``, ``correct_batch``, ``admissible``, ``draw_failure``) of :class:`Rules`
    on flat node indices, so a vector env over different instances keeps every limit
    check and correction in this module. Only the per-node arrays are stacked (no
    distance matrix): ``leg``/``next_mask``/``growth`` are not available."""

    def __init__(self, rules: list[Rules]) -> None:  # noqa: D107 (no super().__init__: no dense arrays)
        first = rules[0]
        if any((r.delta, r.p, r.cap) != (first.delta, first.p, first.cap) or r.n != first.n for r in rules):
            raise ValueError("StackedRules: all instances need the same parameters and node count")
        self.instance = None
        self.n = first.n * len(rules)
        self.delta, self.p, self.cap = first.delta, first.p, first.cap
        for name in ("lim", "lim_v", "lim_h", "corr_axis", "problem", "target", "p_success", "risky"):
            setattr(self, name, _ro(np.concatenate([getattr(r, name) for r in rules])))
        self.p_list = self.p_success.tolist()
        self.limit_names = np.concatenate([r.limit_names for r in rules])

    def set_block(self, k: int, rules: Rules) -> None:
        """Replace the k-th instance's rules (same parameters and node count)."""
        if (rules.delta, rules.p, rules.cap) != (self.delta, self.p, self.cap):
            raise ValueError("StackedRules.set_block: different parameters")
        n = rules.n
        for name in ("lim", "lim_v", "lim_h", "corr_axis", "problem", "target", "p_success", "risky"):
            a = getattr(self, name)
            a.setflags(write=True)
            a[k * n:(k + 1) * n] = getattr(rules, name)
            a.setflags(write=False)
        self.p_list[k * n:(k + 1) * n] = rules.p_list
        self.limit_names[k * n:(k + 1) * n] = rules.limit_names


def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a
