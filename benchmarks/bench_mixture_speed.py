"""``train.py --distribution``'s PPO throughput against single-instance training with the same
PPO settings, in the same process, and where the mixture's time goes.

    python benchmarks/bench_mixture_speed.py [--steps 32768] [--init pretrained] [--profile] [--name NAME]

Both rows are ``MaskablePPO.learn`` on ``recipes/generalist.yaml``'s network and PPO settings
(128 envs x 32 steps, K = 16, embed 64, one attention layer, length weight 3, stations-to-go
features, 1 torch thread), without behaviour cloning and without evaluations: the single-instance
row on dataset 1 (``--vec native``, failures off and on), the mixture row on
:class:`agents.mixture.MixtureVecEnv` (``--distribution``'s env). ``--init`` starts both from a
model's weights (default: the shipped generalist, so episodes are as long as a trained
policy flies them; ``none``: from scratch). Figures are CPU seconds of the process
(``time.process_time``) around ``learn``, with the CPU seconds of the first reset (``learn``'s
``env.reset()``: for the mixture, its 128 slots' first instances) timed apart: a real
``--distribution`` run is 856 064 steps (``recipes/generalist.yaml``), where that reset is paid
once, so the target figure (issue 29: within 1.5x) is the per-step ratio without it; the ratio
with it, and both runs' CPU projected to 856 064 steps (the steps after the reset scaled, the
reset once), are printed beside it.
``--profile`` adds a cProfile split of one more mixture run: PPO update, environment steps,
and drawing instances (generation plus per-instance tables; the 128 of the first reset included). Writes
``benchmarks/results/NAME.md`` (``mixture_speed`` by default).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import RESULTS, machine  # noqa: E402

REAL_RUN = 856_064  # steps of the shipped generalist run (recipes/generalist.yaml)


def config(init: str, **kw):
    from agents.config import TrainConfig, load_recipe

    base = load_recipe(ROOT / "recipes" / "generalist.yaml")
    keep = ("length_weight", "embed_dim", "attention_layers", "max_steps", "failure_share")
    fields = {k: base[k] for k in keep if k in base}
    return TrainConfig(**{**fields, "threads": 1, "init": init, "progress": False, **kw}).validate()


def learn(cfg, steps: int, prof: cProfile.Profile | None = None) -> dict:
    import torch as th

    from agents.training import build_model, init_from, make_vec_env, training_instances

    th.set_num_threads(1)
    inst, gcfg, _ = training_instances(cfg) if not cfg.distribution else (None, None, [])
    venv = make_vec_env(cfg, inst, gcfg)
    model = build_model(cfg, venv)
    if cfg.init != "none":
        init_from(model, cfg.init, cfg.to_go_features)
    first: list[float] = []
    reset = venv.reset

    def timed_reset():  # learn's first reset, CPU seconds (the mixture draws its slots' instances there)
        c = time.process_time()
        obs = reset()
        first.append(time.process_time() - c)
        return obs

    venv.reset = timed_reset  # type: ignore[method-assign]
    load0 = os.getloadavg()[0]
    if prof is not None:
        prof.enable()
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(steps, progress_bar=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if prof is not None:
        prof.disable()
    drawn = getattr(venv, "instances_drawn", None)
    venv.close()
    return {"steps": int(model.num_timesteps), "wall": wall, "cpu": cpu, "load": (load0, os.getloadavg()[0]),
            "drawn": drawn, "reset": first[0] if first else 0.0}


def split(prof: cProfile.Profile) -> dict[str, float]:
    st = pstats.Stats(prof)

    def cum(pred) -> float:
        return max((v[3] for k, v in st.stats.items() if pred(k)), default=0.0)

    return {"update": cum(lambda k: k[2] == "train" and k[0].endswith("ppo_mask.py")),
            "rollout": cum(lambda k: k[2] == "collect_rollouts"),
            "env step": cum(lambda k: k[2] == "step_wait" and k[0].endswith("mixture.py")),
            "drawing instances": cum(lambda k: k[2] in ("_draw", "_make") and k[0].endswith("mixture.py"))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=32768)
    ap.add_argument("--init", default="pretrained", help="pretrained, none or a model path")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--name", default="mixture_speed")
    a = ap.parse_args(argv)
    from uavgbs_env.loaders import data_dir

    ds1 = str(data_dir() / "contest2019_dataset1.csv")
    lines = ["# `train.py --distribution` throughput against single-instance training", "", machine(), "",
             f"Command: `python benchmarks/bench_mixture_speed.py --steps {a.steps} --init {a.init}"
             f"{' --profile' if a.profile else ''}{f' --name {a.name}' if a.name != 'mixture_speed' else ''}`", "",
             "| run | steps | CPU s | of which first reset | env steps/s (CPU, after it) | wall s "
             "| instances drawn | load start -> end |",
             "|---|---|---|---|---|---|---|---|"]
    rows = {}

    def row(name, r):
        rows[name] = r
        lines.append(f"| {name} | {r['steps']:,} | {r['cpu']:.1f} | {r['reset']:.1f} "
                     f"| {r['steps'] / (r['cpu'] - r['reset']):,.0f} | {r['wall']:.1f} | {r['drawn'] if r['drawn'] is not None else '-'} | {r['load'][0]:.2f} -> {r['load'][1]:.2f} |")
        print(lines[-1], flush=True)

    row("single instance (dataset 1, failures off)", learn(config(a.init, instance=ds1, preset="ds1"), a.steps))
    row("single instance (dataset 1, failures on)",
        learn(config(a.init, instance=ds1, preset="ds1", failures=True), a.steps))
    row("--distribution (MixtureVecEnv)", learn(config(a.init, distribution=True), a.steps))
    mix = rows["--distribution (MixtureVecEnv)"]
    lines.append("")

    def per_step(r) -> float:
        return (r["cpu"] - r["reset"]) / r["steps"]

    def projected(r) -> float:
        return r["reset"] + per_step(r) * REAL_RUN

    for name in list(rows)[:2]:
        r = rows[name]
        lines.append(f"CPU time per step, --distribution / {name}: **{per_step(mix) / per_step(r):.2f}x** after the "
                     f"first reset (the target figure); {mix['cpu'] / r['cpu']:.2f}x with it over these {a.steps:,} "
                     f"steps; {projected(mix) / projected(r):.2f}x projected to a {REAL_RUN:,}-step run.")
    if a.profile:
        prof = cProfile.Profile()
        learn(config(a.init, distribution=True), a.steps, prof)
        sp = split(prof)
        lines += ["", f"## Where the mixture's time goes (cProfile of another --distribution run of {a.steps:,} steps; "
                  "profiling inflates it)", "", "| part | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.1f} |" for k, v in sp.items()]
        lines += ["", "(rollout includes the env step, which includes drawing instances)"]
    lines += ["", f"load average at the end: {os.getloadavg()[0]:.2f}"]
    (RESULTS / f"{a.name}.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
