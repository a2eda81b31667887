"""Certified references of suite instances, computed once and kept in SQLite.

One row per (instance content hash, solver version) holds, as JSON:

- ``optimum``: the exact lexicographic optimum (count first, then length;
  :func:`baselines.labels.solve`), status, count, length, route;
- ``p_min=1`` and ``p_min=0.8``: the chance-constrained optima under the exact model;
- ``adaptive``: the exact closed-loop optimum's success probability at the deterministic
  optimum's station budget (:func:`baselines.adaptive.solve_adaptive`), or ``null`` with
  the reason (for instance its time limit, :data:`ADAPTIVE_TIME_LIMIT` s by default);
- ``ceiling`` (suites that ask for it, e.g. ``failure-heavy``): the exact closed-loop ceiling,
  the best adaptive optimum over the budgets from the optimum's count up to
  :data:`CEILING_EXTRA` more (:func:`baselines.adaptive.closed_loop_ceiling`: success first,
  then expected length), its budget, ``E[L]`` and ``E[L | success]``, and where the
  :data:`CEILING_TIME_LIMIT` s limit ran out its status ``time_limit`` and the reason.

Concurrency and crashes: the database runs in WAL mode with a busy timeout; each row is
written in its own transaction with ``INSERT OR IGNORE`` (two writers computing the same
reference store one row, the first; both computed the same thing). SQLite's journal makes
each transaction atomic, so a writer killed mid-write leaves either the whole row or none.

``SOLVER_VERSION`` names the solvers' semantics: bump it when a change to the label or
adaptive solvers could change a reference (the old rows stay, under the old version).
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from uavgbs_env.errors import OutputPathError
from uavgbs_env.instance import Instance

SOLVER_VERSION = "labels-1/adaptive-1"
STORE_ENV = "UAVGBS_STORE"
ADAPTIVE_TIME_LIMIT = 5.0
CEILING_EXTRA = 10
CEILING_TIME_LIMIT = 60.0
P_MINS = (1.0, 0.8)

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
"""


def default_store_path() -> Path:
    env = os.environ.get(STORE_ENV)
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "uavgbs" / "references.sqlite"


def _plan_row(plan) -> dict[str, Any]:
    return {"status": plan.status, "count": plan.count, "length": plan.length, "route": plan.route,
            "success_probability": plan.success_probability, "seconds": plan.seconds}


def compute_ceiling(instance: Instance, opt_count: int | None, time_limit: float = CEILING_TIME_LIMIT) -> dict[str, Any]:
    """The ``ceiling`` entry of a reference (see the module docstring), ``opt_count`` the optimum's count."""
    from baselines.adaptive import closed_loop_ceiling

    c = closed_loop_ceiling(instance, CEILING_EXTRA, time_limit, k0=opt_count)
    return {**c, "extra": CEILING_EXTRA, "time_limit": time_limit}


def compute_reference(instance: Instance, adaptive_time_limit: float | None = ADAPTIVE_TIME_LIMIT,
                      ceiling: bool = False) -> dict[str, Any]:
    """The certified references of one instance (see the module docstring). No time limit
    on the exact optima: a reference is proven or not stored. ``adaptive_time_limit=None``
    or ``0`` skips the adaptive optimum (recorded as skipped); ``ceiling``: add the
    closed-loop ceiling."""
    from baselines.labels import solve

    t0 = time.perf_counter()
    opt = solve(instance)
    ref: dict[str, Any] = {"instance": instance.name, "n_stations": instance.n_stations,
                           "optimum": _plan_row(opt)}
    for pm in P_MINS:
        ref[f"p_min={pm:g}"] = _plan_row(solve(instance, p_min=pm, prob_model="exact"))
    if not opt.found:
        ref["adaptive"] = {"status": "skipped", "reason": "no deterministic route", "success_probability": None}
    elif not adaptive_time_limit:
        ref["adaptive"] = {"status": "skipped", "reason": "adaptive references turned off",
                           "success_probability": None}
    else:
        from baselines.adaptive import solve_adaptive

        ad = solve_adaptive(instance, budget=opt.count, time_limit=adaptive_time_limit)
        if ad.status == "time_limit":
            ref["adaptive"] = {"status": "skipped", "budget": opt.count, "success_probability": None,
                               "reason": f"exceeded the {adaptive_time_limit:g} s time limit"}
        else:
            ref["adaptive"] = {"status": ad.status, "budget": opt.count, "success_probability": ad.success_probability,
                               "expected_length": ad.expected_length, "seconds": ad.seconds}
    if ceiling:
        ref["ceiling"] = compute_ceiling(instance, opt.count) if opt.found else \
            {"status": "infeasible", "success_probability": 0.0, "reason": "no deterministic route",
             "extra": CEILING_EXTRA, "time_limit": CEILING_TIME_LIMIT}
    ref["seconds"] = time.perf_counter() - t0
    return ref


class ReferenceStore:
    """The SQLite store (one connection per instance of this class; open one per process)."""

    def __init__(self, path: str | Path | None = None, solver_version: str = SOLVER_VERSION,
                 timeout: float = 60.0):
        self.path = Path(path) if path is not None else default_store_path()
        self.solver_version = solver_version
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.conn = sqlite3.connect(str(self.path), timeout=timeout, isolation_level=None)
        except (OSError, sqlite3.Error) as exc:
            raise OutputPathError(f"--store {self.path}: cannot open the reference store ({exc})") from None
        self.conn.execute(f"PRAGMA busy_timeout = {int(timeout * 1000)}")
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
        self.conn.executescript(SCHEMA)

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> ReferenceStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def get(self, instance_hash: str) -> dict[str, Any] | None:
        row = self.conn.execute("SELECT payload FROM refs WHERE instance_hash = ? AND solver_version = ?",
                                (instance_hash, self.solver_version)).fetchone()
        return json.loads(row[0]) if row else None

    def get_many(self, hashes: Iterable[str]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        hs = list(dict.fromkeys(hashes))
        for k in range(0, len(hs), 500):
            chunk = hs[k:k + 500]
            q = (f"SELECT instance_hash, payload FROM refs WHERE solver_version = ? "
                 f"AND instance_hash IN ({','.join('?' * len(chunk))})")
            for h, payload in self.conn.execute(q, (self.solver_version, *chunk)):
                out[h] = json.loads(payload)
        return out

    def put(self, instance_hash: str, ref: dict[str, Any], replace: bool = False) -> bool:
        """Store one reference in its own transaction; ``False`` if the row was already there
        (``replace``: overwrite it, for a reference that gained an entry such as ``ceiling``)."""
        opt = ref["optimum"]
        payload = json.dumps(ref, allow_nan=False, default=_json_default)
        cur = self.conn.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            verb = "REPLACE" if replace else "IGNORE"
            cur.execute(f"INSERT OR {verb} INTO refs (instance_hash, solver_version, instance_name, n_stations, "
                        "opt_status, opt_count, opt_length, seconds, created, payload) VALUES (?,?,?,?,?,?,?,?,?,?)",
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
        cur = self.conn.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            cur.executemany("INSERT OR IGNORE INTO suite_index (suite, version, idx, instance_hash) VALUES (?,?,?,?)",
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
