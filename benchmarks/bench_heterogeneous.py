"""Label solver with per-station reliability p_j against the scalar p, same run (issue 32).

    python benchmarks/bench_heterogeneous.py [--data DIR] [--repeat 5] [--reliability SPEC ...]

Dataset 2 under ds2: as published (every problem station p = 0.8) and with each problem
station's own p_j drawn by each ``--reliability`` spec (seeded; default ``beta:8,2``, mean
0.8, and ``uniform:0.75,0.85``, a narrow spread around 0.8).
Every case (deterministic, and p_min in {0.8, 0.64, 0.512} under both probability models)
is timed on both, interleaved, median of ``--repeat`` runs; the ratio heterogeneous /
scalar is the figure (target: within 1.5x).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import md_table, write_result  # noqa: E402

from baselines.labels import solve  # noqa: E402
from uavgbs_env.generator import with_reliability  # noqa: E402
from uavgbs_env.loaders import contest_instance  # noqa: E402

CASES = [(None, "exact")] + [(p, m) for m in ("exact", "paper") for p in (0.8, 0.64, 0.512)]


def run(scalar, spec: str, seed: int, repeat: int) -> tuple[str, list[float]]:
    """One reliability spec: the table and the per-case ratios het / scalar."""
    het = with_reliability(scalar, spec, seed)
    rp = het.reliability[het.problem]
    solve(het)
    rows, ratios = [], []
    for p_min, model in CASES:
        times: dict[str, list[float]] = {"scalar": [], "het": []}
        plans = {}
        for _ in range(repeat):  # interleaved: a load change hits both alike
            for key, inst in (("scalar", scalar), ("het", het)):
                t0 = time.process_time()  # CPU seconds: less sensitive than wall time to a loaded machine
                plans[key] = solve(inst, p_min=p_min, prob_model=model)
                times[key].append(time.process_time() - t0)
        ms = {k: statistics.median(v) * 1000 for k, v in times.items()}
        ratio = ms["het"] / ms["scalar"]
        ratios.append(ratio)
        s, h = plans["scalar"], plans["het"]
        prob = (lambda pl: pl.success_probability) if model == "exact" else (lambda pl: pl.paper_probability)
        rows.append(["-" if p_min is None else p_min, model if p_min is not None else "-",
                     f"{s.count} / {h.count}", f"{prob(s):.4f} / {prob(h):.4f}",
                     s.stats["labels"], h.stats["labels"], f"{ms['scalar']:.1f}", f"{ms['het']:.1f}", f"{ratio:.2f}"])
        print(spec, " ".join(map(str, rows[-1])), flush=True)
    headers = ["p_min", "model", "count scalar / het", "P scalar / het", "labels scalar", "labels het",
               "median CPU ms scalar", "median CPU ms het", "ratio het / scalar"]
    body = (f"## p_j ~ {spec}\n\nDataset 2 (ds2), {int(het.problem.sum())} problem stations, each with its own "
            f"p_j ~ {spec} (seed {seed}): range {rp.min():.3f}..{rp.max():.3f}, mean {rp.mean():.3f}.\n\n"
            + md_table(headers, rows)
            + f"\n\nMedian CPU time (time.process_time) of {repeat} interleaved runs per case (the first chance-constrained "
              "run of each instance at each p_min also builds the count bound's tables, baselines/chance_bounds.py, "
              f"kept per leg graph: the median is of the others). Largest ratio: {max(ratios):.2f}; "
              f"geometric mean {statistics.geometric_mean(ratios):.2f}.")
    return body, ratios


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="contest data folder (default: UAVGBS_DATA or ../shared/data)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--reliability", action="append", default=None, metavar="SPEC",
                    help="beta:A,B or uniform:LO,HI (repeatable; default beta:8,2 and uniform:0.75,0.85)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scalar = contest_instance(2, args.data)
    solve(scalar)  # warm caches (rules, leg graph) outside the timing
    bodies, every = [], []
    for spec in args.reliability or ["beta:8,2", "uniform:0.75,0.85"]:
        body, ratios = run(scalar, spec, args.seed, args.repeat)
        bodies.append(body)
        every += ratios
    body = "\n\n".join(bodies) + (f"\n\nLargest ratio over all specs: {max(every):.2f}, geometric mean "
                                  f"{statistics.geometric_mean(every):.2f} (target: every case within 1.5).")
    path = write_result("heterogeneous", "Label solver: per-station reliability p_j vs the scalar p (dataset 2)",
                        "python benchmarks/bench_heterogeneous.py" + (f" --repeat {args.repeat}" if args.repeat != 5 else "")
                        + "".join(f" --reliability {r}" for r in args.reliability or []), body)  # --data: a path, left out
    print(body)
    print(f"written to {path}")


if __name__ == "__main__":
    main()
