"""The flight model: one leg at a time, scalar or batched, through :class:`Rules` only.

:func:`advance` flies one leg of one UAV and returns the new :class:`FlightState` or the
violated arrival condition; :func:`advance_batch` does the same for N UAVs at once in
numpy. Neither writes a correction or checks a limit itself: growth, limits and
corrections are :class:`uavgbs_env.rules.Rules` methods (``leg``, ``violation``,
``correct`` and their batched forms ``admissible``, ``correct_batch``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .rules import Rules, Violation


class FlightState(NamedTuple):
    """One UAV in flight: node index, errors on leaving it, visited nodes, metres flown,
    stations visited and the failed corrections so far (node indices)."""

    node: int
    v: float = 0.0
    h: float = 0.0
    visited: frozenset = frozenset()
    length: float = 0.0
    stations: int = 0
    failed: tuple = ()

    @classmethod
    def start(cls, rules: Rules) -> FlightState:
        return cls(rules.start, 0.0, 0.0, frozenset([rules.start]))


def advance(rules: Rules, state: FlightState, j: int, failed: bool = False
            ) -> tuple[FlightState, Violation | None]:
    """Fly ``state.node -> j``. On a violation the state is returned unchanged with it;
    ``failed`` applies only at a problem station (rule 6)."""
    j = int(j)
    if j == state.node or j in state.visited:
        return state, rules.revisit(j)
    va, ha = rules.leg(state.node, j, state.v, state.h)
    bad = rules.violation(j, va, ha)
    if bad is not None:
        return state, bad
    failed = bool(failed) and bool(rules.problem[j])
    vo, ho = rules.correct(j, va, ha, failed)
    return FlightState(j, float(vo), float(ho), state.visited | {j}, state.length + float(rules.distance(state.node, j)),
                       state.stations + int(rules.corr_axis[j] >= 0),
                       state.failed + ((j,) if failed else ())), None


class BatchStep(NamedTuple):
    v_arr: np.ndarray
    h_arr: np.ndarray
    v_out: np.ndarray
    h_out: np.ndarray
    ok: np.ndarray


def advance_batch(rules: Rules, node, v, h, visited, j, failed=None) -> BatchStep:
    """N legs ``node[k] -> j[k]`` at once: errors on arrival, errors out (after the
    correction, ``failed[k]`` applying at problem stations) and ``ok`` (arrival limits
    held, ``j`` not A, not the current node, not visited). Where not ``ok`` the errors
    out are the arrival errors (as :meth:`Rules.step`). ``visited`` (N, n) is not changed."""
    node = np.asarray(node, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    v = np.asarray(v, dtype=float)
    h = np.asarray(h, dtype=float)
    va, ha = rules.leg(node, j, v, h)
    ok = rules.admissible(j, va, ha) & (j != node) & ~np.asarray(visited, dtype=bool)[np.arange(len(j)), j]
    f = np.zeros(len(j), dtype=bool) if failed is None else np.asarray(failed, dtype=bool) & rules.problem[j]
    vo, ho = rules.correct_batch(j, va, ha, f)
    vo = np.where(ok, vo, va)
    ho = np.where(ok, ho, ha)
    return BatchStep(va, ha, vo, ho, ok)
