"""Issue 33, part 1: outputs never written through links, the reference store as a database
people trust (kills, Ctrl-C, tampered rows, stale indexes, foreign files). The CLI runs in a
subprocess where the exit code or a signal matters."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from uavgbs_env.errors import EXIT_INTERRUPTED, EXIT_LIMIT, EXIT_USAGE, OutputPathError

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(*argv, timeout=300, cwd=None):
    r = subprocess.run([sys.executable, "-m", "uavgbs.cli", *map(str, argv)], capture_output=True, text=True,
                       env=ENV, timeout=timeout, cwd=str(cwd or ROOT))
    return r.returncode, r.stdout, r.stderr


def one_line(err: str, *needles: str) -> str:
    lines = [x for x in err.strip().splitlines() if not x.startswith("uavgbs: note:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def rows(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(db, timeout=10) as c:
            return int(c.execute("SELECT COUNT(*) FROM refs").fetchone()[0])
    except sqlite3.OperationalError:
        return 0


# -- 1. outputs: one writer, never through a link -----------------------------------------------------
def test_atomic_writer_refuses_links_folders_and_dangling_links(tmp_path):
    from uavgbs_env.paths import atomic_write_text, check_output_file, check_output_files

    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    (tmp_path / "link.json").symlink_to(victim)
    (tmp_path / "dangling.json").symlink_to(tmp_path / "nowhere" / "x")
    (tmp_path / "folder.json").mkdir()
    for name, why in (("link.json", "symbolic link"), ("dangling.json", "dangling"), ("folder.json", "folder")):
        with pytest.raises(OutputPathError, match=why):
            atomic_write_text(tmp_path / name, "x")
        with pytest.raises(OutputPathError, match=why):
            check_output_file(tmp_path / name, "--out")
        with pytest.raises(OutputPathError, match=why):
            check_output_files(tmp_path, [name], "--out")
    assert victim.read_text() == "keep" and not (tmp_path / "nowhere").exists()
    atomic_write_text(tmp_path / "plain.json", "ok")  # an ordinary file is written, no temporary left
    assert (tmp_path / "plain.json").read_text() == "ok"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_benchmark_refuses_a_link_planted_in_out_before_any_work(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "lb"
    out.mkdir()
    (out / "leaderboard.json").symlink_to(victim)
    store = tmp_path / "refs.sqlite"
    code, _, err = cli("benchmark", "--suite", "contest", "--policies", "greedy", "--store", store, "--out", out)
    assert code == EXIT_USAGE
    one_line(err, "--out", "leaderboard.json", "symbolic link")
    assert victim.read_text() == "precious" and not store.exists()  # refused before the store was opened


@pytest.mark.parametrize("planted", ["folder", "dangling", "file"])
def test_benchmark_out_folder_checks(tmp_path, planted):
    """leaderboard.json already a folder, a dangling link in --out, --out a file: one line, exit 2,
    before any work (the store is never created)."""
    out = tmp_path / "lb"
    if planted == "file":
        out.write_text("x")
    else:
        out.mkdir()
        if planted == "folder":
            (out / "leaderboard.json").mkdir()
        else:
            (out / "per_instance.csv").symlink_to(tmp_path / "gone")
    store = tmp_path / "refs.sqlite"
    code, _, err = cli("benchmark", "--suite", "gen200-ds1", "--limit", "1", "--policies", "greedy",
                       "--store", store, "--out", out)
    assert code == EXIT_USAGE
    one_line(err, "--out")
    assert not store.exists() and not (tmp_path / "gone").exists()


def test_suite_export_refuses_a_planted_link_and_an_empty_format(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "ex"
    out.mkdir()
    (out / "0000.json").symlink_to(victim)
    code, _, err = cli("suite", "export", "gen200-ds1", "--limit", "1", "--out", out)
    assert code == EXIT_USAGE
    one_line(err, "0000.json", "symbolic link")
    assert victim.read_text() == "precious" and sorted(p.name for p in out.iterdir()) == ["0000.json"]
    code, out_text, err = cli("suite", "export", "gen200-ds1", "--limit", "1", "--out", tmp_path / "e2",
                              "--format", ",")
    assert code == EXIT_USAGE and "written" not in out_text
    one_line(err, "--format")


def test_plot_trailing_slash_is_a_folder_not_d_png(tmp_path):
    code, _, err = cli("solve", "--instance", "generated:20:1", "--plot", f"{tmp_path}/d/")
    assert code == EXIT_USAGE
    one_line(err, "--plot", "folder")
    assert not (tmp_path / "d.png").exists() and not (tmp_path / "d").exists()


# -- 2. the store: durable, verified, revalidated -----------------------------------------------------
def _ctrl_c_deliverable() -> None:
    """The child's SIGINT as a terminal gives it: a shell without job control starts background
    jobs with SIGINT ignored, and a Python started so never raises KeyboardInterrupt (these tests
    then failed when the suite itself ran as such a job)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_label(db: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "uavgbs.cli", "label", "--suite", "gen200-ds1", "--store",
                             str(db), *extra], env=ENV, cwd=str(ROOT), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_ctrl_c_deliverable)


