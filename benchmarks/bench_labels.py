"""Solve times of the exact label solver on both contest datasets.

    python benchmarks/bench_labels.py [--data DIR] [--repeat 5]

Every case: the deterministic lexicographic optimum (both orders) and each chance
constraint p_min in {1, 0.8, 0.64, 0.512} under both probability models. Reports the
median and best wall time, labels created, peak Python memory, and the result.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import max_rss_mib, md_table, peak_python_mib, timed, write_result  # noqa: E402

from baselines.labels import solve  # noqa: E402
from uavgbs_env.loaders import contest_instance  # noqa: E402

CASES = [("count-first", None, "exact"), ("length-first", None, "exact")] + [
    ("count-first", p, m) for m in ("exact", "paper") for p in (1.0, 0.8, 0.64, 0.512)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="contest data folder (default: UAVGBS_DATA or ../shared/data)")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    rows = []
    for ds in (1, 2):
        inst = contest_instance(ds, args.data)
        solve(inst)  # warm caches (instance.rules, distance matrix) outside the timing
        for order, p_min, model in CASES:
            def call(inst=inst, order=order, p_min=p_min, model=model):
                return solve(inst, order=order, p_min=p_min, prob_model=model)

            plan, med, best = timed(call, args.repeat)
            mem = peak_python_mib(call)
            rows.append([f"ds{ds}", order, "-" if p_min is None else p_min, model if p_min is not None else "-",
                         plan.status, plan.count, round(plan.length, 2), round(plan.success_probability, 4),
                         round(plan.paper_probability, 4), f"{med * 1000:.1f}", f"{best * 1000:.1f}",
                         plan.stats["labels"], f"{mem:.1f}"])
            print(" ".join(map(str, rows[-1])), flush=True)
    headers = ["data", "order", "p_min", "model", "status", "count", "length m", "P exact", "P paper",
               "median ms", "best ms", "labels", "peak MiB"]
    body = md_table(headers, rows) + f"\n\nProcess max RSS: {max_rss_mib():.0f} MiB. Median and best of {args.repeat} runs."
    path = write_result("labels", "Exact label solver: solve times on the contest data",
                        "python benchmarks/bench_labels.py", body)
    print(body)
    print(f"written to {path}")


if __name__ == "__main__":
    main()
