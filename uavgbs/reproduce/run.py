"""Reproduce and extend the seed paper's experiment (its Table 3 and Figures 9-12).

For each contest dataset and each required success probability of the paper's Table 3
(1, 0.8, 0.64, 0.512), under both probability models (``paper`` and ``exact``, PROBLEM.md)
and without a chance constraint, the lexicographic optimum (fewest stations, then
shortest) comes from the exact label solver (:func:`baselines.labels.solve`); where the
MILP models the constraint (the paper model and the deterministic problem) the MILP
(:func:`baselines.milp.solve_milp`, with a time limit) is asked to confirm it, and its
status is reported as it comes back. Every route is re-simulated by the route checker,
and its exact probability is cross-checked by Monte Carlo.

The paper's published values (:mod:`uavgbs.reproduce.paper_reference`) sit beside ours; where
they differ, the report says by how much and which explanations the facts allow. The
paper lists the stations (not the order) of two routes; :func:`reconstruct_route`
recovers every order the rules accept, so those routes are re-checked too.

Beyond the paper: the exact trade-off curve of (count, length) against the required
probability (:func:`tradeoff_curve`, every step of the optimum's step function from a
floor up to 1) under both models, and the gap between the two models on the same routes.
If :mod:`baselines.adaptive` is importable, its adaptive-vs-fixed rows are added.

Entry point: :func:`run` (the ``uavgbs reproduce`` command, :mod:`uavgbs.reproduce.cli`).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from baselines.labels import solve
from baselines.plan import Plan, to_jsonable
from uavgbs_env.errors import ArgumentError
from uavgbs_env.instance import Instance, InstanceError
from uavgbs_env.loaders import contest_instance
from uavgbs_env.probability import breaking_stations, exact_probability, monte_carlo_probability, paper_probability
from uavgbs_env.route import simulate

from .paper_reference import (
    PAPER_FILE,
    PAPER_METHOD,
    PAPER_OPTIMALITY_QUOTE,
    PAPER_PROBABILITY,
    PAPER_RESIDUAL,
    PUBLISHED,
    TABLE3_LEVELS,
    PublishedResult,
    published,
)

MODELS = ("paper", "exact")
STEP_UP = 1e-9  # the trade-off sweep asks for P >= P_last * (1 + STEP_UP): strictly above the last step
MATCH_M = 1.0  # the paper prints lengths to the metre: within this, a length "matches"
GUROBI_DEFAULT_GAP = 1e-4  # Gurobi's default relative MIPGap


@dataclass
class Config:
    """What :func:`run` computes. ``milp_time_limit`` is per MILP call (seconds);
    ``time_limit`` per label solve; ``floor`` is the lowest required probability of the
    trade-off curve; ``mc_samples`` per route for the Monte Carlo cross-check."""

    data: Path
    out: Path
    datasets: tuple[int, ...] = (1, 2)
    milp: bool = True
    milp_time_limit: float = 120.0
    milp_warm_start: bool = False
    time_limit: float | None = 600.0
    floor: float = 0.3
    mc_samples: int = 100_000
    figures: bool = True
    adaptive: bool = True
    adaptive_time_limit: float | None = 120.0
    progress: bool = True
    dpi: int = 110

    def validate(self) -> None:
        if not self.datasets or any(d not in (1, 2) for d in self.datasets):
            raise ArgumentError(f"--datasets {','.join(map(str, self.datasets))}: each must be 1 or 2")
        if not 0.01 <= self.floor <= 1.0:
            raise ArgumentError(f"--floor {self.floor}: must be in [0.01, 1]")
        if self.milp_time_limit is not None and not self.milp_time_limit > 0:
            raise ArgumentError(f"--milp-time-limit {self.milp_time_limit}: must be > 0 seconds")
        if not 30 <= self.dpi <= 600:
            raise ArgumentError(f"--dpi {self.dpi}: must be in [30, 600]")
        if self.mc_samples < 0:
            raise ArgumentError(f"--mc-samples {self.mc_samples}: must be >= 0")


# -- data ----------------------------------------------------------------------------------
def load_contest(dataset: int, folder: str | os.PathLike) -> Instance:
    """Contest dataset 1 or 2 from ``folder`` (its CSV if present, else its workbook)."""
    base = Path(folder)
    if not base.is_dir():
        raise InstanceError(f"--data {base}: not a folder (it must hold contest2019_dataset{{1,2}}.csv or .xlsx)")
    for fmt in ("csv", "xlsx"):
        if (base / f"contest2019_dataset{dataset}.{fmt}").exists():
            return contest_instance(dataset, base, fmt=fmt)
    raise InstanceError(f"--data {base}: neither contest2019_dataset{dataset}.csv nor contest2019_dataset{dataset}.xlsx")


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

    def dfs(node: int, v: float, h: float, rest: frozenset, path: list[int], length: float) -> None:
        if not rest:
            if rules.step(node, instance.dest, v, h)[4] is None:
                found.append((length + float(instance.dist[node, instance.dest]), path + [instance.dest]))
            return
        for j in rest:
            _, _, vo, ho, bad = rules.step(node, j, v, h)
            if bad is None:
                dfs(j, vo, ho, rest - {j}, path + [j], length + float(instance.dist[node, j]))

    dfs(instance.start, 0.0, 0.0, frozenset(idx), [instance.start], 0.0)
    found.sort(key=lambda t: t[0])
    return [{"route": instance.ids_of(p), "length": length} for length, p in found]


# -- solving -------------------------------------------------------------------------------------
def _plan_dict(plan: Plan) -> dict[str, Any]:
    d = {"status": plan.status, "found": plan.found, "count": plan.count, "length": plan.length,
         "route": plan.route, "p_exact": plan.success_probability, "p_paper": plan.paper_probability,
         "seconds": plan.seconds, "method": plan.method}
    if plan.bound is not None:
        d["bound"], d["gap"] = plan.bound, plan.gap
    return d


def _same_objective(a: dict[str, Any], b: dict[str, Any]) -> bool:
    if not a.get("found") or not b.get("found"):
        return not a.get("found") and not b.get("found")
    return a["count"] == b["count"] and abs(a["length"] - b["length"]) <= 1e-6 * max(1.0, b["length"])


def milp_check(instance: Instance, p_min: float | None, reference: dict[str, Any], time_limit: float | None,
               warm_start: bool = True) -> dict[str, Any]:
    """Ask the MILP (paper model, or deterministic when ``p_min`` is None) for the optimum and
    compare it with the label solver's ``reference``. ``verdict``: ``confirmed`` (proven
    optimal or infeasible, same objective), ``disagrees``, ``unproven`` (time limit or gap
    left: the incumbent and bound are reported) or ``error``."""
    from baselines.milp import solve_milp

    try:
        plan = solve_milp(instance, p_min=p_min, prob_model="paper", time_limit=time_limit, warm_start=warm_start)
    except Exception as exc:  # noqa: BLE001 - the report must survive a MILP failure, and says what it was
        return {"verdict": "error", "status": "error", "error": f"{type(exc).__name__}: {exc}",
                "time_limit": time_limit, "warm_start": warm_start}
    d = _plan_dict(plan)
    stages = []
    for s in plan.stats.get("stages", []):
        st = {k: s.get(k) for k in ("stage", "objective_name", "status", "objective", "bound", "seconds")}
        # deepening rounds (objective <= limit) that the solver proved infeasible: a proven lower bound
        proven = [r["limit"] for r in s.get("rounds", []) or []
                  if isinstance(r, dict) and r.get("status") == "infeasible" and isinstance(r.get("limit"), (int, float))]
        if proven:
            st["proven_infeasible_up_to"] = max(proven)
        stages.append(st)
    d.update(time_limit=time_limit, warm_start=warm_start, stages=stages)
    same = _same_objective(d, reference)
    if plan.status in ("optimal", "infeasible"):
        d["verdict"] = "confirmed" if same else "disagrees"
    else:
        d["verdict"] = "unproven"
        d["incumbent_matches"] = same
    return d


def _milp_text(m: dict[str, Any] | None) -> str:
    if m is None:
        return "-"
    v = m["verdict"]
    if v == "confirmed":
        return f"confirmed ({m['seconds']:.1f} s)"
    if v == "error":
        return "error: " + m["error"][:80]
    if v == "disagrees":
        got = f"{m['count']} / {m['length']:.2f}" if m.get("found") else "no route"
        return f"DISAGREES: {m['status']} {got}"
    # unproven: say what is known
    parts = [f"{m['status']} after {m['seconds']:.0f} s"]
    if m.get("found"):
        parts.append(f"incumbent {m['count']} / {m['length']:.2f}" + (" (= ours)" if m.get("incumbent_matches")
                                                                       else ""))
    for s in m.get("stages", []):
        if s.get("status") == "optimal":
            continue
        what = "stations" if s.get("objective_name") == "count" else "m"
        if s.get("proven_infeasible_up_to") is not None:
            parts.append(f"stage {s['stage']} proved no route with <= {s['proven_infeasible_up_to']:g} {what}")
        elif s.get("bound") is not None:
            parts.append(f"stage {s['stage']} ({s['objective_name']}) bound {s['bound']:.6g}")
    return "; ".join(parts)


def tradeoff_curve(instance: Instance, model: str, floor: float = 0.3, time_limit: float | None = None,
                   on_step: Callable[[float], None] | None = None) -> dict[str, Any]:
    """The optimum as a function of the required probability, exactly, on ``[floor, 1]``.

    The lexicographic optimum is a step function of ``p_min`` (the feasible set shrinks as
    ``p_min`` grows). Starting at ``floor``, the optimum ``r`` holds on ``[floor, P(r)]``;
    the next solve asks for ``P >= P(r) (1 + STEP_UP)``, i.e. strictly more than ``P(r)``,
    and its optimum holds up to its own probability; and so on up to 1. Each solve gives
    exactly one step, so no step is missed (up to probabilities within ``STEP_UP`` of each
    other). Steps: ``{"lo", "hi", "lo_open", plan...}``; the optimum for ``p_min`` in
    ``(lo, hi]`` (``[lo, hi]`` for the first).
    """
    steps: list[dict[str, Any]] = []
    q, lo, lo_open = floor, floor, False
    status = "complete"
    while True:
        plan = solve(instance, p_min=min(q, 1.0), prob_model=model, time_limit=time_limit)
        if on_step:
            on_step(q)
        if plan.status == "time_limit":
            status = f"time limit at p_min={q:.6g}"
            break
        if not plan.found:
            status = "complete" if steps else "infeasible at the floor"
            if steps:
                steps[-1]["infeasible_above"] = True
            break
        p = plan.success_probability if model == "exact" else plan.paper_probability
        steps.append({"lo": lo, "lo_open": lo_open, "hi": min(p, 1.0), "query": q, **_plan_dict(plan)})
        if p >= 1.0 - 1e-12:
            break
        lo, lo_open, q = p, True, p * (1.0 + STEP_UP)
    return {"model": model, "floor": floor, "status": status, "steps": steps}


def _curve_at(curve: dict[str, Any], q: float) -> dict[str, Any] | None:
    for s in curve["steps"]:
        if (s["lo"] < q - 1e-12 or (not s["lo_open"] and abs(s["lo"] - q) <= 1e-12)) and q <= s["hi"] + 1e-12:
            return s
    return None


# -- figures (composed from uavgbs_env.render) -----------------------------------------------------------
def _plt():
    import matplotlib.pyplot as plt

    from uavgbs_env import render  # selects a headless backend when there is no display

    return render, plt


def _save(fig, path: Path, dpi: int) -> None:
    """Write ``fig`` as a PNG with a 256-colour palette (line art: about a third of the size,
    no visible loss), and close it."""
    _, plt = _plt()
    import io

    try:
        buf = io.BytesIO()
        fig.savefig(buf, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    try:
        from PIL import Image

        buf.seek(0)
        Image.open(buf).convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(path, format="PNG", optimize=True)
    except ImportError:  # Pillow comes with matplotlib; without it, the plain PNG
        Path(path).write_bytes(buf.getvalue())


ROUTE_STYLES = ({"color": "#222222"}, {"color": "#E69F00", "ls": "--", "lw": 1.2, "ms": 3},
                {"color": "#56B4E9", "ls": ":", "lw": 1.2, "ms": 3})


def figure_route_map(instance: Instance, routes: Sequence[tuple[str, Sequence[int]]], path: Path, title: str,
                     dpi: int = 110) -> None:
    """Figures 9 and 11: the routes on the station map, 2D (left) and 3D (right)."""
    render, plt = _plt()
    fig = plt.figure(figsize=(13.5, 5.6), layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    render.plot_stations(ax, instance)
    station_legend = ax.get_legend()
    lines = [render.plot_route(ax, instance, r, label=name, annotate=(k == 0), **ROUTE_STYLES[k % 3])
             for k, (name, r) in enumerate(routes)]
    # one legend below the map: the routes, then plot_stations' own entries
    handles, labels = list(lines), [ln.get_label() for ln in lines]
    if station_legend is not None:
        handles += list(getattr(station_legend, "legend_handles", getattr(station_legend, "legendHandles", [])))
        labels += [t.get_text() for t in station_legend.get_texts()]
    ax.legend(handles=handles, labels=labels, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2,
              fontsize=7.5, frameon=False)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    for k, (name, r) in enumerate(routes):
        render.plot_route_3d(ax3, instance, r, stations=(k == 0), **ROUTE_STYLES[k % 3])
    ax3.view_init(elev=28, azim=-60)
    fig.suptitle(title, fontsize=10.5)
    _save(fig, path, dpi)


def failure_scenarios(instance: Instance, route: Sequence[int], max_breaking: int = 3) -> list[tuple[str, list[int]]]:
    """Figures 10 and 12: all corrections succeeding, every problem station failing, each
    station whose lone failure breaks the route, and every lone-survivable failure at once."""
    info = check_route(instance, route)
    out: list[tuple[str, list[int]]] = [("all corrections succeed", [])]
    problem, breaking, alone = info["problem_stations"], info["breaking"], info["survived_alone"]
    if problem:
        out.append(("every problem station fails (" + ", ".join(map(str, problem)) + ")", problem))
    # the stations reached (flown up to) when every problem station fails: a lone-failure
    # scenario that reaches the same failures draws the same picture, so it is not repeated
    t_all = simulate(instance, route, failed=problem) if problem else None
    reached_all = {r.node_id for r in t_all.legs if r.failed} if t_all is not None else set()
    for b in breaking[:max_breaking]:
        if reached_all == {b}:
            out[-1] = (out[-1][0] + f"; {b} alone breaks it the same way", problem)
            continue
        out.append((f"only {b} fails (breaks the route alone)", [b]))
    if alone and breaking and len(alone) > 1:
        out.append(("the failures survived alone, all at once (" + ", ".join(map(str, alone)) + ")", alone))
    return out


def figure_profiles(instance: Instance, route: Sequence[int], path: Path, title: str, dpi: int = 110) -> list[dict]:
    """The error profile under each failure scenario (one panel each); returns the scenarios'
    outcomes as the route checker reports them."""
    render, plt = _plt()
    scen = failure_scenarios(instance, route)
    fig, axes = plt.subplots(len(scen), 1, figsize=(11, 3.3 * len(scen) + 0.9), layout="constrained", squeeze=False)
    outcomes = []
    for k, (ax, (name, failed)) in enumerate(zip(axes[:, 0], scen)):
        trace = simulate(instance, route, failed=failed)
        render.plot_error_profile(ax, trace, legend=(k == len(scen) - 1))
        if ax.get_legend() is not None:  # below the axis label, not over it
            ax.get_legend().set_bbox_to_anchor((0.5, -0.2))
        state = "mission completes" if trace.feasible else f"mission fails: {trace.reason}"
        ax.set_title(f"({chr(97 + k)}) {name}: {state}", fontsize=9, pad=24)
        outcomes.append({"scenario": name, "failed": failed, "feasible": trace.feasible, "reason": trace.reason,
                         "broken_at": trace.broken_at})
    fig.suptitle(title, fontsize=10.5)
    _save(fig, path, dpi)
    return outcomes


def figure_tradeoff(name: str, curves: dict[str, dict], pub: Sequence[PublishedResult], deterministic: dict | None,
                    path: Path, dpi: int = 110) -> None:
    """Station count and length of the optimum against the required probability, both models,
    with the paper's published points."""
    _, plt = _plt()
    fig, (ax_k, ax_l) = plt.subplots(1, 2, figsize=(12.5, 4.6), layout="constrained")
    colors = {"exact": "#0072B2", "paper": "#D55E00"}
    for model in sorted(curves, key=lambda m: m != "exact"):  # the exact model first, the paper's dashed on top
        curve = curves[model]
        for ax, key, scale in ((ax_k, "count", 1.0), (ax_l, "length", 1e-3)):
            first = True
            for s in curve["steps"]:
                y = s[key] * scale
                ax.plot([s["lo"], s["hi"]], [y, y], color=colors[model], lw=3.0 if model == "exact" else 1.4,
                        ls="-" if model == "exact" else "--", alpha=0.6 if model == "exact" else 1.0, label=f"{model} model" if first else None,
                        solid_capstyle="butt")
                ax.plot([s["hi"]], [y], "o", color=colors[model], ms=4)
                if s["lo_open"]:
                    ax.plot([s["lo"]], [y], "o", mfc="white", mec=colors[model], ms=4)
                first = False
    pts = [r for r in pub if r.p_min is not None and r.count is not None]
    if pts:
        ax_k.plot([r.p_min for r in pts], [r.count for r in pts], "k*", ms=10, label="seed paper (Section 4)")
        ax_l.plot([r.p_min for r in pts], [r.length / 1e3 for r in pts], "k*", ms=10, label="seed paper (Section 4)")
    if deterministic and deterministic.get("found"):
        ax_k.axhline(deterministic["count"], color="0.5", lw=0.8, ls=":", label="no chance constraint")
        ax_l.axhline(deterministic["length"] / 1e3, color="0.5", lw=0.8, ls=":", label="no chance constraint")
    from matplotlib.ticker import MaxNLocator

    ax_k.yaxis.set_major_locator(MaxNLocator(integer=True))
    for ax, lab in ((ax_k, "stations (corrections)"), (ax_l, "length (km)")):
        ax.set_xlabel("required success probability p_min")
        ax.set_ylabel(lab)
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.legend(fontsize=8)
    fig.suptitle(f"{name}: lexicographic optimum (fewest stations, then shortest) against p_min", fontsize=10.5)
    _save(fig, path, dpi)


