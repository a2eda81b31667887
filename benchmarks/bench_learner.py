"""The learner alone: PPO update samples/s of the candidate network, by candidate slots.

    python benchmarks/bench_learner.py [--dataset 1] [--samples 8192] [--threads 1 2]

Observations come from random feasible rollouts of the training env on a contest
dataset; one "sample" is one observation through ``evaluate_actions`` + backward + Adam
step in minibatches of 512 (what one PPO epoch does per sample). Rows: ``max_candidates``
64 and 16, with and without trimming each batch to its largest real candidate count.
Writes ``benchmarks/results/learner.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import RESULTS, machine  # noqa: E402


def collect(inst, k: int, samples: int, seed: int = 0) -> dict[str, np.ndarray]:
    from agents.envs import make_env

    env = make_env(instance=inst, max_candidates=k, seed=seed)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    keys = ("candidates", "candidate_mask", "candidate_features", "global")
    out: dict[str, list] = {key: [] for key in keys}
    acts = []
    while len(acts) < samples:
        m = env.action_masks()
        if not m.any():
            obs, _ = env.reset()
            continue
        a = int(rng.choice(np.flatnonzero(m)))
        for key in keys:
            out[key].append(np.asarray(obs[key]).copy())
        acts.append(a)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            obs, _ = env.reset()
    res = {key: np.stack(v) for key, v in out.items()}
    res["actions"] = np.asarray(acts)
    return res


def time_updates(data, env_spaces, trim: bool, threads: int, batch: int = 512, repeats: int = 2) -> float:
    import torch as th

    from agents.policy import CandidatePolicy

    th.set_num_threads(threads)
    obs_space, act_space = env_spaces
    pol = CandidatePolicy(obs_space, act_space, lambda _: 3e-4, trim_padding=trim)
    n = len(data["actions"])
    t = {k: th.as_tensor(v) for k, v in data.items()}
    # candidates-in-action: the random actions may fall outside the K kept; clamp to slot 0's node
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for s in range(0, n, batch):
            sl = slice(s, s + batch)
            obs = {k: t[k][sl] for k in ("candidates", "candidate_mask", "candidate_features", "global")}
            v, logp, ent = pol.evaluate_actions(obs, t["actions"][sl])
            loss = -(logp.mean()) + v.pow(2).mean() - 0.01 * ent.mean()
            pol.optimizer.zero_grad()
            loss.backward()
            pol.optimizer.step()
        best = min(best, time.perf_counter() - t0)
    return n / best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--samples", type=int, default=8192)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    a = ap.parse_args(argv)
    from agents.envs import make_env
    from uavgbs_env.loaders import contest_instance

    lines = ["# Learner throughput (PPO update samples/s)", "", machine(), "",
             f"Command: `python benchmarks/bench_learner.py --samples {a.samples}`", "",
             "| dataset | K | trim | mean real candidates | threads | samples/s |", "|---|---|---|---|---|---|"]
    for ds in a.dataset:
        inst = contest_instance(ds)
        for k in (64, 16):
            data = collect(inst, k, a.samples)
            env = make_env(instance=inst, max_candidates=k)
            spaces = (env.observation_space, env.action_space)
            real = float(data["candidate_mask"].sum(axis=1).mean())
            for trim in ((False, True) if k == 64 else (True,)):
                for th_n in a.threads:
                    sps = time_updates(data, spaces, trim, th_n)
                    row = f"| {ds} | {k} | {'yes' if trim else 'no'} | {real:.1f} | {th_n} | {sps:,.0f} |"
                    print(row, flush=True)
                    lines.append(row)
    import os

    lines += ["", f"load average after: {os.getloadavg()[0]:.2f}"]
    (RESULTS / "learner.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
