"""Writes tests/data/cli_reference.json: `uavgbs solve/check --json` outputs of a reference
checkout (the main before the layer redesign, c53f21e), for tests/test_cli_regression.py.

    PYTHONPATH=OLD_CHECKOUT python tests/data/make_cli_reference.py MODULE DATA_DIR
(MODULE: the CLI module of that checkout, uavgbs_env.cli there.)
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

CASES = []
for ds in (1, 2):
    f = f"contest2019_dataset{ds}.csv"
    base = ["--instance", f"{{data}}/{f}", "--preset", f"ds{ds}"]
    for extra in ([], ["--p-min", "1"], ["--p-min", "0.8"], ["--p-min", "0.64"], ["--p-min", "0.8", "--prob-model", "paper"],
                  ["--order", "length-first", "--p-min", "0.8"]):
        CASES.append(["solve", *base, *extra, "--json"])
CHECKS = [(1, "0 503 294 91 607 540 250 340 277 612", None), (1, "0 503 294 91 607 540 250 340 277 612", "340"),
          (2, "0 163 114 8 309 305 123 45 160 92 93 61 292 326", None)]
KEEP = ("status", "route", "count", "length", "success_probability", "paper_probability", "feasible", "reason",
        "broken_at", "failed", "breaking_stations")


def main() -> int:
    module, data = sys.argv[1], sys.argv[2]
    out = []
    cases = [c for c in CASES] + [["check", "--instance", f"{{data}}/contest2019_dataset{d}.csv", "--preset", f"ds{d}",
                                   "--route", r, *(["--fail", fl] if fl else []), "--json"] for d, r, fl in CHECKS]
    for case in cases:
        args = [a.replace("{data}", data) for a in case]
        r = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, check=False)
        d = json.loads(r.stdout)
        out.append({"args": case, "returncode": r.returncode, "output": {k: d[k] for k in KEEP if k in d}})
    Path(__file__).with_name("cli_reference.json").write_text(json.dumps(out, indent=1) + "\n")
    print(f"{len(out)} cases")
    return 0


if __name__ == "__main__":
    sys.exit(main())
