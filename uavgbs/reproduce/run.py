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
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from baselines.labels import solve
from baselines.plan import Plan, to_jsonable
from uavgbs_env.errors import ArgumentError
from uavgbs_env.instance import Instance, InstanceError
from uavgbs_env.loaders import contest_instance
from uavgbs_env.probability import MODELS as PROBABILITY_MODELS

from .checks import check_route, reconstruct_route
from .figures import figure_model_gap, figure_profiles, figure_route_map, figure_tradeoff
from .markdown import explain_row, level_text, markdown
from .paper_reference import (
    MATCH_M,
    PAPER_FILE,
    PAPER_METHOD,
    PAPER_OPTIMALITY_QUOTE,
    PAPER_PROBABILITY,
    PAPER_RESIDUAL,
    PUBLISHED,
    TABLE3_LEVELS,
    published,
)

MODELS = PROBABILITY_MODELS[::-1]  # uavgbs_env.probability.MODELS, the paper's model first (report order)
STEP_UP = 1e-9  # the trade-off sweep asks for P >= P_last * (1 + STEP_UP): strictly above the last step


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
        assert p is not None  # a found plan has both probabilities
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
    rows: list[dict[str, Any]] = []
    for q, model in settings:
        plan = solve(instance, p_min=q, prob_model="exact" if model == "deterministic" else model,
                     time_limit=cfg.time_limit)
        prog.step(f"{name} labels p_min={level_text(q)} {model}")
        ours = _plan_dict(plan)
        check = check_route(instance, plan.route, cfg.mc_samples, seed=dataset) if plan.found else None
        if check is not None:
            prog.step(f"{name} check + Monte Carlo")
        pub = published(dataset, q)
        row: dict[str, Any] = {"dataset": name, "case": dataset, "p_min": q, "model": model, "ours": ours, "check": check,
               "published": None, "diff": None, "milp": None}
        if pub is not None:
            row["published"] = {"count": pub.count, "length": pub.length, "source": pub.source, "by": pub.by,
                                "quote": pub.quote}
            if pub.count is not None and plan.found:
                assert plan.count is not None and plan.length is not None  # a found plan has both
                assert pub.length is not None  # PUBLISHED gives a length with every count
                row["diff"] = {"count": plan.count - pub.count, "length": plan.length - pub.length,
                               "length_rel": (plan.length - pub.length) / pub.length}
        if q is not None:
            row["meets_exact"] = bool(plan.found and plan.success_probability is not None  # (found: it is set)
                                      and plan.success_probability >= q - 1e-12)
        rows.append(row)
    # 2. the MILP where it models the constraint
    if cfg.milp:
        for row in rows:
            if row["model"] in ("paper", "deterministic"):
                row["milp"] = milp_check(instance, row["p_min"], row["ours"], cfg.milp_time_limit,
                                         cfg.milp_warm_start)
                prog.step(f"{name} MILP p_min={level_text(row['p_min'])} -> {row['milp']['verdict']}")
    # 3. the trade-off curves
    curves = {}
    for model in MODELS:
        def on_step(q: float, m: str = model) -> None:
            prog.more(1)
            prog.step(f"{name} curve {m} p>={q:.4g}")
        curves[model] = tradeoff_curve(instance, model, cfg.floor, cfg.time_limit, on_step=on_step)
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
            route: list[int] | None = [int(instance.ids[instance.start]), *pub.stations, int(instance.ids[instance.dest])]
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
        prog.step(f"{name} published route p_min={level_text(pub.p_min)}")
    res["published_routes"] = checked
    # 5. explanations
    known = []
    for row in rows:
        if row["ours"]["found"]:
            known.append({**row["ours"], "where": f"p_min = {level_text(row['p_min'])} ({row['model']} model)"})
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


