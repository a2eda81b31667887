"""Suites (deterministic, content-hashed, exportable) and the SQLite reference store."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from uavgbs.cli import main
from uavgbs.leaderboard import label
from uavgbs.store import ReferenceStore, compute_reference
from uavgbs.suites import SUITES, content_hash, get_suite
from uavgbs_env.errors import UsageError
from uavgbs_env.loaders import load_instance
from uavgbs_env.params import get_preset

ROOT = Path(__file__).resolve().parents[1]

# Same instances on any machine: PCG64 streams and float64 bits, hashed (uavgbs.suites.content_hash).
PINNED = {
    ("gen200-ds1", 0): "eabbe840e77b3bb97a5e4004793e7488f2e855f495beb2d026b41a631f4430b4",
    ("gen200-ds1", 1): "5646dff450c652573870c07f44d3c2fa72f4f8750dd9a1d9e0cbde138040ad9d",
    ("gen200-ds2", 0): "126455f61f03ef9be55f0f97466ecc4e25af1d465f986b67372ba21e95aef804",
    ("clustered200", 0): "9cde03a512b389c126393a417962c9a16115fd4e3a6a45eddc89297b3bcaed42",
    ("corridor200", 0): "34f1a18ddaa58ba01e14277e478b03024506b32a0bbc84baf42b026e4280ce52",
    ("gen200-ds1-1k", 1): "5646dff450c652573870c07f44d3c2fa72f4f8750dd9a1d9e0cbde138040ad9d",  # shares the stream
    ("failure-heavy", 0): "61245809dd39e94cf4457757bd4b1817adac7fdde147571fe3b455c4193af9b1",
    ("failure-heavy", 1): "d786fe031f24fa9cdd3cf32dd817b338d17ec9f815fbe40d37949c42bf32e1a9",
}


@pytest.mark.parametrize("name,k", sorted(PINNED))
def test_generation_deterministic(name, k):
    s = get_suite(name)
    a, b = s.instance(k), s.instance(k)
    assert content_hash(a) == content_hash(b) == PINNED[(name, k)]
    assert a.name.startswith(f"{name}/{k:04d}")
    assert s.n_stations is None or a.n_stations == s.n_stations
    assert a.params == get_preset(s.preset)


def test_content_hash_is_content_only():
    inst = get_suite("gen200-ds1").instance(0)
    renamed = type(inst)(inst.ids, inst.xyz, inst.kinds, inst.problem, inst.params, name="other")
    assert content_hash(renamed) == content_hash(inst)
    assert content_hash(inst.with_params(get_preset("ds2"))) != content_hash(inst)
    flags = inst.problem.copy()
    flags[1] = not flags[1]
    flipped = type(inst)(inst.ids, inst.xyz, inst.kinds, flags, inst.params)
    assert content_hash(flipped) != content_hash(inst)


def test_suites_listed(capsys):
    assert main(["suites", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    names = {r["name"] for r in rows}
    assert {"contest", "gen200-ds1", "gen200-ds2", "clustered200", "corridor200", "gen800"} <= names
    for r in rows:
        assert {"version", "size", "family", "params"} <= set(r)
        assert 2 <= r["size"] <= 1000
    assert main(["suites"]) == 0
    assert "| gen800 | 1 | 100 | uniform | 800 |" in capsys.readouterr().out
    with pytest.raises(UsageError, match="unknown suite"):
        get_suite("nope")


def test_export_roundtrip(tmp_path, capsys):
    assert main(["suite", "export", "corridor200", "--out", str(tmp_path), "--limit", "2"]) == 0
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["suite"] == "corridor200" and m["version"] == 1 and m["exported"] == 2
    for row in m["instances"]:
        inst = load_instance(tmp_path / row["files"]["json"])  # JSON keeps the parameters
        assert content_hash(inst) == row["hash"]
        csv_inst = load_instance(tmp_path / row["files"]["csv"], preset="ds1")
        assert content_hash(csv_inst) == row["hash"]
    assert m["instances"][0]["hash"] == PINNED[("corridor200", 0)]
    assert (tmp_path / "manifest.csv").read_text().count("\n") == 3


def test_contest_suite(data_dir):
    s = get_suite("contest")
    ds1, ds2 = s.instance(0), s.instance(1)
    assert (ds1.n_stations, ds2.n_stations) == (611, 325)
    assert ds1.params == get_preset("ds1") and ds2.params == get_preset("ds2")


def _strip(ref):
    """A reference without its timings."""
    if isinstance(ref, dict):
        return {k: _strip(v) for k, v in ref.items() if k != "seconds"}
    return ref


def test_cached_references_equal_fresh_solve(tmp_path):
    suite = get_suite("gen200-ds2")
    db = tmp_path / "refs.sqlite"
    with ReferenceStore(db) as st:
        first = label(suite, st, limit=3)
        assert first["computed"] == 3 and st.count() == 3
        again = label(suite, st, limit=3)
        assert again["computed"] == 0 and again["hashes"] == first["hashes"]
    with ReferenceStore(db) as st:  # a new process would see the same rows
        for k, h in enumerate(first["hashes"]):
            cached = st.get(h)
            fresh = compute_reference(suite.instance(k))
            assert _strip(cached) == _strip(json.loads(json.dumps(fresh)))
            assert cached["optimum"]["status"] == "optimal"
            assert set(cached) >= {"optimum", "p_min=1", "p_min=0.8", "adaptive"}
    with ReferenceStore(db, solver_version="other") as st:  # keyed by the solver version too
        assert st.count() == 0 and st.get(first["hashes"][0]) is None


def test_adaptive_reference_skipped_with_reason(monkeypatch):
    import baselines.adaptive as adaptive

    class Slow:
        status = "time_limit"

    seen = {}
    monkeypatch.setattr(adaptive, "solve_adaptive", lambda inst, budget, time_limit: seen.update(
        budget=budget, time_limit=time_limit) or Slow())
    ref = compute_reference(get_suite("gen200-ds1").instance(0), adaptive_time_limit=0.5)
    assert seen == {"budget": ref["optimum"]["count"], "time_limit": 0.5}
    assert ref["adaptive"]["success_probability"] is None
    assert "time limit" in ref["adaptive"]["reason"]
    assert compute_reference(get_suite("gen200-ds1").instance(0), adaptive_time_limit=0)["adaptive"]["status"] \
        == "skipped"


WRITER = textwrap.dedent("""
    import sys
    from uavgbs.store import ReferenceStore
    st = ReferenceStore(sys.argv[1])
    pad = "x" * 200_000  # big rows: the kill lands inside a write more often
    k = 0
    while True:
        ref = {"instance": f"i{k}", "n_stations": 1, "seconds": 0.0, "pad": pad,
               "optimum": {"status": "optimal", "count": k, "length": 1.0 * k, "route": [0, 1]}}
        st.put(f"{sys.argv[2]}-{k:08d}", ref)
        k += 1
