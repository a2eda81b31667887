"""No behaviour change across the layer redesign: `uavgbs solve/check --json` on both contest
datasets print the same routes, counts, lengths, probabilities and statuses as the main
before it (stored in tests/data/cli_reference.json by tests/data/make_cli_reference.py
from commit c53f21e)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CASES = json.loads((ROOT / "tests" / "data" / "cli_reference.json").read_text())


@pytest.mark.parametrize("case", CASES, ids=lambda c: " ".join(a for a in c["args"] if "{data}" not in a)[:60])
def test_same_output_as_before_the_redesign(case, data_dir):
    args = [a.replace("{data}", str(data_dir)) for a in case["args"]]
    r = subprocess.run([sys.executable, "-m", "uavgbs.cli", *args], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert r.returncode == case["returncode"], r.stderr
    got = json.loads(r.stdout)
    for key, want in case["output"].items():
        if isinstance(want, float):
            assert got[key] == pytest.approx(want, rel=1e-12, abs=1e-12), key
        else:
            assert got[key] == want, key
