"""One route, the checker's view: re-simulation and both probabilities, and the orders of a
published station list that the rules accept."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from uavgbs_env.flight import FlightState, advance
from uavgbs_env.instance import Instance
from uavgbs_env.probability import breaking_stations, exact_probability, monte_carlo_probability, paper_probability
from uavgbs_env.route import simulate


# -- one route: the checker's view ------------------------------------------------------------
def check_route(instance: Instance, route: Sequence[int], mc_samples: int = 0, seed: int = 0) -> dict[str, Any]:
    """Re-simulate ``route`` (ids) and evaluate it: feasibility, length, both probabilities,
    the stations whose lone failure breaks it, and a Monte Carlo estimate of P(success)."""
    trace = simulate(instance, route)
    out: dict[str, Any] = {"feasible": trace.feasible, "reason": trace.reason, "count": trace.count,
                           "length": trace.length}
    if not trace.feasible:
        return out
    problem = [int(s) for s in route if instance.problem[instance.index_of(s)]]
    breaking = breaking_stations(instance, route)
    out.update(p_exact=exact_probability(instance, route), p_paper=paper_probability(instance, route),
               problem_stations=problem, breaking=breaking,
               survived_alone=[s for s in problem if s not in breaking])
    if mc_samples > 0:
        est = monte_carlo_probability(instance, route, samples=mc_samples, seed=seed, confidence=0.999)
        out["monte_carlo"] = {"samples": est.trials, "estimate": est.value, "low": est.low, "high": est.high,
                              "confidence": est.confidence, "contains_exact": out["p_exact"] in est}
    return out


def reconstruct_route(instance: Instance, stations: Iterable[int], max_stations: int = 12) -> list[dict[str, Any]]:
    """Every order of ``stations`` (ids, each once, A first and B last) that the rules accept
    without failures, shortest first. The paper lists a route's stations, not their order."""
    st = list(dict.fromkeys(int(s) for s in stations))
    if len(st) > max_stations:
        raise ValueError(f"reconstruct_route: {len(st)} stations (at most {max_stations}: the search is factorial)")
    rules = instance.rules
    idx = instance.indices_of(st)
    found: list[tuple[float, list[int]]] = []

    def dfs(state: FlightState, rest: frozenset) -> None:
        if not rest:
            end, bad = advance(rules, state, instance.dest)
            if bad is None:
                found.append((end.length, list(end.route)))
            return
        for j in rest:
            nxt, bad = advance(rules, state, j)
            if bad is None:
                dfs(nxt, rest - {j})

    dfs(FlightState.start(rules), frozenset(idx))
    found.sort(key=lambda t: t[0])
    return [{"route": instance.ids_of(p), "length": length} for length, p in found]


