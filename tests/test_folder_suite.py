"""Issue 32: a folder of instance files is a benchmark suite (benchmark / label / evaluate_policy),
with an optional suite.yaml, --preset / --set for CSV and XLSX, --skip-bad, and `uavgbs suite
export` output that is itself a folder suite."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from baselines.labels import solve
from uavgbs.cli import main
from uavgbs.folder_suite import load_folder_suite, resolve_suite
from uavgbs.leaderboard import evaluate_policy
from uavgbs.suites import content_hash, get_suite
from uavgbs_env.errors import UsageError
from uavgbs_env.generator import generate
from uavgbs_env.loaders import load_instance, save_instance
from uavgbs_env.params import get_preset

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(*argv, timeout=600):
    r = subprocess.run([sys.executable, "-m", "uavgbs.cli", *map(str, argv)], capture_output=True, text=True,
                       env=ENV, timeout=timeout, cwd=str(ROOT))
    return r.returncode, r.stdout, r.stderr


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Three generated JSON instances, written by `uavgbs generate`."""
    d = tmp_path_factory.mktemp("mysuite")
    for s in (1, 2, 3):
        code, _out, err = cli("generate", "--stations", 150, "--seed", s, "--feasible", "--out", d / f"inst{s}.json")
        assert code == 0, err
    return d


@pytest.mark.slow
def test_benchmark_folder_references_equal_solve(folder, tmp_path):
    code, out, err = cli("benchmark", "--suite", folder, "--policies", "greedy,to_go_greedy", "--store",
                         tmp_path / "s.sqlite", "--out", tmp_path / "lb", "--adaptive-time-limit", 0, "--json")
    assert code == 0, err
    board = json.loads((tmp_path / "lb" / "leaderboard.json").read_text())
    rows = board["policies"]["greedy"]["per_instance"]
    assert [r["instance"] for r in rows] == ["inst1.json", "inst2.json", "inst3.json"]  # named by file
    for r in rows:
        code, out, err = cli("solve", "--instance", folder / r["instance"], "--json")
        assert code == 0, err
        doc = json.loads(out)
        assert (r["opt_count"], r["opt_length"]) == (doc["count"], doc["length"])
        assert r["hash"] == content_hash(load_instance(folder / r["instance"]))
    assert board["meta"]["suite"]["family"] == "folder" and board["meta"]["references_computed"] == 3
    # cached by content hash: a second run (label) computes nothing
    code, out, err = cli("label", "--suite", folder, "--store", tmp_path / "s.sqlite", "--adaptive-time-limit", 0,
                         "--json")
    assert code == 0, err
    assert json.loads(out)["computed"] == 0 and json.loads(out)["instances"] == 3


def test_evaluate_policy_on_a_folder(folder, tmp_path):
    entry = evaluate_policy("greedy", str(folder), store=tmp_path / "s.sqlite", adaptive_time_limit=0, limit=2)
    assert entry["instances"] == 2 and [r["instance"] for r in entry["per_instance"]] == ["inst1.json", "inst2.json"]
    ref = solve(load_instance(folder / "inst1.json"))
    assert entry["per_instance"][0]["opt_length"] == ref.length


def test_csv_takes_preset_and_set_and_suite_yaml(tmp_path):
    inst = generate(80, seed=4)
    save_instance(inst, tmp_path / "a.csv")
    save_instance(inst, tmp_path / "b.csv")
    with pytest.raises(UsageError, match=r"a\.csv: no parameters given"):
        load_folder_suite(tmp_path)
    s = load_folder_suite(tmp_path, preset="ds2", overrides=["p=0.9"])
    assert [i.params for i in s.instances()] == [get_preset("ds2").with_overrides({"p": 0.9})] * 2
    (tmp_path / "suite.yaml").write_text("name: net\nversion: 3\npreset: ds1\nfiles:\n  a.csv: {preset: ds2}\n"
                                         "  b.csv: {set: {alpha1: 21}}\n")
    s = load_folder_suite(tmp_path, overrides=["cap=4"])
    assert (s.name, s.version, s.ident) == ("net", 3, "net@v3")
    a, b = s.instances()
    assert a.params == get_preset("ds2").with_overrides({"cap": 4})
    assert b.params == get_preset("ds1").with_overrides({"alpha1": 21, "cap": 4})
    for bad, needle in [("nme: x\n", "unknown key"), ("files:\n  c.txt: {}\n", "ending in"),
                        ("files: 3\n", "'files'"), ("preset: ds9\n", "unknown preset"), ("[1, 2\n", "suite.yaml")]:
        (tmp_path / "suite.yaml").write_text(bad)
        with pytest.raises(UsageError, match=needle):
            load_folder_suite(tmp_path, preset="ds1")


@pytest.mark.slow
def test_bad_file_is_one_line_and_skip_bad_runs_the_others(folder, tmp_path):
    d = tmp_path / "mixed"
    d.mkdir()
    for f in ("inst1.json", "inst2.json"):
        (d / f).write_bytes((folder / f).read_bytes())
    (d / "broken.json").write_text("{not json")
    code, out, err = cli("benchmark", "--suite", d, "--policies", "greedy", "--store", tmp_path / "s.sqlite",
                         "--out", tmp_path / "lb", "--adaptive-time-limit", 0)
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "broken.json" in err and "--skip-bad" in err
    assert not (tmp_path / "lb").exists()
    code, out, err = cli("benchmark", "--suite", d, "--policies", "greedy", "--store", tmp_path / "s.sqlite",
                         "--out", tmp_path / "lb", "--adaptive-time-limit", 0, "--skip-bad")
    assert code == 0, err
    assert "skipped" in err and "broken.json" in err
    board = json.loads((tmp_path / "lb" / "leaderboard.json").read_text())
    assert board["meta"]["instances"] == 2 and any("broken.json" in x for x in board["meta"]["suite"]["skipped"])
    # a built-in suite takes no --preset; a file is not a folder
    code, out, err = cli("label", "--suite", "gen200-ds1", "--preset", "ds1", "--limit", 1)
    assert code == 2 and "folder" in err
    code, out, err = cli("label", "--suite", folder / "inst1.json")
    assert code == 2 and "not a folder" in err and len(err.strip().splitlines()) == 1


def test_export_is_a_folder_suite_round_trip(tmp_path):
    assert main(["suite", "export", "hetp200", "--out", str(tmp_path / "x"), "--limit", "3"]) == 0
    built = get_suite("hetp200")
    folder = resolve_suite(str(tmp_path / "x"))
    assert (folder.name, folder.version, len(folder)) == ("hetp200", 1, 3)
    assert [content_hash(i) for i in folder.instances()] == [content_hash(built.instance(k)) for k in range(3)]
    assert all(i.heterogeneous for i in folder.instances())
    # and the folder suite exports again, to a folder suite of the same instances
    assert main(["suite", "export", str(tmp_path / "x"), "--out", str(tmp_path / "y")]) == 0
    again = resolve_suite(str(tmp_path / "y"))
    assert [content_hash(i) for i in again.instances()] == [content_hash(i) for i in folder.instances()]
