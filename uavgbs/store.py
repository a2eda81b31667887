"""Certified references of suite instances, computed once and kept in SQLite.

One row per (instance content hash, solver version) holds, as JSON:

- ``optimum``: the exact lexicographic optimum (count first, then length;
  :func:`baselines.labels.solve`), status, count, length, route;
- ``p_min=1`` and ``p_min=0.8``: the chance-constrained optima under the exact model;
- ``adaptive``: the exact closed-loop optimum's success probability at the deterministic
  optimum's station budget (:func:`baselines.adaptive.solve_adaptive`), or ``null`` with
  the reason (for instance its time limit, :data:`ADAPTIVE_TIME_LIMIT` s by default, kept in
  ``time_limit``: a later run with a larger limit computes it again);
- ``ceiling`` (suites that ask for it, e.g. ``failure-heavy``): the exact closed-loop ceiling,
  the best adaptive optimum over the budgets from the optimum's count up to
  :data:`CEILING_EXTRA` more (:func:`baselines.adaptive.closed_loop_ceiling`: success first,
  then expected length), its budget, ``E[L]`` and ``E[L | success]``, and where the
  :data:`CEILING_TIME_LIMIT` s limit ran out its status ``time_limit`` and the reason.

Trust: a reference read back is checked against its instance (:func:`verify_reference`: every
route re-simulated to its count and length) before it is used; a row that fails (or whose
payload does not parse) is recomputed and replaced, and the run says so.

Concurrency and crashes: the database runs in WAL mode with a busy timeout; each row is
written in its own transaction with ``INSERT OR IGNORE`` (two writers computing the same
reference store one row, the first; both computed the same thing), by the worker that computed
it, as soon as it is computed. SQLite's journal makes each transaction atomic, so a writer killed
mid-write leaves either the whole row or none.

Format: a ``meta`` table names the format (:data:`FORMAT`) and its schema version
(:data:`SCHEMA_VERSION`, also SQLite's ``user_version``); a store of schema 1 (no ``meta``) is
migrated in place; a file that is not SQLite, is corrupt, holds other tables or a newer schema is
refused in one line (:class:`StoreError`, exit status 2).

``SOLVER_VERSION`` names the solvers' semantics: bump it when a change to the label or
adaptive solvers could change a reference (the old rows stay, under the old version).
"""

from __future__ import annotations

import json
import math
import os
import re
import sqlite3
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from uavgbs_env.errors import LimitError, OutputPathError, UsageError
from uavgbs_env.instance import Instance

SOLVER_VERSION = "labels-1/adaptive-1"
STORE_ENV = "UAVGBS_STORE"
ADAPTIVE_TIME_LIMIT = 5.0
CEILING_EXTRA = 10
CEILING_TIME_LIMIT = 60.0
P_MINS = (1.0, 0.8)
FORMAT = "uavgbs-references"
SCHEMA_VERSION = 2  # 1: refs + suite_index; 2: + meta (format, schema)
SQLITE_MAGIC = b"SQLite format 3\x00"

