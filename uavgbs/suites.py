"""Named, versioned benchmark suites: fixed instance sets with certified references.

A suite is a recipe, not a folder: the contest workbooks (read from the data folder,
``uavgbs_env.loaders.data_dir()``) or seeded generated instances (instance ``k`` of a
generated suite is :func:`uavgbs_env.generator.generate_family` with seed ``seed + k``,
redrawn from the same stream until :func:`baselines.labels.is_feasible`). The same name
and version give the same instances on every machine; :func:`content_hash` identifies an
instance by what it *is* (ids, coordinates, kinds, problem flags and parameters, never its
name), and the reference store is keyed by that hash. The ``failure-heavy`` suite is the
held-out split of :data:`uavgbs_env.distribution.FAILURE_HEAVY` (instance ``k``:
:func:`~uavgbs_env.distribution.failure_heavy_instance` of split ``held_out``, the families
alternating, tight boxes at even ``k``), and its references also hold the exact closed-loop
ceiling (``ceiling=True``, :func:`uavgbs.store.compute_ceiling`).

A change to a suite's recipe must bump its ``version``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uavgbs_env.errors import UsageError
from uavgbs_env.instance import Instance
from uavgbs_env.params import get_preset

HASH_FORMAT = "uavgbs-instance-sha256/1"


def content_hash(instance: Instance) -> str:
    """SHA-256 of the instance's content: ids (int64), coordinates (float64 bits), kinds,
    problem flags, in node order, the eight parameters (float64 bits, field order) and, only
    when some station's own ``p`` differs from the instance's (:attr:`Instance.heterogeneous`),
    every node's success probability (float64 bits): an instance with the scalar ``p`` hashes
    as before. The name and source path are not part of it."""
    h = hashlib.sha256(HASH_FORMAT.encode())
    h.update(struct.pack("<q", instance.n))
    h.update(np.ascontiguousarray(instance.ids, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(instance.xyz, dtype="<f8").tobytes())
    h.update("".join(instance.kinds.tolist()).encode("ascii"))
    h.update(np.ascontiguousarray(instance.problem, dtype=np.uint8).tobytes())
    pr = instance.params.to_dict()
    for k in ("alpha1", "alpha2", "beta1", "beta2", "theta", "delta", "p", "cap"):
        h.update(k.encode() + struct.pack("<d", float(pr[k])))
    if instance.heterogeneous:
        h.update(b"p_j" + np.ascontiguousarray(instance.reliability, dtype="<f8").tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class Suite:
    """A named, versioned instance set.

    ``family``: ``contest`` (the two datasets), ``failure-heavy`` (see the module docstring) or
    a generator family (``uniform``, ``clustered``, ``corridor``); ``size``: number of
    instances; ``seed``: seed of instance 0 (instance ``k`` uses ``seed + k``); ``ceiling``:
    its references hold the closed-loop ceiling."""

    name: str
    version: int
    family: str
    size: int
    n_stations: int | None = None
    preset: str | None = None
    seed: int = 0
    description: str = ""
    reliability: str | None = None  # per-station p_j of problem stations (generator spec, e.g. "beta:8,2")
    index_cache = True  # the store may remember instance k's hash (a recipe's instances never change)
    ceiling: bool = False

    def __len__(self) -> int:
        return self.size

    @property
    def ident(self) -> str:
        return f"{self.name}@v{self.version}"

    def info(self) -> dict:
        params: dict[str, Any]
        if self.family == "contest":
            params = {"ds1": get_preset("ds1").to_dict(), "ds2": get_preset("ds2").to_dict()}
            stations = "611 / 325"
        elif self.family == "failure-heavy":
            from uavgbs_env.distribution import FAILURE_HEAVY

            assert self.preset is not None  # the failure-heavy suite names its preset (ds2)
            params = get_preset(self.preset).to_dict()
            stations = "{}-{} / {}-{}".format(*FAILURE_HEAVY.tight_n, *FAILURE_HEAVY.n_range)
        else:
            assert self.preset is not None  # every generator suite (SUITES) names its preset
            params = get_preset(self.preset).to_dict()
            stations = str(self.n_stations)
        return {"name": self.name, "version": self.version, "size": self.size, "family": self.family,
                "stations": stations, "preset": self.preset or "ds1 / ds2", "seed": self.seed,
                "params": params, "description": self.description, "ceiling": self.ceiling,
                **({"reliability": self.reliability} if self.reliability else {})}

    def instance(self, k: int) -> Instance:
        """Instance ``k`` (0-based), built afresh (not cached: 1 000 instances of 800 stations
        would hold gigabytes of distance matrices)."""
        if not 0 <= k < self.size:
            raise UsageError(f"suite {self.name}: instance {k} out of range 0..{self.size - 1}")
        return self._build(k)

    def instance_name(self, k: int) -> str:
        """The name of instance ``k`` (its last part is the stem of its exported files)."""
        return f"{self.name}/ds{k + 1}" if self.family == "contest" else f"{self.name}/{k:04d}"

    def _build(self, k: int) -> Instance:
        if self.family == "contest":
            from uavgbs_env.loaders import contest_instance

            ds = k + 1
            inst = contest_instance(ds)
            inst = inst.with_params(get_preset(f"ds{ds}"))
            return _renamed(inst, self.instance_name(k))
        from baselines.labels import is_feasible  # the feasibility predicate (L1, imported here by L3)

        if self.family == "failure-heavy":
            from uavgbs_env.distribution import FAILURE_HEAVY, failure_heavy_instance

            fam = FAILURE_HEAVY.families[k % len(FAILURE_HEAVY.families)]
            inst = failure_heavy_instance("held_out", self.seed + k, require=is_feasible, family=fam)
            return _renamed(inst, f"{self.name}/{k:04d}-{fam}")
        from uavgbs_env.generator import generate_family

        assert self.preset is not None and self.n_stations is not None  # every generator suite (SUITES) sets both
        return generate_family(self.family, int(self.n_stations), self.seed + k, get_preset(self.preset),
                               require_feasible=is_feasible, name=self.instance_name(k),
                               reliability=self.reliability)

    def instances(self, limit: int | None = None) -> Iterator[Instance]:
        for k in range(self.size if limit is None else min(limit, self.size)):
            yield self.instance(k)


def _renamed(inst: Instance, name: str) -> Instance:
    return inst.renamed(name)


SUITES: dict[str, Suite] = {s.name: s for s in (
    Suite("contest", 1, "contest", 2, description="the 2019 contest datasets: ds1 (611 stations, preset ds1) and "
                                                   "ds2 (325 stations, preset ds2)"),
    Suite("gen200-ds1", 1, "uniform", 100, 200, "ds1", 1_500_000, "uniform box like the contest data, ds1 limits"),
    Suite("gen200-ds2", 1, "uniform", 100, 200, "ds2", 1_600_000, "uniform box, ds2 (tighter) limits"),
    Suite("clustered200", 1, "clustered", 100, 200, "ds1", 1_700_000, "stations in Gaussian clusters, ds1 limits"),
    Suite("corridor200", 1, "corridor", 100, 200, "ds1", 1_800_000, "stations along the A-B corridor, ds1 limits"),
    Suite("gen800", 1, "uniform", 100, 800, "ds1", 1_900_000, "uniform box, 800 stations, ds1 limits"),
    Suite("gen200-ds1-1k", 1, "uniform", 1000, 200, "ds1", 1_500_000,
          "1 000 instances of gen200-ds1's stream (its first 100 are gen200-ds1)"),
    Suite("hetp200", 1, "uniform", 100, 200, "ds1", 2_000_000,
          "uniform box, ds1 limits; each problem station has its own p_j ~ Beta(4, 1) (mean 0.8)",
          reliability="beta:4,1"),
    Suite("failure-heavy", 1, "failure-heavy", 10, None, "ds2", 0,
          "held-out tight boxes and long missions, ds2, problem share 0.5-0.7; references hold the exact "
          "closed-loop ceiling", ceiling=True),
)}


def get_suite(name: str) -> Suite:
    try:
        return SUITES[name]
    except KeyError:
        raise UsageError(f"unknown suite {name!r}; known suites: {', '.join(SUITES)} (see `uavgbs suites`)") from None


def suites_table(suites: Sequence[Suite] | None = None) -> str:
    rows = [s.info() for s in (suites or list(SUITES.values()))]
    head = "| name | version | size | family | stations | preset | seed | description |"
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['name']} | {r['version']} | {r['size']} | {r['family']} | {r['stations']} | "
                     f"{r['preset']} | {r['seed'] if r['family'] != 'contest' else '-'} | {r['description']} |")
    return "\n".join(lines)


def export_suite(suite: Suite, out: str | Path, limit: int | None = None, formats: Sequence[str] = ("json", "csv")) \
        -> dict:
    """Write every instance as ``<k>.json`` (nodes and parameters) and ``<k>.csv`` (nodes) and
    ``manifest.json`` (suite, version, parameters, per instance file names and content hash).
    Every target is checked before the first instance is built and written atomically
    (:mod:`uavgbs_env.paths`: a link planted in the folder is refused, never written through)."""
    from uavgbs_env.loaders import save_instance
    from uavgbs_env.paths import atomic_write, atomic_write_text, check_output_files, make_output_dir

    formats = list(dict.fromkeys(formats))
    if not formats:
        raise UsageError("--format: give json, csv or json,csv")
    bad = sorted(set(formats) - {"json", "csv"})
    if bad:
        raise UsageError(f"unknown export format(s) {bad}; use json and/or csv")
    n = suite.size if limit is None else min(limit, suite.size)
    stems = [_stem(suite.instance_name(k)) for k in range(n)]
    check_output_files(out, ["manifest.json", "manifest.csv", "suite.yaml",
                             *[f"{s}.{f}" for s in stems for f in formats]], "--out")
    out = make_output_dir(out, "--out")
    rows: list[dict[str, Any]] = []
    for k, inst in enumerate(suite.instances(limit)):
        stem = stems[k]
        files = {}
        for fmt in formats:
            path = out / f"{stem}.{fmt}"
            save_instance(inst, path)
            files[fmt] = path.name
        rows.append({"index": k, "name": inst.name, "n_stations": inst.n_stations, "hash": content_hash(inst),
                     "params": inst.params.to_dict(), "files": files,
                     "file_sha256": {f: hashlib.sha256((out / p).read_bytes()).hexdigest() for f, p in files.items()}})
    manifest = {"suite": suite.name, "version": suite.version, "hash_format": HASH_FORMAT, **{
        k: v for k, v in suite.info().items() if k not in ("name", "version")}, "exported": len(rows),
        "formats": formats, "instances": rows}
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=1), "--out")
    _write_suite_yaml(out, suite, [r["files"]["json"] if "json" in r["files"] else r["files"]["csv"] for r in rows],
                      None if "json" in formats else (suite.preset or "ds1"))
    with atomic_write(out / "manifest.csv", "w", "--out", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["index", "name", "n_stations", "hash", *[f"file_{f}" for f in formats]])
        for r in rows:
            w.writerow([r["index"], r["name"], r["n_stations"], r["hash"], *[r["files"][f] for f in formats]])
    return manifest


def _stem(name: str) -> str:
    """The stem of an instance's exported files: the last part of its name (a folder suite's
    instance, named by its file, without the file's extension)."""
    stem = name.split("/")[-1]
    return Path(stem).stem if Path(stem).suffix.lower() in (".json", ".csv", ".xlsx") else stem


def _write_suite_yaml(out: Path, suite: Suite, files: list[str], preset: str | None) -> None:
    """``suite.yaml``: the export is itself a folder suite (``uavgbs benchmark --suite DIR``) of
    its JSON files (they carry their parameters; CSV only: under ``preset``), in suite order."""
    from uavgbs_env.paths import atomic_write_text

    lines = [f"# written by `uavgbs suite export {suite.name}`: a folder suite (uavgbs benchmark --suite DIR)",
             f"name: {json.dumps(suite.name)}", f"version: {int(suite.version)}",
             f"description: {json.dumps(suite.description or suite.name)}"]
    if preset is not None:
        lines.append(f"preset: {preset}")
    lines.append("files:")
    lines += [f"  - {json.dumps(f)}" for f in files]
    atomic_write_text(out / "suite.yaml", "\n".join(lines) + "\n", "--out")