def figure_model_gap(routes: Sequence[dict[str, Any]], path: Path, dpi: int = 110) -> None:
    """Exact against paper probability of every distinct route found."""
    _, plt = _plt()
    fig, ax = plt.subplots(figsize=(6.2, 5.6), layout="constrained")
    marks = {"ds1": ("o", "#0072B2"), "ds2": ("s", "#D55E00")}
    for ds in sorted({r["dataset"] for r in routes}):
        rs = [r for r in routes if r["dataset"] == ds]
        m, c = marks.get(ds, ("^", "0.3"))
        ax.scatter([r["p_paper"] for r in rs], [r["p_exact"] for r in rs], marker=m, c=c, s=28, label=ds, zorder=3,
                   alpha=0.8)
        for r in rs:
            if r["p_paper"] - r["p_exact"] > 1e-9:
                ax.annotate(f"{r['count']} st.", (r["p_paper"], r["p_exact"]), xytext=(4, -10),
                            textcoords="offset points", fontsize=7)
    lo = min([0.3] + [r["p_exact"] for r in routes])
    ax.plot([lo, 1], [lo, 1], color="0.5", lw=0.8, ls="--", label="equal")
    ax.set_xlabel("paper-model probability (lone failures only)")
    ax.set_ylabel("exact probability (every failure combination)")
    ax.set_title("The two probability models on the same routes", fontsize=10)
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(fontsize=8)
    _save(fig, path, dpi)


