"""Heuristic baselines: greedy, slack-keeping greedy, random feasible, beam search,
and a closed-loop runner that flies any of them under sampled correction failures.

Every heuristic is a *choice rule* on the true flight state (node, errors, visited set),
so the same rule builds an open-loop route (no failures) and flies a closed-loop mission
(it sees a failed correction's residual error and decides again). Feasibility is always
``instance.rules.next_targets`` (rules 1-5, one row of the sparse leg graph); nothing here re-implements a rule.

- :func:`greedy`: fly to B when feasible, else to the feasible station nearest to B.
- :func:`slack_greedy`: fly to B when feasible, else to the feasible station whose
  *shortfall* ``d(j, B) - range(j)`` is smallest, where ``range(j)`` is how far the UAV can
  still fly after correcting at ``j`` before its uncorrected error reaches the limit at
  which that axis is corrected (``alpha1`` for v at a V station, ``beta2`` for h at an H
  station): it trades progress toward B for error slack.
- :func:`to_go_greedy`: fly to B when feasible, else to the feasible station with the fewest
  stations still needed after it (``LegGraph.stations_to_go``: the exact backward
  relaxation with rule 5 ignored but for flying straight back), ties broken by the shortest detour
  ``d(i, j) + d(j, B)``. It reaches B at the optimal count on almost every instance of
  the suites (a lower bound, so never *below* the optimum): the yardstick for a
  learned policy that reads the same bound in its observation.
- :func:`to_go_length_greedy`: the same fewest stations to go, ties broken by the shortest
  relaxed completion ``d(i, j) + length_to_go(j)`` (``LegGraph.length_to_go``: the
  lexicographic optimum of the relaxation with rule 5 ignored and the errors rounded down
  to a grid) instead of the straight-line detour: what the observation's length-to-go
  columns give without any learning.
- :func:`robust_length_greedy`: the failure-aware rule: fly to B when feasible, else to the
  feasible station with the shortest *robust* completion ``LegGraph.robust_length_at``
  (a relaxation in which every later problem correction may fail and leave ``cap``; at a
  problem station the expected value over its own outcome, ``p_j`` (the station's own
  reliability) after success and ``1 - p_j`` after failure), so it takes a problem station only where a failure there still
  leaves a way to B, and re-decides after every outcome. Stations are not counted: under
  failures it trades them for certainty and length. Candidates that the stations-to-go bound
  proves dead ends are never taken (the relaxation's rounded grid can promise them a way);
  where no other candidate has a robust completion it falls back to ``to_go_length_greedy``'s
  choice. With ``p = 1`` it is the
  shortest-length greedy of the (robust = plain) relaxation.
- :func:`random_feasible`: a uniformly random feasible next node (B included).
- :func:`beam_search`: breadth-synchronous beam over partial routes ordered by the
  lexicographic key ``(count + hop bound, length + distance to B)`` (the label solver's
  A* key), with per-node dominance pruning; ``width`` labels survive each depth.

Each returns a :class:`baselines.plan.Plan` (``status="feasible"`` with a re-simulated
route, or ``"no_route"`` when the rule dead-ends: no claim that no route exists).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from uavgbs_env import flight
from uavgbs_env.errors import ArgumentError
from uavgbs_env.instance import Instance

from .labels import hop_lower_bounds
from .plan import ORDERS, Plan, make_plan

__all__ = [
    "FlightState", "ChoiceRule", "start_state", "greedy_choice", "SlackChoice", "ToGoChoice", "ToGoLengthChoice", "RobustLengthChoice", "RandomChoice",
    "BeamChoice", "OptimumChoice",
    "route_from", "greedy", "slack_greedy", "to_go_greedy", "to_go_length_greedy", "robust_length_greedy",
    "random_feasible", "beam_search", "beam_route",
    "Episode", "failure_draws", "fly_closed_loop", "fly_route", "CHOICE_RULES", "HEURISTICS",
]


# -- flight state ------------------------------------------------------------------------------
# The UAV's state is the flight model's own (:class:`uavgbs_env.flight.FlightState`: node,
# errors, visited set, length, stations, failed corrections, route); these are thin wrappers.
FlightState = flight.FlightState


def start_state(instance: Instance) -> FlightState:
    """At A with no error (:meth:`FlightState.start`)."""
    return FlightState.start(instance.rules)


def feasible_next(instance: Instance, s: FlightState) -> np.ndarray:
    """Indices of the nodes one may fly to next (rules 1-5, via ``Rules.next_targets``: one
    row of the sparse leg graph, ascending index as ``np.flatnonzero(next_mask)``)."""
    return instance.rules.next_targets(s.node, s.v, s.h, s.mask(instance.n))


def advance(instance: Instance, s: FlightState, j: int, failed: bool = False) -> FlightState:
    """Fly ``s.node -> j`` and correct there (``failed``: the correction at ``j`` fails), by
    :func:`uavgbs_env.flight.advance`. Raises ``ValueError`` if a rule breaks (callers
    choose feasible nodes)."""
    new, bad = flight.advance(instance.rules, s, j, failed)
    if bad is not None:
        raise ValueError(f"infeasible move to node {instance.ids[j]}: {bad.describe(int(instance.ids[j]))}")
    return new


class ChoiceRule(Protocol):
    """A heuristic policy: the next node index from a flight state, or ``None`` at a dead end."""

    name: str

    def __call__(self, instance: Instance, s: FlightState) -> int | None: ...


# -- choice rules ------------------------------------------------------------------------------
class _StationRule:
    """What the greedy rules share: no choice at a dead end, B whenever it is feasible;
    otherwise :meth:`pick` chooses among the feasible stations ``js``."""

    name = ""

    def __call__(self, instance: Instance, s: FlightState) -> int | None:
        js = feasible_next(instance, s)
        if js.size == 0:
            return None
        if np.any(js == instance.dest):
            return instance.dest
        return self.pick(instance, s, js)

    def pick(self, instance: Instance, s: FlightState, js: np.ndarray) -> int:
        raise NotImplementedError


class GreedyChoice(_StationRule):
    """B when feasible, else the feasible station nearest to B."""

    name = "greedy"

    def pick(self, instance: Instance, s: FlightState, js: np.ndarray) -> int:
        return int(js[np.argmin(instance.distances(instance.dest, js))])


greedy_choice = GreedyChoice()


class SlackChoice(_StationRule):
    """B when feasible, else the feasible station with the smallest shortfall
    ``d(j, B) - weight * range(j)`` (see the module docstring)."""

    name = "slack_greedy"

    def __init__(self, weight: float = 1.0):
        self.weight = float(weight)

    def pick(self, instance: Instance, s: FlightState, js: np.ndarray) -> int:
        rules = instance.rules
        # errors after a successful correction at each j (the planner's nominal view)
        vo, ho = rules.correct_batch(js, *rules.leg(s.node, js, s.v, s.h))
        reach = rules.reach(vo, ho)
        d_b = instance.distances(instance.dest, js)
        score = d_b - self.weight * np.minimum(reach, 1e12)
        # lexsort: primary score, tie-break by distance to B
        return int(js[np.lexsort((d_b, score))[0]])


class ToGoChoice(_StationRule):
    """B when feasible, else the feasible station with the fewest stations to go after it,
    then the shortest detour (see the module docstring)."""

    name = "to_go_greedy"

    def pick(self, instance: Instance, s: FlightState, js: np.ndarray) -> int:
        rules = instance.rules
        # after a successful correction at j its axis is 0: the larger error is the one it leaves
        vo, ho = rules.correct_batch(js, *rules.leg(s.node, js, s.v, s.h))
        go = rules.graph.stations_to_go(s.node, js, np.maximum(vo, ho))
        detour = instance.distances(s.node, js) + instance.distances(instance.dest, js)
        return int(js[np.lexsort((detour, go))[0]])


class ToGoLengthChoice(_StationRule):
    """B when feasible, else the feasible station with the fewest stations to go after it,
    then the shortest relaxed completion ``d(i, j) + length_to_go(j)`` (see the module docstring)."""

    name = "to_go_length_greedy"

    def pick(self, instance: Instance, s: FlightState, js: np.ndarray) -> int:
        rules = instance.rules
        vo, ho = rules.correct_batch(js, *rules.leg(s.node, js, s.v, s.h))
        left = np.maximum(vo, ho)
        go = rules.graph.stations_to_go(s.node, js, left)
        rest = instance.distances(s.node, js) + rules.graph.length_to_go_at(js, left)
        return int(js[np.lexsort((rest, go))[0]])


class RobustLengthChoice(_StationRule):
    """B when feasible, else the feasible station with the shortest failure-robust
    completion ``LegGraph.robust_length_at`` among those the stations-to-go bound does not prove
    dead ends (see the module docstring); where none has one, :class:`ToGoLengthChoice`'s pick."""

    name = "robust_length_greedy"

    def pick(self, instance: Instance, s: FlightState, js: np.ndarray) -> int:
        rules = instance.rules
        vo, ho = rules.correct_batch(js, *rules.leg(s.node, js, s.v, s.h))
        left = np.maximum(vo, ho)
        est = rules.graph.robust_length_at(js, left, instance.distances(s.node, js))
        est[~np.isfinite(rules.graph.stations_to_go(s.node, js, left))] = np.inf
        if not np.isfinite(est).any():
            return ToGoLengthChoice().pick(instance, s, js)
        return int(js[np.argmin(est)])


