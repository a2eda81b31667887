"""The flight model: one leg at a time, scalar or batched, through :class:`Rules` only.

:func:`fly` flies one leg ``i -> j`` from errors ``(v, h)`` and returns its :class:`Leg`
record (errors on arrival and after the correction, the violated arrival condition);
:func:`advance` flies one leg of one UAV's :class:`FlightState` and returns the new state
or the violated condition; :func:`fly_batch` / :func:`advance_batch` do the same for N
UAVs at once in numpy. This is the one flight model: the env, the route checker, the
heuristics, the adaptive policy evaluation, the brute force and the reproduction's route
reconstruction all fly through it. Nothing here writes a correction or checks a limit
itself: growth, limits and corrections are :class:`uavgbs_env.rules.Rules` methods
(``leg``, ``violation``, ``correct`` and their batched forms ``admissible``,
``correct_batch``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .rules import Rules, Violation


class FlightState(NamedTuple):
    """One UAV in flight: node index, errors on leaving it, visited nodes, metres flown,
    stations visited, the failed corrections so far (node indices) and the route flown
    (node indices, A first). Immutable: :func:`advance` returns a new state."""

    node: int
    v: float = 0.0
    h: float = 0.0
    visited: frozenset[int] = frozenset()
    length: float = 0.0
    stations: int = 0
    failed: tuple[int, ...] = ()
    route: tuple[int, ...] = ()

    @classmethod
    def start(cls, rules: Rules) -> FlightState:
        """At A with no error; only A visited."""
        return cls(rules.start, 0.0, 0.0, frozenset([rules.start]), route=(rules.start,))

    def copy(self) -> FlightState:
        """The state itself (immutable): kept for callers of the old mutable state."""
        return self

    def mask(self, n: int) -> np.ndarray:
        """The visited set as a boolean (n,) array."""
        m = np.zeros(n, dtype=bool)
        m[list(self.visited)] = True
        return m

    def after(self, leg: Leg, rules: Rules) -> FlightState:
        """The state at ``leg.j`` after flying ``leg`` from this state (``leg`` held)."""
        j = leg.j
        return FlightState(j, leg.v_out, leg.h_out, self.visited | {j}, self.length + leg.d,
                           self.stations + int(rules.corr_axis[j] >= 0),
                           self.failed + (j,) if leg.failed else self.failed, self.route + (j,))

    def broken(self, leg: Leg, rules: Rules) -> FlightState:
        """The state at ``leg.j`` with the arrival errors, where ``leg`` broke an arrival
        condition: the UAV got there and the mission ended (no correction)."""
        j = leg.j
        return FlightState(j, leg.v_arr, leg.h_arr, self.visited | {j}, self.length + leg.d,
                           self.stations + int(rules.corr_axis[j] >= 0), self.failed, self.route + (j,))


class Leg(NamedTuple):
    """One leg flown ``i -> j`` of ``d`` metres: errors on arrival, errors out (after the
    correction; the arrival errors on a violation), whether the correction failed and the
    violated arrival condition (``None``: it held)."""

    i: int
    j: int
    d: float
    v_arr: float
    h_arr: float
    v_out: float
    h_out: float
    failed: bool
    violation: Violation | None


def fly(rules: Rules, i: int, j: int, v: float, h: float, failed: bool = False, check: bool = True) -> Leg:
    """Fly ``i -> j`` leaving ``i`` with ``(v, h)``: grow the errors, check the arrival at
    ``j``, correct there (``failed`` applies only at a problem station, rule 6). Rule 5
    (visited nodes) is the caller's, or :func:`advance`'s. ``check=False``: the caller
    already knows the leg is admissible (the env's action mask, built by the leg graph's
    exact comparison ``g <= limit - e``), so the arrival is not checked again."""
    va, ha = rules.leg(i, j, v, h)
    d = float(rules.distance(i, j))
    bad = rules.violation(j, va, ha) if check else None
    if bad is not None:
        return Leg(i, j, d, float(va), float(ha), float(va), float(ha), False, bad)
    failed = bool(failed) and bool(rules.problem[j])
    vo, ho = rules.correct(j, va, ha, failed)
    return Leg(i, j, d, float(va), float(ha), float(vo), float(ho), failed, None)


def advance(rules: Rules, state: FlightState, j: int, failed: bool = False
            ) -> tuple[FlightState, Violation | None]:
    """Fly ``state.node -> j``. On a violation the state is returned unchanged with it;
    ``failed`` applies only at a problem station (rule 6)."""
    j = int(j)
    if j == state.node or j in state.visited:
        return state, rules.revisit(j)
    leg = fly(rules, state.node, j, state.v, state.h, failed)
    if leg.violation is not None:
        return state, leg.violation
    return state.after(leg, rules), None


class BatchStep(NamedTuple):
    v_arr: np.ndarray
    h_arr: np.ndarray
    v_out: np.ndarray
    h_out: np.ndarray
    ok: np.ndarray


def fly_batch(rules: Rules, i, j, v, h, failed=None) -> BatchStep:
    """:func:`fly` for many legs at once (``i``, ``j`` index scalars or arrays, ``v``, ``h``
    and ``failed`` arrays, broadcasting): errors on arrival, errors out (after the
    correction, ``failed`` applying at problem stations) and ``ok`` (arrival limits held,
    ``j`` not A). Where not ``ok`` the errors out are the arrival errors. No rule 5."""
    va, ha = rules.leg(i, j, v, h)
    ok = rules.admissible(j, va, ha)
    f = np.zeros(np.shape(ok), dtype=bool) if failed is None else np.asarray(failed, dtype=bool) & rules.problem[j]
    vo, ho = rules.correct_batch(j, va, ha, f)
    return BatchStep(va, ha, np.where(ok, vo, va), np.where(ok, ho, ha), ok)


def advance_batch(rules: Rules, node, v, h, visited, j, failed=None) -> BatchStep:
    """N legs ``node[k] -> j[k]`` at once: errors on arrival, errors out (after the
    correction, ``failed[k]`` applying at problem stations) and ``ok`` (arrival limits
    held, ``j`` not A, not the current node, not visited). Where not ``ok`` the errors
    out are the arrival errors (as :meth:`Rules.step`). ``visited`` (N, n) is not changed."""
    node = np.asarray(node, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    b = fly_batch(rules, node, j, np.asarray(v, dtype=float), np.asarray(h, dtype=float), failed)
    ok = b.ok & (j != node) & ~np.asarray(visited, dtype=bool)[np.arange(len(j)), j]
    return BatchStep(b.v_arr, b.h_arr, np.where(ok, b.v_out, b.v_arr), np.where(ok, b.h_out, b.h_arr), ok)


def start_from(rules: Rules, route: list[int], rng: np.random.Generator | None = None, candidates: int = 16,
               max_steps: int | None = None) -> FlightState:
    """Exploring starts: the state after flying ``route`` (node indices, A first) with every
    correction held; with ``rng``, one more leg to a uniformly random node among the first
    ``candidates`` feasible ones closest to B (the envs' candidates in their ``"b"`` order;
    the same K nodes under either order, but where the ``"relaxed"`` order truncates), never B, after
    which a move is left (none such: the route's end). Both envs start episodes here
    (``reset(options={"start_route" / "start_routes": ..., "branch": True})``).

    Raises ``ValueError`` naming the node for a route that is not from A, breaks a rule,
    reaches B or leaves no move (within ``max_steps`` steps)."""
    n, dest = len(rules.corr_axis), rules.dest
    if not route or int(route[0]) != rules.start:
        raise ValueError(f"a route of node indices starting at A (index {rules.start})")
    cap = max_steps if max_steps is not None else n

    def moves(s: FlightState) -> np.ndarray:
        if len(s.route) - 1 >= cap:
            return np.zeros(0, np.int64)
        return rules.next_targets(s.node, s.v, s.h, s.mask(n), order="b")

    state = FlightState.start(rules)
    for j in route[1:]:
        j = int(j)
        if not 0 <= j < n:
            raise ValueError(f"node index {j} is out of range 0..{n - 1}")
        if j == dest:
            raise ValueError(f"node index {j} is B: a start route ends before B")
        state, bad = advance(rules, state, j)
        if bad is not None:
            raise ValueError(f"node index {j}: {bad.describe()}")
    nxt = moves(state)
    if not nxt.size:
        raise ValueError("no move is left after the route")
    if rng is not None:
        options = nxt[:candidates]
        for j in rng.permutation(options[options != dest]):
            after, _ = advance(rules, state, int(j))  # j is feasible
            if moves(after).size:
                return after
    return state