# -- the differences, in words --------------------------------------------------------------------
def _fmt_p(p: float | None) -> str:
    return "-" if p is None else f"{p:.6g}"


def _level_text(q: float | None) -> str:
    return "none" if q is None else f"{q:g}"


def explain_row(row: dict[str, Any], known: Sequence[dict[str, Any]], curves: dict[str, dict],
                milp: dict[str, Any] | None, twin: dict[str, Any] | None = None,
                pub_route: dict[str, Any] | None = None) -> str:
    """Why our optimum and the published one differ, from the facts at hand (empty if no value
    is published). ``known``: every route we found (to recognise the paper's), ``curves``:
    the trade-off curves of this dataset, ``milp``: the MILP check at this level, ``twin``:
    the paper-model row at this level (an exact-model row with the same route refers to it),
    ``pub_route``: the paper's route at this level, re-checked (when the text lists it)."""
    pub, ours, q = row["published"], row["ours"], row["p_min"]
    if pub is None or pub.get("count") is None:
        return ""
    if twin is not None and twin is not row and twin["ours"]["route"] == ours["route"] and twin.get("explanation"):
        return "the same route as the paper-model optimum at this level: see that note."
    if not ours["found"]:
        return f"our solver found no route ({ours['status']}); the paper reports {pub['count']} stations."
    dk, dl = ours["count"] - pub["count"], ours["length"] - pub["length"]
    if dk == 0 and abs(dl) < MATCH_M:
        return "agrees with the published value (printed to the metre)."
    rel = dl / pub["length"]
    model = row["model"]
    need = "no chance constraint" if q is None else f"P_{model} >= {q:g}"
    parts = []
    if dk < 0 or (dk == 0 and dl < 0):
        what = f"{-dk} station{'s' if -dk > 1 else ''} fewer" if dk < 0 else "the same station count"
        parts.append(f"Ours has {what} and is {abs(dl):,.1f} m {'shorter' if dl < 0 else 'longer'} "
                     f"({rel:+.2%}).")
        if q is not None:
            parts.append(f"Our route passes the route checker and has P_paper = {_fmt_p(ours['p_paper'])} >= {q:g} "
                         f"(P_paper >= P_exact always), so it is a feasible point of the paper's model as Section 3 "
                         f"describes it: a proven lexicographic optimum of that model cannot be worse.")
        if dk == 0:
            parts.append(f"A {abs(rel):.2%} length gap is above Gurobi's default relative MIP gap "
                         f"({GUROBI_DEFAULT_GAP:g}); the paper states no time limit or gap and calls its solutions "
                         f"'close-to-optimal' (Section 4).")
        else:
            parts.append("The paper's first stage (minimise the count) did not reach the minimum.")
            if q is not None and abs((ours["p_paper"] or 0) - q) < 1e-9:
                parts.append(f"Our route's probability is exactly the required level ({q:g} = 0.8^"
                             f"{round(math.log(q) / math.log(0.8))}): a strict inequality, or a numerical tolerance "
                             f"on the log-linear probability constraint (Section 3.3), would exclude it.")
    else:
        parts.append(f"The paper reports a better objective ({pub['count']} stations, {pub['length']:,.0f} m) than our "
                     f"optimum ({ours['count']}, {ours['length']:,.2f} m), which the label solver proves "
                     f"({ours['status']}).")
        if milp is not None:
            parts.append(f"MILP: {_milp_text(milp)}.")
        curve = curves.get(model if model in curves else "paper")
        if curve and q is not None:
            fewer = [s for s in curve["steps"] if s["count"] <= pub["count"]]
            if fewer:
                best = max(fewer, key=lambda s: s["hi"])
                parts.append(f"Under the rules of PROBLEM.md, with {pub['count']} or fewer stations the highest "
                             f"attainable P_{curve['model']} is {best['hi']:.6g} (trade-off curve), below {q:g}.")
        parts.append("The text does not list this route, so it cannot be checked; it cannot satisfy both the rules "
                     "as we model them and the stated probability. Possible causes (not verified): the paper's "
                     "residual constraints (Figure 8 checks a failure's residual at the next two stations only, "
                     "while PROBLEM.md lets it persist until the next successful correction of that axis), its "
                     "four-station-window error constraints (Section 3.2), or Case 2 parameters other than the ds2 "
                     "preset (the values of Table 2 are lost in our copy of the text).")
    if pub_route and pub_route.get("route") and pub_route.get("check", {}).get("feasible"):
        pr, c = pub_route["route"], pub_route["check"]
        n_orders = len(pub_route["orders"] or [])
        common = next((k for k, (a, b) in enumerate(zip(pr, ours["route"])) if a != b), min(len(pr), len(ours["route"])))
        only_paper = [s for s in pr if s not in ours["route"]]
        only_ours = [s for s in ours["route"] if s not in pr]
        parts.append(f"The paper's route ({'the only' if n_orders == 1 else f'the shortest of {n_orders}'} order of "
                     f"its listed stations that the rules accept) flies {c['length']:,.2f} m by our checker "
                     f"(published {pub['length']:,.0f} m) with P_exact = {_fmt_p(c['p_exact'])}, P_paper = "
                     f"{_fmt_p(c['p_paper'])}; it shares its first {common - 1} stations with ours, and uses "
                     f"{', '.join(map(str, only_paper)) or 'no other station'} where ours uses "
                     f"{', '.join(map(str, only_ours)) or 'none'}.")
    # does the published value match one of our routes at another level?
    for r in known:
        if r["count"] == pub["count"] and abs(r["length"] - pub["length"]) < MATCH_M and r["route"] != ours["route"]:
            parts.append(f"The published {pub['length']:,.0f} m matches, to the metre, our route "
                         f"{' '.join(map(str, r['route']))} ({r['length']:,.2f} m, P_exact = {_fmt_p(r['p_exact'])}, "
                         f"P_paper = {_fmt_p(r['p_paper'])}), found as the optimum at {r['where']}.")
            if q is not None and r["p_paper"] is not None and r["p_paper"] > q + 1e-9:
                parts.append(f"If that is the paper's route, its probability {r['p_paper']:.6g} already met a "
                             f"higher requirement, where the paper reported a worse route.")
            break
    return " ".join(parts)