class RandomChoice:
    """A uniformly random feasible next node (B included when feasible)."""

    name = "random"

    def __init__(self, seed: int | np.random.Generator | None = 0):
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    def __call__(self, instance: Instance, s: FlightState) -> int | None:
        js = feasible_next(instance, s)
        if js.size == 0:
            return None
        return int(js[self.rng.integers(js.size)])


class _PlanFollower:
    """What the planning rules share: plan a whole route from the true state (:meth:`plan`,
    node indices, A first; ``[]``: B cannot be reached; ``None``: no plan this time, then
    :meth:`fallback` chooses) and follow it, re-planning whenever the state differs from the
    planned one (a failed correction, a move off the plan). After a success the state is the
    planned one, so the rest of the plan stays feasible and re-planning would only repeat it."""

    name = ""

    def __init__(self) -> None:
        self._plan: list[int] | None = None
        self._expect: tuple[int, float, float] | None = None
        self._instance: Instance | None = None

    def reset(self) -> None:
        self._plan, self._expect = None, None

    def new_instance(self, instance: Instance) -> None:
        """Called when the rule meets another instance (per-instance caches start empty)."""

    def plan(self, instance: Instance, s: FlightState) -> list[int] | None:
        raise NotImplementedError

    def fallback(self, instance: Instance, s: FlightState) -> int | None:
        raise NotImplementedError

    def __call__(self, instance: Instance, s: FlightState) -> int | None:
        if instance is not self._instance:
            self._instance = instance
            self.new_instance(instance)
            self.reset()
        here = (s.node, s.v, s.h)
        if self._plan is None or self._expect is None or not _same_state(here, self._expect) \
                or list(s.route[: len(self._plan)]) != self._plan[: len(s.route)]:
            self._plan = self.plan(instance, s)
            if self._plan is None:
                return self.fallback(instance, s)
        if len(self._plan) <= len(s.route):
            self._plan = None
            return None
        j = self._plan[len(s.route)]
        # what the state will be after a successful correction at j
        leg = flight.fly(instance.rules, s.node, j, s.v, s.h)
        self._expect = (j, leg.v_out, leg.h_out)
        return j


