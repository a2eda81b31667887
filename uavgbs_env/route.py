"""The route checker: fly a route through the rules and record every arrival.

``simulate`` is what "re-checkable" means in this toolkit: every plan a solver prints
can be passed here (optionally with a set of failed corrections) and must come out
feasible with the same length.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from .errors import UAVGBSError
from .flight import FlightState, fly, fly_batch
from .instance import Instance
from .rules import Violation


class RouteError(UAVGBSError, ValueError):
    """A route names an unknown node, or a failure names a station that cannot fail."""


@dataclass(frozen=True)
class LegRecord:
    """One arrival: the leg flown to ``node_id`` and the correction made there."""

    node_id: int
    kind: str
    problem: bool
    leg: float  # metres of this leg
    distance: float  # metres flown so far
    v_arrival: float
    h_arrival: float
    limit_v: float
    limit_h: float
    ok: bool
    failed: bool  # the correction here failed (only at problem stations)
    v_after: float
    h_after: float


@dataclass(frozen=True)
class RouteTrace:
    """The outcome of flying a route: feasible or not, and where it broke."""

    route: list[int]  # node ids, A first
    legs: list[LegRecord]
    feasible: bool  # every arrival held and the route ends at B
    complete: bool  # the route ends at B
    length: float  # metres flown up to the end or the break
    count: int  # stations visited (A and B not counted)
    broken_at: int | None = None  # node id where it broke
    reason: str = ""  # why it is infeasible ("" when feasible)
    violation: Violation | None = field(default=None, repr=False)

    def table(self) -> str:
        """The per-arrival error trace as a fixed-width text table."""
        head = (f"{'#':>3} {'node':>6} {'kind':<5} {'leg m':>10} {'dist m':>11} {'v arr':>8} {'h arr':>8} "
                f"{'lim v':>6} {'lim h':>6} {'v out':>7} {'h out':>7}  note")
        lines = [head, "-" * len(head)]

        def lim(x):
            return "-" if not np.isfinite(x) else f"{x:g}"

        for k, r in enumerate(self.legs):
            kind = r.kind + ("*" if r.problem else "")
            note = "" if r.ok else "VIOLATED"
            if r.failed:
                note = "correction failed" + (", " + note if note else "")
            lines.append(f"{k:>3} {r.node_id:>6} {kind:<5} {r.leg:>10.2f} {r.distance:>11.2f} {r.v_arrival:>8.3f} "
                         f"{r.h_arrival:>8.3f} {lim(r.limit_v):>6} {lim(r.limit_h):>6} {r.v_after:>7.3f} "
                         f"{r.h_after:>7.3f}  {note}")
        lines.append(f"{'feasible' if self.feasible else 'INFEASIBLE: ' + self.reason}; "
                     f"{self.count} stations, {self.length:.2f} m  (* = problem station)")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("violation", None)
        return d


def _as_indices(instance: Instance, route: Sequence[int], ids: bool) -> list[int]:
    if ids:
        try:
            return instance.indices_of(route)
        except KeyError as exc:
            raise RouteError(str(exc.args[0])) from None
    out = [int(i) for i in route]
    bad = [i for i in out if not 0 <= i < instance.n]
    if bad:
        raise RouteError(f"{instance.name}: node index {bad[0]} out of range 0..{instance.n - 1}")
    return out


def simulate(instance: Instance, route: Sequence[int], failed: Iterable[int] = (), ids: bool = True) -> RouteTrace:
    """Fly ``route`` (node ids, or indices with ``ids=False``), A first.

    ``failed`` names the stations (same addressing) whose correction fails; each must be
    a problem station on the route. A route that does not end at B is simulated as far as
    it goes and reported ``complete=False``.
    """
    rules = instance.rules
    idx = _as_indices(instance, route, ids)
    fail_idx = set(_as_indices(instance, list(failed), ids))
    for f in sorted(fail_idx):
        if not instance.problem[f]:
            raise RouteError(f"{instance.name}: node {instance.ids[f]} is not a problem station; "
                             f"only problem stations can fail")
        if f not in idx:
            raise RouteError(f"{instance.name}: failed station {instance.ids[f]} is not on the route")
    route_ids = instance.ids_of(idx)
    if not idx or idx[0] != instance.start:
        raise RouteError(f"{instance.name}: a route starts at A (id {instance.ids[instance.start]}), "
                         f"got {route_ids[:1] or 'an empty route'}")
    legs: list[LegRecord] = []
    state = FlightState.start(rules)
    reason, broken, viol = "", None, None
    for pos in range(1, len(idx)):
        i, j = idx[pos - 1], idx[pos]
        if j in state.visited:
            reason, broken = f"node {instance.ids[j]} visited twice (rule 5)", int(instance.ids[j])
            break
        if i == instance.dest:
            reason, broken = "the route continues after B", int(instance.ids[j])
            break
        leg = fly(rules, i, j, state.v, state.h, j in fail_idx)
        bad = leg.violation
        legs.append(LegRecord(int(instance.ids[j]), str(instance.kinds[j]), bool(instance.problem[j]), leg.d,
                              state.length + leg.d,
                              leg.v_arr, leg.h_arr, float(rules.lim[j, 0]), float(rules.lim[j, 1]), bad is None,
                              leg.failed, leg.v_out, leg.h_out))
        if bad is not None:
            state = state.broken(leg, rules)
            viol, broken = bad, int(instance.ids[j])
            reason = bad.describe(int(instance.ids[j]))
            break
        state = state.after(leg, rules)
    complete = idx[-1] == instance.dest and broken is None
    if not reason and not complete:
        reason = "the route does not end at B"
    return RouteTrace(route_ids, legs, complete and not reason, complete, state.length, state.stations, broken,
                      reason, viol)


def simulate_batch(instance: Instance, route: Sequence[int], failed: np.ndarray, ids: bool = True) -> np.ndarray:
    """Success of ``route`` under many failure patterns at once.

    ``failed`` is a boolean (samples, len(route)) array: ``failed[s, k]`` means the
    correction at the k-th node of the route fails in sample s (ignored where that node
    is not a problem station). Returns a boolean (samples,) array: B reached with every
    arrival condition held. The route must be elementary and start at A.
    """
    rules = instance.rules
    idx = _as_indices(instance, route, ids)
    failed = np.asarray(failed, dtype=bool)
    if failed.ndim != 2 or failed.shape[1] != len(idx):
        raise ValueError(f"failed must have shape (samples, {len(idx)}), got {failed.shape}")
    if len(set(idx)) != len(idx) or idx[0] != instance.start:
        return np.zeros(len(failed), dtype=bool)
    v = np.zeros(len(failed))
    h = np.zeros(len(failed))
    alive = np.ones(len(failed), dtype=bool)
    for pos in range(1, len(idx)):
        b = fly_batch(rules, idx[pos - 1], idx[pos], v, h, failed[:, pos])
        alive &= b.ok
        v, h = b.v_out, b.h_out
    return alive & (idx[-1] == instance.dest)