# -- adaptive (another module; optional) -----------------------------------------------------------------
def adaptive_section(instance: Instance, budgets: Sequence[int], time_limit: float | None) -> dict[str, Any]:
    """Rows of :func:`baselines.adaptive.adaptive_vs_fixed_table` if that module is importable;
    any failure is recorded, never raised (the rest of the report does not depend on it)."""
    try:
        from baselines.adaptive import adaptive_vs_fixed_table
    except Exception as exc:  # noqa: BLE001 - optional module, possibly mid-development
        return {"available": False, "error": f"{type(exc).__name__}: {exc}"}
    t0 = time.perf_counter()
    try:
        rows = adaptive_vs_fixed_table(instance, list(budgets), time_limit=time_limit)
    except Exception as exc:  # noqa: BLE001 - see above
        return {"available": True, "error": f"{type(exc).__name__}: {exc}", "budgets": list(budgets)}
    return {"available": True, "budgets": list(budgets), "rows": to_jsonable(rows),
            "seconds": time.perf_counter() - t0}


# -- the run ------------------------------------------------------------------------------------
class _Progress:
    def __init__(self, enabled: bool, total: int):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="step", file=sys.stderr, dynamic_ncols=True)

    def more(self, n: int) -> None:
        if self.bar is not None:
            self.bar.total += n
            self.bar.refresh()

    def step(self, what: str) -> None:
        if self.bar is not None:
            self.bar.set_description(what[:48])
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _machine() -> dict[str, Any]:
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    commit = None
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
                                cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        pass
    dirty = None
    try:  # the solvers' files differ from the commit: say so
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "status", "--porcelain", "--", str(here), str(here.parent / "uavgbs_env")],
                             capture_output=True, text=True, timeout=5, cwd=here).stdout
        dirty = sorted({ln[3:].strip() for ln in out.splitlines() if ln[:2].strip() and ln[3:].endswith(".py")})
    except (OSError, subprocess.SubprocessError):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "load_at_start": load,
            "commit": commit, "uncommitted": dirty}