class BeamChoice(_PlanFollower):
    """Closed-loop beam search: plans a whole route with :func:`beam_route` and follows it,
    re-planning from the true state whenever the state differs from the planned one (a
    failed correction; :class:`_PlanFollower`)."""

    name = "beam"

    def __init__(self, width: int = 64, order: str = "count-first"):
        super().__init__()
        self.width, self.order = int(width), order
        self._planned: dict[tuple, list[int]] = {}

    def new_instance(self, instance: Instance) -> None:
        self._planned = {}

    def plan(self, instance: Instance, s: FlightState) -> list[int]:
        key = (tuple(s.route), round(s.v, 9), round(s.h, 9))
        if key not in self._planned:  # the same failure history gives the same plan: cache it
            self._planned[key] = beam_route(instance, s, self.width, self.order) or []
        return self._planned[key]


class OptimumChoice(_PlanFollower):
    """The exact optimum as a state-feedback rule: from any state, the first move of the
    lexicographic optimum from there (:func:`baselines.labels.optimal_continuation`: the
    visited nodes excluded, failures off), followed while the state stays the planned one
    and re-solved from the true state when it leaves the plan (a random move, a failed
    correction; :class:`_PlanFollower`). Along its own route one solve serves the whole
    route (a suffix of an optimal route is optimal from its first state). ``None`` where B
    cannot be reached (a proof); where a solve runs past ``time_limit`` seconds,
    :class:`ToGoLengthChoice`'s pick (``timeouts`` counts them). The teacher of
    ``train.py --bc optimum`` and the policy ``replan_optimum``."""

    name = "replan_optimum"

    def __init__(self, time_limit: float = 5.0):
        super().__init__()
        self.time_limit = float(time_limit)
        self.timeouts = self.solves = 0
        self._fallback = ToGoLengthChoice()

    def plan(self, instance: Instance, s: FlightState) -> list[int] | None:
        from .labels import optimal_continuation

        self.solves += 1
        rest = optimal_continuation(instance, s.node, s.v, s.h, s.visited, self.time_limit)
        if isinstance(rest, str):
            self.timeouts += 1
            return None
        return list(s.route) + rest[1:] if rest is not None else []

    def fallback(self, instance: Instance, s: FlightState) -> int | None:
        return self._fallback(instance, s)


