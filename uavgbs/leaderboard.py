"""The leaderboard: any policy on a suite, scored against the certified references.

Per instance, every policy flies once with failures off (its nominal route) and, with
``episodes=K``, ``K`` closed-loop episodes under failures. Failures use common random
numbers: ``u = failure_draws(instance, K, seed)`` once per instance, and the correction at
node ``j`` fails in episode ``e`` iff ``Rules.draw_failure(j, u[e, j])``, whoever flies
there (the convention of :mod:`baselines.heuristics` and :mod:`agents.evaluate`).

Every route a policy produces is re-simulated by :func:`uavgbs_env.route.simulate` (with the
failures it met): counts, lengths and success come from the route checker, never from the
policy. A policy whose claimed success the checker rejects is scored as not reaching B and
the row says ``resim_rejected``.

Definitions (per policy, over the instances of the run):

- ``reach_rate``: fraction of instances where the nominal route reaches B;
- ``optimal_count_rate``: fraction of instances where it reaches B with the optimum's
  station count (an unreached instance is not optimal);
- ``mean_count_gap``: mean of (stations - optimum's stations) over reached instances;
- ``mean_length_gap_pct``: mean of ``100 (L / L_opt - 1)`` over the instances reached at
  the optimal count;
- ``mean_seconds``: mean wall time of the nominal episode (the only field that depends on
  the machine and backend);
- with failures: ``success_rate`` (successful episodes / all episodes) and ``mean_length``
  (mean metres over the successful episodes);
- with failures, on suites whose references hold the closed-loop ceiling (``failure-heavy``):
  ``ceiling_success_gap``, the mean over instances of (the policy's success rate - the
  ceiling's success probability P*); ``ceiling_length_gap_pct``, the mean over instances with
  a success of ``100 (mean length / E*[L | success] - 1)`` (where P* = 1, E*[L | success] is
  the ceiling's expected length E[L]); ``ceiling_within_noise``: the instances whose success
  rate is at least ``P* - 2.5 sqrt(P* (1 - P*) / episodes)`` (at P* = 1: no failed episode),
  out of ``ceiling_instances`` (those with a ceiling P*: a ceiling cut short by its time limit
  is a lower bound and counts too, flagged in the per-instance rows);
- ``rejected_instances``: instances where the policy broke the protocol (it raised, hung past
  the per-decision time limit, answered something that is not an integer node index, or could
  not be built); such a row does not reach B and ``rejected`` says why;
- ``agreement``: per built-in heuristic of :data:`AGREEMENT_RULES` (and ``optimum``, the
  reference's exact route), the share of instances where the policy's nominal route is that
  heuristic's route, node for node.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from baselines.plan import check_time_limit
from uavgbs_env.errors import UsageError
from uavgbs_env.instance import Instance

from .args import check_seed
from .backends import batches, run_batches
from .labelling import item_instance, items_of, label, merge_stats, worker_stats
from .policies import DECISION_TIME_LIMIT, Outcome, make_runner
from .store import ADAPTIVE_TIME_LIMIT, ReferenceStore
from .suites import Suite, content_hash

AGREEMENT_RULES = ("greedy", "slack_greedy", "to_go_greedy", "to_go_length_greedy", "robust_length_greedy")
CEILING_SE = 2.5  # the success target's noise band, in standard errors of the ceiling's P

SUMMARY_KEYS = ("instances", "reach_rate", "optimal_count_rate", "mean_count_gap", "mean_length_gap_pct",
                "mean_seconds")
FAILURE_KEYS = ("success_rate", "mean_length")
CSV_KEYS = ("policy", "instance", "hash", "n_stations", "opt_count", "opt_length", "p1_count", "p1_length",
            "p08_count", "p08_length", "adaptive_p", "reached", "count", "length", "count_gap", "length_gap_pct",
            "seconds", "reason", "policy_reason", "rejected", "resim_rejected", "episodes", "successes", "success_rate",
            "mean_length",
            "ceiling_status", "ceiling_budget", "ceiling_p", "ceiling_expected_length", "ceiling_length",
            "ceiling_success_gap", "ceiling_length_gap_pct", "ceiling_within_noise", "same_route_as")


# -- work items ------------------------------------------------------------------------------------
MAX_EPISODES = 100_000  # --episodes per instance and policy (drawn in blocks: no gigabytes)

_RUNNERS: dict[tuple[str, float | None], Any] = {}


def _runner(policy: Any, decision_time_limit: float | None = DECISION_TIME_LIMIT):
    if isinstance(policy, str):
        key = (policy, decision_time_limit)
        r = _RUNNERS.get(key)
        if r is None:
            r = _RUNNERS[key] = make_runner(policy, decision_time_limit=decision_time_limit)
        return r
    return make_runner(policy, decision_time_limit=decision_time_limit)


def _resim(inst: Instance, out: Outcome) -> dict[str, Any]:
    from uavgbs_env.route import simulate

    if out.rejected:
        return {"reached": False, "count": None, "length": None, "reason": f"rejected: {out.rejected}",
                "policy_reason": out.reason, "resim_rejected": False, "rejected": out.rejected}
    try:
        tr = simulate(inst, out.route, failed=out.failed)
    except Exception as exc:  # a route the checker cannot even read: the policy's fault
        return {"reached": False, "count": None, "length": None, "reason": f"invalid route: {exc}",
                "policy_reason": out.reason, "resim_rejected": bool(out.success), "rejected": ""}
    ok = bool(tr.feasible)  # the checker's verdict wins over the policy's claim
    rejected = bool(out.success and not ok)
    return {"reached": ok,
            "count": tr.count if ok else None, "length": tr.length if ok else None,
            "reason": "" if ok else tr.reason, "policy_reason": "" if ok else out.reason,
            "resim_rejected": rejected, "rejected": ""}


def _eval_batch(items: list, suite: Suite | None, policies: Sequence[Any], names: Sequence[str],
                episodes: int, seed: int, decision_time_limit: float | None = DECISION_TIME_LIMIT) \
        -> tuple[list, dict[str, Any]]:
    from baselines.heuristics import failure_draw_chunks

    c0 = time.process_time()
    rows = []
    for it in items:
        inst = item_instance(it, suite)
        res = {}
        for pol, name in zip(policies, names):
            r = _runner(pol, decision_time_limit)
            nom = r.fly(inst, None)
            row = {**_resim(inst, nom), "seconds": nom.seconds, "route": nom.route}
            if episodes > 0:
                ok, total = 0, 0.0
                if not nom.rejected:
                    for _, block in failure_draw_chunks(inst, episodes, seed):
                        for out in r.fly_many(inst, block):  # the agent: a block at once in the batched env
                            s = _resim(inst, out)
                            if s["rejected"]:
                                row.update(reached=False, rejected=s["rejected"],
                                           reason=f"rejected under failures: {s['rejected']}")
                                break
                            if s["reached"]:
                                ok += 1
                                total += s["length"]
                        if row["rejected"]:
                            break
                row.update(episodes=episodes, successes=ok if not row["rejected"] else 0,
                           length_sum=total if not row["rejected"] else 0.0)
            res[name] = row
        # the built-in heuristics' nominal routes, for the agreement table (a policy that is one of them: its own)
        heur = {h: res[n]["route"] for h in AGREEMENT_RULES for pol, n in zip(policies, names) if pol == h}
        heur.update({h: _runner(h).fly(inst, None).route for h in AGREEMENT_RULES if h not in heur})
        rows.append({"hash": content_hash(inst), "instance": inst.name, "n_stations": inst.n_stations,
                     "results": res, "heuristic_routes": heur})
    return rows, worker_stats(c0)


# -- the leaderboard ---------------------------------------------------------------------------------
def _mean(xs) -> float | None:
    a = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return float(np.mean(a)) if a else None


def benchmark(suite: Suite | Sequence[Instance] | str, policies: Sequence[Any], episodes: int = 0, seed: int = 0,
              limit: int | None = None, backend: str = "local", workers: int = 1, address: str | None = None,
              store: ReferenceStore | str | Path | None = None,
              adaptive_time_limit: float | None = ADAPTIVE_TIME_LIMIT, batch_size: int | None = None,
              names: Sequence[str] | None = None, progress: Callable[[str, int, int], None] | None = None,
              ceiling: bool | None = None, time_limit: float | None = None,
              decision_time_limit: float | None = DECISION_TIME_LIMIT,
              notes: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Score ``policies`` (spec strings or policy objects, see :mod:`uavgbs.policies`) on a
    suite; returns the leaderboard dict (what ``leaderboard.json`` holds). ``ceiling``: as
    :func:`uavgbs.labelling.label` (default: the suite's own flag); ``time_limit`` bounds the
    reference building; ``decision_time_limit`` each decision of a user's policy (past it the
    policy is rejected on that instance)."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or not 0 <= episodes <= MAX_EPISODES:
        raise UsageError(f"--episodes {episodes}: must be in 0..{MAX_EPISODES:,}")
    check_seed(seed)
    decision_time_limit = check_time_limit(decision_time_limit, "--decision-time-limit")
    adaptive_time_limit = check_time_limit(adaptive_time_limit, "--adaptive-time-limit", allow_zero=True)
    if not policies:
        raise UsageError("no policies to score")
    names = list(names) if names is not None else [
        p if isinstance(p, str) else (getattr(p, "name", None) or type(p).__name__) for p in policies]
    if len(set(names)) != len(names):
        raise UsageError(f"two policies share a name: {names}")
    for p in policies:  # fail fast, in this process, on a bad spec (one clear line)
        _runner(p, decision_time_limit)
    own = not isinstance(store, ReferenceStore)
    st = store if isinstance(store, ReferenceStore) else ReferenceStore(store)
    try:
        t0 = time.perf_counter()
        lab = label(suite, st, limit, backend, workers, address, adaptive_time_limit, batch_size,
                    (lambda d, t: progress("label", d, t)) if progress else None, time_limit, notes, ceiling)
        su, items = items_of(suite, limit)
        t1 = time.perf_counter()
        work = batches(items, workers, batch_size)
        got = run_batches(_eval_batch, work, (su, list(policies), names, episodes, seed, decision_time_limit),
                          backend, workers, address, (lambda d, t: progress("evaluate", d, t)) if progress else None)
        t2 = time.perf_counter()
        eval_workers = merge_stats([g[1] for g in got])
        rows = [r for b in got for r in b[0]]
        for h, r in zip(lab["hashes"], rows):
            if h != r["hash"]:
                raise RuntimeError(f"{r['instance']}: the evaluated instance differs from the labelled one")
        board = _assemble(rows, lab["refs"], names, episodes)
        board["meta"] = {
            "suite": su.info() if su is not None else {"name": "custom", "size": len(items)},
            "instances": len(items), "episodes": episodes, "seed": seed, "backend": backend, "workers": workers,
            "solver_version": st.solver_version, "store": str(st.path),
            "references_computed": lab["computed"], "references_replaced": lab["replaced"],
            "reference_notes": lab["notes"], "label_seconds": lab["seconds"],
            "decision_time_limit": decision_time_limit,
            "evaluate_seconds": t2 - t1, "seconds": t2 - t0,
            "label_workers": lab["workers_used"], "evaluate_workers": eval_workers,
        }
        return board
    finally:
        if own:
            st.close()


def _ref_fields(ref: dict[str, Any]) -> dict[str, Any]:
    o, p1, p8, ad = ref["optimum"], ref["p_min=1"], ref["p_min=0.8"], ref["adaptive"]
    out = {"opt_status": o["status"], "opt_count": o["count"], "opt_length": o["length"],
           "p1_count": p1["count"], "p1_length": p1["length"], "p08_count": p8["count"], "p08_length": p8["length"],
           "adaptive_p": ad.get("success_probability"),
           "adaptive_note": ad.get("reason", "") if ad.get("success_probability") is None else ""}
    c = ref.get("ceiling")
    if c is not None:
        out.update(ceiling_status=c["status"], ceiling_budget=c.get("budget"), ceiling_p=c.get("success_probability"),
                   ceiling_expected_length=c.get("expected_length"),
                   ceiling_length=c.get("expected_length_given_success"), ceiling_note=c.get("reason", ""))
    return out


def _ceiling_gaps(row: dict[str, Any]) -> dict[str, Any]:
    """A failure row's gaps to the closed-loop ceiling (see the definitions)."""
    pc, n = row.get("ceiling_p"), row["episodes"]
    if pc is None:
        return {"ceiling_success_gap": None, "ceiling_length_gap_pct": None, "ceiling_within_noise": None}
    lc, ml = row.get("ceiling_length"), row["mean_length"]
    return {"ceiling_success_gap": row["success_rate"] - pc,
            "ceiling_length_gap_pct": 100.0 * (ml / lc - 1.0) if ml is not None and lc else None,
            "ceiling_within_noise": bool(row["success_rate"] >= pc - CEILING_SE * math.sqrt(pc * (1 - pc) / n)
                                         - 1e-12)}