def run_dataset(instance: Instance, dataset: int, cfg: Config, prog: _Progress) -> dict[str, Any]:
    """Everything the report shows for one dataset (figures written to ``cfg.out``)."""
    name = instance.name
    res: dict[str, Any] = {"dataset": dataset, "name": name, "instance": instance.summary(),
                           "params": instance.params.to_dict(), "source": instance.source}
    t0 = time.perf_counter()
    # 1. Table 3: labels at every level and model, plus the deterministic optimum
    settings: list[tuple[float | None, str]] = [(None, "deterministic")]
    settings += [(q, m) for q in TABLE3_LEVELS for m in MODELS]
    rows = []
    for q, model in settings:
        plan = solve(instance, p_min=q, prob_model="exact" if model == "deterministic" else model,
                     time_limit=cfg.time_limit)
        prog.step(f"{name} labels p_min={_level_text(q)} {model}")
        ours = _plan_dict(plan)
        check = check_route(instance, plan.route, cfg.mc_samples, seed=dataset) if plan.found else None
        if check is not None:
            prog.step(f"{name} check + Monte Carlo")
        pub = published(dataset, q)
        row = {"dataset": name, "case": dataset, "p_min": q, "model": model, "ours": ours, "check": check,
               "published": None, "diff": None, "milp": None}
        if pub is not None:
            row["published"] = {"count": pub.count, "length": pub.length, "source": pub.source, "by": pub.by,
                                "quote": pub.quote}
            if pub.count is not None and plan.found:
                row["diff"] = {"count": plan.count - pub.count, "length": plan.length - pub.length,
                               "length_rel": (plan.length - pub.length) / pub.length}
        if q is not None:
            row["meets_exact"] = bool(plan.found and plan.success_probability >= q - 1e-12)
        rows.append(row)
    # 2. the MILP where it models the constraint
    if cfg.milp:
        for row in rows:
            if row["model"] in ("paper", "deterministic"):
                row["milp"] = milp_check(instance, row["p_min"], row["ours"], cfg.milp_time_limit,
                                         cfg.milp_warm_start)
                prog.step(f"{name} MILP p_min={_level_text(row['p_min'])} -> {row['milp']['verdict']}")
    # 3. the trade-off curves
    curves = {}
    for model in MODELS:
        curves[model] = tradeoff_curve(instance, model, cfg.floor, cfg.time_limit,
                                       on_step=lambda q, m=model: (prog.more(1),
                                                                   prog.step(f"{name} curve {m} p>={q:.4g}")))
    res["curves"] = curves
    # 4. the published routes, re-checked
    checked = []
    for pub in PUBLISHED:
        if pub.dataset != dataset or not pub.stations:
            continue
        entry: dict[str, Any] = {"p_min": pub.p_min, "by": pub.by, "source": pub.source,
                                 "published_count": pub.count, "published_length": pub.length,
                                 "stations": list(pub.stations), "published_breaking": list(pub.breaking)}
        if pub.by == "contest solutions":  # the order is given
            route = [int(instance.ids[instance.start]), *pub.stations, int(instance.ids[instance.dest])]
            entry["orders"] = None
        else:
            orders = reconstruct_route(instance, pub.stations)
            entry["orders"] = orders
            route = orders[0]["route"] if orders else None
        entry["route"] = route
        entry["check"] = check_route(instance, route, cfg.mc_samples, seed=dataset) if route else None
        if route:
            c = entry["check"]
            entry["length_matches"] = bool(c["feasible"] and abs(c["length"] - pub.length) < MATCH_M
                                           if pub.by == "seed paper" else abs(c["length"] - pub.length) < 0.01)
            entry["breaking_matches"] = (sorted(c.get("breaking", [])) == sorted(pub.breaking)
                                         if pub.breaking else None)
        checked.append(entry)
        prog.step(f"{name} published route p_min={_level_text(pub.p_min)}")
    res["published_routes"] = checked
    # 5. explanations
    known = []
    for row in rows:
        if row["ours"]["found"]:
            known.append({**row["ours"], "where": f"p_min = {_level_text(row['p_min'])} ({row['model']} model)"})
    for model, curve in curves.items():
        for s in curve["steps"]:
            known.append({**s, "where": f"p_min in {'(' if s['lo_open'] else '['}{s['lo']:.6g}, {s['hi']:.6g}] "
                                        f"({model} model, curve)"})
    by_level_milp = {r["p_min"]: r["milp"] for r in rows if r["model"] in ("paper", "deterministic")}
    twins = {r["p_min"]: r for r in rows if r["model"] == "paper"}
    for row in rows:  # paper-model rows come before their exact twins
        pr = next((e for e in checked if e["by"] == "seed paper" and e["p_min"] == row["p_min"]), None)
        row["explanation"] = explain_row(row, known, curves, by_level_milp.get(row["p_min"]),
                                         twins.get(row["p_min"]), pr)
        # the table level must sit on the curve's step (two independent solves of the same optimum)
        if row["p_min"] is not None and row["p_min"] >= cfg.floor and row["ours"]["found"]:
            st = _curve_at(curves[row["model"]], row["p_min"])
            row["curve_agrees"] = bool(st is not None and _same_objective(st, row["ours"]))
    res["table"] = rows
    # 6. figures
    figs: list[dict[str, Any]] = []
    if cfg.figures:
        pub_routes = {e["p_min"]: e for e in checked if e["by"] == "seed paper" and e.get("route")}
        for q, fig_no in ((0.8, (9, 10)), (1.0, (11, 12))):
            row = next(r for r in rows if r["p_min"] == q and r["model"] == "exact")
            prow = next(r for r in rows if r["p_min"] == q and r["model"] == "paper")
            if not row["ours"]["found"]:
                continue
            routes = [(f"ours, exact model: {row['ours']['count']} st., {row['ours']['length']:,.1f} m",
                       row["ours"]["route"])]
            if prow["ours"]["found"] and prow["ours"]["route"] != row["ours"]["route"]:
                routes.append((f"ours, paper model: {prow['ours']['count']} st., {prow['ours']['length']:,.1f} m",
                               prow["ours"]["route"]))
            if q in pub_routes:
                pr = pub_routes[q]
                routes.append((f"seed paper (order reconstructed): {pr['check']['count']} st., "
                               f"{pr['check']['length']:,.1f} m", pr["route"]))
            stem = f"{name}_p{q:g}"
            path = cfg.out / f"{stem}_map.png"
            figure_route_map(instance, routes, path, f"{name}, p_min = {q:g}: routes on the station map, 2D and 3D "
                                                     f"(cf. the paper's Figure {fig_no[0]})", cfg.dpi)
            figs.append({"file": path.name, "what": f"route map 2D/3D at p_min={q:g} (paper Figure {fig_no[0]})"})
            prog.step(f"{name} figure {path.name}")
            path = cfg.out / f"{stem}_profiles.png"
            outcomes = figure_profiles(instance, row["ours"]["route"], path,
                                       f"{name}, p_min = {q:g}, our optimum: error profiles under failures "
                                       f"(cf. the paper's Figure {fig_no[1]})", cfg.dpi)
            figs.append({"file": path.name, "what": f"error profiles of our route at p_min={q:g} "
                                                    f"(paper Figure {fig_no[1]})", "scenarios": outcomes})
            prog.step(f"{name} figure {path.name}")
            if q in pub_routes:
                path = cfg.out / f"{stem}_paper_route_profiles.png"
                outcomes = figure_profiles(instance, pub_routes[q]["route"], path,
                                           f"{name}, p_min = {q:g}, the paper's route (order reconstructed): error "
                                           f"profiles under failures (cf. its Figure {fig_no[1]})", cfg.dpi)
                pub_routes[q]["scenarios"] = outcomes
                figs.append({"file": path.name, "what": f"error profiles of the paper's route at p_min={q:g} "
                                                        f"(paper Figure {fig_no[1]})", "scenarios": outcomes})
                prog.step(f"{name} figure {path.name}")
        path = cfg.out / f"{name}_tradeoff.png"
        figure_tradeoff(name, curves, [p for p in PUBLISHED if p.dataset == dataset and p.by == "seed paper"],
                        rows[0]["ours"], path, cfg.dpi)
        figs.append({"file": path.name, "what": "trade-off curve: count and length against p_min, both models"})
        prog.step(f"{name} figure {path.name}")
    res["figures"] = figs
    # 7. adaptive vs fixed (optional)
    if cfg.adaptive:
        k0 = rows[0]["ours"]["count"] if rows[0]["ours"]["found"] else None
        if k0 is not None:
            budgets = list(range(k0, k0 + 4))
            res["adaptive"] = adaptive_section(instance, budgets, cfg.adaptive_time_limit)
        prog.step(f"{name} adaptive vs fixed")
    res["seconds"] = time.perf_counter() - t0
    return res


