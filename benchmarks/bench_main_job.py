"""The README's main job, timed: ``python train.py`` with no arguments, as a user runs it.

Runs it in a child process from the project root with its output folder redirected to a
temporary directory (``--out`` is the only argument added, so the checkout stays clean),
and records wall time, the child's CPU time and peak memory, and the lines ``train.py``
prints at the end (the best model against the optimum and the heuristics).

    python benchmarks/bench_main_job.py            # writes benchmarks/results/main_job.md
    python benchmarks/bench_main_job.py --no-write
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import write_result  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-write", action="store_true", help="print only, do not write results/main_job.md")
    args = ap.parse_args()
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "train.py", "--out", str(Path(tmp) / "agent"), "--no-progress"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"train.py failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    # drop the periodic evaluations; the temporary folder is named $TMP (no machine path in the result)
    tail = [ln.replace(str(tmp), "$TMP") for ln in proc.stdout.splitlines() if not ln.startswith("[")]
    load1 = os.getloadavg()
    body = "\n".join([
        f"Load average (1, 5, 15 min) before: {' '.join(f'{x:.2f}' for x in load0)}; after: "
        f"{' '.join(f'{x:.2f}' for x in load1)} (2 cores; above ~1 another job shared them).",
        "",
        "| wall s | CPU s (user + sys) | CPU share | max RSS MiB |",
        "|---|---|---|---|",
        f"| {wall:.0f} | {ru.ru_utime + ru.ru_stime:.0f} | {(ru.ru_utime + ru.ru_stime) / wall:.0%} | "
        f"{ru.ru_maxrss / 1024:.0f} |",
        "",
        "What `train.py` printed (periodic evaluation lines left out; the output folder was a",
        "temporary directory):",
        "",
        "```",
        *tail,
        "```",
    ])
    print(body)
    if not args.no_write:
        path = write_result("main_job", "The main job: python train.py (no data, no arguments)",
                            "python benchmarks/bench_main_job.py", body)
        print(f"written to {path}")


if __name__ == "__main__":
    main()