def _same_routes(route: list[int], heur: dict[str, list[int]], opt_route: list[int] | None) -> list[str]:
    same = [h for h in AGREEMENT_RULES if list(heur[h]) == list(route)]
    return same + (["optimum"] if opt_route and list(opt_route) == list(route) else [])


def _assemble(rows: list, refs: dict, names: Sequence[str], episodes: int) -> dict[str, Any]:
    out: dict[str, Any] = {"definitions": __doc__.split("Definitions")[1].strip().split("\n\n", 1)[1].strip(),
                           "policies": {}}
    for name in names:
        per = []
        for r in rows:
            ref = _ref_fields(refs[r["hash"]])
            same = _same_routes(r["results"][name]["route"], r["heuristic_routes"], refs[r["hash"]]["optimum"]["route"])
            x = r["results"][name]
            opt_ok = ref["opt_count"] is not None
            cg = (x["count"] - ref["opt_count"]) if x["reached"] and opt_ok else None
            lg = 100.0 * (x["length"] / ref["opt_length"] - 1.0) if cg == 0 else None
            row = {"policy": name, "instance": r["instance"], "hash": r["hash"], "n_stations": r["n_stations"],
                   **ref, "reached": x["reached"], "count": x["count"], "length": x["length"], "count_gap": cg,
                   "length_gap_pct": lg, "seconds": x["seconds"], "reason": x["reason"],
                   "policy_reason": x["policy_reason"], "rejected": x.get("rejected", ""),
                   "resim_rejected": x["resim_rejected"], "route": x["route"], "same_route_as": " ".join(same)}
            if episodes > 0:
                row.update(episodes=x["episodes"], successes=x["successes"],
                           success_rate=x["successes"] / x["episodes"],
                           mean_length=x["length_sum"] / x["successes"] if x["successes"] else None,
                           length_sum=x["length_sum"])
                if "ceiling_status" in row:
                    row.update(_ceiling_gaps(row))
            per.append(row)
        n = len(per)
        s = {"instances": n,
             "reach_rate": sum(p["reached"] for p in per) / n if n else None,
             "optimal_count_rate": sum(p["count_gap"] == 0 for p in per) / n if n else None,
             "mean_count_gap": _mean(p["count_gap"] for p in per),
             "mean_length_gap_pct": _mean(p["length_gap_pct"] for p in per),
             "mean_seconds": _mean(p["seconds"] for p in per),
             "resim_rejected": sum(p["resim_rejected"] for p in per),
             "rejected_instances": sum(bool(p["rejected"]) for p in per),
             "rejected_reason": next((p["rejected"] for p in per if p["rejected"]), ""),
             "agreement": {h: sum(h in p["same_route_as"].split() for p in per) / n if n else None
                           for h in (*AGREEMENT_RULES, "optimum")}}
        if episodes > 0:
            tot = sum(p["episodes"] for p in per)
            ok = sum(p["successes"] for p in per)
            s["success_rate"] = ok / tot if tot else None
            s["mean_length"] = sum(p["length_sum"] for p in per) / ok if ok else None
            for p in per:
                p.pop("length_sum")
            ceil = [p for p in per if p.get("ceiling_p") is not None]
            if ceil:
                s["ceiling_instances"] = len(ceil)
                s["ceiling_success_gap"] = _mean(p["ceiling_success_gap"] for p in ceil)
                s["ceiling_length_gap_pct"] = _mean(p["ceiling_length_gap_pct"] for p in ceil)
                s["ceiling_within_noise"] = sum(bool(p["ceiling_within_noise"]) for p in ceil)
        out["policies"][name] = {**s, "per_instance": per}
    return out


