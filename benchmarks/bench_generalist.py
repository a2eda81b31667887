"""The shipped generalist, zero-shot: held-out instances per family, the contest datasets,
and closed-loop flying under failures.

    python benchmarks/bench_generalist.py [--per-family 100] [--episodes 1000] [--model pretrained]

Failures off (deterministic decoding, and best of ``--samples`` rollouts, drawn without replacement
(the default of ``solve_agent``) and independently): per family of
:mod:`uavgbs_env.distribution`, instances drawn from seeds the training never used
(``default_rng(900_000 + j)``, kept when the exact solver finds a route), scored against
the exact optimum (labels) beside beam search of width 16, ``to_go_greedy`` (the
stations-to-go bound the observation carries, flown greedily) and ``to_go_length_greedy`` (the
same with the length-to-go relaxation as the tie-break: what the features alone give). Failures on: ``--episodes``
closed-loop episodes on each contest dataset under common random numbers, beside the best
fixed route with P = 1 and the exact adaptive optimum with the same budget; and on
``--failure-per-family`` held-out instances per family (other seeds, failures drawn with each
instance's own ``p`` and ``cap``), ``--failure-episodes`` episodes each, the agent beside the
failure-aware heuristic ``robust_length_greedy`` and ``to_go_length_greedy``. Writes
``benchmarks/results/<name>.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import RESULTS, machine  # noqa: E402

SEED0 = 900_000


def family_instances(family: str, count: int, seed: int):
    """``count`` routable instances of one family, from ``default_rng(seed + j)``."""
    from agents.selection import held_out_instances
    from uavgbs_env.distribution import InstanceDistribution

    return held_out_instances(count, seed=seed, distribution=replace(InstanceDistribution(), families=(family,)))


def held_out(family: str, count: int):
    return family_instances(family, count, SEED0 + 10_000 * len(family))


FAILURE_POLICIES = ("robust_length_greedy", "to_go_length_greedy")


def failure_held_out(agent_spec, per_family: int, episodes: int, seed0: int = SEED0 + 50_000) -> dict:
    """Per family, ``per_family`` held-out instances flown ``episodes`` times with failures by the
    agent and :data:`FAILURE_POLICIES` (common random numbers per instance): pooled success rate,
    instances where every episode reached B, and the mean length of the successes over |AB|."""
    from uavgbs.fly import fly
    from uavgbs.policies import make_runner
    from uavgbs_env.distribution import FAMILIES

    runners = [make_runner(spec) for spec in (agent_spec, *FAILURE_POLICIES)]
    out: dict = {}
    for fam in FAMILIES:
        insts = family_instances(fam, per_family, seed0 + 10_000 * len(fam))
        rows = []
        for runner in runners:
            succ = tot = full = 0
            ratios: list[float] = []
            for inst in insts:
                r = fly(inst, runner, episodes, seed=0)
                succ += r["successes"]
                tot += r["episodes"]
                full += r["successes"] == r["episodes"]
                if r["mean_length"] is not None:
                    ratios.extend([r["mean_length"] / inst.distance(inst.start, inst.dest)] * r["successes"])
            rows.append({"policy": runner.name, "success_rate": succ / max(tot, 1), "all_success": full,
                         "instances": len(insts), "mean_length_ratio": float(np.mean(ratios)) if ratios else math.nan})
        out[fam] = rows
    return out


def score(plans, opts):
    reach = [p.found for p in plans]
    same = [p.found and p.count == o.count for p, o in zip(plans, opts)]
    gaps = [100 * (p.length / o.length - 1) for p, o, s in zip(plans, opts, same) if s]
    return {"reach": float(np.mean(reach)), "optimal_count": float(np.mean(same)),
            "mean_gap_pct": float(np.mean(gaps)) if gaps else math.nan,
            "mean_count_gap": float(np.mean([p.count - o.count for p, o in zip(plans, opts) if p.found]))
            if any(reach) else math.nan}


def lexicographic_tally(plans, others, tol: float = 1e-6) -> dict[str, int]:
    """Per instance: is ``plans[k]`` better, equal or worse than ``others[k]`` (reaching B
    first, then fewer stations, then shorter by more than ``tol`` relative)? ``worse_count``
    of the worse ones lose on reach or stations, the rest on length at the same count."""
    out = {"better": 0, "equal": 0, "worse": 0, "worse_count": 0}

    def key(p):
        return (0, p.count, p.length) if p.found else (1, 0, 0.0)

    for p, o in zip(plans, others):
        kp, ko = key(p), key(o)
        if kp[:2] == ko[:2] and abs(kp[2] - ko[2]) <= tol * max(ko[2], 1.0):
            out["equal"] += 1
        elif kp < ko:
            out["better"] += 1
        else:
            out["worse"] += 1
            out["worse_count"] += int(kp[:2] != ko[:2])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-family", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--multistart", type=int, default=16,
                    help="starts of the multi-start greedy rows (0: no such rows)")
    ap.add_argument("--failure-per-family", type=int, default=25,
                    help="held-out instances per family flown with failures (0: no such table)")
    ap.add_argument("--failure-episodes", type=int, default=20, help="episodes per such instance")
    ap.add_argument("--model", default="pretrained")
    ap.add_argument("--temperature", type=float, default=None, metavar="T",
                    help="of the sampled rows (default: agents.solver.TEMPERATURE, per sampling)")
    ap.add_argument("--candidate-order", choices=("relaxed", "b"), default=None,
                    help="decode the agent with this candidate order (default: the model's own)")
    ap.add_argument("--name", default="generalist", help="results file stem under benchmarks/results/")
    a = ap.parse_args(argv)
    import agents
    from agents.solver import TEMPERATURE
    from agents.solver import solve_agent as _solve_agent

    if a.temperature is not None and not a.temperature > 0:
        ap.error("--temperature must be > 0")
    t_distinct = TEMPERATURE["distinct"] if a.temperature is None else a.temperature
    t_iid = TEMPERATURE["iid"] if a.temperature is None else a.temperature

    def solve_agent(inst, agent, **kw):
        if kw.get("samples"):
            kw["temperature"] = t_iid if kw.get("sampling") == "iid" else t_distinct
        return _solve_agent(inst, agent, **kw)

    from baselines.heuristics import beam_search, to_go_greedy, to_go_length_greedy
    from baselines.labels import solve
    from uavgbs.fly import fly, make_fly_runner
    from uavgbs.policies import AgentRunner
    from uavgbs_env.distribution import FAMILIES
    from uavgbs_env.loaders import contest_instance

    agent = agents.load(a.model)
    if a.candidate_order:
        agent = agent.with_candidate_order(a.candidate_order)
    agent_runner = AgentRunner(agent, "agent-net:" + a.model)  # the loaded network alone, in its candidate order
    lines = ["# The generalist, zero-shot", "", machine(), "",
             f"Command: `python benchmarks/bench_generalist.py --per-family {a.per_family} --episodes {a.episodes} "
             f"--samples {a.samples} --multistart {a.multistart} --failure-per-family {a.failure_per_family} "
             f"--failure-episodes {a.failure_episodes} --model {a.model}"
             + ("" if a.temperature is None else f" --temperature {a.temperature:g}")
             + ("" if a.candidate_order is None else f" --candidate-order {a.candidate_order}") + f" --name {a.name}`",
             f"Candidate order: {agent.candidate_order}", "",
             "## Failures off (held-out instances, never trained on)", "",
             "| family | instances | policy | reach B | optimal count | mean count gap | mean length gap at optimal count | mean s |",
             "|---|---|---|---|---|---|---|---|"]
    results: dict = {"families": {}, "contest": {}, "failures": {}}
    for fam in FAMILIES:
        t0 = time.perf_counter()
        insts = held_out(fam, a.per_family)
        opts = [solve(i) for i in insts]
        rows = {}
        plans_of = {}
        multi = f"agent, multi-start greedy ({a.multistart} starts)"
        distinct = f"agent, best of {a.samples} distinct samples (without replacement; the default), T = {t_distinct:g}"
        iid = f"agent, best of {a.samples} iid samples, T = {t_iid:g}"
        methods = [("agent (greedy decoding)", lambda i: solve_agent(i, agent)),
                   (distinct, lambda i: solve_agent(i, agent, samples=a.samples)),
                   (iid, lambda i: solve_agent(i, agent, samples=a.samples, sampling="iid"))]
        if a.multistart:
            methods.append((multi, lambda i: solve_agent(i, agent, multistart=a.multistart)))
        methods += [("to_go_greedy (the bound alone)", to_go_greedy),
                    ("to_go_length_greedy (the bound and the length relaxation alone)", to_go_length_greedy),
                    ("beam16", lambda i: beam_search(i, 16))]
        for name, fn in methods:
            ts = time.perf_counter()
            plans = [fn(i) for i in insts]
            plans_of[name] = plans
            sc = score(plans, opts)
            sc["seconds"] = (time.perf_counter() - ts) / len(insts)
            rows[name] = sc
            lines.append(f"| {fam} | {len(insts)} | {name} | {100 * sc['reach']:.1f} % | {100 * sc['optimal_count']:.1f} % "
                         f"| {sc['mean_count_gap']:+.3f} | {sc['mean_gap_pct']:.3f} % | {sc['seconds']:.3f} |")
            print(lines[-1], flush=True)
        tallies = {}
        for key, label in ((distinct, f"best of {a.samples} distinct samples"),
                           (iid, f"best of {a.samples} iid samples"),
                           (multi, f"multi-start greedy ({a.multistart})")):
            if key not in plans_of:
                continue
            wins = tallies[label] = lexicographic_tally(plans_of[key], plans_of["beam16"])
            lines.append(f"| {fam} | {len(insts)} | {label} vs beam16, per instance "
                         f"(count, then length) | better {wins['better']}, equal {wins['equal']}, worse {wins['worse']} "
                         f"({wins['worse_count']} on the count) "
                         f"| | | | |")
            print(lines[-1], flush=True)
        results["families"][fam] = {"instances": len(insts), "rows": rows, "vs_beam16": tallies,
                                    "seconds": time.perf_counter() - t0}
    lines += ["", "## Contest datasets (failures off)", "", "| dataset | optimum | agent (greedy) | agent, best of "
              f"{a.samples} distinct | agent, best of {a.samples} iid | agent, multi-start ({a.multistart}) "
              "| to_go_greedy | to_go_length_greedy | beam16 |",
              "|---|---|---|---|---|---|---|---|---|"]
    contest = {1: contest_instance(1), 2: contest_instance(2)}
    for ds, inst in contest.items():
        opt = solve(inst)
        cells = [f"{opt.count} st {opt.length:,.0f} m"]
        for plan in (solve_agent(inst, agent), solve_agent(inst, agent, samples=a.samples),
                     solve_agent(inst, agent, samples=a.samples, sampling="iid"),
                     solve_agent(inst, agent, multistart=a.multistart) if a.multistart else None, to_go_greedy(inst),
                     to_go_length_greedy(inst), beam_search(inst, 16)):
            if plan is None:
                cells.append("-")
                continue
            cells.append(f"{plan.count} st {plan.length:,.0f} m ({100 * (plan.length / opt.length - 1):+.2f} %)"
                         if plan.found else "does not reach B")
        lines.append(f"| {ds} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
        results["contest"][ds] = cells
    if a.episodes > 0:
        lines += ["", f"## Failures on: {a.episodes} closed-loop episodes, common random numbers (seed 0)", "",
                  "| dataset | policy | success rate (Wilson 95 %) | mean length of successes | mean stations |",
                  "|---|---|---|---|---|"]
        for ds, inst in contest.items():
            p1 = solve(inst, p_min=1.0)
            specs = [("agent-net:" + a.model, None), ("route:" + " ".join(map(str, p1.route)), "best fixed route, P = 1"),
                     (f"adaptive:{p1.count}", None), ("to_go_greedy", "to_go_greedy re-planning"),
                     ("to_go_length_greedy", "to_go_length_greedy re-planning"),
                     ("robust_length_greedy", "robust_length_greedy (the failure-aware heuristic; the features alone)"),
                     ("beam16", "beam16 re-planning")]
            for spec, label in specs:
                runner = agent_runner if spec == "agent-net:" + a.model else make_fly_runner(spec, inst, 600.0)
                r = fly(inst, runner, a.episodes, seed=0)
                ml = f"{r['mean_length']:,.0f} m" if r["mean_length"] is not None else "-"
                ms = f"{r['mean_stations']:.2f}" if r["mean_stations"] is not None else "-"
                lines.append(f"| {ds} | {label or spec} | {r['success_rate']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}] "
                             f"| {ml} | {ms} |")
                print(lines[-1], flush=True)
                results["failures"].setdefault(ds, []).append({"policy": label or spec, **r})
    if a.failure_per_family > 0:
        lines += ["", f"## Failures on, held-out instances: {a.failure_per_family} per family x {a.failure_episodes} "
                  "episodes (common random numbers, seed 0)", "",
                  "| family | policy | success rate (pooled episodes) | instances with every episode at B "
                  "| mean length of successes / &#124;AB&#124; |", "|---|---|---|---|---|"]
        for fam, rows in failure_held_out(agent_runner, a.failure_per_family, a.failure_episodes).items():
            for r in rows:
                lines.append(f"| {fam} | {r['policy']} | {r['success_rate']:.3f} | {r['all_success']} of {r['instances']} "
                             f"| {r['mean_length_ratio']:.4f} |")
                print(lines[-1], flush=True)
            results.setdefault("failures_held_out", {})[fam] = rows
    lines += ["", f"load average at the end: {os.getloadavg()[0]:.2f}"]
    (RESULTS / f"{a.name}.md").write_text("\n".join(lines) + "\n")
    (RESULTS / f"{a.name}.json").write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
