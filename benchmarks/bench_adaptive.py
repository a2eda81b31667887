"""Exact adaptive (closed-loop) optimum vs the best fixed route, per station budget, on the contest data.

For every budget K: the adaptive optimum (:func:`baselines.adaptive.solve_adaptive`, solved
from scratch: "cold") with its success probability, expected length flown (failed branches
up to their abort), expected length given success, policy size and solve time; beside it
the best fixed route with at most K stations (maximum exact probability, then shortest:
:func:`baselines.adaptive.best_fixed_route`, from the exact label solver). A second timing
solves the whole budget range with one solver ("one run": the memo is kept from one budget to
the next unless a DSSR round grew the critical set, as ``solve_adaptive(p_min=...)`` does).

    python benchmarks/bench_adaptive.py                       # ds1 8-12, ds2 12-24
    python benchmarks/bench_adaptive.py --budgets ds2:12-21 --no-write
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import machine, max_rss_mib, md_table, write_result  # noqa: E402

from baselines.adaptive import AdaptiveSolver, adaptive_vs_fixed_table  # noqa: E402
from uavgbs_env.loaders import contest_instance  # noqa: E402

DEFAULT = "ds1:8-12,ds2:12-24"


def parse_budgets(text: str) -> list[tuple[int, list[int]]]:
    out = []
    for part in text.split(","):
        try:
            name, rng = part.split(":")
            lo, hi = (int(x) for x in rng.split("-"))
            ds = {"ds1": 1, "ds2": 2}[name.strip()]
        except (ValueError, KeyError):
            raise SystemExit(f"--budgets {text!r}: expected e.g. {DEFAULT}") from None
        out.append((ds, list(range(lo, hi + 1))))
    return out


def warm_range(instance, budgets: list[int]) -> float:
    """Seconds to solve every budget with one solver (memo kept across budgets while no DSSR
    round grew the critical set), as the ``p_min`` mode does."""
    t0 = time.perf_counter()
    solver = AdaptiveSolver(instance, float("inf"))
    for K in budgets:
        solver.solve(K)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budgets", default=DEFAULT, help=f"data:lo-hi,... (default {DEFAULT})")
    ap.add_argument("--time-limit", type=float, default=600.0, help="seconds per budget (default 600)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not write benchmarks/results")
    args = ap.parse_args()
    print(machine(), flush=True)
    sections, summary = [], []
    head = ["K", "adaptive P", "E[flown] m", "E[length / success] m", "branches", "states", "DSSR rounds",
            "adaptive s (cold)", "fixed P", "fixed length m", "fixed stations", "fixed s"]
    for ds, budgets in parse_budgets(args.budgets):
        inst = contest_instance(ds)
        rows = []
        for K in budgets:
            (r,) = adaptive_vs_fixed_table(inst, [K], time_limit=args.time_limit)
            rows.append(r)
            fl = r["fixed_length"]
            print(f"ds{ds} K={K}: adaptive {r['adaptive_status']} P={r['adaptive_probability']} "
                  f"E[L]={r['adaptive_expected_length']} in {r['adaptive_seconds']:.2f} s "
                  f"({r['adaptive_states']} states, {r['adaptive_dssr_rounds']} rounds); fixed P={r['fixed_probability']} "
                  f"L={fl} ({r['fixed_count']} stations, {r['fixed_seconds']:.2f} s)", flush=True)
        table = []
        for r in rows:
            ok = r["adaptive_status"] == "optimal"
            fixed_len = "-" if r["fixed_length"] is None else (f"{r['fixed_length']:.2f}"
                                                                + ("" if r["fixed_length_exact"] else " *"))
            table.append([r["budget"],
                          f"{r['adaptive_probability']:.6g}" if ok else r["adaptive_status"],
                          f"{r['adaptive_expected_length']:.2f}" if ok else "-",
                          f"{r['adaptive_length_given_success']:.2f}" if ok else "-",
                          r["adaptive_branches"] if ok else "-", r["adaptive_states"], r["adaptive_dssr_rounds"],
                          f"{r['adaptive_seconds']:.2f}", f"{r['fixed_probability']:.6g}", fixed_len,
                          r["fixed_count"] if r["fixed_count"] is not None else "-", f"{r['fixed_seconds']:.2f}"])
        warm = warm_range(inst, budgets)
        print(f"ds{ds}: budgets {budgets[0]}-{budgets[-1]} with one solver: {warm:.2f} s", flush=True)
        total_cold = sum(r["adaptive_seconds"] for r in rows)
        summary.append(f"ds{ds}, budgets {budgets[0]}-{budgets[-1]}: {total_cold:.1f} s solved one by one, "
                       f"{warm:.1f} s with one solver (memo kept across budgets unless DSSR grew the critical set).")
        sections.append(f"## ds{ds} ({inst.summary()})\n\n" + md_table(head, table))
    body = "\n\n".join(sections) + "\n\n" + "\n".join(f"- {s}" for s in summary) + f"""

Process max RSS: {max_rss_mib():.0f} MiB. Times are wall seconds of one run each, measured while other
jobs shared the 2 cores (see the load average above): treat them as upper bounds.

Columns. *adaptive P*: the optimal success probability over policies with at most K stations on every
branch. *E[flown]*: the expected total length flown by that policy, a failed branch counting what it flew
up to the point where B became unreachable (it aborts there); among the P-optimal policies it is the
smallest. *E[length / success]*: the mean length of the successful flights. *branches*: leaves of the
decision tree. *states*: states solved by the search (over all DSSR rounds). *DSSR rounds*: 1 when the
relaxed optimum (only critical stations' revisits forbidden) was already elementary. *fixed P / length*:
the best fixed route with at most K stations (maximum exact probability, then the shortest;
its length is the label solver's length-first optimum with `max_stations=K`; `*` = that solve hit its
time limit, so the fewest-station route of that probability is shown and a shorter one may exist).
"""
    if not args.no_write:
        path = write_result("adaptive", "Exact adaptive optimum vs best fixed route, per station budget",
                            "python benchmarks/bench_adaptive.py " + " ".join(sys.argv[1:]), body)
        print(f"written to {path}")
    else:
        print(body)


if __name__ == "__main__":
    main()
