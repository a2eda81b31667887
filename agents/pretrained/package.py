"""Package a trained run as the shipped pretrained model.

    python -m agents.pretrained.package RUN_DIR [--note TEXT]

Copies ``RUN_DIR/best_model.zip`` to ``agents/pretrained/generalist.zip`` and writes
``manifest.json`` (file, SHA-256, size, the run's config, timesteps, wall and CPU seconds,
best evaluation, machine) so :func:`agents.pretrained.model_path` can check the file.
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
    ap.add_argument("--note", default="")
    a = ap.parse_args(argv)
    src = a.run / "best_model.zip"
    state = json.loads((a.run / "state.json").read_text())
    dst = HERE / FILE
    shutil.copyfile(src, dst)
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.processor())
    man = {"file": FILE, "sha256": sha256(dst), "bytes": dst.stat().st_size,
           "trained_timesteps": state.get("timesteps"), "wall_seconds": state.get("wall_seconds"),
           "cpu_seconds": state.get("cpu_seconds"), "best_eval": state.get("best_eval"),
           "config": state.get("config"), "machine": f"{cpu}, {os.cpu_count()} cores, no GPU", "note": a.note}
    MANIFEST.write_text(json.dumps(man, indent=1, allow_nan=False) + "\n")
    print(f"{dst} ({man['bytes']} bytes, sha256 {man['sha256'][:16]}...) and {MANIFEST}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