def _distinct_routes(datasets: dict[str, Any]) -> list[dict[str, Any]]:
    seen, out = set(), []
    for name, d in datasets.items():
        cands = [r["ours"] for r in d["table"] if r["ours"]["found"]]
        cands += [s for c in d["curves"].values() for s in c["steps"]]
        for r in cands:
            key = (name, tuple(r["route"]))
            if key not in seen:
                seen.add(key)
                out.append({"dataset": name, "route": r["route"], "count": r["count"], "length": r["length"],
                            "p_exact": r["p_exact"], "p_paper": r["p_paper"]})
    return out


def run(cfg: Config) -> dict[str, Any]:
    """Compute everything, write ``report.json``, ``report.md`` and the PNGs to ``cfg.out``;
    return the report (the JSON's content)."""
    cfg.validate()
    t0 = time.perf_counter()
    from uavgbs_env.paths import make_output_dir

    make_output_dir(cfg.out, "--out")  # before the long computation
    instances = {d: load_contest(d, cfg.data) for d in cfg.datasets}
    total = 0
    for d in instances:  # the curves add their steps as they go
        total += 2 * (1 + len(TABLE3_LEVELS) * len(MODELS)) + (1 + len(TABLE3_LEVELS) if cfg.milp else 0)
        pub = [p for p in PUBLISHED if p.dataset == d and p.stations]
        total += len(pub) + (5 + sum(p.by == "seed paper" and p.p_min in (0.8, 1.0) for p in pub) if cfg.figures
                             else 0)
        total += 1 if cfg.adaptive else 0
    prog = _Progress(cfg.progress, total)
    report: dict[str, Any] = {
        "title": "Reproduction of the seed paper's Table 3 and Figures 9-12",
        "date": _dt.datetime.now().isoformat(timespec="seconds"), "machine": _machine(),
        "config": {"data": str(cfg.data), "out": str(cfg.out), "datasets": list(cfg.datasets), "milp": cfg.milp,
                   "milp_time_limit": cfg.milp_time_limit if cfg.milp else None,
                   "milp_warm_start": cfg.milp_warm_start if cfg.milp else None, "label_time_limit": cfg.time_limit,
                   "floor": cfg.floor, "mc_samples": cfg.mc_samples, "figures": cfg.figures},
        "paper": {"file": PAPER_FILE, "method": PAPER_METHOD, "optimality_quote": PAPER_OPTIMALITY_QUOTE,
                  "residual": PAPER_RESIDUAL, "probability": PAPER_PROBABILITY,
                  "published": [to_jsonable(p) for p in PUBLISHED]},
        "datasets": {},
    }
    try:
        for d, inst in instances.items():
            report["datasets"][inst.name] = run_dataset(inst, d, cfg, prog)
        routes = _distinct_routes(report["datasets"])
        report["model_gap"] = routes
        if cfg.figures and routes:
            figure_model_gap(routes, cfg.out / "model_gap.png", cfg.dpi)
            report["figures"] = [{"file": "model_gap.png", "what": "exact vs paper probability, every route found"}]
    finally:
        prog.close()
    report["seconds"] = time.perf_counter() - t0
    report = to_jsonable(report)
    from uavgbs_env.paths import atomic_write_text

    atomic_write_text(cfg.out / "report.json", json.dumps(report, indent=1, allow_nan=False) + "\n", "--out")
    atomic_write_text(cfg.out / "report.md", markdown(report), "--out")
    return report


