"""The plan object every solver and heuristic returns, re-checked by the route checker."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from uavgbs_env.errors import ArgumentError
from uavgbs_env.instance import Instance
from uavgbs_env.probability import MODELS, exact_probability, paper_probability
from uavgbs_env.route import simulate

ORDERS = ("count-first", "length-first")
EXACT_STATUSES = ("optimal", "infeasible", "time_limit")  # an exact solver's (and the adaptive solver's) verdicts
STATUSES = EXACT_STATUSES + ("feasible", "no_route")  # a heuristic's route, no optimality claim; or none found (no proof)


class SolverBug(AssertionError):
    """A solver produced a route the route checker rejects: a bug, never a user error."""


@dataclass
class Plan:
    """A route and what it achieves.

    ``status``: ``optimal`` (proven), ``infeasible`` (proven: no route satisfies the
    constraints), ``time_limit`` (stopped early; ``route`` is the incumbent, possibly
    empty), ``feasible`` (a heuristic's route, no optimality claim), ``no_route`` (a heuristic or
    learned solver found no route: *not* a proof that none exists).
    ``route`` holds node ids as in the file, A first and B last.
    """

    status: str
    route: list[int]
    count: int | None
    length: float | None
    success_probability: float | None  # exact model
    paper_probability: float | None
    seconds: float
    method: str
    order: str = "count-first"
    p_min: float | None = None
    prob_model: str = "exact"
    instance: str = ""
    bound: float | None = None
    gap: float | None = None
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def found(self) -> bool:
        return bool(self.route)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in list(d.items()):
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        return d

    def to_json(self, **kw: Any) -> str:
        return json.dumps(to_jsonable(self.to_dict()), allow_nan=False, **kw)

    def summary(self) -> str:
        head = f"{self.method} [{self.order}"
        if self.p_min is not None:
            head += f", p_min={self.p_min:g} ({self.prob_model} model)"
        head += f"] on {self.instance}: {self.status}"
        if not self.found:
            return f"{head}, no route ({self.seconds:.3f} s)"
        lines = [f"{head} in {self.seconds:.3f} s",
                 f"  stations: {self.count}   length: {self.length:.2f} m",
                 f"  success probability: exact {self.success_probability:.6g}, paper {self.paper_probability:.6g}",
                 "  route: " + " ".join(map(str, self.route))]
        if self.bound is not None:
            lines.insert(2, f"  bound: {self.bound:.6g}   gap: {self.gap if self.gap is not None else float('nan'):.3g}")
        return "\n".join(lines)


def make_plan(instance: Instance, route: Sequence[int] | None, status: str, method: str, seconds: float,
              ids: bool = False, **kw: Any) -> Plan:
    """Build a plan, re-simulating ``route`` with the rules: the length, count and both
    probabilities come from the route checker and the evaluators, not from the solver.
    A route the checker rejects raises :class:`SolverBug`."""
    if status not in STATUSES:
        raise ValueError(f"unknown status {status!r}")
    if not route:
        return Plan(status, [], None, None, None, None, seconds, method, instance=instance.name, **kw)
    idx = instance.indices_of(route) if ids else [int(i) for i in route]
    trace = simulate(instance, idx, ids=False)
    if not trace.feasible:
        raise SolverBug(f"{method} returned a route the rules reject ({trace.reason}): {instance.ids_of(idx)}")
    expect = kw.pop("expected_length", None)
    if expect is not None and abs(expect - trace.length) > 1e-6 * max(1.0, trace.length):
        raise SolverBug(f"{method}: claimed length {expect} but the route flies {trace.length}")
    return Plan(status, instance.ids_of(idx), trace.count, trace.length,
                exact_probability(instance, idx, ids=False), paper_probability(instance, idx, ids=False),
                seconds, method, instance=instance.name, **kw)


def gap_to_optimum(count: int | None, length: float, opt: Plan | None) -> tuple[float, float]:
    """(count gap = count - optimum's, length gap in % at equal count); NaN where not
    comparable (no route, or no optimum found)."""
    if count is None or opt is None or not opt.found:
        return math.nan, math.nan
    assert opt.count is not None and opt.length is not None  # a found plan: make_plan sets both
    cg = float(count - opt.count)
    return cg, (100.0 * (length / opt.length - 1.0) if cg == 0 else math.nan)


def check_solve_args(order: str, prob_model: str, p_min: float | None) -> None:
    """The argument checks every exact solver shares (one message for one mistake)."""
    if order not in ORDERS:
        raise ArgumentError(f"unknown order {order!r}; expected one of {ORDERS}")
    if prob_model not in MODELS:
        raise ArgumentError(f"unknown probability model {prob_model!r}; expected one of {MODELS}")
    if p_min is not None and not (isinstance(p_min, (int, float)) and 0.0 <= p_min <= 1.0):
        raise ArgumentError(f"p_min={p_min!r} must be a probability in [0, 1]")


def check_time_limit(time_limit: float | None, name: str = "time_limit", allow_zero: bool = False) -> float | None:
    """The one check of a time limit (labels, MILP, adaptive, every CLI option of seconds):
    ``None`` (no limit) or a finite number of seconds > 0; ``0``, negatives, NaN and
    infinity are refused with the same message. ``allow_zero``: 0 is accepted too (it
    means "skip", e.g. ``--adaptive-time-limit 0``)."""
    if time_limit is None:
        return None
    if allow_zero and time_limit == 0 and not isinstance(time_limit, bool):
        return 0.0
    if isinstance(time_limit, bool) or not isinstance(time_limit, (int, float)) \
            or not math.isfinite(time_limit) or time_limit <= 0:
        what = ">= 0 (0: skip them)" if allow_zero else "> 0 (omit it for no limit)"
        raise ArgumentError(f"{name}={time_limit!r}: must be a finite number of seconds {what}")
    return float(time_limit)


def exit_status(status: str, found: bool) -> int:
    """The exit code of a solver answer (docs/errors.md): 0 with a route (optimal, a
    heuristic's, or the incumbent at a time limit), 1 proven infeasible, 3 stopped by a
    limit with no route, 4 a heuristic or learned solver found no route (no proof)."""
    from uavgbs_env.errors import EXIT_INFEASIBLE, EXIT_LIMIT, EXIT_NO_ROUTE, EXIT_OK

    if found:
        return EXIT_OK
    if status == "no_route":
        return EXIT_NO_ROUTE
    return EXIT_INFEASIBLE if status == "infeasible" else EXIT_LIMIT


def strict_json(x: Any, **kw: Any) -> str:
    """RFC 8259 JSON of ``x`` (via :func:`to_jsonable`: NaN and infinity become ``null``)."""
    return json.dumps(to_jsonable(x), allow_nan=False, **kw)


def to_jsonable(x: Any) -> Any:
    """``x`` with plans, dataclasses and NumPy values turned into JSON types (NaN/inf -> None)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "to_dict"):
        return to_jsonable(x.to_dict())
    if hasattr(x, "__dataclass_fields__"):
        return to_jsonable(asdict(x))
    if hasattr(x, "item") and hasattr(x, "dtype"):  # NumPy scalars and 0-d arrays
        return to_jsonable(x.item()) if getattr(x, "ndim", 0) == 0 else to_jsonable(x.tolist())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (str, int, bool)) or x is None:
        return x
    return str(x)
