"""The tree carries no machine: no absolute path of any machine in a tracked file (text, or
inside a tracked zip such as the shipped model's metadata), and the README's examples write
only where .gitignore covers."""

from __future__ import annotations

import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the roots /work, /root, /home, /Users (and a Windows user folder), built from parts so this file stays clean
_ROOTS = "|".join(["wo" + "rk", "ro" + "ot", "ho" + "me", "Us" + "ers"])
MACHINE_PATH = re.compile(rb"(?<![A-Za-z0-9_.~-])/(?:" + _ROOTS.encode() + rb")/[A-Za-z0-9_.-]"
                          rb"|[A-Za-z]:\\\\?Users\\\\?")


def _tracked() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [ROOT / p for p in out.decode().split("\0") if p]


def machine_paths(path: Path) -> list[str]:
    """Where ``path`` (a file, or each member of a zip) holds an absolute machine path."""
    data = path.read_bytes()
    hits = [f"{path.name}: {m.group().decode(errors='replace')}" for m in MACHINE_PATH.finditer(data)]
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as zf:
            for name in zf.namelist():
                hits += [f"{path.name}!{name}: {m.group().decode(errors='replace')}"
                         for m in MACHINE_PATH.finditer(zf.read(name))]
    return hits


def test_the_detector_finds_a_machine_path(tmp_path):
    (tmp_path / "a.md").write_text("see " + "/" + "wo" + "rk/runs/x.zip\n")
    with zipfile.ZipFile(tmp_path / "m.zip", "w") as zf:
        zf.writestr("uavgbs.json", '{"out": "' + "/" + "ro" + 'ot/r"}')
    (tmp_path / "ok.md").write_text("runs/agent, ../shared/data, http://host/work/x, a/home/b\n")
    assert machine_paths(tmp_path / "a.md") and machine_paths(tmp_path / "m.zip")
    assert not machine_paths(tmp_path / "ok.md")


def test_no_tracked_file_holds_a_machine_path():
    bad = [h for p in _tracked() if p.is_file() for h in machine_paths(p)]
    assert not bad, "absolute machine paths in tracked files:\n" + "\n".join(bad[:20])


def test_readme_examples_write_into_ignored_folders():
    text = (ROOT / "README.md").read_text()
    targets = set()
    for block in re.findall(r"```(?:bash|sh|console)?\n(.*?)```", text, re.S):
        targets |= {m for m in re.findall(r"--(?:out|plot|save)\s+([^\s`\]|]+)", block)
                    if not m.isupper() and "NAME" not in m}
    assert targets, "no example output in the README"
    _tracked()  # skips outside a checkout
    res = subprocess.run(["git", "check-ignore", "--no-index", *sorted(targets)], cwd=ROOT, capture_output=True,
                         text=True)
    ignored = set(res.stdout.split())
    assert targets <= ignored, f"README examples write outside .gitignore: {sorted(targets - ignored)}"


def test_benchmarks_results_keep_the_current_result_of_each_benchmark_only():
    """At most 20 files (issue 31): the current result of each benchmark; history is in git."""
    files = [p for p in (ROOT / "benchmarks" / "results").iterdir() if p.is_file()]
    assert len(files) <= 20, sorted(p.name for p in files)