def _same_state(a: tuple[int, float, float], b: tuple[int, float, float]) -> bool:
    return a[0] == b[0] and abs(a[1] - b[1]) <= 1e-9 and abs(a[2] - b[2]) <= 1e-9


# -- open-loop routes ------------------------------------------------------------------------
def route_from(instance: Instance, choose: Callable[[Instance, FlightState], int | None],
               state: FlightState | None = None) -> tuple[list[int], str]:
    """Follow a choice rule without failures. Returns (node-index route, reason) where
    reason is ``""`` when B was reached."""
    s = start_state(instance) if state is None else state.copy()
    for _ in range(instance.n):
        j = choose(instance, s)
        if j is None:
            return list(s.route), f"dead end at node {instance.ids[s.node]}"
        s = advance(instance, s, j)
        if j == instance.dest:
            return list(s.route), ""
    return list(s.route), "step limit"


def _plan(instance: Instance, route: list[int], reason: str, method: str, t0: float, **stats) -> Plan:
    if reason:
        return make_plan(instance, None, "no_route", method, time.perf_counter() - t0,
                         stats={"reason": reason, "partial_route": instance.ids_of(route), **stats})
    return make_plan(instance, route, "feasible", method, time.perf_counter() - t0, stats=stats)


def greedy(instance: Instance) -> Plan:
    """Greedy: B when feasible, else the feasible station nearest to B."""
    t0 = time.perf_counter()
    route, reason = route_from(instance, greedy_choice)
    return _plan(instance, route, reason, "greedy", t0)


def slack_greedy(instance: Instance, weight: float = 1.0) -> Plan:
    """Slack-keeping greedy (see :class:`SlackChoice`)."""
    t0 = time.perf_counter()
    route, reason = route_from(instance, SlackChoice(weight))
    return _plan(instance, route, reason, "slack_greedy", t0, weight=weight)


def to_go_greedy(instance: Instance) -> Plan:
    """To-go greedy: B when feasible, else the fewest stations to go, then the shortest detour."""
    t0 = time.perf_counter()
    route, reason = route_from(instance, ToGoChoice())
    return _plan(instance, route, reason, "to_go_greedy", t0)


def to_go_length_greedy(instance: Instance) -> Plan:
    """To-go greedy with the length-to-go tie-break (see :class:`ToGoLengthChoice`)."""
    t0 = time.perf_counter()
    route, reason = route_from(instance, ToGoLengthChoice())
    return _plan(instance, route, reason, "to_go_length_greedy", t0)


def robust_length_greedy(instance: Instance) -> Plan:
    """The failure-aware greedy flown without failures (see :class:`RobustLengthChoice`)."""
    t0 = time.perf_counter()
    route, reason = route_from(instance, RobustLengthChoice())
    return _plan(instance, route, reason, "robust_length_greedy", t0)


def random_feasible(instance: Instance, seed: int = 0) -> Plan:
    """One rollout of the uniformly random feasible policy."""
    t0 = time.perf_counter()
    route, reason = route_from(instance, RandomChoice(seed))
    return _plan(instance, route, reason, "random", t0, seed=seed)


