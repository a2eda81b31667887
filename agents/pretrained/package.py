"""Package a trained run as the shipped pretrained model.

    python -m agents.pretrained.package RUN_DIR [--model FILE] [--candidate-order relaxed|b] [--note TEXT]

Copies ``RUN_DIR/best_model.zip`` (or ``--model FILE``, e.g. the run's ``clone.zip``) to
``agents/pretrained/generalist.zip`` and writes ``manifest.json`` (file, SHA-256, size, the
run's config, the file's own PPO timesteps, wall and CPU seconds, its evaluation row,
machine) so :func:`agents.pretrained.model_path` can check the file. ``--candidate-order``: the
env's candidate order ``agents.load("pretrained")`` decodes it with, where it differs from the
one the model trained with (chosen on validation seeds; the model card says so). For a behaviour clone
(0 PPO steps) the seconds are the cloning's and the row is the run's ``after_bc`` one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
from pathlib import Path

from . import HERE, MANIFEST, sha256

FILE = "generalist.zip"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--model", type=Path, default=None, help="the file to ship (default RUN_DIR/best_model.zip)")
    ap.add_argument("--candidate-order", choices=("relaxed", "b"), default=None,
                    help="decode the shipped model with this candidate order (default: the one it trained with)")
    ap.add_argument("--note", default="")
    a = ap.parse_args(argv)
    src = a.model if a.model is not None else a.run / "best_model.zip"
    state = json.loads((a.run / "state.json").read_text())
    from agents.modelio import ModelFile

    steps = int(ModelFile(src).num_timesteps)
    dst = HERE / FILE
    shutil.copyfile(src, dst)
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.processor())
    clone = steps == 0 and bool(state.get("bc"))
    row = _after_bc_row(a.run) if clone else state.get("best_eval")
    man = {"file": FILE, "sha256": sha256(dst), "bytes": dst.stat().st_size, "source": str(src),
           "trained_timesteps": 0 if clone else state.get("timesteps"), "ppo_timesteps": steps,
           "behaviour_clone": clone,
           "wall_seconds": state["bc"].get("seconds") if clone else state.get("wall_seconds"),
           "cpu_seconds": state["bc"].get("cpu_seconds") if clone else state.get("cpu_seconds"),
           "bc": state.get("bc"), "best_eval": row,
           "config": state.get("config"), "machine": f"{cpu}, {os.cpu_count()} cores, no GPU", "note": a.note}
    if a.candidate_order:
        man["candidate_order"] = a.candidate_order
    MANIFEST.write_text(json.dumps(man, indent=1, allow_nan=False) + "\n")
    print(f"{dst} ({man['bytes']} bytes, sha256 {man['sha256'][:16]}...) and {MANIFEST}")
    return 0


def _after_bc_row(run: Path) -> dict | None:
    """The run's evaluation of its behaviour clone (``eval.csv``'s ``after_bc`` row)."""
    import csv

    path = run / "eval.csv"
    if not path.exists():
        return None
    with open(path) as fh:
        for r in csv.DictReader(fh):
            if r.get("tag") == "after_bc":
                return {k: (v if k == "tag" else float(v)) for k, v in r.items() if v not in ("", None)}
    return None


if __name__ == "__main__":
    sys.exit(main())