def _wait_rows(db: Path, p: subprocess.Popen, at_least: int, timeout: float = 240) -> int:
    deadline = time.time() + timeout
    while time.time() < deadline:
        n = rows(db)
        if n >= at_least:
            return n
        assert p.poll() is None, "the label run ended before it was interrupted"
        time.sleep(0.1)
    raise AssertionError(f"fewer than {at_least} rows after {timeout} s")


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(x) for x in out]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_kill_during_label_keeps_every_reference_done(tmp_path):
    """One batch of 30 instances: before, a kill lost the whole batch; now each reference is
    committed as soon as it is computed."""
    db = tmp_path / "refs.sqlite"
    p = _start_label(db, "--limit", "30", "--batch-size", "30")
    try:
        _wait_rows(db, p, 2)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    with sqlite3.connect(db) as c:
        assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    done = rows(db)
    assert done >= 2
    code, out, err = cli("label", "--suite", "gen200-ds1", "--limit", "30", "--store", db, "--json")
    assert code == 0, err
    assert json.loads(out)["computed"] == 30 - done  # the kept ones are reused, whole


def test_ctrl_c_with_two_workers_stops_them_and_keeps_what_is_done(tmp_path):
    db = tmp_path / "refs.sqlite"
    p = _start_label(db, "--limit", "60", "--workers", "2", "--batch-size", "30")
    try:
        _wait_rows(db, p, 2)
        kids = _children(p.pid)
        os.killpg(p.pid, signal.SIGINT)
        code = p.wait(timeout=60)  # before: it ran on to the end, then kept no rows
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert code == EXIT_INTERRUPTED, p.stderr.read() if p.stderr else ""
    assert rows(db) >= 2 and len(kids) == 2
    deadline = time.time() + 10
    while any(_alive(k) for k in kids) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(_alive(k) for k in kids)


def test_pool_workers_die_with_a_sigkilled_parent(tmp_path):
    db = tmp_path / "refs.sqlite"
    p = _start_label(db, "--limit", "60", "--workers", "2", "--batch-size", "30")
    try:
        _wait_rows(db, p, 1)
        kids = _children(p.pid)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    assert len(kids) == 2
    deadline = time.time() + 15
    while any(_alive(k) for k in kids) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(_alive(k) for k in kids)


def test_label_time_limit_keeps_what_is_done_and_exits_3(tmp_path):
    db = tmp_path / "refs.sqlite"
    code, _, err = cli("label", "--suite", "gen800", "--limit", "50", "--store", db, "--time-limit", "2")
    assert code == EXIT_LIMIT
    one_line(err, "--time-limit", "kept in the store")
    with sqlite3.connect(db) as c:
        assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def _label(db, limit=3, **kw):
    from uavgbs.labelling import label
    from uavgbs.store import ReferenceStore
    from uavgbs.suites import get_suite

    notes: list[str] = []
    with ReferenceStore(db) as st:
        r = label(get_suite("gen200-ds1"), st, limit=limit, notes=notes.append, **kw)
    return r, notes


def test_tampered_and_unparsable_references_are_recomputed_and_said(tmp_path):
    db = tmp_path / "refs.sqlite"
    first, _ = _label(db)
    true = {h: first["refs"][h] for h in first["hashes"]}
    h0, h1 = first["hashes"][:2]
    with sqlite3.connect(db) as c:  # an optimum 7 stations worse: greedy would look 7 stations better
        bad = dict(true[h0], optimum={**true[h0]["optimum"], "count": true[h0]["optimum"]["count"] + 7})
        c.execute("UPDATE refs SET payload = ? WHERE instance_hash = ?", (json.dumps(bad), h0))
        c.execute("UPDATE refs SET payload = '{not json' WHERE instance_hash = ?", (h1,))
    again, notes = _label(db)
    assert again["replaced"] == 2 and again["computed"] == 0
    assert any("does not hold" in n and "stations" in n for n in notes) and any("does not parse" in n for n in notes)
    for h in (h0, h1):
        assert again["refs"][h]["optimum"]["count"] == true[h]["optimum"]["count"]
    third, notes = _label(db)
    assert third["replaced"] == 0 and notes == []