SCHEMA = """
CREATE TABLE IF NOT EXISTS refs (
    instance_hash  TEXT NOT NULL,
    solver_version TEXT NOT NULL,
    instance_name  TEXT NOT NULL,
    n_stations     INTEGER NOT NULL,
    opt_status     TEXT NOT NULL,
    opt_count      INTEGER,
    opt_length     REAL,
    seconds        REAL NOT NULL,
    created        REAL NOT NULL,
    payload        TEXT NOT NULL,
    PRIMARY KEY (instance_hash, solver_version)
);
CREATE TABLE IF NOT EXISTS suite_index (
    suite         TEXT NOT NULL,
    version       INTEGER NOT NULL,
    idx           INTEGER NOT NULL,
    instance_hash TEXT NOT NULL,
    PRIMARY KEY (suite, version, idx)
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""
OUR_TABLES = {"refs", "suite_index", "meta"}
REF_COLUMNS = ["instance_hash", "solver_version", "instance_name", "n_stations", "opt_status", "opt_count",
               "opt_length", "seconds", "created", "payload"]


class StoreError(UsageError):
    """A reference store that is not ours, corrupt, or of a newer schema."""


def default_store_path() -> Path:
    env = os.environ.get(STORE_ENV)
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "uavgbs" / "references.sqlite"


def _plan_row(plan) -> dict[str, Any]:
    return {"status": plan.status, "count": plan.count, "length": plan.length, "route": plan.route,
            "success_probability": plan.success_probability, "seconds": plan.seconds}


def _remaining(deadline: float | None, what: str, instance: Instance) -> float | None:
    if deadline is None:
        return None
    left = deadline - time.time()
    if left <= 0:
        raise LimitError(f"{instance.name}: --time-limit reached before its {what} reference")
    return left


def compute_ceiling(instance: Instance, opt_count: int | None, time_limit: float = CEILING_TIME_LIMIT) -> dict[str, Any]:
    """The ``ceiling`` entry of a reference (see the module docstring), ``opt_count`` the optimum's count."""
    from baselines.adaptive import closed_loop_ceiling

    c = closed_loop_ceiling(instance, CEILING_EXTRA, time_limit, k0=opt_count)
    return {**c, "extra": CEILING_EXTRA, "time_limit": time_limit}


def ceiling_reference(instance: Instance, ref: dict[str, Any], deadline: float | None = None) -> dict[str, Any]:
    """The ``ceiling`` entry of ``ref`` (whose ``optimum`` is known), within ``deadline``."""
    count = ref["optimum"]["count"]
    if count is None:
        return {"status": "infeasible", "success_probability": 0.0, "reason": "no deterministic route",
                "extra": CEILING_EXTRA, "time_limit": CEILING_TIME_LIMIT}
    left = _remaining(deadline, "ceiling", instance)
    return compute_ceiling(instance, count, CEILING_TIME_LIMIT if left is None else min(CEILING_TIME_LIMIT, left))


def compute_reference(instance: Instance, adaptive_time_limit: float | None = ADAPTIVE_TIME_LIMIT,
                      deadline: float | None = None, ceiling: bool = False) -> dict[str, Any]:
    """The certified references of one instance (see the module docstring). The exact optima
    are proven or not stored: with ``deadline`` (``time.time()`` seconds, the run's
    ``--time-limit``) a solve still running then raises :class:`~uavgbs_env.errors.LimitError`
    and nothing is returned. ``adaptive_time_limit=None`` or ``0`` skips the adaptive optimum
    (recorded as skipped); ``ceiling``: add the closed-loop ceiling."""
    from baselines.labels import solve

    t0 = time.perf_counter()
    ref: dict[str, Any] = {"instance": instance.name, "n_stations": instance.n_stations}
    pms: list[tuple[str, float | None]] = [("optimum", None), *[(f"p_min={pm:g}", pm) for pm in P_MINS]]
    for key, pm in pms:
        plan = solve(instance, p_min=pm, prob_model="exact", time_limit=_remaining(deadline, key, instance))
        if plan.status == "time_limit":
            raise LimitError(f"{instance.name}: --time-limit reached while proving its {key} reference")
        ref[key] = _plan_row(plan)
    ref["adaptive"] = adaptive_reference(instance, ref, adaptive_time_limit, deadline)
    if ceiling:
        ref["ceiling"] = ceiling_reference(instance, ref, deadline)
    ref["seconds"] = time.perf_counter() - t0
    return ref