# -- markdown ------------------------------------------------------------------------------------
TABLE_HEADER = ("case", "data", "required P", "model", "paper CPS", "paper length m", "our CPS", "our length m",
                "Δ CPS", "Δ length m", "P exact", "P paper", "meets P (exact)", "MILP (paper model)")


def _len(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def table_rows(report: dict[str, Any]) -> list[list[str]]:
    """The Table 3 rows as printed in the markdown (the test re-reads them)."""
    out = []
    for name, d in report["datasets"].items():
        for r in d["table"]:
            pub, ours, diff = r["published"] or {}, r["ours"], r["diff"]
            milp = _milp_text(r["milp"]) if r["milp"] is not None else (
                "n/a (not linear)" if r["model"] == "exact" else
                ("skipped (--no-milp)" if not report["config"]["milp"] else "-"))
            meets = "-" if r["p_min"] is None else ("yes" if r.get("meets_exact") else "**no**")
            out.append([str(d["dataset"]), name, _level_text(r["p_min"]), r["model"],
                        "-" if pub.get("count") is None else str(pub["count"]),
                        _len(pub.get("length")) if pub.get("count") is not None else "-",
                        "-" if not ours["found"] else str(ours["count"]),
                        _len(ours["length"]) if ours["found"] else ours["status"],
                        "-" if diff is None else f"{diff['count']:+d}",
                        "-" if diff is None else f"{diff['length']:+.2f}",
                        _fmt_p(ours["p_exact"]), _fmt_p(ours["p_paper"]), meets, milp])
    return out


def _md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "/") for c in r) + " |" for r in rows]
    return "\n".join(lines)


