"""The optimal-gap evaluation report (``uavgbs evaluate``).

On each instance, every policy and plan is flown

1. *nominally* (failures off): the agent's deterministic route, the heuristics' routes,
   and the exact plans (the lexicographic optimum, and the chance-constrained optima for
   ``p_min`` in {1, 0.8, 0.64} under both probability models, from
   :func:`baselines.labels.solve`);
2. *under failures*: ``K`` episodes with common random numbers: draw ``u[e, j]`` once per
   episode ``e`` and node ``j``; the correction at ``j`` fails in episode ``e`` iff
   ``Rules.draw_failure(j, u[e, j])``, whoever flies there. The agent and the heuristics
   fly closed loop (they see the true errors after each correction and decide again);
   exact plans are open-loop routes and fail at the first arrival whose limit breaks.

Definitions (stated in the report too): *count gap* = stations of the route minus
stations of the lexicographic optimum; *length gap* = ``100 (L / L_opt - 1)`` %, only at
equal count; *feasibility* = the nominal route reaches B; *success rate* = fraction of
the ``K`` failure episodes that reach B, with a 95 % Wilson interval; *mean length* =
mean metres flown over the successful episodes.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from baselines.heuristics import (
    CHOICE_RULES,
    BeamChoice,
    RandomChoice,
    beam_search,
    failure_draws,
    fly_closed_loop,
    fly_route,
    greedy,
    robust_length_greedy,
    route_from,
    slack_greedy,
    to_go_greedy,
    to_go_length_greedy,
)
from baselines.labels import solve
from baselines.plan import gap_to_optimum, to_jsonable
from uavgbs_env.instance import Instance
from uavgbs_env.paths import atomic_savefig
from uavgbs_env.probability import MODELS, wilson_interval

from .envs import eval_env
from .figures import instance_figures, learning_curve_figure
from .rollout import Agent, run_agent
from .solver import fly_episodes

P_MINS = (1.0, 0.8, 0.64)
BEAM_WIDTH = 16
DEFINITIONS = [
    "count gap = stations of the route - stations of the lexicographic optimum (count first, then length)",
    "length gap = 100 * (length / optimum length - 1) %, only where the count gap is 0",
    "feasible = the nominal route (no failures) reaches B",
    "success rate = fraction of the K failure episodes reaching B (95 % Wilson interval); every policy and plan "
    "meets the same failure draws (common random numbers: one uniform per episode and node)",
    "mean length / count = over the successful failure episodes only",
    "agent and heuristics fly closed loop (they see a failed correction's residual and decide again); "
    "exact plans are fixed routes flown open loop; the exact adaptive optimum (when present) is a decision tree "
    "over the revealed outcomes, flown closed loop",
]


# -- one instance ---------------------------------------------------------------------------------
def _failure_stats(eps) -> dict[str, Any]:
    ok = [e for e in eps if e.success]
    w = wilson_interval(len(ok), len(eps))
    return {"episodes": len(eps), "successes": len(ok), "success_rate": w.value if eps else math.nan,
            "ci_low": w.low, "ci_high": w.high,
            "mean_length": float(np.mean([e.length for e in ok])) if ok else math.nan,
            "mean_count": float(np.mean([e.count for e in ok])) if ok else math.nan}


def exact_plans(instance: Instance, time_limit: float | None = None) -> dict[str, Any]:
    """The lexicographic optimum and the chance-constrained optima (label solver)."""
    plans = {"optimum": solve(instance, time_limit=time_limit)}
    for pm in P_MINS:
        for model in MODELS:
            plans[f"p_min={pm:g} ({model})"] = solve(instance, p_min=pm, prob_model=model, time_limit=time_limit)
    return plans


def evaluate_instance(instance: Instance, agents: Sequence[Agent], episodes: int = 200, seed: int = 0,
                      failures: bool = True, beam_width: int = BEAM_WIDTH,
                      time_limit: float | None = None, adaptive_budgets: int = 3) -> dict[str, Any]:
    """Every policy and plan on ``instance`` (see the module docstring). Returns a dict
    with ``rows`` (one per policy or plan) and the routes the figures need."""
    t0 = time.perf_counter()
    plans = exact_plans(instance, time_limit)
    opt = plans["optimum"]
    rows: list[dict[str, Any]] = []
    u = failure_draws(instance, episodes, seed) if failures and episodes > 0 else None

    def add(name, kind, success, count, length, route, fail_eps, extra=None):
        cg, lg = gap_to_optimum(count if success else None, length, opt)
        row = {"name": name, "kind": kind, "feasible": bool(success), "count": count if success else None,
               "length": length if success else None, "count_gap": cg, "length_gap": lg,
               "route": route if success else []}
        if extra:
            row.update(extra)
        if fail_eps is not None:
            row["failures"] = _failure_stats(fail_eps)
        rows.append(row)
        return row

    for agent in agents:
        ep = run_agent(agent, instance, None, env=eval_env(instance, failures=False, **agent.env_kwargs))
        fe = fly_episodes(agent, instance, u) if u is not None else None  # batched: run_agent's episodes
        add(agent.name, "agent", ep.success, ep.count, ep.length, ep.route, fe,
            {"reason": ep.reason, "partial_route": ep.route})
    # each heuristic's open-loop plan and, under failures, its choice rule re-deciding after each failure
    heuristics = {"greedy": greedy, "slack_greedy": slack_greedy, "to_go_greedy": to_go_greedy,
             "to_go_length_greedy": to_go_length_greedy, "robust_length_greedy": robust_length_greedy}
    named = [(k, fn, CHOICE_RULES[k]) for k, fn in heuristics.items()]
    for name, fn, rule in (*named, (f"beam{beam_width}", lambda i: beam_search(i, beam_width),
                                    lambda: BeamChoice(beam_width))):
        p = fn(instance)
        if u is not None:
            r = rule()
            fe = [fly_closed_loop(instance, r, u[e]) for e in range(len(u))]
        else:
            fe = None
        add(name, "heuristic", p.found, p.count, p.length, p.route, fe, {"seconds": p.seconds})
    # random feasible: a distribution over routes, so its nominal figures are rates over K rollouts
    k_rand = max(episodes, 100)
    rand = [route_from(instance, RandomChoice(seed * 100_003 + e)) for e in range(k_rand)]
    ok = [r for r, reason in rand if not reason]
    lens = [float(sum(instance.distance(a, b) for a, b in zip(r, r[1:]))) for r in ok]
    fe = [fly_closed_loop(instance, RandomChoice(seed * 100_003 + e), u[e]) for e in range(len(u))] \
        if u is not None else None
    rows.append({"name": "random", "kind": "heuristic", "feasible": bool(ok), "count": None, "length": None,
                 "count_gap": math.nan, "length_gap": math.nan, "route": [],
                 "nominal_success_rate": len(ok) / k_rand, "nominal_rollouts": k_rand,
                 "nominal_mean_length": float(np.mean(lens)) if lens else math.nan,
                 **({"failures": _failure_stats(fe)} if fe is not None else {})})
    for name, p in plans.items():
        fe = [fly_route(instance, p.route, u[e]) for e in range(len(u))] if (u is not None and p.found) else None
        row = add(name, "exact plan", p.found, p.count, p.length, p.route, fe,
                  {"status": p.status, "p_min": p.p_min, "prob_model": p.prob_model,
                   "success_probability": p.success_probability, "paper_probability": p.paper_probability,
                   "seconds": p.seconds})
        if u is not None and not p.found:
            row["failures"] = {"episodes": len(u), "successes": 0, "success_rate": 0.0, "ci_low": 0.0,
                               "ci_high": 0.0, "mean_length": math.nan, "mean_count": math.nan,
                               "note": "no route"}
    ad_rows, ad_note = adaptive_rows(instance, u, adaptive_budgets)
    for row in ad_rows:
        row["count_gap"], row["length_gap"] = gap_to_optimum(row["count"], row["length"], opt)
        rows.append(row)
    adaptive = {"available": bool(ad_rows), "note": ad_note}
    return {"instance": instance.name, "summary": instance.summary(), "n": instance.n, "episodes": episodes,
            "seed": seed, "rows": rows, "adaptive": adaptive, "seconds": time.perf_counter() - t0,
            "optimum": {"count": opt.count, "length": opt.length, "route": opt.route, "status": opt.status}}


def adaptive_rows(instance: Instance, u: np.ndarray | None, budgets: int = 3,
                  time_limit: float = 60.0) -> tuple[list[dict[str, Any]], str]:
    """The exact adaptive (closed-loop) optimum for station budgets ``K_min .. K_min + budgets - 1``
    (``K_min`` = the deterministic minimum), flown on the same draws; ``([], note)`` when none is asked for or no route exists."""
    if budgets <= 0:
        return [], "adaptive rows not requested"
    from baselines.adaptive import AdaptiveChoice, deterministic_minimum, solve_adaptive

    kmin = deterministic_minimum(instance)
    if kmin is None:
        return [], "no feasible route: no adaptive policy"
    rows = []
    for K in range(kmin, kmin + budgets):
        res = solve_adaptive(instance, budget=K, time_limit=time_limit)
        row: dict[str, Any] = {"name": f"adaptive K={K}", "kind": "adaptive", "status": res.status, "budget": K,
                               "success_probability": res.success_probability,
                               "expected_length_given_success": res.expected_length_given_success,
                               "branches": res.branches, "seconds": res.seconds}
        if res.policy is None:
            row.update(feasible=False, count=None, length=None, count_gap=math.nan, length_gap=math.nan, route=[])
            rows.append(row)
            continue
        rule = AdaptiveChoice(res.policy)
        nominal = fly_closed_loop(instance, rule, None)
        row.update(feasible=nominal.success, count=nominal.count if nominal.success else None,
                   length=nominal.length if nominal.success else None,
                   route=nominal.route if nominal.success else [])
        if u is not None:
            row["failures"] = _failure_stats([fly_closed_loop(instance, rule, u[e]) for e in range(len(u))])
        rows.append(row)
    return rows, ""


def evaluate(agents: Sequence[Agent], instances: Sequence[Instance], out: str | Path, episodes: int = 200,
             seed: int = 0, train_dir: str | Path | None = None, figures: int = 4, command: str = "",
             failures: bool = True, adaptive_budgets: int = 3, log=print,
             models: dict[str, str] | None = None) -> dict[str, Any]:
    """Evaluate, write ``report.md``, ``report.json`` and the PNG figures to ``out``.
    ``models``: agent name -> which model it is (file, steps, selection), listed in the report."""
    from uavgbs_env.paths import make_output_dir

    out = make_output_dir(out, "--out")  # checked before the long evaluation
    results = []
    for _k, inst in enumerate(instances):
        r = evaluate_instance(inst, agents, episodes, seed, failures=failures, adaptive_budgets=adaptive_budgets)
        results.append(r)
        log(f"evaluated {inst.name} ({r['seconds']:.1f} s)")
    figs: dict[str, list[str]] = {}
    for r, inst in list(zip(results, instances))[:figures]:
        figs[r["instance"]] = instance_figures(inst, r, out, agents)
    curve = None
    if train_dir is not None and (Path(train_dir) / "eval.csv").exists():
        curve = _learning_curve(Path(train_dir) / "eval.csv", out / "learning_curve.png")
    report = {"command": command, "episodes": episodes, "seed": seed, "definitions": DEFINITIONS,
              "agents": [a.name for a in agents], "models": dict(models or {}), "instances": results,
              "aggregate": _aggregate(results) if len(results) > 1 else None,
              "learning_curve": curve, "figures": figs}
    from uavgbs_env.paths import atomic_write_text

    atomic_write_text(out / "report.json", json.dumps(to_jsonable(report), indent=1, allow_nan=False))
    atomic_write_text(out / "report.md", _markdown(report))
    return report


def _aggregate(results: list[dict]) -> list[dict]:
    """Per policy, over the instances. Rows whose name depends on the instance (the exact
    adaptive optimum is named by its budget, which follows each instance's optimal count)
    are aggregated only where every instance has them."""
    common = set.intersection(*({x["name"] for x in r["rows"]} for r in results))
    names = [r["name"] for r in results[0]["rows"] if r["name"] in common]
    agg = []
    for name in names:
        rows = [next(x for x in r["rows"] if x["name"] == name) for r in results]
        solvable = [x for x, r in zip(rows, results) if r["optimum"]["count"] is not None]
        feas = [x["feasible"] for x in solvable] if name != "random" else \
            [x.get("nominal_success_rate", 0.0) for x in solvable]
        cg = np.array([x["count_gap"] for x in solvable], dtype=float)
        lg = np.array([x["length_gap"] for x in solvable], dtype=float)
        item = {"name": name, "kind": rows[0]["kind"], "instances": len(solvable),
                "feasible_rate": float(np.mean(feas)) if feas else math.nan,
                "optimal_count_rate": float(np.mean(cg == 0)) if cg.size else math.nan,
                "mean_count_gap": float(np.nanmean(cg)) if np.isfinite(cg).any() else math.nan,
                "mean_length_gap": float(np.nanmean(lg)) if np.isfinite(lg).any() else math.nan,
                "median_length_gap": float(np.nanmedian(lg)) if np.isfinite(lg).any() else math.nan}
        fs = [x["failures"] for x in rows if "failures" in x]
        if fs:
            s, n = sum(f["successes"] for f in fs), sum(f["episodes"] for f in fs)
            w = wilson_interval(s, n)
            item["failures"] = {"successes": s, "episodes": n, "success_rate": w.value, "ci_low": w.low,
                                "ci_high": w.high}
        agg.append(item)
    return agg


# -- figures (agents.figures) ----------------------------------------------------------------------------
def _learning_curve(csv_path: Path, png: Path) -> dict[str, Any]:
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))

    def col(k):
        return np.array([float(x[k]) if x.get(k) not in (None, "") else np.nan for x in rows])

    t, wall = col("timesteps"), col("wall_seconds")
    cg, lg = col("mean_count_gap"), col("mean_length_gap")
    atomic_savefig(learning_curve_figure(rows, csv_path), png, 120, "--out")
    return {"file": png.name, "source": csv_path.name, "points": len(rows),
            "final": rows[-1] if rows else None,
            "first_zero_count_gap": _first(t, wall, cg == 0),
            "first_length_gap_le_1pct": _first(t, wall, (cg == 0) & (lg <= 1.0))}


def _first(t, wall, cond) -> dict[str, float] | None:
    k = np.flatnonzero(cond)
    return {"timesteps": float(t[k[0]]), "wall_seconds": float(wall[k[0]])} if k.size else None


# -- markdown -----------------------------------------------------------------------------------------
def _f(x, fmt="{:.2f}", none="-"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return fmt.format(x)


def _markdown(rep: dict) -> str:
    L = ["# uavgbs evaluation report", ""]
    if rep["command"]:
        L += [f"Command: `{rep['command']}`", ""]
    L += [f"Agents: {', '.join(rep['agents']) or 'none'}; failure episodes per policy and plan: {rep['episodes']} "
          f"(seed {rep['seed']}).", ""]
    if rep.get("models"):
        L += ["## Models", "", "| agent | which model |", "|---|---|"]
        L += [f"| {k} | {v} |" for k, v in rep["models"].items()]
        L.append("")
    L += ["## Definitions", ""]
    L += [f"- {d}" for d in rep["definitions"]]
    L.append("")
    if rep.get("aggregate"):
        L += [f"## Aggregate over {len(rep['instances'])} instances", "",
              "| policy / plan | kind | feasible (nominal) | optimal count | mean count gap | mean length gap % "
              "| median length gap % | success under failures [95 % CI] |",
              "|---|---|---|---|---|---|---|---|"]
        for a in rep["aggregate"]:
            fs = a.get("failures")
            fcell = f"{fs['success_rate']:.3f} [{fs['ci_low']:.3f}, {fs['ci_high']:.3f}]" if fs else "-"
            L.append(f"| {a['name']} | {a['kind']} | {_f(a['feasible_rate'], '{:.3f}')} | "
                     f"{_f(a['optimal_count_rate'], '{:.3f}')} | {_f(a['mean_count_gap'])} | "
                     f"{_f(a['mean_length_gap'])} | {_f(a['median_length_gap'])} | {fcell} |")
        L.append("")
    for r in rep["instances"]:
        o = r["optimum"]
        L += [f"## {r['instance']}", "", r["summary"], "",
              f"Lexicographic optimum: {o['count']} stations, {_f(o['length'], '{:,.2f}')} m ({o['status']}).", "",
              "### Nominal routes (failures off): gap table", "",
              "| policy / plan | kind | reaches B | stations | length m | count gap | length gap % | P(success) exact "
              "| P paper |", "|---|---|---|---|---|---|---|---|---|"]
        for x in r["rows"]:
            if x["name"] == "random":
                L.append(f"| random | heuristic | {x['nominal_success_rate']:.3f} of {x['nominal_rollouts']} rollouts "
                         f"| - | {_f(x['nominal_mean_length'], '{:,.1f}')} (mean) | - | - | - | - |")
                continue
            L.append(f"| {x['name']} | {x['kind']} | {'yes' if x['feasible'] else 'no'} | {_f(x['count'], '{}')} | "
                     f"{_f(x['length'], '{:,.2f}')} | {_f(x['count_gap'], '{:+.0f}')} | {_f(x['length_gap'])} | "
                     f"{_f(x.get('success_probability'), '{:.4f}')} | {_f(x.get('paper_probability'), '{:.4f}')} |")
        L.append("")
        frows = [x for x in r["rows"] if "failures" in x]
        if frows:
            L += [f"### Under failures: {r['episodes']} episodes, common random numbers", "",
                  "| policy / plan | kind | successes | success rate [95 % Wilson] | exact P (plans) | mean length m "
                  "| mean stations |", "|---|---|---|---|---|---|---|"]
            for x in frows:
                fs = x["failures"]
                L.append(f"| {x['name']} | {x['kind']} | {fs['successes']}/{fs['episodes']} | "
                         f"{fs['success_rate']:.3f} [{fs['ci_low']:.3f}, {fs['ci_high']:.3f}] | "
                         f"{_f(x.get('success_probability'), '{:.4f}')} | {_f(fs['mean_length'], '{:,.1f}')} | "
                         f"{_f(fs['mean_count'])} |")
            L.append("")
        ad = r.get("adaptive", {})
        arows = [x for x in r["rows"] if x["kind"] == "adaptive"]
        if arows:
            L += ["### Exact adaptive (closed-loop) optimum per station budget K", "",
                  "`baselines.adaptive.solve_adaptive`: the policy maximising P(success) with at most K stations on "
                  "every branch, then the expected length. Its rows above were flown on the same failure draws.", "",
                  "| K | status | exact P(success) | E[length given success] m | branches | nominal route: stations, m "
                  "| seconds |", "|---|---|---|---|---|---|---|"]
            for x in arows:
                nom = f"{x['count']}, {x['length']:,.1f}" if x["feasible"] else "-"
                L.append(f"| {x['budget']} | {x['status']} | {_f(x['success_probability'], '{:.4f}')} | "
                         f"{_f(x['expected_length_given_success'], '{:,.1f}')} | {x['branches']} | {nom} | "
                         f"{x['seconds']:.1f} |")
            L.append("")
        elif ad.get("note"):
            L += [f"Adaptive optimum: not in this report ({ad['note']}).", ""]
        for f in rep["figures"].get(r["instance"], []):
            L += [f"![{f}]({f})", ""]
    lc = rep.get("learning_curve")
    if lc:
        L += ["## Learning curve", "", f"From `{lc['source']}` ({lc['points']} evaluations).", ""]
        for k, label in (("first_zero_count_gap", "first evaluation at the optimal count"),
                         ("first_length_gap_le_1pct", "first evaluation at the optimal count and <= 1 % length gap")):
            v = lc.get(k)
            L.append(f"- {label}: " + (f"{v['timesteps']:.0f} steps, {v['wall_seconds']:.0f} s" if v else "never"))
        L += ["", f"![learning curve]({lc['file']})", ""]
    return "\n".join(L)