def adaptive_reference(instance: Instance, ref: dict[str, Any], adaptive_time_limit: float | None,
                       deadline: float | None = None) -> dict[str, Any]:
    """The ``adaptive`` entry of ``ref`` (whose ``optimum`` is known)."""
    opt = ref["optimum"]
    if opt["count"] is None:
        return {"status": "skipped", "reason": "no deterministic route", "success_probability": None}
    if not adaptive_time_limit:
        return {"status": "skipped", "reason": "adaptive references turned off", "success_probability": None,
                "time_limit": 0.0}
    from baselines.adaptive import solve_adaptive

    tl = adaptive_time_limit
    left = _remaining(deadline, "adaptive", instance)
    if left is not None and left < tl:
        tl = left
    ad = solve_adaptive(instance, budget=opt["count"], time_limit=tl)
    if ad.status == "time_limit":
        return {"status": "skipped", "budget": opt["count"], "success_probability": None, "time_limit": tl,
                "reason": f"exceeded the {tl:g} s time limit"}
    return {"status": ad.status, "budget": opt["count"], "success_probability": ad.success_probability,
            "expected_length": ad.expected_length, "seconds": ad.seconds}


def adaptive_limit_tried(ad: dict[str, Any]) -> float | None:
    """The time limit a skipped adaptive reference ran out of (``None``: not skipped for time)."""
    if ad.get("status") != "skipped" or ad.get("reason") == "no deterministic route":
        return None
    if isinstance(ad.get("time_limit"), (int, float)):
        return float(ad["time_limit"])
    m = re.search(r"the ([0-9.eE+-]+) s time limit", str(ad.get("reason", "")))  # rows of schema 1
    return float(m.group(1)) if m else 0.0


def verify_reference(instance: Instance, ref: Any) -> str | None:
    """Why a stored reference cannot be trusted for ``instance`` (``None``: it holds). Every
    stored route is re-simulated by the rules to its count and length; the keys and types are
    the ones :func:`compute_reference` writes."""
    from uavgbs_env.route import simulate

    if not isinstance(ref, dict):
        return "the payload is not an object"
    for key in ("optimum", *(f"p_min={pm:g}" for pm in P_MINS)):
        row = ref.get(key)
        if not isinstance(row, dict) or not isinstance(row.get("status"), str):
            return f"{key}: missing or malformed"
        route, count, length = row.get("route"), row.get("count"), row.get("length")
        if row["status"] == "optimal":
            if not isinstance(route, list) or not route or not all(isinstance(x, int) for x in route):
                return f"{key}: an optimum without a route"
            try:
                tr = simulate(instance, route)
            except Exception as exc:  # an id the instance does not have
                return f"{key}: its route cannot be simulated ({exc})"
            if not tr.feasible:
                return f"{key}: its route breaks a rule ({tr.reason})"
            if tr.count != count or not isinstance(length, (int, float)) \
                    or not math.isclose(tr.length, float(length), rel_tol=1e-9, abs_tol=1e-6):
                return (f"{key}: stored {count} stations / {length} m, the route flies {tr.count} stations / "
                        f"{tr.length:.6g} m")
        elif row["status"] == "infeasible":
            if route or count is not None:
                return f"{key}: infeasible with a route"
        else:
            return f"{key}: status {row['status']!r} is not a proven reference"
    ad = ref.get("adaptive")
    if not isinstance(ad, dict) or "success_probability" not in ad:
        return "adaptive: missing or malformed"
    p = ad["success_probability"]
    if p is not None and (not isinstance(p, (int, float)) or not 0.0 <= float(p) <= 1.0):
        return f"adaptive: success probability {p!r} is not a probability"
    opt = ref["optimum"]
    for pm in P_MINS:  # a chance constraint can only cost stations or metres (lexicographically)
        row = ref[f"p_min={pm:g}"]
        if row["status"] == "optimal" and (opt["status"] != "optimal" or
                                           (row["count"], row["length"] + 1e-6) < (opt["count"], opt["length"])):
            return f"p_min={pm:g}: beats the unconstrained optimum ({row['count']} < {opt['count']} stations)"
    return None


