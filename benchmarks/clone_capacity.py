"""Does a bigger candidate network clone the exact optimum better? The same labelled states, held-out episodes.

    python benchmarks/clone_capacity.py [--episodes 2000] [--epochs 60] [--archs 64x1,128x1,64x2]
        [--name clone_capacity]

Labels ``--episodes`` training episodes of the generalist's teacher (``train.py --distribution --bc optimum
--bc-failures robust_length``: the exact optimum from each state, ``robust_length_greedy`` on failure episodes;
instances from the stream ``default_rng([424 242, ep])``, not the shipped model's), holds out 15 % of the episodes,
and fits one fresh candidate network per ``EMBEDxLAYERS`` (embedding width, self-attention layers) for ``--epochs``
passes of Adam (lr 1e-3, batch 256, two threads), reporting its parameters, training and held-out accuracy and
cross-entropy, and the fit's wall time. The shipped model is 64x1. Writes ``benchmarks/results/<name>.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import write_result  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--archs", default="64x1,128x1,64x2", metavar="EMBEDxLAYERS,...")
    ap.add_argument("--name", default="clone_capacity", help="results file stem under benchmarks/results/")
    a = ap.parse_args(argv)
    if a.episodes < 2 or a.epochs < 1:
        ap.error("--episodes must be >= 2 and --epochs >= 1")
    try:
        archs = [tuple(int(x) for x in s.split("x")) for s in a.archs.split(",")]
        if any(len(t) != 2 or t[0] < 1 or t[1] < 0 for t in archs):
            raise ValueError
    except ValueError:
        ap.error(f"--archs {a.archs!r}: expected EMBEDxLAYERS items such as 64x1,128x1")
    import numpy as np
    import torch as th

    import agents
    from agents.config import TrainConfig, build_model
    from agents.imitation import _fit, _held_out_fit, collect_parallel, validation_split

    cfg = TrainConfig(distribution=True, bc="optimum", bc_failures="robust_length", max_candidates=16,
                      to_go_features=True, bc_workers=2)
    t0 = time.perf_counter()
    data = collect_parallel(cfg, None, None, a.episodes, 2, seed=424_242)
    label_s = time.perf_counter() - t0
    held = validation_split(data["episode"], 0.15)
    obs = {k: th.as_tensor(v) for k, v in data["obs"].items()}
    slot, ret = th.as_tensor(data["slot"]), th.as_tensor(data["return"])
    fit = th.as_tensor(np.flatnonzero(~held))
    ref = agents.load("pretrained").model  # the observation and action spaces the generalist uses
    rows = []
    for emb, layers in archs:
        m = build_model(TrainConfig(distribution=True, bc="optimum", embed_dim=emb, attention_layers=layers, seed=0),
                        None, spaces=(ref.observation_space, ref.action_space))
        params = sum(p.numel() for p in m.policy.parameters())
        t1 = time.perf_counter()
        _, acc = _fit(m.policy, {k: v[fit] for k, v in obs.items()}, slot[fit], ret[fit], a.epochs, 256, 1e-3, 2)
        val = _held_out_fit(m.policy, obs, slot, np.flatnonzero(held), 256)
        rows.append(f"| {emb}x{layers} | {params} | {100 * acc / len(fit):.2f} % | "
                    f"{100 * val['validation_accuracy']:.2f} % | {val['validation_ce']:.3f} | "
                    f"{time.perf_counter() - t1:.0f} s |")
        print(rows[-1], flush=True)
    cmd = ("python benchmarks/clone_capacity.py " + " ".join(argv if argv is not None else sys.argv[1:])).strip()
    body = "\n".join([f"{len(fit)} fitted and {int(held.sum())} held-out states from {a.episodes} episodes (labelled in "
                      f"{label_s:.0f} s on 2 processes), {a.epochs} epochs.", "",
                      "| embed x attention layers | parameters | training accuracy | held-out accuracy | held-out "
                      "cross-entropy | fit time |", "|---|---|---|---|---|---|", *rows])
    path = write_result(a.name, "Cloning the exact optimum: network size", cmd, body)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
