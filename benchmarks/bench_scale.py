"""Scale: the label solver and the env on density-preserving networks up to 10^5 stations.

    python benchmarks/bench_scale.py [--sizes 1000,3000,10000,30000,100000] [--skip-env] [--no-write]

Instances: ``generate(N, seed=0, density="contest")`` (the box grows with N, dataset 1's
station density, ``ds1`` parameters). Every case runs in its own subprocess, so the peak
resident memory reported (``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of that process)
is the case's own: Python, NumPy and the instance included. Times are wall clock:
``build`` = drawing the instance plus the sparse leg graph (k-d trees) and its hop
bound; ``solve`` = ``baselines.labels.solve`` after that (the build is outside it);
``total`` = both. The env case: ``UAVGBSEnv`` construction + ``reset`` + 1 000 steps of
uniformly random candidates (compact observation; resets when an episode ends), and
the same with the ``full`` observation (``nodes``: O(n) per step).

Targets (issue 16): 10^4 stations < 5 s and < 1 GB; 10^5 < 60 s and < 4 GB; p_min 0.8
(exact model) at 10^4 < 60 s; env reset + 1 000 steps at 10^5 < 60 s.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import md_table, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def case_labels(n: int, p_min: float | None, model: str) -> dict:
    from baselines.labels import solve
    from uavgbs_env.generator import generate

    t0 = time.perf_counter()
    inst = generate(n, seed=0, density="contest")
    g = inst.rules.graph
    g.hop_bounds()
    t1 = time.perf_counter()
    plan = solve(inst, p_min=p_min, prob_model=model, time_limit=600)
    t2 = time.perf_counter()
    return dict(n=n, legs=g.n_legs, degree=g.n_legs / inst.n, build_s=t1 - t0, solve_s=t2 - t1, total_s=t2 - t0,
                status=plan.status, count=plan.count, length=plan.length, p_exact=plan.success_probability,
                labels=plan.stats.get("labels"), rss_mib=_rss_mib())


def case_env(n: int, steps: int, observation: str) -> dict:
    import numpy as np

    from uavgbs_env.env import UAVGBSEnv
    from uavgbs_env.generator import generate

    t0 = time.perf_counter()
    inst = generate(n, seed=0, density="contest")
    env = UAVGBSEnv(inst, observation=observation)
    obs, _ = env.reset(seed=0)
    t1 = time.perf_counter()
    rng = np.random.default_rng(0)
    episodes = successes = 0
    for _ in range(steps):
        k = int(obs["candidate_mask"].sum())
        a = int(obs["candidates"][rng.integers(k)])
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            episodes += 1
            successes += bool(info["is_success"])
            obs, _ = env.reset()
    t2 = time.perf_counter()
    return dict(n=n, observation=observation, steps=steps, init_reset_s=t1 - t0, steps_s=t2 - t1, total_s=t2 - t0,
                episodes=episodes, successes=successes, rss_mib=_rss_mib())


def run_sub(kind: str, *args) -> dict:
    code = (f"import json, sys; sys.path.insert(0, {str(ROOT)!r}); sys.path.insert(0, {str(ROOT / 'benchmarks')!r}); "
            f"import bench_scale as b; print(json.dumps(b.case_{kind}(*{args!r})))")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    load = os.getloadavg()[0]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    if out.returncode != 0:
        return dict(error=(out.stderr.strip().splitlines() or ["?"])[-1], load=load)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["load"] = load
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,3000,10000,30000,100000")
    ap.add_argument("--chance", type=int, default=10000, help="size of the p_min 0.8 cases (0: skip)")
    ap.add_argument("--env-size", type=int, default=100000)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--skip-env", action="store_true")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    sizes = [int(x) for x in args.sizes.split(",") if x]
    rows = []
    for n in sizes:
        r = run_sub("labels", n, None, "exact")
        print("labels", n, r, flush=True)
        rows.append(("-", r))
    if args.chance:
        for model in ("exact", "paper"):
            r = run_sub("labels", args.chance, 0.8, model)
            print("labels p0.8", model, r, flush=True)
            rows.append((f"0.8 {model}", r))
    erows = []
    if not args.skip_env:
        for obs in ("compact", "full"):
            r = run_sub("env", args.env_size, args.steps, obs)
            print("env", obs, r, flush=True)
            erows.append(r)
    head = ["stations", "p_min", "legs", "legs/node", "build s", "solve s", "total s", "peak RSS MiB", "status",
            "count", "length m", "P exact", "labels", "load"]
    table = []
    for p, r in rows:
        if "error" in r:
            table.append([r.get("n", "?"), p, "error: " + r["error"]] + [""] * (len(head) - 3))
            continue
        table.append([r["n"], p, r["legs"], round(r["degree"], 1), r["build_s"], r["solve_s"], r["total_s"],
                      round(r["rss_mib"]), r["status"], r["count"], r["length"], r["p_exact"], r["labels"],
                      round(r["load"], 2)])
    body = md_table(head, table)
    if erows:
        ehead = ["stations", "observation", "steps", "init + reset s", "steps s", "total s", "episodes",
                 "successes", "peak RSS MiB", "load"]
        body += "\n\nEnv (`UAVGBSEnv`, random candidate actions):\n\n" + md_table(ehead, [
            ["error: " + r["error"]] if "error" in r else
            [r["n"], r["observation"], r["steps"], r["init_reset_s"], r["steps_s"], r["total_s"], r["episodes"],
             r["successes"], round(r["rss_mib"]), round(r["load"], 2)] for r in erows])
    print(body)
    if not args.no_write:
        cmd = "python benchmarks/bench_scale.py " + " ".join(sys.argv[1:])
        path = write_result("scale", "Scale: label solver and env on density-preserving networks",
                            cmd.strip(), body + "\n\nEach case in its own subprocess; load = 1-minute load "
                            "average when the case started (2 cores shared with other jobs).")
        print("written", path)


if __name__ == "__main__":
    main()