class ReferenceStore:
    """The SQLite store (one connection per instance of this class; open one per process)."""

    def __init__(self, path: str | Path | None = None, solver_version: str = SOLVER_VERSION,
                 timeout: float = 60.0):
        from uavgbs_env.paths import check_name_length, quote

        self.path = Path(path) if path is not None else default_store_path()
        self.solver_version = solver_version
        what = f"--store {quote(self.path)}"
        check_name_length(self.path, "--store")
        if self.path.is_symlink():
            raise OutputPathError(f"{what}: is a symbolic link; refusing to write through it")
        if self.path.is_dir():
            raise OutputPathError(f"{what}: is a folder, expected a file name")
        self._check_header(what)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.conn = sqlite3.connect(str(self.path), timeout=timeout, isolation_level=None)
        except (OSError, sqlite3.Error) as exc:
            raise OutputPathError(f"{what}: cannot open the reference store ({exc})") from None
        try:
            self.conn.execute(f"PRAGMA busy_timeout = {int(timeout * 1000)}")
            self._check_schema(what)
            # Switching a fresh file to WAL while another process does the same can fail at once with
            # "database is locked" (SQLite does not call the busy handler there): retry until the timeout.
            deadline = time.monotonic() + timeout
            while True:
                try:
                    self.conn.execute("PRAGMA journal_mode = WAL")
                    break
                except sqlite3.OperationalError as exc:
                    if "locked" not in str(exc) or time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
            self.conn.execute("PRAGMA synchronous = NORMAL")
            self._create()
        except sqlite3.DatabaseError as exc:
            self.conn.close()
            if isinstance(exc, sqlite3.OperationalError) and "readonly" in str(exc):
                raise OutputPathError(f"{what}: the store is read-only") from None
            raise StoreError(f"{what}: not a readable uavgbs reference store ({exc})") from None

    def _check_header(self, what: str) -> None:
        try:
            with open(self.path, "rb") as fh:
                head = fh.read(len(SQLITE_MAGIC))
        except FileNotFoundError:
            return
        except OSError as exc:
            raise OutputPathError(f"{what}: cannot read the reference store ({exc.strerror or exc})") from None
        if head and head != SQLITE_MAGIC:
            raise StoreError(f"{what}: not an SQLite database (not a uavgbs reference store); "
                             f"give another --store or remove the file")

    def _check_schema(self, what: str) -> None:
        tables = {r[0] for r in self.conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not tables:
            return
        if "refs" not in tables or tables - OUR_TABLES - {"sqlite_sequence"}:
            raise StoreError(f"{what}: an SQLite database of something else (tables: "
                             f"{', '.join(sorted(tables))[:120]}), not a uavgbs reference store")
        cols = [r[1] for r in self.conn.execute("PRAGMA table_info(refs)")]
        if cols != REF_COLUMNS:
            raise StoreError(f"{what}: its refs table has other columns ({', '.join(cols)[:120]}); "
                             f"not a uavgbs reference store")
        if "meta" in tables:
            meta = dict(self.conn.execute("SELECT key, value FROM meta"))
            if meta.get("format") != FORMAT:
                raise StoreError(f"{what}: format {meta.get('format')!r}, expected {FORMAT!r}")
            try:
                schema = int(meta.get("schema", "0"))
            except ValueError:
                schema = -1
            if schema > SCHEMA_VERSION:
                raise StoreError(f"{what}: schema {schema} was written by a newer uavgbs (this one reads up to "
                                 f"{SCHEMA_VERSION}); upgrade, or give another --store")
            if schema < 1:
                raise StoreError(f"{what}: unknown schema {meta.get('schema')!r}")

    def _create(self) -> None:
        """Create the tables, or migrate a store of an older schema (1: no ``meta``) in place."""
        cur = self.conn.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            for statement in SCHEMA.split(";"):  # (executescript would commit at once)
                if statement.strip():
                    cur.execute(statement)
            cur.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('format', ?)", (FORMAT,))
            cur.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
            cur.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            cur.execute("COMMIT")
        except BaseException:
            cur.execute("ROLLBACK")
            raise

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> ReferenceStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @staticmethod
    def _decode(payload: Any) -> dict[str, Any] | None:
        try:
            ref = json.loads(payload)
        except (TypeError, ValueError):
            return None
        return ref if isinstance(ref, dict) else None

    def get(self, instance_hash: str) -> dict[str, Any] | None:
        """The stored reference (``None``: none, or a payload that does not parse)."""
        return self.lookup(instance_hash)[1]

    def lookup(self, instance_hash: str) -> tuple[bool, dict[str, Any] | None]:
        """(is there a row, its reference or ``None`` when its payload does not parse)."""
        row = self.conn.execute("SELECT payload FROM refs WHERE instance_hash = ? AND solver_version = ?",
                                (instance_hash, self.solver_version)).fetchone()
        return (row is not None), (self._decode(row[0]) if row else None)

    def get_many(self, hashes: Iterable[str]) -> dict[str, dict[str, Any]]:
        """The stored references of ``hashes`` whose payload parses (see :func:`verify_reference`
        for the check against the instance)."""
        out: dict[str, dict[str, Any]] = {}
        hs = list(dict.fromkeys(hashes))
        for k in range(0, len(hs), 500):
            chunk = hs[k:k + 500]
            q = (f"SELECT instance_hash, payload FROM refs WHERE solver_version = ? "
                 f"AND instance_hash IN ({','.join('?' * len(chunk))})")
            for h, payload in self.conn.execute(q, (self.solver_version, *chunk)):
                ref = self._decode(payload)
                if ref is not None:
                    out[h] = ref
        return out

    def put(self, instance_hash: str, ref: dict[str, Any], replace: bool = False) -> bool:
        """Store one reference in its own transaction; ``False`` if the row was already there
        (``replace=True``: overwrite it, for a row found wrong, an adaptive reference computed
        again, or a reference that gained an entry such as ``ceiling``)."""
        opt = ref["optimum"]
        payload = json.dumps(ref, allow_nan=False, default=_json_default)
        cur = self.conn.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            cur.execute(f"INSERT OR {'REPLACE' if replace else 'IGNORE'} INTO refs (instance_hash, solver_version, "
                        "instance_name, n_stations, opt_status, opt_count, opt_length, seconds, created, payload) "
                        "VALUES (?,?,?,?,?,?,?,?,?,?)",
                        (instance_hash, self.solver_version, ref["instance"], int(ref["n_stations"]), opt["status"],
                         opt["count"], opt["length"], float(ref["seconds"]), time.time(), payload))
            added = cur.rowcount == 1
            cur.execute("COMMIT")
        except BaseException:
            cur.execute("ROLLBACK")
            raise
        return added

    def suite_hashes(self, suite: str, version: int) -> dict[int, str]:
        """Content hashes of a suite's instances recorded by earlier runs (index -> hash)."""
        return {int(k): h for k, h in self.conn.execute(
            "SELECT idx, instance_hash FROM suite_index WHERE suite = ? AND version = ?", (suite, int(version)))}

    def put_suite_hashes(self, suite: str, version: int, hashes: dict[int, str]) -> None:
        """Record index -> content hash (a changed instance, e.g. edited contest data, replaces
        its old entry: the index is revalidated on every run)."""
        cur = self.conn.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            cur.executemany("INSERT OR REPLACE INTO suite_index (suite, version, idx, instance_hash) VALUES (?,?,?,?)",
                            [(suite, int(version), int(k), h) for k, h in hashes.items()])
            cur.execute("COMMIT")
        except BaseException:
            cur.execute("ROLLBACK")
            raise

    def count(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM refs WHERE solver_version = ?",
                                     (self.solver_version,)).fetchone()[0])


def _json_default(x):
    if hasattr(x, "item"):
        return x.item()
    raise TypeError(f"not JSON: {type(x).__name__}")