# -- beam search -------------------------------------------------------------------------------
def beam_route(instance: Instance, state: FlightState | None = None, width: int = 64,
               order: str = "count-first", stats: dict | None = None) -> list[int] | None:
    """The best complete route (node indices, from A) the beam finds from ``state``
    (default: the start), or ``None``. Keys are lexicographic lower bounds of the final
    objective (consistent, as in the label solver), so the search stops once the best
    complete route is no worse than every surviving partial route."""
    if width < 1:
        raise ArgumentError(f"beam width must be >= 1, got {width}")
    if order not in ORDERS:
        raise ArgumentError(f"unknown order {order!r}; expected one of {ORDERS}")
    rules = instance.rules
    hop = _hop_cache(instance)
    dest = instance.dest
    d_b = instance.distances(dest)  # dist[:, dest] bit for bit
    usable = np.isfinite(hop)
    count_first = order == "count-first"

    def key(k: float, length: float) -> tuple[float, float]:
        return (k, length) if count_first else (length, k)

    s0 = start_state(instance) if state is None else state
    k0 = s0.stations
    # a label: (key, count, length, node, v, h, route tuple)
    beam = [(key(k0 + hop[s0.node] if s0.node != dest else k0, s0.length + d_b[s0.node]),
             k0, s0.length, s0.node, s0.v, s0.h, tuple(s0.route))]
    best: tuple | None = None
    seen: dict[int, list[tuple[int, float, float, float]]] = {}  # node -> (k, length, v, h) kept
    expanded = 0
    for _ in range(instance.n):
        if not beam:
            break
        if best is not None and best[0] <= beam[0][0]:
            break
        children = []
        for _, k, length, node, v, h, route in beam:
            expanded += 1
            js = rules.next_targets(node, v, h)  # one leg-graph row, ascending index
            js = js[usable[js] & ~np.isin(js, route)]  # rule 5 against the partial route
            if js.size == 0:
                continue
            vo, ho = rules.correct_batch(js, *rules.leg(node, js, v, h))  # nominal corrections at each js
            lens = length + instance.distances(node, js)
            for t, j in enumerate(js.tolist()):
                if j == dest:
                    cand = (key(k, float(lens[t])), k, float(lens[t]), j, 0.0, 0.0, route + (j,))
                    if best is None or cand[0] < best[0]:
                        best = cand
                    continue
                kj = k + 1
                children.append((key(kj + hop[j], float(lens[t]) + d_b[j]), kj, float(lens[t]), j,
                                 float(vo[t]), float(ho[t]), route + (j,)))
        children.sort(key=lambda c: c[0])
        beam = []
        for c in children:
            if best is not None and best[0] <= c[0]:
                break  # sorted: no later child can beat the incumbent
            _, k, length, j, v, h, _ = c
            kept = seen.setdefault(j, [])
            if any(k2 <= k and l2 <= length + 1e-9 and v2 <= v + 1e-12 and h2 <= h + 1e-12
                   for k2, l2, v2, h2 in kept):
                continue
            kept.append((k, length, v, h))
            beam.append(c)
            if len(beam) >= width:
                break
    if stats is not None:
        stats["expanded"] = expanded
    return list(best[6]) if best is not None else None


_HOP: dict[int, tuple[Instance, np.ndarray]] = {}


def _hop_cache(instance: Instance) -> np.ndarray:
    hit = _HOP.get(id(instance))
    if hit is None or hit[0] is not instance:
        if len(_HOP) > 32:
            _HOP.clear()
        hit = (instance, hop_lower_bounds(instance.rules))
        _HOP[id(instance)] = hit
    return hit[1]


def beam_search(instance: Instance, width: int = 64, order: str = "count-first") -> Plan:
    """Beam search over partial routes (see :func:`beam_route`)."""
    t0 = time.perf_counter()
    stats: dict = {"width": width}
    route = beam_route(instance, None, width, order, stats)
    if route is None:
        return make_plan(instance, None, "no_route", "beam", time.perf_counter() - t0, order=order, stats=stats)
    return make_plan(instance, route, "feasible", "beam", time.perf_counter() - t0, order=order, stats=stats)


