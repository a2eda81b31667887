"""Choose the generalist to ship on validation instances: never on the benchmark's, never on the contest data.

    python benchmarks/select_generalist.py MODEL [MODEL ...] [--per-family 50] [--failure-per-family 10]
        [--failure-episodes 16] [--name selection]

Per family of :mod:`uavgbs_env.distribution`: ``--per-family`` instances drawn from validation seeds
(``default_rng(700 000 + 10 000 k + j)`` for the k-th family, kept when the exact solver finds a route), each
model's greedy route scored against the exact optimum; and ``--failure-per-family`` other validation instances
(seeds ``750 000 + 10 000 k + j``) flown ``--failure-episodes`` times with failures under common random numbers
(each instance's own ``p`` and ``cap``). None of these seeds is a training stream (``default_rng([seed, k])``),
an instance of train.py's periodic evaluation (10 000+, 20 000+) or of ``bench_generalist.py`` (900 000+).

The key is the one ``train.py --distribution`` selects checkpoints with (:func:`agents.selection.score`): the
optimal-count rate plus the failure success rate, pooled over the families, then the share reaching B, then the
mean length gap at the optimal count. Writes ``benchmarks/results/<name>.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import RESULTS, machine  # noqa: E402

VALIDATION_SEED = 700_000
FAILURE_VALIDATION_SEED = 750_000


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="model files (or 'pretrained'); MODEL@relaxed or MODEL@b decodes "
                                                "it with that candidate order instead of its own")
    ap.add_argument("--per-family", type=int, default=50)
    ap.add_argument("--failure-per-family", type=int, default=10)
    ap.add_argument("--failure-episodes", type=int, default=16)
    ap.add_argument("--name", default="selection", help="results file stem under benchmarks/results/")
    a = ap.parse_args(argv)
    for flag in ("per_family", "failure_per_family", "failure_episodes"):
        if getattr(a, flag) < 1:
            ap.error(f"--{flag.replace('_', '-')} must be >= 1")
    from bench_generalist import family_instances
    from bench_generalist import score as plan_score

    import agents
    from agents.selection import evaluate_failures, score
    from agents.solver import solve_agent
    from baselines.labels import solve
    from uavgbs_env.distribution import FAMILIES

    loaded = []
    for m in a.models:
        path, _, order = m.rpartition("@") if m.endswith(("@relaxed", "@b")) else (m, "", "")
        try:
            ag = agents.load(path)
            loaded.append(ag.with_candidate_order(order) if order else ag)
        except Exception as exc:  # one clear line, no traceback
            print(f"error: {m}: {exc}", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    rows: dict[str, dict] = {m: {"families": {}} for m in a.models}
    for k, fam in enumerate(FAMILIES):
        det = family_instances(fam, a.per_family, VALIDATION_SEED + 10_000 * k)
        opts = [solve(i) for i in det]
        fail = family_instances(fam, a.failure_per_family, FAILURE_VALIDATION_SEED + 10_000 * k)
        for m, ag in zip(a.models, loaded):
            sc = plan_score([solve_agent(i, ag) for i in det], opts)
            ev = evaluate_failures(ag, fail, a.failure_episodes, seed=0)
            rows[m]["families"][fam] = {**sc, "failure_success_rate": ev["failure_success_rate"],
                                        "failure_mean_length_ratio": ev["failure_mean_length_ratio"]}
            print(f"{fam:9s} {m}: reach {100 * sc['reach']:.0f} %, optimal count {100 * sc['optimal_count']:.0f} %, "
                  f"gap {sc['mean_gap_pct']:.3f} %, failure success {ev['failure_success_rate']:.3f}", flush=True)
    for m in a.models:
        fams = rows[m]["families"].values()
        gaps = [f["mean_gap_pct"] for f in fams if math.isfinite(f["mean_gap_pct"])]
        pooled = {"success_rate": float(np.mean([f["reach"] for f in fams])),
                  "optimal_count_rate": float(np.mean([f["optimal_count"] for f in fams])),
                  "failure_success_rate": float(np.mean([f["failure_success_rate"] for f in fams])),
                  "mean_length_gap": float(np.mean(gaps)) if gaps else math.nan}
        rows[m]["pooled"] = pooled
        rows[m]["key"] = list(score(pooled, False, distribution=True))
    order = sorted(a.models, key=lambda m: tuple(rows[m]["key"]), reverse=True)
    lines = ["# Choosing the generalist on validation instances", "", machine(), "",
             f"Command: `python benchmarks/select_generalist.py {' '.join(a.models)} --per-family {a.per_family} "
             f"--failure-per-family {a.failure_per_family} --failure-episodes {a.failure_episodes} --name {a.name}`",
             "", f"Validation seeds {VALIDATION_SEED}+ (routes) and {FAILURE_VALIDATION_SEED}+ (failures); "
             f"{time.perf_counter() - t0:.0f} s.", "",
             "| model | key: optimal count + failure success | reach B | optimal count | failure success | "
             "length gap at optimal count | per family: optimal count / reach / failure success |",
             "|---|---|---|---|---|---|---|"]
    for m in order:
        p = rows[m]["pooled"]
        per = "; ".join(f"{fam} {100 * f['optimal_count']:.0f} / {100 * f['reach']:.0f} / {f['failure_success_rate']:.3f}"
                        for fam, f in rows[m]["families"].items())
        lines.append(f"| {m}{' (**chosen**)' if m == order[0] else ''} | {rows[m]['key'][0]:.4f} | "
                     f"{100 * p['success_rate']:.1f} % | {100 * p['optimal_count_rate']:.1f} % | "
                     f"{p['failure_success_rate']:.3f} | {p['mean_length_gap']:.3f} % | {per} |")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{a.name}.md").write_text("\n".join(lines) + "\n")
    (RESULTS / f"{a.name}.json").write_text(json.dumps({"rows": rows, "order": order}, indent=1, default=str))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
