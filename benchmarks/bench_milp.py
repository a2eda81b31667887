"""The MILP baseline (Pyomo + HiGHS) on the contest data, beside the label solver.

Every case runs in a fresh child process (so the process max RSS is that case's): the
MILP (both lexicographic stages, with and without the label solver's warm start), then
the label solver in the same process, which also checks the MILP's optimum. A second
pass measures the peak Python heap with tracemalloc (its timings are not used: tracing
slows Pyomo's model building). An ablation shows what the deepening rounds and the
error-state pruning buy (rules 6-7 of baselines/milp/).

    python benchmarks/bench_milp.py                    # everything (about 15 min on 2 cores)
    python benchmarks/bench_milp.py --data 2 --p-min none,0.8 --no-ablation --no-write
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import max_rss_mib, md_table, write_result  # noqa: E402

ORDERS = ("count-first", "length-first")


def run_case(case: dict) -> dict:
    """One case, in this process (the child)."""
    import tracemalloc

    from baselines.labels import solve
    from baselines.milp import solve_milp
    from uavgbs_env.loaders import contest_instance

    inst = contest_instance(case["data"])
    p_min = case["p_min"]
    kw = dict(order=case["order"], p_min=p_min, prob_model="paper", time_limit=case["time_limit"],
              warm_start=case["warm"], deepen=case.get("deepen", True), state_pruning=case.get("state", True))
    if case.get("trace"):
        tracemalloc.start()
    t0 = time.perf_counter()
    plan = solve_milp(inst, **kw)
    secs = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] / 2**20 if case.get("trace") else None
    if case.get("trace"):
        tracemalloc.stop()
    t0 = time.perf_counter()
    ref = solve(inst, order=case["order"], p_min=p_min, prob_model="paper")
    lab_s = time.perf_counter() - t0
    same = (plan.found == ref.found and (not ref.found or (
        plan.count == ref.count and abs(plan.length - ref.length) <= 1e-6 * ref.length)))
    stages = plan.stats.get("stages", [])
    return {"status": plan.status, "count": plan.count, "length": plan.length, "seconds": secs,
            "stage_seconds": [s["seconds"] for s in stages], "stage_status": [s["status"] for s in stages],
            "rounds": [len(s.get("rounds", [])) for s in stages],
            "max_arcs": max((r.get("arcs", 0) for s in stages for r in s.get("rounds", [])), default=0),
            "bound": plan.bound, "gap": plan.gap, "labels_seconds": lab_s, "labels_count": ref.count,
            "labels_length": ref.length, "labels_status": ref.status, "agree": same,
            "warm_seconds": plan.stats.get("warm_start_seconds"), "peak_py_mib": peak,
            "max_rss_mib": max_rss_mib(),
            "mismatch": len(plan.stats.get("solver_objective_mismatch", []))}


def child(case: dict, timeout: float) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--case", json.dumps(case)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=True).stdout
    except subprocess.TimeoutExpired:
        return {"status": "killed", "seconds": timeout}
    except subprocess.CalledProcessError as exc:
        return {"status": "error", "error": exc.stderr.strip().splitlines()[-1:]}
    return json.loads(out.strip().splitlines()[-1])


def fmt_p(p) -> str:
    return "-" if p is None else f"{p:g}"


def fmt_s(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="1,2", help="datasets (default 1,2)")
    ap.add_argument("--p-min", default="none,1,0.8,0.64", help="paper-model levels, 'none' = deterministic")
    ap.add_argument("--time-limit", type=float, default=300.0, help="MILP seconds per case (default 300)")
    ap.add_argument("--no-warm", action="store_true", help="skip the warm-started runs")
    ap.add_argument("--no-memory", action="store_true", help="skip the tracemalloc pass")
    ap.add_argument("--no-ablation", action="store_true", help="skip the ablation")
    ap.add_argument("--ablation-time-limit", type=float, default=120.0)
    ap.add_argument("--no-write", action="store_true", help="print only, do not write results/milp.md")
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(run_case(json.loads(args.case))))
        return
    datas = [int(x) for x in args.data.split(",")]
    levels = [None if x.strip().lower() == "none" else float(x) for x in args.p_min.split(",")]
    load0 = os.getloadavg()[0]
    rows, mem_rows = [], []
    misses = []
    for d in datas:
        for p in levels:
            for order in ORDERS:
                for warm in ((False,) if args.no_warm else (False, True)):
                    case = {"data": d, "order": order, "p_min": p, "warm": warm, "time_limit": args.time_limit}
                    r = child(case, args.time_limit * 3 + 120)
                    if "count" not in r:
                        rows.append([f"ds{d}", order, fmt_p(p), "yes" if warm else "no", r["status"]] + ["-"] * 12)
                        continue
                    ratio = r["seconds"] / max(r["labels_seconds"], 1e-9)
                    st = r["stage_seconds"] + [None] * (2 - len(r["stage_seconds"]))
                    rows.append([f"ds{d}", order, fmt_p(p), "yes" if warm else "no", r["status"],
                                 r["count"] if r["count"] is not None else "-",
                                 f"{r['length']:.2f}" if r["length"] else "-",
                                 "yes" if r["agree"] else "NO", fmt_s(st[0]), fmt_s(st[1]),
                                 "+".join(map(str, r["rounds"])), r["max_arcs"], f"{r['seconds']:.2f}",
                                 f"{1000 * r['labels_seconds']:.1f}", f"{ratio:.0f}", f"{r['max_rss_mib']:.0f}",
                                 r["mismatch"]])
                    target = 30.0 if d == 1 else 5.0
                    if (d == 2 or p is None) and r["seconds"] > target and not warm:
                        misses.append(f"ds{d} {order} p_min={fmt_p(p)}: {r['seconds']:.1f} s > {target:g} s")
                    print(" | ".join(map(str, rows[-1])), flush=True)
                if not args.no_memory:
                    m = child({"data": d, "order": order, "p_min": p, "warm": False, "time_limit": args.time_limit,
                               "trace": True}, args.time_limit * 3 + 120)
                    mem_rows.append([f"ds{d}", order, fmt_p(p), m.get("status"),
                                     f"{m['peak_py_mib']:.1f}" if m.get("peak_py_mib") is not None else "-",
                                     f"{m['max_rss_mib']:.0f}" if m.get("max_rss_mib") else "-"])
                    print("memory", " | ".join(map(str, mem_rows[-1])), flush=True)
    abl_rows = []
    if not args.no_ablation:
        variants = [("plain model (one solve per stage, rules 1-5)", False, False),
                    ("deepening rounds, rules 1-5", True, False),
                    ("deepening rounds, rules 1-7 (default)", True, True)]
        for d, order, p in ((2, "count-first", None), (1, "count-first", None), (2, "count-first", 0.8),
                            (2, "length-first", 0.64)):
            for name, deepen, state in variants:
                case = {"data": d, "order": order, "p_min": p, "warm": False, "deepen": deepen, "state": state,
                        "time_limit": args.ablation_time_limit}
                r = child(case, args.ablation_time_limit * 3 + 120)
                abl_rows.append([f"ds{d}", order, fmt_p(p), name, r["status"], r.get("count", "-"),
                                 "yes" if r.get("agree") else "no", "+".join(map(str, r.get("rounds", []))),
                                 fmt_s(r.get("seconds"))])
                print("ablation", " | ".join(map(str, abl_rows[-1])), flush=True)
    load1 = os.getloadavg()[0]
    headers = ["data", "order", "p_min", "warm", "status", "count", "length m", "= labels", "stage 1 s",
               "stage 2 s", "rounds", "max arcs", "MILP s", "labels ms", "MILP/labels", "max RSS MiB",
               "HiGHS obj. mismatch"]
    body = [f"Load average: {load0:.2f} at start, {load1:.2f} at the end (the machine is shared with other "
            f"jobs; times are wall clock under that load; the Machine line's load is read when this file is "
            f"written).", "",
            "MILP: both lexicographic stages, paper probability model, HiGHS via Pyomo (APPSI), default "
            f"options, time limit {args.time_limit:g} s per case. `warm`: seeded with the label solver's route "
            "(its time is included). `rounds`: deepening rounds per stage. `labels ms`: the label solver in the "
            "same process. `= labels`: same count and length (1e-6 relative) as the label solver.", "",
            md_table(headers, rows), ""]
    if mem_rows:
        body += ["Peak memory (separate pass, no warm start): Python heap by tracemalloc (includes NumPy; "
                 "HiGHS's C++ memory is not traced, hence the process max RSS of that child as well).", "",
                 md_table(["data", "order", "p_min", "status", "peak Python MiB", "max RSS MiB"], mem_rows), ""]
    if abl_rows:
        body += [f"Ablation (no warm start, time limit {args.ablation_time_limit:g} s):", "",
                 md_table(["data", "order", "p_min", "variant", "status", "count", "= labels", "rounds", "s"],
                          abl_rows), ""]
    body += ["Targets (issue 3): dataset 1 deterministic under 30 s, every dataset-2 case under 5 s "
             "(no warm start). " + ("Missed: " + "; ".join(misses) + "." if misses else "All met in this run.")]
    text = "\n".join(body)
    print()
    print(text)
    if not args.no_write:
        cmd = "python benchmarks/bench_milp.py" + ("" if len(sys.argv) == 1 else " " + " ".join(sys.argv[1:]))
        path = write_result("milp", "MILP baseline (Pyomo + HiGHS) vs the label solver", cmd, text)
        print(f"\nwritten to {path}")


if __name__ == "__main__":
    main()
