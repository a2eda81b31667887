"""The report writer: the differences from the paper in words, the tables and ``report.md``."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from typing import Any

from .paper_reference import (
    GUROBI_DEFAULT_GAP,
    MATCH_M,
)


# -- the differences, in words --------------------------------------------------------------------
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



def fmt_p(p: float | None) -> str:
    return "-" if p is None else f"{p:.6g}"


def level_text(q: float | None) -> str:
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
    parts = []
    if dk < 0 or (dk == 0 and dl < 0):
        what = f"{-dk} station{'s' if -dk > 1 else ''} fewer" if dk < 0 else "the same station count"
        parts.append(f"Ours has {what} and is {abs(dl):,.1f} m {'shorter' if dl < 0 else 'longer'} "
                     f"({rel:+.2%}).")
        if q is not None:
            parts.append(f"Our route passes the route checker and has P_paper = {fmt_p(ours['p_paper'])} >= {q:g} "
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
                     f"(published {pub['length']:,.0f} m) with P_exact = {fmt_p(c['p_exact'])}, P_paper = "
                     f"{fmt_p(c['p_paper'])}; it shares its first {common - 1} stations with ours, and uses "
                     f"{', '.join(map(str, only_paper)) or 'no other station'} where ours uses "
                     f"{', '.join(map(str, only_ours)) or 'none'}.")
    # does the published value match one of our routes at another level?
    for r in known:
        if r["count"] == pub["count"] and abs(r["length"] - pub["length"]) < MATCH_M and r["route"] != ours["route"]:
            parts.append(f"The published {pub['length']:,.0f} m matches, to the metre, our route "
                         f"{' '.join(map(str, r['route']))} ({r['length']:,.2f} m, P_exact = {fmt_p(r['p_exact'])}, "
                         f"P_paper = {fmt_p(r['p_paper'])}), found as the optimum at {r['where']}.")
            if q is not None and r["p_paper"] is not None and r["p_paper"] > q + 1e-9:
                parts.append(f"If that is the paper's route, its probability {r['p_paper']:.6g} already met a "
                             f"higher requirement, where the paper reported a worse route.")
            break
    return " ".join(parts)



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
            out.append([str(d["dataset"]), name, level_text(r["p_min"]), r["model"],
                        "-" if pub.get("count") is None else str(pub["count"]),
                        _len(pub.get("length")) if pub.get("count") is not None else "-",
                        "-" if not ours["found"] else str(ours["count"]),
                        _len(ours["length"]) if ours["found"] else ours["status"],
                        "-" if diff is None else f"{diff['count']:+d}",
                        "-" if diff is None else f"{diff['length']:+.2f}",
                        fmt_p(ours["p_exact"]), fmt_p(ours["p_paper"]), meets, milp])
    return out


def md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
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
    L += [md_table(TABLE_HEADER, table_rows(report)), ""]
    L += ["Routes:", ""]
    rr = [[name, level_text(r["p_min"]), r["model"], " ".join(map(str, r["ours"]["route"])) or "-"]
          for name, d in report["datasets"].items() for r in d["table"]]
    L += [md_table(("data", "required P", "model", "route (A ... B)"), rr), ""]
    # differences
    L += ["## Where we differ from the paper, and why", ""]
    notes = [(name, r) for name, d in report["datasets"].items() for r in d["table"] if r.get("explanation")]
    for name, r in notes:
        L.append(f"- **{name}, required P {level_text(r['p_min'])}, {r['model']} model** "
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
            prow.append([name, e["by"], level_text(e["p_min"]), n_orders,
                         " ".join(map(str, e["route"])) if e.get("route") else "no feasible order",
                         _len(e["published_length"]), _len(c.get("length")),
                         "yes" if c.get("feasible") else "no", fmt_p(c.get("p_exact")), fmt_p(c.get("p_paper")),
                         ", ".join(map(str, c.get("breaking", []))) or "none",
                         ", ".join(map(str, e["published_breaking"])) or "-"])
    L += [md_table(("data", "by", "P", "order", "route", "published m", "checker m", "feasible", "P exact",
                     "P paper", "breaking (ours)", "breaking (text)"), prow), ""]
    L += ["The paper lists its routes' stations but not their order; every order the rules accept was enumerated "
          "(`reconstruct_route`), and the shortest is shown.", ""]
    # figures
    L += ["## Figures", ""]
    for d in report["datasets"].values():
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
                     _len(s["length"]), fmt_p(s["p_exact"]), fmt_p(s["p_paper"]), " ".join(map(str, s["route"]))]
                    for s in curve["steps"]]
            L += [md_table(("required P in", "CPS", "length m", "P exact", "P paper", "route"), rows), ""]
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
        L += [md_table(("data", "CPS", "length m", "P exact", "P paper", "gap", "route"),
                        [[r["dataset"], str(r["count"]), _len(r["length"]), fmt_p(r["p_exact"]),
                          fmt_p(r["p_paper"]), f"{r['p_paper'] - r['p_exact']:.4g}", " ".join(map(str, r["route"]))]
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
                L += adaptive_md(a["rows"]) + [""]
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


def adaptive_md(rows: Any) -> list[str]:
    if isinstance(rows, list) and rows and isinstance(rows[0], dict) and all(
            k in rows[0] for k, _ in ADAPTIVE_COLUMNS):
        def cell(k: str, v: Any) -> str:
            if v is None:
                return "-"
            if k.endswith("length") or k.endswith("success"):
                return f"{v:.2f}"
            if k.endswith("seconds"):
                return f"{v:.1f}"
            return fmt_p(v) if isinstance(v, float) else str(v)

        body = [[cell(k, r.get(k)) for k, _ in ADAPTIVE_COLUMNS] for r in rows]
        return [md_table([h for _, h in ADAPTIVE_COLUMNS], body),
                "", "Budget K: at most K stations on every branch of the policy (fixed route: K stations at most). "
                    "E[flown]: the expected distance flown, aborted flights included; E[length / success]: the "
                    "expected length given success. A fixed route's probability is a lower bound on the adaptive "
                    "one (PROBLEM.md)."]
    if isinstance(rows, list) and rows and isinstance(rows[0], dict):
        keys = list(rows[0].keys())
        body = [[(fmt_p(v) if isinstance(v, float) else str(v)) for v in (r.get(k) for k in keys)] for r in rows]
        return [md_table(keys, body)]
    return ["```", json.dumps(rows, indent=1)[:4000], "```"]
