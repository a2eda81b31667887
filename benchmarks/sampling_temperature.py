"""The --samples temperature on validation instances: distinct samples at several T against beam 16.

    python benchmarks/sampling_temperature.py [--model pretrained] [--per-family 50] [--samples 64]
        [--temperatures 1,0.25,0.03] [--name sampling_temperature]

Per family of :mod:`uavgbs_env.distribution`: ``--per-family`` instances from the validation seeds of
``select_generalist.py`` (``700 000 + 10 000 k + j``; not the benchmark's held-out 900 000+), the exact
optimum, beam 16, and the agent's best of the greedy rollout and ``--samples`` distinct samples
(stochastic beam search) at each temperature T (every move from ``softmax(logits / T)``): per instance
against beam 16 (count, then length), the optimal-count rate and the mean length gap at the optimal
count. Chooses nothing by itself: it says whether a T other than 1 should be the default. Writes
``benchmarks/results/<name>.md`` (and, with ``--json FILE``, the raw figures as JSON).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import write_result  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="pretrained")
    ap.add_argument("--per-family", type=int, default=50)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--temperatures", default="1,0.25,0.03", metavar="T,T,...")
    ap.add_argument("--name", default="sampling_temperature", help="results file stem under benchmarks/results/")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the raw figures as JSON to FILE")
    a = ap.parse_args(argv)
    if a.per_family < 1 or a.samples < 1:
        ap.error("--per-family and --samples must be >= 1")
    try:
        temps = [float(t) for t in a.temperatures.split(",")]
    except ValueError:
        ap.error(f"--temperatures {a.temperatures!r}: expected numbers separated by commas")
    if not all(t > 0 for t in temps):
        ap.error("--temperatures: every T must be > 0")
    from bench_generalist import family_instances, lexicographic_tally
    from select_generalist import VALIDATION_SEED

    import agents
    from agents.solver import solve_agent
    from baselines.heuristics import beam_search
    from baselines.labels import solve
    from uavgbs_env.distribution import FAMILIES

    agent = agents.load(a.model)
    t0 = time.perf_counter()
    rows, out = [], {"model": a.model, "samples": a.samples, "families": {}}
    for k, fam in enumerate(FAMILIES):
        insts = family_instances(fam, a.per_family, VALIDATION_SEED + 10_000 * k)
        opts = [solve(i) for i in insts]
        beams = [beam_search(i, 16) for i in insts]
        out["families"][fam] = {}
        for t in temps:
            s0 = time.perf_counter()
            plans = [solve_agent(i, agent, samples=a.samples, temperature=t) for i in insts]
            sec = (time.perf_counter() - s0) / len(insts)
            tally = lexicographic_tally(plans, beams)
            at = [(p, o) for p, o in zip(plans, opts) if p.found and p.count == o.count]
            gap = sum(100 * (p.length / o.length - 1) for p, o in at) / max(len(at), 1)
            r = {**tally, "optimal_count": len(at) / len(insts), "gap": gap, "seconds": sec}
            out["families"][fam][str(t)] = r
            rows.append(f"| {fam} | {t:g} | {len(insts)} | better {r['better']}, equal {r['equal']}, worse "
                        f"{r['worse']} ({r['worse_count']} on the count) | {100 * r['optimal_count']:.0f} % | "
                        f"{gap:.3f} % | {sec:.2f} s |")
            print(rows[-1], flush=True)
    cmd = ("python benchmarks/sampling_temperature.py " + " ".join(argv if argv is not None else sys.argv[1:])).strip()
    body = "\n".join([f"{time.perf_counter() - t0:.0f} s; model {a.model}, {a.samples} distinct samples (plus the greedy "
                      "rollout); validation seeds of select_generalist.py.", "",
                      "| family | T | instances | per instance vs beam16 | optimal count | length gap at optimal count "
                      "| time per instance |", "|---|---|---|---|---|---|---|", *rows])
    path = write_result(a.name, "Sampling temperature: distinct samples against beam 16 on validation instances", cmd,
                        body)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
