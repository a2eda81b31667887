"""train.py's learner speed: env steps/s at its defaults against the previous defaults in the
same run, time to <= 1 % on each contest dataset, and where the time goes.

    python benchmarks/bench_training_speed.py [--datasets 1 2] [--steps 163840 327680] [--baseline-steps 32768]
        [--threads 1 2] [--busy] [--variant n_epochs=2,batch_size=2048 ...] [--seeds 0 1] [--name NAME]

Rows: the current defaults (native batched env, 128 envs x 32 steps, K = 16 with padding
trimmed, 4 epochs, batch 1024, no stations-to-go columns as train.py on one ``--instance``) with each ``--threads`` count (``train.py``'s default, auto,
takes the idle cores: 2 on an idle 2-core machine), and the previous ones (16 DummyVecEnv
envs x 256 steps, K = 64, 10 epochs, batch 512, 1 thread) on dataset 1 (throughput only,
``--baseline-steps``). ``--busy`` adds dataset 1 rows with 1 and 2 threads while another
process keeps one core busy (why auto looks at the load). ``--variant K=V,...`` (repeatable)
adds rows for the defaults with those ``TrainConfig`` fields changed (the tuning evidence:
throughput and time to <= 1 % side by side); ``--seeds`` repeats every current-defaults and
variant row per seed (time to a gap varies with the seed more than throughput does).
Time to <= 1 % is read from ``eval.csv`` (wall and CPU seconds of the process). The split
comes from cProfile of a short run at the defaults. Writes
``benchmarks/results/NAME.md`` (``training_speed`` by default).
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import RESULTS, machine  # noqa: E402


def run(dataset: int, steps: int, out: Path, eval_freq: int, **kw) -> dict:
    from agents.config import TrainConfig
    from agents.training import train
    from uavgbs_env.loaders import data_dir

    kw.setdefault("to_go_features", False)  # train.py's default for one --instance trained from scratch
    cfg = TrainConfig(instance=str(data_dir() / f"contest2019_dataset{dataset}.csv"), preset=f"ds{dataset}",
                      timesteps=steps, eval_freq=eval_freq, out=str(out), progress=False, **kw)
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    st = train(cfg, log=lambda *a: None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    hit = None
    with open(out / "eval.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            if row["mean_count_gap"] not in ("", "nan") and float(row["mean_count_gap"]) == 0 and \
                    row["mean_length_gap"] not in ("", "nan") and float(row["mean_length_gap"]) <= 1.0:
                hit = row
                break
    last = st.get("last_eval") or {}
    return {"steps": st["timesteps"], "wall": wall, "cpu": cpu, "sps": st["timesteps"] / wall,
            "sps_cpu": st["timesteps"] / cpu, "hit": hit, "load": (load0, os.getloadavg()[0]),
            "final_count_gap": last.get("mean_count_gap"), "final_length_gap": last.get("mean_length_gap")}


def profile_split(dataset: int, steps: int, out: Path) -> dict[str, float]:
    prof = cProfile.Profile()
    prof.enable()
    run(dataset, steps, out, eval_freq=10**9, threads=1)
    prof.disable()
    st = pstats.Stats(prof)
    total = max(v[3] for v in st.stats.values())  # cumulative time of the outermost call

    def cum(pred) -> float:
        return max((v[3] for k, v in st.stats.items() if pred(k)), default=0.0)

    train_t = cum(lambda k: k[2] == "train" and k[0].endswith("ppo_mask.py"))
    rollout = cum(lambda k: k[2] == "collect_rollouts")
    env = cum(lambda k: k[2] == "step_wait" and k[0].endswith("vec.py"))
    return {"total": total, "update": train_t, "rollout": rollout, "env": env}


def parse_variant(text: str, ap: argparse.ArgumentParser) -> tuple[str, dict]:
    """``"n_epochs=2,batch_size=2048"`` -> (its text, the TrainConfig fields); a field that
    TrainConfig lacks, or a value of the wrong type, is a one-line usage error."""
    from dataclasses import fields

    from agents.config import TrainConfig

    types = {f.name: type(getattr(TrainConfig(), f.name)) for f in fields(TrainConfig)}
    kw: dict = {}
    for item in text.split(","):
        key, eq, val = item.partition("=")
        key = key.strip()
        if not eq or key not in types or key in ("instance", "preset", "out", "timesteps", "threads", "seed"):
            ap.error(f"--variant {text!r}: {key!r} is not a TrainConfig field this benchmark can change")
        t = float if types[key] is type(None) else types[key]  # optional numbers (ent_coef_end, time_limit)
        try:
            kw[key] = (val.strip().lower() in ("1", "true", "yes")) if t is bool else t(val.strip())
        except ValueError:
            ap.error(f"--variant {text!r}: {key}={val!r} is not a {t.__name__}")
    return text.replace(",", ", "), kw


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--datasets", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, nargs="+", default=[163840, 327680])
    ap.add_argument("--baseline-steps", type=int, default=32768)
    ap.add_argument("--eval-freq", type=int, default=8192)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--busy", action="store_true", help="also run dataset 1 beside a busy-loop process")
    ap.add_argument("--variant", action="append", default=[], metavar="K=V,...",
                    help="extra rows: the defaults with these TrainConfig fields changed")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--name", default="training_speed", help="results file name (benchmarks/results/NAME.md)")
    a = ap.parse_args(argv)
    variants = [parse_variant(v, ap) for v in a.variant]
    seeds_arg = f" --seeds {' '.join(map(str, a.seeds))}" if a.seeds != [0] else ""
    variant_arg = "".join(f" --variant {v}" for v in a.variant)
    lines = ["# train.py learner speed", "", machine(), "",
             f"Command: `python benchmarks/bench_training_speed.py --datasets {' '.join(map(str, a.datasets))} "
             f"--steps {' '.join(map(str, a.steps))} --baseline-steps {a.baseline_steps} "
             f"--threads {' '.join(map(str, a.threads))}{' --busy' if a.busy else ''}{variant_arg}{seeds_arg}"
             f"{f' --name {a.name}' if a.name != 'training_speed' else ''}`", "",
             "| run | dataset | steps | wall s | env steps/s (wall) | env steps/s (CPU) | first <= 1 % (steps, wall s, CPU s) | final gaps (count, length %) | load start -> end |",
             "|---|---|---|---|---|---|---|---|---|"]
    tmp = Path(tempfile.mkdtemp(prefix="bench_speed_"))

    def row(name, ds, r):
        h = r["hit"]
        hit = f"{int(h['timesteps']):,}, {float(h['wall_seconds']):.0f}, {float(h['cpu_seconds']):.0f}" if h else "not reached"
        cg, lg = r["final_count_gap"], r["final_length_gap"]
        lines.append(f"| {name} | {ds} | {r['steps']:,} | {r['wall']:.0f} | {r['sps']:,.0f} | {r['sps_cpu']:,.0f} | {hit} "
                     f"| {cg if cg is not None else '-'}, {f'{lg:.2f}' if isinstance(lg, float) else '-'} "
                     f"| {r['load'][0]:.2f} -> {r['load'][1]:.2f} |")
        print(lines[-1], flush=True)

    base = run(1, a.baseline_steps, tmp / "base", eval_freq=10**9, vec="dummy", n_envs=16, n_steps=256,
               max_candidates=64, n_epochs=10, batch_size=512, threads=1)
    row("previous defaults (DummyVecEnv x16, K=64, 10 epochs, 1 thread)", 1, base)
    cur = {}
    for n_th in a.threads:
        for ds, steps in zip(a.datasets, a.steps):
            for seed in a.seeds:
                r = run(ds, steps, tmp / f"ds{ds}-{n_th}-{seed}", eval_freq=a.eval_freq, threads=n_th, seed=seed)
                cur.setdefault((ds, n_th), r)
                row(f"current defaults, {n_th} torch thread{'s' if n_th > 1 else ''}"
                    f"{f', seed {seed}' if len(a.seeds) > 1 else ''}", ds, r)
            for k, (text, kw) in enumerate(variants):
                for seed in a.seeds:
                    r = run(ds, steps, tmp / f"ds{ds}-{n_th}-v{k}-{seed}", eval_freq=a.eval_freq, threads=n_th,
                            seed=seed, **kw)
                    row(f"defaults with {text}, {n_th} torch thread{'s' if n_th > 1 else ''}"
                        f"{f', seed {seed}' if len(a.seeds) > 1 else ''}", ds, r)
    if a.busy:
        import subprocess

        for n_th in (1, 2):
            hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            try:
                r = run(1, a.steps[0], tmp / f"busy-{n_th}", eval_freq=a.eval_freq, threads=n_th)
            finally:
                hog.kill()
                hog.wait()
            row(f"current defaults, {n_th} torch thread{'s' if n_th > 1 else ''}, one core kept busy", 1, r)
    lines.append("")
    for (ds, n_th), r in cur.items():
        if ds == 1:
            lines.append(f"Throughput ratio, dataset 1, current defaults with {n_th} thread(s) / previous defaults: "
                         f"{r['sps'] / base['sps']:.1f}x wall, {r['sps_cpu'] / base['sps_cpu']:.1f}x CPU.")
    sp = profile_split(1, 32768, tmp / "prof")
    lines += ["", "## Where the time goes (cProfile, dataset 1, 32 768 steps at the defaults, 1 thread)", "",
              "| part | seconds | share |", "|---|---|---|"]
    for k in ("update", "rollout", "env"):
        lines.append(f"| {k} | {sp[k]:.1f} | {100 * sp[k] / sp['total']:.0f} % |")
    lines += ["", "(rollout includes the env; update = PPO's epochs over the rollout buffer)",
              "", f"load average at the end: {os.getloadavg()[0]:.2f}"]
    (RESULTS / f"{a.name}.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
