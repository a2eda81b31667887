"""Package a trained run as the shipped pretrained model.

    python -m agents.packaging RUN_DIR [--model FILE] [--candidate-order relaxed|b] [--note TEXT]

Copies ``RUN_DIR/best_model.zip`` (or ``--model FILE``, e.g. the run's ``clone.zip``) to
``agents/pretrained/generalist.zip`` and writes ``manifest.json`` (file, SHA-256, size, the run's
config, the file's own PPO timesteps, wall and CPU seconds, its evaluation row, machine) so
:func:`agents.pretrained.model_path` can check the file. ``--candidate-order``: the env's candidate
order the shipped model is decoded with, where it differs from the one it trained with (chosen on
validation seeds; the model card says so): written into the zip's own metadata (``uavgbs.json``'s
``env``), as :func:`rewrite_meta` does, the weights untouched. No absolute path is written: the run
folder is recorded relative to the working directory (or by its name). For a behaviour clone (0 PPO
steps) the seconds are the cloning's and the row is the run's ``after_bc`` one.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import zipfile
from pathlib import Path
from typing import Any

from .modelio import META_NAME, ModelFile
from .pretrained import HERE, MANIFEST, sha256

FILE = "generalist.zip"


def portable(path: Path) -> str:
    """``path`` relative to the working directory, or the last two parts when it lies outside."""
    rel = os.path.relpath(Path(path).resolve(), Path.cwd())
    return Path(rel).as_posix() if not rel.startswith("..") else Path(*Path(path).resolve().parts[-2:]).as_posix()


def rewrite_meta(src: Path, dst: Path, update) -> None:
    """Copy the model zip ``src`` to ``dst`` with ``update(meta)`` applied to its ``uavgbs.json``;
    every other member (the weights, the optimizer state) is copied byte for byte."""
    with zipfile.ZipFile(src) as zin:
        meta = json.loads(zin.read(META_NAME))
        update(meta)
        tmp = dst.with_name(f".{dst.name}.tmp")
        with zipfile.ZipFile(tmp, "w") as zout:
            for info in zin.infolist():
                data = json.dumps(meta, indent=1, allow_nan=False).encode() if info.filename == META_NAME \
                    else zin.read(info.filename)
                out = zipfile.ZipInfo(info.filename, date_time=info.date_time)
                out.compress_type, out.external_attr = info.compress_type, info.external_attr
                out.create_system = info.create_system
                zout.writestr(out, data)
    os.replace(tmp, dst)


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
    mf = ModelFile(src)
    steps = int(mf.num_timesteps)
    env = {**mf.env_settings(), **({"candidate_order": a.candidate_order} if a.candidate_order else {})}
    config = {**(state.get("config") or {}), "out": portable(a.run)}

    def update(meta: dict[str, Any]) -> None:
        meta["env"] = env
        meta["config"]["out"] = config["out"]

    dst = HERE / FILE
    rewrite_meta(src, dst, update)
    try:
        cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                    if ln.startswith("model name")), platform.processor())
    except OSError:
        cpu = platform.processor()
    clone = steps == 0 and bool(state.get("bc"))
    row = _after_bc_row(a.run) if clone else state.get("best_eval")
    man = {"file": FILE, "sha256": sha256(dst), "bytes": dst.stat().st_size, "source": portable(src),
           "trained_timesteps": 0 if clone else state.get("timesteps"), "ppo_timesteps": steps,
           "behaviour_clone": clone,
           "wall_seconds": state["bc"].get("seconds") if clone else state.get("wall_seconds"),
           "cpu_seconds": state["bc"].get("cpu_seconds") if clone else state.get("cpu_seconds"),
           "bc": state.get("bc"), "best_eval": row, "config": config,
           "machine": f"{cpu}, {os.cpu_count()} cores, no GPU", "note": a.note}
    MANIFEST.write_text(json.dumps(man, indent=1, allow_nan=False) + "\n")
    print(f"{dst} ({man['bytes']} bytes, sha256 {man['sha256'][:16]}...) and {MANIFEST}")
    return 0


def _after_bc_row(run: Path) -> dict | None:
    """The run's evaluation of its behaviour clone (``eval.csv``'s ``after_bc`` row)."""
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