def evaluate_policy(policy: Any, suite: Suite | Sequence[Instance] | str, **kw: Any) -> dict[str, Any]:
    """Score one policy (an object with ``act(obs, info)``, a runner, or a spec string) on a
    suite. Returns its leaderboard entry: the summary fields and ``per_instance`` rows.
    Keywords as :func:`benchmark` (``episodes``, ``limit``, ``store``, ``backend``, ...)."""
    board = benchmark(suite, [policy], **kw)
    (entry,) = board["policies"].values()
    return {**entry, "meta": board["meta"]}


# -- output -------------------------------------------------------------------------------------------
def _fmt(x: Any, spec: str) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec)


def table(board: dict[str, Any]) -> str:
    fail = board["meta"]["episodes"] > 0
    head = ["policy", "instances", "reach", "optimal count", "mean count gap", "mean length gap %", "mean s"]
    ceil = fail and any("ceiling_instances" in p for p in board["policies"].values())
    if fail:
        head += [f"success ({board['meta']['episodes']} ep.)", "mean length (m)"]
    if ceil:
        head += ["gap to the closed-loop ceiling: success", "length %", f"within {CEILING_SE:g} SE of P*"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, p in board["policies"].items():
        cells = [name, str(p["instances"]), _fmt(100 * p["reach_rate"], ".1f") + " %",
                 _fmt(100 * p["optimal_count_rate"], ".1f") + " %", _fmt(p["mean_count_gap"], "+.3f"),
                 _fmt(p["mean_length_gap_pct"], ".3f"), _fmt(p["mean_seconds"], ".4f")]
        if fail:
            cells += [_fmt(100 * p["success_rate"], ".1f") + " %", _fmt(p["mean_length"], ",.1f")]
        if ceil:
            cells += [_fmt(p.get("ceiling_success_gap"), "+.3f"), _fmt(p.get("ceiling_length_gap_pct"), "+.2f"),
                      f"{p.get('ceiling_within_noise', '-')} / {p.get('ceiling_instances', '-')}"]
        lines.append("| " + " | ".join(cells) + " |")
    for name, p in board["policies"].items():
        if p.get("rejected_instances"):
            lines.append(f"\n{name}: rejected on {p['rejected_instances']} of {p['instances']} instances "
                         f"({p['rejected_reason']}); those rows count as not reaching B")
    return "\n".join(lines)


def agreement_table(board: dict[str, Any]) -> str:
    """Per policy, the share of instances where its nominal route is each built-in heuristic's
    (and the exact optimum's) route."""
    cols = (*AGREEMENT_RULES, "optimum")
    lines = ["| policy | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for name, p in board["policies"].items():
        lines.append(f"| {name} | " + " | ".join(_fmt(100 * p["agreement"][c], ".1f") + " %" for c in cols) + " |")
    return "\n".join(lines)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item"):
        return x.item()
    return x


OUTPUT_FILES = ("leaderboard.json", "leaderboard.md", "per_instance.csv", "gap_distribution.png", "gap_vs_size.png",
                "time.png")


def check_outputs(out: str | Path) -> Path:
    """The output folder and every file :func:`write_outputs` writes there, checked before any
    work (a link, a folder or a read-only file under one of the names: one line, exit 2)."""
    from uavgbs_env.paths import check_output_files

    return check_output_files(out, OUTPUT_FILES, "--out")


def write_outputs(board: dict[str, Any], out: str | Path, command: str = "") -> dict[str, Path]:
    """``leaderboard.md``, ``leaderboard.json``, ``per_instance.csv`` and three figures, each
    written atomically (:func:`uavgbs_env.paths.atomic_write`: never through a link)."""
    from uavgbs_env.paths import atomic_write, atomic_write_text, make_output_dir

    check_outputs(out)
    out = make_output_dir(out, "--out")
    paths = {"json": out / "leaderboard.json", "md": out / "leaderboard.md", "csv": out / "per_instance.csv"}
    atomic_write_text(paths["json"], json.dumps(_jsonable(board), indent=1), "--out")
    with atomic_write(paths["csv"], "w", "--out", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_KEYS, extrasaction="ignore")
        w.writeheader()
        for p in board["policies"].values():
            for r in p["per_instance"]:
                w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_KEYS})
    figs = _figures(board, out)
    paths.update(figs)
    m = board["meta"]
    s = m["suite"]
    refs = [r for r in next(iter(board["policies"].values()))["per_instance"]]
    n_opt = sum(r["opt_status"] == "optimal" for r in refs)
    n_ad = sum(r["adaptive_p"] is not None for r in refs)
    md = [f"# Leaderboard: {s.get('name')} (v{s.get('version', '-')})", ""]
    if command:
        md += ["```", command, "```", ""]
    md += [f"{m['instances']} instances ({s.get('family', 'custom')}, {s.get('stations', '?')} stations), "
           f"references from the store `{m['store']}` (solver version {m['solver_version']}; "
           f"{m['references_computed']} computed in this run). {n_opt} of {len(refs)} optima proven; "
           f"adaptive reference P at the optimum's budget on {n_ad} of {len(refs)}.",
           f"Backend {m['backend']}, {m['workers']} worker(s); labelling {m['label_seconds']:.1f} s, "
           f"evaluation {m['evaluate_seconds']:.1f} s"
           + (f"; {m['episodes']} failure episodes per instance (common random numbers, seed {m['seed']})."
              if m["episodes"] else "; failures off."), "", table(board), "",
           "## Same route as a heuristic", "",
           "Share of instances where the policy's nominal route (failures off) is node for node the route of "
           "each built-in heuristic (and of the exact optimum):", "", agreement_table(board), "",
           *_ceiling_notes(refs),
           "## Definitions", "", board["definitions"], "", "## Files", "",
           "- `leaderboard.json`: the summary per policy and its `per_instance` rows (optimum's count and length "
           "beside the policy's; chance-constrained optima p_min 1 and 0.8; adaptive P)",
           "- `per_instance.csv`: the same rows, flat",
           *[f"- `{p.name}`" for p in figs.values()], ""]
    atomic_write_text(paths["md"], "\n".join(md), "--out")
    return paths