def test_stale_suite_index_is_revalidated_by_content_hash(tmp_path):
    """The index says instance 0 has another hash (as after an edit of the contest data): the run
    hashes the instance itself and uses (or computes) the reference of what it really is."""
    from uavgbs.store import ReferenceStore

    db = tmp_path / "refs.sqlite"
    first, _ = _label(db, limit=2)
    h0, h1 = first["hashes"]
    with ReferenceStore(db) as st:
        st.put_suite_hashes("gen200-ds1", 1, {0: h1})  # stale: instance 0 -> instance 1's hash
    again, _ = _label(db, limit=2)
    assert again["hashes"] == [h0, h1]
    assert again["refs"][h0]["instance"] == "gen200-ds1/0000"
    with ReferenceStore(db) as st:
        assert st.suite_hashes("gen200-ds1", 1) == {0: h0, 1: h1}  # the index is repaired


def test_skipped_adaptive_reference_is_recomputed_when_the_limit_allows(tmp_path):
    db = tmp_path / "refs.sqlite"
    first, _ = _label(db, limit=2, adaptive_time_limit=0)
    assert all(first["refs"][h]["adaptive"]["success_probability"] is None for h in first["hashes"])
    again, notes = _label(db, limit=2, adaptive_time_limit=5.0)
    assert again["replaced"] == 2 and len(notes) == 2
    assert all(again["refs"][h]["adaptive"]["success_probability"] is not None for h in again["hashes"])
    third, _ = _label(db, limit=2, adaptive_time_limit=5.0)
    assert third["replaced"] == 0


@pytest.mark.parametrize("kind", ["text", "truncated", "foreign", "newer", "link", "folder"])
def test_a_store_that_is_not_ours_is_refused_in_one_line(tmp_path, kind):
    db = tmp_path / "refs.sqlite"
    if kind == "text":
        db.write_text("hello, not a database\n" * 10)
    elif kind == "truncated":
        _label(db, limit=1)
        with sqlite3.connect(db) as c:
            c.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        data = bytearray(db.read_bytes())
        for p in tmp_path.glob("refs.sqlite-*"):
            p.unlink()
        data[100:] = b"\xff" * (len(data) - 100)  # the header kept, every page after it garbage
        db.write_bytes(bytes(data))
    elif kind == "foreign":
        with sqlite3.connect(db) as c:
            c.execute("CREATE TABLE users (name TEXT)")
    elif kind == "newer":
        _label(db, limit=1)
        with sqlite3.connect(db) as c:
            c.execute("UPDATE meta SET value = '99' WHERE key = 'schema'")
    elif kind == "link":
        (tmp_path / "real.sqlite").write_bytes(b"")
        db.symlink_to(tmp_path / "real.sqlite")
    else:
        db.mkdir()
    for argv in (["label", "--suite", "gen200-ds1", "--limit", "1", "--store", db],
                 ["benchmark", "--suite", "gen200-ds1", "--limit", "1", "--policies", "greedy", "--store", db,
                  "--out", tmp_path / "lb"]):
        code, _, err = cli(*argv)
        assert code == EXIT_USAGE, (kind, err)
        one_line(err, "--store")


def test_schema_1_store_is_migrated_in_place(tmp_path):
    from uavgbs.store import SCHEMA_VERSION, ReferenceStore

    db = tmp_path / "refs.sqlite"
    first, _ = _label(db, limit=1)
    with sqlite3.connect(db) as c:  # what a store written before the meta table looks like
        c.execute("DROP TABLE meta")
        c.execute("PRAGMA user_version = 0")
    with ReferenceStore(db) as st:
        assert st.count() == 1
        assert dict(st.conn.execute("SELECT key, value FROM meta"))["schema"] == str(SCHEMA_VERSION)
        assert st.conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    again, _ = _label(db, limit=1)
    assert again["computed"] == 0 and again["hashes"] == first["hashes"]