def markdown(report: dict[str, Any]) -> str:
    """The human-readable report (every number comes from ``report``)."""
    cfg, mach = report["config"], report["machine"]
    L: list[str] = [f"# {report['title']}", ""]
    dirty = mach.get("uncommitted")
    commit = (mach.get("commit") or "?") + (f" with uncommitted changes to {', '.join(dirty)}" if dirty else "")
    L += [f"Generated by `uavgbs reproduce` on {report['date']} (commit {commit}), "
          f"{mach['cpu']}, {mach['cores']} cores, Python {mach['python']}, load average at start "
          f"{mach['load_at_start'] if mach['load_at_start'] is None else round(mach['load_at_start'], 2)}; "
          f"total {report['seconds']:.0f} s.", ""]
    L += [f"Data: `{cfg['data']}`. Exact solver: `baselines.labels.solve` (label setting, proven optimum). "
          + (f"MILP check: `baselines.milp.solve_milp` (HiGHS), paper model and deterministic only, "
             f"{cfg['milp_time_limit']:g} s per call, "
             + ("warm-started from the label route." if cfg["milp_warm_start"] else "cold (independent of the "
                "label solver).")
             if cfg["milp"] else "MILP check skipped (`--no-milp`).")
          + f" Every route is re-simulated by the route checker; P exact is cross-checked by Monte Carlo "
            f"({cfg['mc_samples']} samples per route, 99.9% Wilson interval).", ""]
    L += [f"Seed paper: `{report['paper']['file']}`; method: {report['paper']['method']}. Its published values are "
          f"entered in `uavgbs/reproduce/paper_reference.py` with their place in the text. Our copy of the text lost the "
          f"body of Table 3, so only the values its Section 4 states are shown; the rest read '-'.", ""]
    L += ["## Table 3, reproduced", "",
          "CPS = correction points (stations). Δ = ours − paper. `P exact`: probability over every combination of "
          "failures; `P paper`: the paper's figure (p per station whose lone failure breaks the route). "
          "`meets P (exact)`: whether the route really reaches the required probability. Deterministic rows compare "
          "with the public contest solutions of PROBLEM.md.", ""]
    L += [_md_table(TABLE_HEADER, table_rows(report)), ""]
    L += ["Routes:", ""]
    rr = [[name, _level_text(r["p_min"]), r["model"], " ".join(map(str, r["ours"]["route"])) or "-"]
          for name, d in report["datasets"].items() for r in d["table"]]
    L += [_md_table(("data", "required P", "model", "route (A ... B)"), rr), ""]
    # differences
    L += ["## Where we differ from the paper, and why", ""]
    notes = [(name, r) for name, d in report["datasets"].items() for r in d["table"] if r.get("explanation")]
    for name, r in notes:
        L.append(f"- **{name}, required P {_level_text(r['p_min'])}, {r['model']} model** "
                 f"(source: {r['published']['source']}): {r['explanation']}")
    L += ["", f"What the paper says about its method: \"{report['paper']['optimality_quote']}\" (Section 4). "
          f"Failure residual: {report['paper']['residual']}. Probability: {report['paper']['probability']}.", ""]
    # published routes
    L += ["## The published routes, re-checked by our route checker", ""]
    prow = []
    for name, d in report["datasets"].items():
        for e in d["published_routes"]:
            c = e.get("check") or {}
            n_orders = "given" if e["orders"] is None else f"{len(e['orders'])} feasible order(s)"
            prow.append([name, e["by"], _level_text(e["p_min"]), n_orders,
                         " ".join(map(str, e["route"])) if e.get("route") else "no feasible order",
                         _len(e["published_length"]), _len(c.get("length")),
                         "yes" if c.get("feasible") else "no", _fmt_p(c.get("p_exact")), _fmt_p(c.get("p_paper")),
                         ", ".join(map(str, c.get("breaking", []))) or "none",
                         ", ".join(map(str, e["published_breaking"])) or "-"])
    L += [_md_table(("data", "by", "P", "order", "route", "published m", "checker m", "feasible", "P exact",
                     "P paper", "breaking (ours)", "breaking (text)"), prow), ""]
    L += ["The paper lists its routes' stations but not their order; every order the rules accept was enumerated "
          "(`reconstruct_route`), and the shortest is shown.", ""]
    # figures
    L += ["## Figures", ""]
    for name, d in report["datasets"].items():
        for f in d["figures"]:
            L.append(f"- {f['what']}: `{f['file']}`")
            for s in f.get("scenarios", []):
                L.append(f"  - {s['scenario']}: " + ("completes" if s["feasible"] else f"fails ({s['reason']})"))
        for f in d["figures"]:
            L.append(f"\n![{f['what']}]({f['file']})")
        L.append("")
    for f in report.get("figures", []):
        L += [f"- {f['what']}: `{f['file']}`", f"\n![{f['what']}]({f['file']})", ""]
    # trade-off
    L += ["## Beyond the paper: the whole trade-off curve", "",
          f"Every step of the optimum as a function of the required probability, from {cfg['floor']:g} to 1: each "
          f"solve asks for strictly more than the last step's probability (`tradeoff_curve`), so no step is "
          f"skipped. Row: the optimum for required P in the interval.", ""]
    for name, d in report["datasets"].items():
        for model, curve in d["curves"].items():
            L += [f"**{name}, {model} model** ({curve['status']}):", ""]
            rows = [[("(" if s["lo_open"] else "[") + f"{s['lo']:.6g}, {s['hi']:.6g}]", str(s["count"]),
                     _len(s["length"]), _fmt_p(s["p_exact"]), _fmt_p(s["p_paper"]), " ".join(map(str, s["route"]))]
                    for s in curve["steps"]]
            L += [_md_table(("required P in", "CPS", "length m", "P exact", "P paper", "route"), rows), ""]
            det = d["table"][0]["ours"]
            if curve["steps"] and det.get("found") and curve["steps"][0]["route"] == det["route"]:
                L += [f"For required P up to {curve['steps'][0]['hi']:.6g} the chance constraint does not bind: the "
                      f"optimum is the deterministic one.", ""]
    # model gap
    gap = [r for r in report.get("model_gap", []) if r["p_paper"] - r["p_exact"] > 1e-9]
    L += ["## Beyond the paper: the gap between the two probability models", "",
          f"Of {len(report.get('model_gap', []))} distinct routes found, {len(gap)} have P paper > P exact (two "
          f"failures together break a route that survives each alone; the paper's model does not count that):", ""]
    if gap:
        L += [_md_table(("data", "CPS", "length m", "P exact", "P paper", "gap", "route"),
                        [[r["dataset"], str(r["count"]), _len(r["length"]), _fmt_p(r["p_exact"]),
                          _fmt_p(r["p_paper"]), f"{r['p_paper'] - r['p_exact']:.4g}", " ".join(map(str, r["route"]))]
                         for r in gap]), ""]
    short = [(name, r) for name, d in report["datasets"].items() for r in d["table"]
             if r["model"] == "paper" and r["p_min"] is not None and r["ours"]["found"] and not r.get("meets_exact")]
    for name, r in short:
        ex = next(x for x in report["datasets"][name]["table"] if x["p_min"] == r["p_min"] and x["model"] == "exact")
        extra = (f"; the exact-model optimum needs {ex['ours']['count']} stations and {ex['ours']['length']:,.2f} m "
                 f"({ex['ours']['length'] - r['ours']['length']:+,.2f} m)" if ex["ours"]["found"] else "")
        L.append(f"- {name}, required P {r['p_min']:g}: the paper-model optimum ({r['ours']['count']} stations, "
                 f"{r['ours']['length']:,.2f} m) only reaches P exact = {r['ours']['p_exact']:.6g}{extra}.")
    L.append("")
    # adaptive
    ad = [(name, d["adaptive"]) for name, d in report["datasets"].items() if "adaptive" in d]
    if ad:
        L += ["## Beyond the paper: adaptive (closed-loop) vs the best fixed route", ""]
        for name, a in ad:
            if a.get("error"):
                L.append(f"- {name}: not available ({a['error']})")
            else:
                L += [f"**{name}** (`baselines.adaptive.adaptive_vs_fixed_table`, budgets {a['budgets']}):", ""]
                L += _adaptive_md(a["rows"]) + [""]
        L.append("")
    # checks
    L += ["## Checks", ""]
    n_routes = n_mc = n_in = n_curve = n_curve_ok = 0
    for d in report["datasets"].values():
        for r in d["table"]:
            c = r["check"]
            if c:
                n_routes += 1
                mc = c.get("monte_carlo")
                if mc:
                    n_mc += 1
                    n_in += bool(mc["contains_exact"])
            if "curve_agrees" in r:
                n_curve += 1
                n_curve_ok += bool(r["curve_agrees"])
    L += [f"- Route checker: every route above was re-simulated ({n_routes} table routes, all feasible: "
          f"{all(r['check']['feasible'] for d in report['datasets'].values() for r in d['table'] if r['check'])}).",
          f"- Monte Carlo: the exact probability lies in the 99.9% Wilson interval for {n_in} of {n_mc} routes.",
          f"- The table's optimum equals the trade-off curve's step at the same level (independent solves) for "
          f"{n_curve_ok} of {n_curve} rows.", ""]
    return "\n".join(L)


ADAPTIVE_COLUMNS = (("budget", "budget K"), ("adaptive_status", "adaptive status"),
                    ("adaptive_probability", "adaptive P"), ("adaptive_expected_length", "adaptive E[flown] m"),
                    ("adaptive_length_given_success", "adaptive E[length / success] m"),
                    ("adaptive_branches", "policy branches"), ("fixed_probability", "best fixed P"),
                    ("fixed_length", "best fixed length m"), ("fixed_count", "fixed CPS"),
                    ("adaptive_seconds", "adaptive s"))


def _adaptive_md(rows: Any) -> list[str]:
    if isinstance(rows, list) and rows and isinstance(rows[0], dict) and all(
            k in rows[0] for k, _ in ADAPTIVE_COLUMNS):
        def cell(k: str, v: Any) -> str:
            if v is None:
                return "-"
            if k.endswith("length") or k.endswith("success"):
                return f"{v:.2f}"
            if k.endswith("seconds"):
                return f"{v:.1f}"
            return _fmt_p(v) if isinstance(v, float) else str(v)

        body = [[cell(k, r.get(k)) for k, _ in ADAPTIVE_COLUMNS] for r in rows]
        return [_md_table([h for _, h in ADAPTIVE_COLUMNS], body),
                "", "Budget K: at most K stations on every branch of the policy (fixed route: K stations at most). "
                    "E[flown]: the expected distance flown, aborted flights included; E[length / success]: the "
                    "expected length given success. A fixed route's probability is a lower bound on the adaptive "
                    "one (PROBLEM.md)."]
    if isinstance(rows, list) and rows and isinstance(rows[0], dict):
        keys = list(rows[0].keys())
        body = [[(_fmt_p(v) if isinstance(v, float) else str(v)) for v in (r.get(k) for k in keys)] for r in rows]
        return [_md_table(keys, body)]
    return ["```", json.dumps(rows, indent=1)[:4000], "```"]