def _ceiling_notes(refs: list[dict[str, Any]]) -> list[str]:
    rows = [r for r in refs if "ceiling_status" in r]
    if not rows:
        return []
    cut = [r for r in rows if r["ceiling_status"] == "time_limit"]
    lines = ["## The closed-loop ceiling", "",
             f"Best adaptive optimum over the budgets from the optimum's count up to +10 (success first, then "
             f"E[L]) on {len(rows)} instances; {len(rows) - len(cut)} reached, {len(cut)} cut short by the time "
             "limit (a lower bound: the best of the budgets solved):", "",
             "| instance | status | budget | P* | E[L] (m) | E[L given success] (m) | note |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['instance']} | {r['ceiling_status']} | {_fmt(r['ceiling_budget'], 'd')} | "
                     f"{_fmt(r['ceiling_p'], '.4f')} | {_fmt(r['ceiling_expected_length'], ',.0f')} | "
                     f"{_fmt(r['ceiling_length'], ',.0f')} | {r.get('ceiling_note') or ''} |")
    return lines + [""]


def figures(board: dict[str, Any]) -> dict[str, Any]:
    """The leaderboard's figures (matplotlib ``Figure`` objects, by file stem): policy names on the
    vertical axis of the box plots (any length reads), legends outside the plots."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    pols = board["policies"]
    names = list(pols)
    figs: dict[str, Any] = {}
    tall = 1.2 + 0.35 * len(names)
    fig = Figure(figsize=(10, max(4.0, tall)), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    cgs = [[r["count_gap"] for r in pols[n]["per_instance"] if r["count_gap"] is not None] for n in names]
    lgs = [[r["length_gap_pct"] for r in pols[n]["per_instance"] if r["length_gap_pct"] is not None] for n in names]
    top = max([max(c) for c in cgs if c] + [0])
    bins = np.arange(-0.5, top + 1.5, 1.0)
    for n, c in zip(names, cgs):
        if c:
            a1.hist(c, bins=bins, histtype="step", label=n, linewidth=1.5)
    a1.set(xlabel="count gap (stations)", ylabel="instances", title="count gap (reached instances)")
    a1.xaxis.set_major_locator(MaxNLocator(integer=True, nbins=8))
    if any(cgs):
        a1.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2, frameon=False)
    _boxplot(a2, [x if x else [np.nan] for x in lgs], names)
    a2.set(xlabel="length gap (%)", title="length gap at the optimal count")
    figs["gap_distribution"] = fig

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    for k, n in enumerate(names):
        xs = [r["n_stations"] + (k - len(names) / 2) * 2 for r in pols[n]["per_instance"] if r["count_gap"] is not None]
        ys = [r["count_gap"] for r in pols[n]["per_instance"] if r["count_gap"] is not None]
        ax.scatter(xs, ys, s=12, alpha=0.6, label=n)
    ax.set(xlabel="stations in the instance (policies side by side)", ylabel="count gap",
           title="gap against instance size")
    if any(cgs):
        fig.legend(fontsize=8, loc="outside right upper", frameon=False)
    figs["gap_vs_size"] = fig

    fig = Figure(figsize=(7, max(4.0, tall)), layout="constrained")
    ax = fig.subplots()
    secs = [[r["seconds"] for r in pols[n]["per_instance"]] for n in names]
    _boxplot(ax, secs, names)
    ax.set_xscale("log")
    ax.set(xlabel="seconds per nominal episode (log scale)", title="time per instance")
    figs["time"] = fig
    return figs


def _figures(board: dict[str, Any], out: Path) -> dict[str, Path]:
    from uavgbs_env.paths import atomic_savefig

    paths = {}
    made = figures(board)
    for stem, key in (("gap_distribution", "fig_gaps"), ("gap_vs_size", "fig_size"), ("time", "fig_time")):
        paths[key] = out / f"{stem}.png"
        atomic_savefig(made[stem], paths[key], 110, "--out")
    return paths


def _boxplot(ax, data, names) -> None:
    """Horizontal box plots, one row per policy, its name on the vertical axis."""
    try:  # matplotlib >= 3.10: orientation and tick_labels; 3.8: vert and labels
        ax.boxplot(data, tick_labels=names, orientation="horizontal")
    except TypeError:
        ax.boxplot(data, labels=names, vert=False)
    ax.invert_yaxis()  # the first policy on top, as in the table