@pytest.mark.slow
def test_ctrl_c_stops_a_sleeping_user_policy_in_a_pool_worker(tmp_path):
    """Before: a policy sleeping in a pool worker ignored Ctrl-C and the run went on."""
    pol = tmp_path / "sleepy.py"
    pol.write_text("import time\nclass Sleepy:\n    def act(self, obs, info):\n        time.sleep(600)\n")
    db = tmp_path / "refs.sqlite"
    p = subprocess.Popen([sys.executable, "-m", "uavgbs.cli", "benchmark", "--suite", "gen200-ds1", "--limit", "2",
                          "--workers", "2", "--batch-size", "1", "--policies", f"{pol}:Sleepy", "--store", str(db),
                          "--out", str(tmp_path / "lb"), "--decision-time-limit", "600"], env=ENV, cwd=str(ROOT),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=_ctrl_c_deliverable)
    try:
        _wait_rows(db, p, 2)  # the references are done: the evaluation (the sleeping policy) runs now
        time.sleep(2)
        kids = _children(p.pid)
        os.killpg(p.pid, signal.SIGINT)
        code = p.wait(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert code == EXIT_INTERRUPTED
    deadline = time.time() + 10
    while any(_alive(k) for k in kids) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(_alive(k) for k in kids)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_edited_contest_data_gets_its_own_reference_and_the_benchmark_runs(tmp_path, data_dir):
    """Edit a station of dataset 2 after labelling: the index is revalidated, the edited instance
    gets a new reference (before: the old "certified" one was reused and every benchmark crashed)."""
    import csv as csv_mod
    import shutil

    data = tmp_path / "data"
    data.mkdir()
    for ds in (1, 2):
        shutil.copy(data_dir / f"contest2019_dataset{ds}.csv", data / f"contest2019_dataset{ds}.csv")
    env = {**ENV, "UAVGBS_DATA": str(data)}
    db = tmp_path / "refs.sqlite"
    base = ["label", "--suite", "contest", "--store", str(db), "--adaptive-time-limit", "0", "--json"]

    def run(*argv):
        r = subprocess.run([sys.executable, "-m", "uavgbs.cli", *argv], capture_output=True, text=True, env=env,
                           cwd=str(ROOT), timeout=600)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    first = run(*base)
    assert first["computed"] == 2
    path = data / "contest2019_dataset2.csv"
    with open(path, newline="") as fh:
        table = list(csv_mod.reader(fh))
    table[5][1] = str(float(table[5][1]) + 1234.5)  # move one station 1.2 km in x
    with open(path, "w", newline="") as fh:
        csv_mod.writer(fh).writerows(table)
    again = run(*base)
    assert again["computed"] == 1  # the edited dataset only
    board = run("benchmark", "--suite", "contest", "--store", str(db), "--adaptive-time-limit", "0",
                "--policies", "greedy", "--out", str(tmp_path / "lb"), "--json")
    assert board["meta"]["instances"] == 2


@pytest.mark.slow
def test_folder_suite_gets_the_same_checks(tmp_path):
    """The hostile inputs of the built-in suites, on a folder suite (``--suite DIR``): a tampered
    reference is recomputed, a link planted in the export folder is refused."""
    exp = tmp_path / "suite"
    code, _, err = cli("suite", "export", "gen200-ds1", "--limit", "2", "--out", exp)
    assert code == 0, err
    db = tmp_path / "refs.sqlite"
    code, out, err = cli("label", "--suite", exp, "--store", db, "--adaptive-time-limit", "0", "--json")
    assert code == 0 and json.loads(out)["computed"] == 2, err
    with sqlite3.connect(db) as c:
        h, payload = c.execute("SELECT instance_hash, payload FROM refs LIMIT 1").fetchone()
        ref = json.loads(payload)
        ref["optimum"]["length"] *= 0.5  # a "certified" optimum half as long as its route flies
        c.execute("UPDATE refs SET payload = ? WHERE instance_hash = ?", (json.dumps(ref), h))
    code, out, err = cli("label", "--suite", exp, "--store", db, "--adaptive-time-limit", "0", "--json")
    assert code == 0 and json.loads(out)["replaced"] == 1 and "does not hold" in err, err
    victim = tmp_path / "victim"
    victim.write_text("keep")
    again = tmp_path / "again"
    again.mkdir()
    (again / "suite.yaml").symlink_to(victim)
    code, _, err = cli("suite", "export", exp, "--out", again)
    assert code == EXIT_USAGE
    one_line(err, "suite.yaml", "symbolic link")
    assert victim.read_text() == "keep"