# the named station rules, each a fresh rule per call (``uavgbs fly``/``benchmark`` specs, the evaluator)
CHOICE_RULES: dict[str, Callable[[], ChoiceRule]] = {
    "greedy": GreedyChoice, "slack_greedy": SlackChoice, "to_go_greedy": ToGoChoice,
    "to_go_length_greedy": ToGoLengthChoice, "robust_length_greedy": RobustLengthChoice,
    "replan_optimum": OptimumChoice,
}

HEURISTICS: dict[str, Callable[..., Plan]] = {
    "greedy": greedy, "slack_greedy": slack_greedy, "random": random_feasible, "beam": beam_search,
}


# -- closed loop under failures --------------------------------------------------------------
@dataclass(frozen=True)
class Episode:
    """One flown mission: ``success`` means B was reached with every arrival condition held."""

    success: bool
    route: list[int]  # node ids flown, A first
    length: float
    count: int
    failed: list[int]  # ids of the stations whose correction failed
    reason: str


def failure_draws(instance: Instance, episodes: int, seed: int = 0) -> np.ndarray:
    """Common random numbers: ``u[e, j]`` uniform on [0, 1) for episode ``e`` and node ``j``;
    the correction at ``j`` fails iff ``Rules.draw_failure(j, u[e, j])``. A station is
    visited at most once, so every policy and plan flown on episode ``e`` meets the same
    outcome at the same station."""
    return np.random.default_rng(seed).random((episodes, instance.n))


DRAW_CHUNK_BYTES = 64 << 20  # failure_draw_chunks: at most this much of the draws in memory at once


def failure_draw_chunks(instance: Instance, episodes: int, seed: int = 0):
    """:func:`failure_draws` in consecutive blocks of rows (the same numbers: one generator
    drawn row after row), at most :data:`DRAW_CHUNK_BYTES` each, so 10^7 episodes need no
    gigabytes. Yields ``(first episode, block)``."""
    rng = np.random.default_rng(seed)
    rows = max(1, DRAW_CHUNK_BYTES // (8 * max(1, instance.n)))
    for e0 in range(0, episodes, rows):
        yield e0, rng.random((min(rows, episodes - e0), instance.n))


def fly_closed_loop(instance: Instance, choose: Callable[[Instance, FlightState], int | None],
                    u: np.ndarray | None, state: FlightState | None = None) -> Episode:
    """Fly a choice rule under the failures drawn by ``u`` (``None``: no failures); the rule
    sees the true errors after each correction and decides again. ``state``: start there
    (a rollout from a true state; the episode's route, length and count include the part flown)."""
    rules = instance.rules
    if hasattr(choose, "reset"):
        choose.reset()
    s = start_state(instance) if state is None else state.copy()

    def episode(success: bool, reason: str) -> Episode:
        return Episode(success, instance.ids_of(s.route), s.length, s.stations, instance.ids_of(s.failed), reason)

    for _ in range(instance.n):
        j = choose(instance, s)
        if j is None:
            return episode(False, f"dead end at node {instance.ids[s.node]}")
        if not np.any(feasible_next(instance, s) == j):
            # a rule that flies into a broken limit (e.g. a fixed plan) fails there
            leg = flight.fly(rules, s.node, j, s.v, s.h)
            bad = leg.violation
            why = bad.describe(int(instance.ids[j])) if bad else f"node {instance.ids[j]} not allowed"
            s = s.broken(leg, rules)
            return episode(False, why)
        fail = bool(rules.draw_failure(j, u[j])) if u is not None else False
        s = advance(instance, s, j, fail)
        if j == instance.dest:
            return episode(True, "reached B")
    return episode(False, "step limit")


def fly_route(instance: Instance, route: Sequence[int], u: np.ndarray | None, ids: bool = True) -> Episode:
    """Fly a fixed (open-loop) route under the failures drawn by ``u``; it fails at the first
    arrival whose condition breaks."""
    from uavgbs_env.route import simulate

    idx = instance.indices_of(route) if ids else [int(i) for i in route]
    fails = [j for j in idx[1:] if u is not None and bool(instance.rules.draw_failure(j, u[j]))]
    tr = simulate(instance, idx, failed=fails, ids=False)
    flown = instance.ids_of(idx[: len(tr.legs) + 1])
    done = [r.node_id for r in tr.legs if r.failed]
    return Episode(tr.feasible, flown, tr.length, tr.count, done, "reached B" if tr.feasible else tr.reason)