""")


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def test_store_survives_killed_writer(tmp_path):
    db = tmp_path / "refs.sqlite"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    procs = [subprocess.Popen([sys.executable, str(script), str(db), tag], env=_env()) for tag in ("a", "b")]
    try:
        deadline = time.time() + 60
        while time.time() < deadline:  # until both writers committed some rows (concurrent writers)
            time.sleep(0.3)
            if db.exists():
                try:
                    with sqlite3.connect(db, timeout=10) as c:
                        got = dict(c.execute("SELECT substr(instance_hash, 1, 1), COUNT(*) FROM refs GROUP BY 1"))
                    if got.get("a", 0) >= 5 and got.get("b", 0) >= 5:
                        break
                except sqlite3.OperationalError:
                    pass
        for p in procs:
            assert p.poll() is None, "a writer died by itself"
            os.kill(p.pid, signal.SIGKILL)  # mid-write, no cleanup
    finally:
        for p in procs:
            p.wait(timeout=30)
    with ReferenceStore(db) as st:
        assert st.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        rows = st.conn.execute("SELECT instance_hash, opt_count, payload FROM refs").fetchall()
        assert len(rows) >= 10
        for h, count, payload in rows:  # every row whole: its payload parses and matches its columns
            ref = json.loads(payload)
            assert ref["optimum"]["count"] == count == int(h.split("-")[1])
            assert len(ref["pad"]) == 200_000
        for tag in ("a", "b"):  # each writer's rows are a prefix: no gap, no half row
            ks = sorted(int(h.split("-")[1]) for h, _, _ in rows if h.startswith(tag))
            assert ks == list(range(len(ks)))
        assert st.put("a-00000000", json.loads(rows[0][2])) is False  # INSERT OR IGNORE


def test_store_bad_path_is_one_line(tmp_path):
    (tmp_path / "f").write_text("")
    from uavgbs_env.errors import OutputPathError

    with pytest.raises(OutputPathError):
        ReferenceStore(tmp_path / "f" / "refs.sqlite")


def test_every_generated_suite_is_feasible_at_its_head():
    from baselines.labels import is_feasible

    for s in SUITES.values():
        if s.family != "contest" and (s.n_stations or 0) <= 200:
            inst = s.instance(0)
            assert is_feasible(inst)
            assert np.all(inst.ids == np.arange(inst.n_stations + 2))
            if s.n_stations is not None:
                assert inst.n_stations == s.n_stations
