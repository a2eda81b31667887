"""PPO agent benchmarks: time-to-gap on the contest data, closed-loop under failures, zero-shot transfer.

Three steps (each writes into ``--runs``, default ``runs/bench_ppo``; ``report`` reads them all
and writes ``benchmarks/results/ppo.md``):

    python benchmarks/bench_ppo.py train --dataset 1 --mode ppo --minutes 30   # pure PPO
    python benchmarks/bench_ppo.py train --dataset 1 --mode bc  --minutes 10   # BC from beam search, then PPO
    python benchmarks/bench_ppo.py generator --minutes 20                      # --generator training
    python benchmarks/bench_ppo.py report --episodes 500 --held-out 100
    python benchmarks/bench_ppo.py sample --dataset 2 --model runs/bench_ppo/ds2_ppo   # best of 128 samples

``train`` runs :func:`agents.training.train` with failures off and a wall-clock limit, evaluating
the deterministic route every ``--eval-freq`` steps (gap to the exact optimum); time-to-gap is
read from that ``eval.csv`` (wall seconds *and* CPU seconds of the process: the machine is
shared, so wall time depends on the load, which is recorded). ``report`` also flies the best
models under failures (``--episodes`` episodes, common random numbers) against the exact
open-loop plans, and evaluates the generator-trained policy zero-shot on ``--held-out``
generated instances and on both contest datasets, against greedy and beam search.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import RESULTS, machine  # noqa: E402

THRESHOLDS = (10.0, 5.0, 2.0, 1.0, 0.1)
HELD_OUT = 20_000  # seeds of the zero-shot test instances (training eval uses 10 000+, training the env's rng)


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


# -- train -----------------------------------------------------------------------------------------
def cmd_train(a) -> None:
    from agents.config import TrainConfig
    from agents.training import train
    from uavgbs_env.loaders import data_dir

    out = Path(a.runs) / f"ds{a.dataset}_{a.mode}"
    cfg = TrainConfig(instance=str(data_dir() / f"contest2019_dataset{a.dataset}.csv"), preset=f"ds{a.dataset}",
                      timesteps=a.timesteps, time_limit=a.minutes * 60, eval_freq=a.eval_freq, out=str(out),
                      seed=a.seed, progress=False, bc="beam" if a.mode == "bc" else "none")
    load0 = _load()
    summary = train(cfg)
    meta = {"load_start": load0, "load_end": _load(), "minutes": a.minutes, "mode": a.mode, "dataset": a.dataset,
            "machine": machine(), "command": " ".join(sys.argv)}
    (out / "bench.json").write_text(json.dumps(meta, indent=1))
    print(json.dumps({k: summary.get(k) for k in ("timesteps", "wall_seconds", "cpu_seconds")}))


def cmd_generator(a) -> None:
    from agents.config import TrainConfig
    from agents.training import train

    out = Path(a.runs) / "generator"
    cfg = TrainConfig(generator=True, generator_stations=a.stations, timesteps=a.timesteps,
                      time_limit=a.minutes * 60, eval_freq=a.eval_freq, out=str(out), seed=a.seed, progress=False,
                      eval_instances=8)
    load0 = _load()
    summary = train(cfg)
    (out / "bench.json").write_text(json.dumps({"load_start": load0, "load_end": _load(), "minutes": a.minutes,
                                                "machine": machine(), "command": " ".join(sys.argv)}, indent=1))
    print(json.dumps({k: summary.get(k) for k in ("timesteps", "wall_seconds", "cpu_seconds")}))


# -- report ----------------------------------------------------------------------------------------
def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _num(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def time_to_gap(run: Path) -> dict:
    rows = _rows(run / "eval.csv")
    out = {}
    for th in ("count",) + THRESHOLDS:
        hit = None
        for r in rows:
            cg, lg = _num(r["mean_count_gap"]), _num(r["mean_length_gap"])
            ok = cg == 0 if th == "count" else (cg == 0 and lg <= th)
            if ok:
                hit = {"timesteps": int(r["timesteps"]), "wall": _num(r["wall_seconds"]),
                       "cpu": _num(r.get("cpu_seconds"))}
                break
        out[th] = hit
    last = rows[-1]
    out["final"] = {"timesteps": int(last["timesteps"]), "wall": _num(last["wall_seconds"]),
                    "cpu": _num(last.get("cpu_seconds")), "count": last["count"], "length": _num(last["length"]),
                    "count_gap": _num(last["mean_count_gap"]), "length_gap": _num(last["mean_length_gap"])}
    state = json.loads((run / "state.json").read_text())
    be = state.get("best_eval") or {}
    out["best"] = {"timesteps": be.get("timesteps"), "count": be.get("count"), "length": be.get("length"),
                   "count_gap": be.get("mean_count_gap"), "length_gap": be.get("mean_length_gap"),
                   "route": be.get("route")}
    out["bc"] = state.get("bc")
    return out


def _fmt_hit(h) -> str:
    if not h:
        return "not reached"
    return f"{h['timesteps']:,} steps / {h['wall']:.0f} s wall / {h['cpu']:.0f} s CPU"


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def cmd_report(a) -> None:
    import agents as agents_pkg
    from agents.evaluate import evaluate
    from baselines.heuristics import beam_search, greedy
    from baselines.labels import solve
    from uavgbs_env.generator import GeneratorConfig, generate
    from uavgbs_env.loaders import contest_instance

    runs = Path(a.runs)
    L = ["# PPO agent benchmarks", "",
         f"Machine: {machine()}. No GPU. The machine was shared with other jobs during every run: "
         "wall times depend on the load (recorded per run); CPU seconds of the training process are given too.",
         "", f"Reproduce: see `benchmarks/bench_ppo.py` (its docstring lists the commands). Report written "
         f"{time.strftime('%Y-%m-%d %H:%M')} by `{' '.join(sys.argv)}`.", ""]
    data: dict = {"machine": machine()}
    # 1. time-to-gap, failures off
    L += ["## Contest datasets, failures off: time to gap", "",
          "Gap of the deterministic route (greedy decoding of the policy) to the exact lexicographic optimum "
          "(label solver), evaluated every few thousand steps during training. *count gap* = stations - optimum's; "
          "*length gap* = 100 (L / L_opt - 1) % at equal count. Target of issue 5: count gap 0 and length gap <= 1 % "
          "on both datasets (greedy: 7.1 % / 2.1 %).", "",
          "| run | minutes (limit) | load start / end | steps done | optimal count at | <= 5 % at | <= 2 % at | "
          "<= 1 % at | <= 0.1 % at | final route | best route (saved model) |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    tt = {}
    for ds in (1, 2):
        opt = solve(contest_instance(ds))
        g = greedy(contest_instance(ds))
        for mode in ("ppo", "bc"):
            run = runs / f"ds{ds}_{mode}"
            if not (run / "eval.csv").exists():
                continue
            meta = json.loads((run / "bench.json").read_text()) if (run / "bench.json").exists() else {}
            t = time_to_gap(run)
            tt[f"ds{ds}_{mode}"] = {**t, "meta": meta}
            fin, best = t["final"], t["best"]
            L.append(f"| ds{ds} {'PPO' if mode == 'ppo' else 'BC(beam) + PPO'} | {meta.get('minutes', '-')} | "
                     f"{meta.get('load_start', '-')} / {meta.get('load_end', '-')} | {fin['timesteps']:,} | "
                     f"{_fmt_hit(t['count'])} | {_fmt_hit(t[5.0])} | {_fmt_hit(t[2.0])} | {_fmt_hit(t[1.0])} | "
                     f"{_fmt_hit(t[0.1])} | {fin['count']} st, {_f(fin['length'], '{:,.1f}')} m, "
                     f"gap {_f(fin['length_gap'])} % | {best['count']} st, {_f(best['length'], '{:,.1f}')} m, "
                     f"gap {_f(best['length_gap'])} % |")
        L.append(f"| ds{ds} reference | | | | optimum {opt.count} st, {opt.length:,.2f} m | greedy {g.count} st, "
                 f"{100 * (g.length / opt.length - 1):.2f} % | | | | | |")
    L += ["", "Learning curves (gap vs steps) are in each run's `eval.csv`; `uavgbs evaluate --model RUN` draws them.",
          ""]
    data["time_to_gap"] = tt
    # 2. failures on: best models closed loop vs exact plans
    L += ["## Contest datasets, failures on: the agent closed loop vs the exact plans", "",
          f"{a.episodes} episodes per policy and plan, the same failure draws for all (common random numbers). "
          "The agent was trained with failures off and flies closed loop (its observation shows the residual "
          "error after a failed correction). Exact plans are fixed routes (open loop); the adaptive rows are "
          "the exact closed-loop optimum per station budget K (`baselines.adaptive`). Success rate with 95 % "
          "Wilson interval; mean length and stations over the successful episodes.", ""]
    data["failures"] = {}
    for ds in (1, 2):
        inst = contest_instance(ds)
        for mode in ("bc", "ppo"):
            run = runs / f"ds{ds}_{mode}"
            if (run / "best_model.zip").exists():
                break
        else:
            continue
        agent = agents_pkg.load(run / "best_model.zip", name=f"agent ({'BC+PPO' if mode == 'bc' else 'PPO'})")
        agents = [agent]
        other = runs / f"ds{ds}_ppo"
        if mode == "bc" and (other / "best_model.zip").exists():
            agents.append(agents_pkg.load(other / "best_model.zip", name="agent (PPO)"))
        gen = runs / "generator"
        if (gen / "best_model.zip").exists():
            agents.append(agents_pkg.load(gen / "best_model.zip", name="agent (generator, zero-shot)"))
        rep = evaluate(agents, [inst], runs / f"report_ds{ds}", episodes=a.episodes, seed=0, train_dir=run,
                       adaptive_budgets=3, log=lambda *x: None)
        rows = rep["instances"][0]["rows"]
        data["failures"][f"ds{ds}"] = rows
        L += [f"### ds{ds}", "", "| policy / plan | kind | nominal route | success rate [95 % CI] | exact P "
              "| mean length m | mean stations |", "|---|---|---|---|---|---|---|"]
        for x in rows:
            fs = x.get("failures")
            if not fs:
                continue
            nom = (f"{x['count']} st, {x['length']:,.1f} m" if x.get("feasible") and x.get("count") is not None
                   else ("random" if x["name"] == "random" else "does not reach B"))
            L.append(f"| {x['name']} | {x['kind']} | {nom} | {fs['success_rate']:.3f} [{fs['ci_low']:.3f}, "
                     f"{fs['ci_high']:.3f}] | {_f(x.get('success_probability'), '{:.4f}')} | "
                     f"{_f(fs['mean_length'], '{:,.1f}')} | {_f(fs['mean_count'])} |")
        L += ["", f"Full report with figures: `{runs / f'report_ds{ds}' / 'report.md'}` (not committed).", ""]
    # 3. zero-shot
    gen = runs / "generator"
    if (gen / "best_model.zip").exists():
        agent = agents_pkg.load(gen / "best_model.zip", name="agent")
        meta = json.loads((gen / "bench.json").read_text()) if (gen / "bench.json").exists() else {}
        state = json.loads((gen / "state.json").read_text())
        cfg = state["config"]
        gcfg = GeneratorConfig(n_stations=cfg["generator_stations"])
        from baselines.labels import is_feasible
        t0 = time.perf_counter()
        insts = [generate(config=gcfg, seed=HELD_OUT + k, require_feasible=is_feasible) for k in range(a.held_out)]
        from agents.rollout import run_agent

        res = {"agent": [], "greedy": [], "beam16": [], "slack_greedy": []}
        from baselines.heuristics import slack_greedy
        for inst in insts:
            opt = solve(inst)
            ep = run_agent(agent, inst)
            for name, (ok, c, length) in (("agent", (ep.success, ep.count, ep.length)),
                                     ("greedy", _plan(greedy(inst))), ("slack_greedy", _plan(slack_greedy(inst))),
                                     ("beam16", _plan(beam_search(inst, 16)))):
                res[name].append((ok, c - opt.count if ok else None,
                                  100 * (length / opt.length - 1) if ok and c == opt.count else None))
        L += ["## Zero-shot: a policy trained with `--generator`", "",
              f"Trained for {meta.get('minutes', '-')} min ({state['timesteps']:,} steps, load "
              f"{meta.get('load_start', '-')} / {meta.get('load_end', '-')}) on a fresh {cfg['generator_stations']}-"
              f"station instance every episode; evaluated (deterministic route, failures off) on {len(insts)} "
              f"held-out generated instances (seeds {HELD_OUT}..., redrawn until a route exists) and on both "
              "contest datasets, which it never saw.", "",
              "| policy | instances | reaches B | optimal count | mean count gap (when reached) | "
              "mean length gap % (at optimal count) |", "|---|---|---|---|---|---|"]
        zs = {}
        for name, r in res.items():
            ok = [x for x in r if x[0]]
            cg = [x[1] for x in ok]
            lg = [x[2] for x in ok if x[2] is not None]
            zs[name] = {"reach": len(ok) / len(r), "optimal_count": sum(1 for c in cg if c == 0) / len(r),
                        "mean_count_gap": float(np.mean(cg)) if cg else math.nan,
                        "mean_length_gap": float(np.mean(lg)) if lg else math.nan}
            z = zs[name]
            L.append(f"| {name} | {len(r)} | {z['reach']:.2f} | {z['optimal_count']:.2f} | {_f(z['mean_count_gap'])} "
                     f"| {_f(z['mean_length_gap'])} |")
        L += ["", "| contest dataset | agent (zero-shot) | greedy | beam16 | optimum |", "|---|---|---|---|---|"]
        for ds in (1, 2):
            inst = contest_instance(ds)
            opt = solve(inst)
            ep = run_agent(agent, inst)
            cells = []
            for ok, c, length in ((ep.success, ep.count, ep.length), _plan(greedy(inst)), _plan(beam_search(inst, 16))):
                cells.append(f"{c} st, {length:,.1f} m ({100 * (length / opt.length - 1):+.2f} %)" if ok and c == opt.count
                             else (f"{c} st, {length:,.1f} m" if ok else "does not reach B"))
            L.append(f"| ds{ds} | {' | '.join(cells)} | {opt.count} st, {opt.length:,.1f} m |")
            zs[f"ds{ds}"] = cells
        L += ["", f"(zero-shot evaluation took {time.perf_counter() - t0:.0f} s)", ""]
        data["zero_shot"] = zs
    (RESULTS / "ppo.md").write_text("\n".join(L) + "\n")
    (Path(a.runs) / "bench_report.json").write_text(json.dumps(data, indent=1, default=str))
    print("\n".join(L))


def _plan(p):
    return (p.found, p.count, p.length)


# -- sample ----------------------------------------------------------------------------------------
def cmd_sample(a) -> None:
    """Best of ``--samples`` stochastic rollouts of a saved model (failures off): does sampling
    from the policy find a better route than its greedy decoding?"""
    from collections import Counter

    import agents as agents_pkg
    from agents.envs import eval_env
    from agents.rollout import run_agent
    from baselines.labels import solve
    from uavgbs_env.loaders import contest_instance

    inst = contest_instance(a.dataset)
    opt = solve(inst)
    agent = agents_pkg.load(a.model)
    env = eval_env(inst, failures=False)
    t0 = time.perf_counter()
    greedy_ep = run_agent(agent, inst, env=env)
    routes: Counter = Counter()
    best = None
    for s in range(a.samples):
        ep = run_agent(agent, inst, env=env, deterministic=False, seed=s)
        if ep.success:
            routes[tuple(ep.route)] += 1
            if best is None or (ep.count, ep.length) < (best.count, best.length):
                best = ep
    gap = lambda ep: (f"{ep.count} st, {ep.length:,.1f} m"  # noqa: E731
                      + (f", +{100 * (ep.length / opt.length - 1):.2f} %" if ep.count == opt.count else ""))
    print(f"ds{a.dataset}: optimum {opt.count} st, {opt.length:,.1f} m; model {a.model}")
    print(f"  greedy decoding: {gap(greedy_ep) if greedy_ep.success else 'does not reach B'}")
    print(f"  {a.samples} samples: {sum(routes.values())} reach B, {len(routes)} distinct routes, "
          f"best {gap(best) if best else '-'} ({time.perf_counter() - t0:.1f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(ROOT / "runs" / "bench_ppo"))
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--dataset", type=int, choices=(1, 2), required=True)
    t.add_argument("--mode", choices=("ppo", "bc"), default="ppo")
    t.add_argument("--minutes", type=float, default=30.0)
    t.add_argument("--timesteps", type=int, default=5_000_000)
    t.add_argument("--eval-freq", type=int, default=8192)
    t.add_argument("--seed", type=int, default=0)
    g = sub.add_parser("generator")
    g.add_argument("--minutes", type=float, default=30.0)
    g.add_argument("--stations", type=int, default=200)
    g.add_argument("--timesteps", type=int, default=5_000_000)
    g.add_argument("--eval-freq", type=int, default=16384)
    g.add_argument("--seed", type=int, default=0)
    r = sub.add_parser("report")
    r.add_argument("--episodes", type=int, default=500)
    r.add_argument("--held-out", type=int, default=100)
    sp = sub.add_parser("sample", help="best of N stochastic rollouts of a saved model")
    sp.add_argument("--dataset", type=int, choices=(1, 2), required=True)
    sp.add_argument("--model", required=True, help="run folder or .zip")
    sp.add_argument("--samples", type=int, default=128)
    a = ap.parse_args()
    {"train": cmd_train, "generator": cmd_generator, "report": cmd_report, "sample": cmd_sample}[a.cmd](a)


if __name__ == "__main__":
    main()
