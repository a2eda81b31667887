"""Labelling and evaluating a suite with 1 and 2 workers, local and Ray.

    PYTHONPATH=. python benchmarks/bench_suites.py [--suite gen200-ds1-1k] [--limit N]

For each backend x workers: a fresh reference store (so every reference is computed),
``uavgbs label`` (generation + the certified references: labels optimum, p_min 1 and 0.8,
adaptive P at the optimum's budget) then ``uavgbs benchmark`` (greedy, beam16, failures
off) on the same instances; wall seconds, the speed-up over 1 worker, the peak resident
memory of the worker processes (each batch reports its process's ``ru_maxrss``) and the
load average. Then, at 1 worker, the per-instance costs the Ray plan of docs/benchmark.md
uses: failure episodes (greedy, beam16) and 800-station labelling. Writes
``benchmarks/results/suites.md``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import RESULTS, machine  # noqa: E402
from uavgbs.leaderboard import benchmark  # noqa: E402
from uavgbs.store import ReferenceStore  # noqa: E402
from uavgbs.suites import get_suite  # noqa: E402


def one(suite, limit, backend, workers, tmp: Path) -> dict:
    store = tmp / f"{backend}-{workers}.sqlite"
    load0 = os.getloadavg()
    t_ray = 0.0
    if backend == "ray":
        from uavgbs.backends import init_ray

        t = time.perf_counter()
        init_ray(workers)
        t_ray = time.perf_counter() - t
    with ReferenceStore(store) as st:
        b = benchmark(suite, ["greedy", "beam16"], limit=limit, backend=backend, workers=workers, store=st)
    m = b["meta"]
    if backend == "ray":
        import ray

        ray.shutdown()
    return {"backend": backend, "workers": workers, "instances": m["instances"], "ray_init": t_ray,
            "label": m["label_seconds"], "evaluate": m["evaluate_seconds"],
            "label_cpu": m["label_workers"]["cpu_seconds"], "eval_cpu": m["evaluate_workers"]["cpu_seconds"],
            "label_rss": m["label_workers"]["max_rss_mib"], "label_procs": m["label_workers"]["processes"],
            "eval_rss": m["evaluate_workers"]["max_rss_mib"], "load0": load0, "load1": os.getloadavg(),
            "board": {k: {x: v for x, v in p.items() if x not in ("per_instance", "mean_seconds")}
                      for k, p in b["policies"].items()}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="gen200-ds1-1k")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--failure-instances", type=int, default=50)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--big-instances", type=int, default=10)
    args = ap.parse_args()
    suite = get_suite(args.suite)
    n = suite.size if args.limit is None else min(args.limit, suite.size)
    head = machine()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for backend in ("local", "ray"):
            for w in (1, 2):
                r = one(suite, n, backend, w, tmp)
                rows.append(r)
                print(f"{backend} x{w}: label {r['label']:.1f} s, evaluate {r['evaluate']:.1f} s, "
                      f"load {r['load0'][0]:.2f}->{r['load1'][0]:.2f}", flush=True)
        same = all(r["board"] == rows[0]["board"] for r in rows)
        # per-instance costs at 1 worker: failures, and 800 stations
        t = time.perf_counter()
        lf = os.getloadavg()
        with ReferenceStore(tmp / "local-1.sqlite") as st:  # references already there: evaluation only
            bf = benchmark(suite, ["greedy", "beam16"], limit=args.failure_instances, episodes=args.episodes,
                           store=st)
        fail_eval = time.perf_counter() - t
        big = get_suite("gen800")
        lb = os.getloadavg()
        with ReferenceStore(tmp / "big.sqlite") as st:
            bb = benchmark(big, ["greedy", "beam16"], limit=args.big_instances, store=st)
    base = {r["backend"]: r for r in rows if r["workers"] == 1}
    lines = ["# Suites: labelling and evaluation, local and Ray\n", f"Machine: {head}.\n",
             f"Command: `PYTHONPATH=. python benchmarks/bench_suites.py --suite {args.suite}"
             + (f" --limit {args.limit}" if args.limit else "") + "`\n",
             f"Suite `{suite.ident}`, {n} instances of {suite.n_stations} stations ({suite.family}, {suite.preset}). "
             "Each row starts from an empty reference store: *label* = generate each instance (redrawn until "
             "feasible) and compute its certified references (lexicographic optimum, p_min 1 and 0.8 exact, "
             "adaptive P at the optimum's budget, 5 s limit); *evaluate* = greedy and beam16, failures off, "
             "every route re-simulated. Wall seconds; Ray rows exclude `ray.init` (column of its own). "
             "Memory = peak resident set of a worker process (the largest over the processes that ran batches; "
             "workers=1 local runs inline, so it is the driver's). CPU = the workers' CPU seconds (process time) "
             "summed over batches: on a shared machine the honest per-instance cost; wall times and speed-ups "
             "depend on what else ran (load averages in the last column).\n",
             "| backend | workers | label s | per instance ms | speed-up | label CPU ms / instance | evaluate s | "
             "per instance ms | speed-up | evaluate CPU ms / instance | ray.init s | worker RSS label / eval MiB | "
             "load before -> after |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b1 = base[r["backend"]]
        lines.append(f"| {r['backend']} | {r['workers']} | {r['label']:.1f} | {1000 * r['label'] / n:.1f} | "
                     f"{b1['label'] / r['label']:.2f} | {1000 * r['label_cpu'] / n:.1f} | {r['evaluate']:.1f} | "
                     f"{1000 * r['evaluate'] / n:.2f} | {b1['evaluate'] / r['evaluate']:.2f} | "
                     f"{1000 * r['eval_cpu'] / n:.2f} | {r['ray_init']:.1f} | {r['label_rss']:.0f} / "
                     f"{r['eval_rss']:.0f} | {r['load0'][0]:.2f} -> {r['load1'][0]:.2f} |")
    lines += ["", f"Identical leaderboards (all fields but timings) across the four rows: **{same}**.", ""]
    g = rows[0]["board"]
    lines += ["Leaderboard of the run (failures off):", "", "| policy | reach | optimal count | mean count gap | "
              "mean length gap % |", "|---|---|---|---|---|"]
    for k, p in g.items():
        lines.append(f"| {k} | {100 * p['reach_rate']:.1f} % | {100 * p['optimal_count_rate']:.1f} % | "
                     f"{p['mean_count_gap']:+.3f} | {p['mean_length_gap_pct']:.3f} |")
    fm = bf["meta"]
    bm = bb["meta"]
    lines += ["", "Per-instance costs at 1 worker (local, inline):", "",
              f"- failures: {fm['instances']} instances x {args.episodes} episodes x 2 policies (greedy, beam16, "
              f"closed loop, common random numbers; references cached): {fail_eval:.1f} s, "
              f"{1000 * fail_eval / fm['instances']:.0f} ms per instance (load at start {lf[0]:.2f}); success "
              + ", ".join(f"{k} {100 * p['success_rate']:.1f} %" for k, p in bf["policies"].items()) + ".",
              f"- 800 stations (`gen800`, {bm['instances']} instances): label {bm['label_seconds']:.1f} s "
              f"({1000 * bm['label_seconds'] / bm['instances']:.0f} ms per instance), evaluate "
              f"{bm['evaluate_seconds']:.1f} s ({1000 * bm['evaluate_seconds'] / bm['instances']:.0f} ms per "
              f"instance), CPU {1000 * bm['label_workers']['cpu_seconds'] / bm['instances']:.0f} + "
              f"{1000 * bm['evaluate_workers']['cpu_seconds'] / bm['instances']:.0f} ms per instance, "
              f"worker RSS {bm['label_workers']['max_rss_mib']:.0f} MiB (load at start {lb[0]:.2f}).",
              ""]
    out = RESULTS / "suites.md"
    out.write_text("\n".join(lines))
    print("\n".join(lines))
    print(f"written to {out}")


if __name__ == "__main__":
    main()
