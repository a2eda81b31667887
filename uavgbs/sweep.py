"""``uavgbs sweep --config sweep.yaml``: training sweeps on Ray Tune, one trial per configuration.

The config (YAML or JSON) names :class:`agents.config.TrainConfig` fields::

    name: lr-and-seeds
    out: runs/sweep                 # trial k trains into out/trial-k (train.py's output layout)
    base:                           # fields every trial shares
      instance: generated:30:0
      timesteps: 512
      eval_freq: 256
    grid:                           # the cartesian product: one trial per combination
      seed: [0, 1]
      learning_rate: [0.001]
    trials:                         # and/or explicit configurations (added after the grid)
      - {seed: 7, ent_coef: 0.0}
    max_concurrent: 2               # default: the Ray CPUs
    cpus_per_trial: 1

Every periodic evaluation of :func:`agents.training.train` is reported to Tune
(``tune.report``): ``success_rate``, ``optimal_count_rate``, ``mean_count_gap``,
``mean_length_gap`` and ``objective`` (smaller is better)::

    objective = 100 * (1 - success_rate) + mean_count_gap + mean_length_gap / 100

(a missing gap counts as 100 stations, a missing length gap as 0). At the end the
sweep prints a results table (last and best objective per trial, also in
``out/sweep_results.csv`` and ``.json``) and the best trial's ``best_model.zip``.

Implementation note: :func:`agents.training.train` has no evaluation hook, so in each
trial's own process the sweep swaps ``agents.training._Callback`` for a subclass whose
``evaluate_now`` reports the row it just computed; training itself is unchanged.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import re
from pathlib import Path
from typing import Any

from uavgbs_env.errors import UsageError

METRICS = ("success_rate", "optimal_count_rate", "mean_count_gap", "mean_length_gap")
MAX_TRIALS = 10_000  # a grid is counted (the product of its list lengths) before any trial is built
OUTPUT_FILES = ("sweep_results.json", "sweep_results.csv")


def objective(row: dict[str, Any]) -> float:
    def val(x, missing):
        return float(x) if x is not None and math.isfinite(float(x)) else missing
    return (100.0 * (1.0 - val(row.get("success_rate"), 0.0)) + val(row.get("mean_count_gap"), 100.0)
            + val(row.get("mean_length_gap"), 0.0) / 100.0)


def load_config(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"--config {p}: no such file")
    text = p.read_text()
    if p.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise UsageError("a YAML sweep config needs pyyaml: pip install -e \".[distributed]\" (or use JSON)") \
                from None
        try:
            cfg = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise UsageError(f"--config {p}: not valid YAML ({str(exc).splitlines()[0]})") from None
    else:
        try:
            cfg = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(f"--config {p}: not valid JSON ({exc})") from None
    if not isinstance(cfg, dict):
        raise UsageError(f"--config {p}: expected a mapping with base / grid / trials")
    return cfg


def expand(cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """The trials' TrainConfig dicts (base + each grid combination, then each explicit trial)."""
    from agents.config import TrainConfig

    known = set(TrainConfig.__dataclass_fields__)
    extra = sorted(set(cfg) - {"name", "out", "base", "grid", "trials", "max_concurrent", "cpus_per_trial"})
    if extra:
        raise UsageError(f"sweep config: unknown key(s) {extra}; expected name, out, base, grid, trials, "
                         f"max_concurrent, cpus_per_trial")
    for key, kind in (("base", dict), ("grid", dict), ("trials", list)):
        if cfg.get(key) is not None and not isinstance(cfg[key], kind):
            raise UsageError(f"sweep config: {key} must be a {'mapping' if kind is dict else 'list'}, "
                             f"not {type(cfg[key]).__name__}")
    base = dict(cfg.get("base") or {})
    grid = dict(cfg.get("grid") or {})
    explicit = list(cfg.get("trials") or [])
    for where, d in [("base", base), ("grid", grid), *[(f"trials[{k}]", t) for k, t in enumerate(explicit)]]:
        if not isinstance(d, dict):
            raise UsageError(f"sweep config: {where} must be a mapping")
        bad = sorted(set(d) - known)
        if bad:
            raise UsageError(f"sweep config: {where}: unknown TrainConfig field(s) {bad}")
        if {"out", "resume"} & set(d):
            raise UsageError(f"sweep config: {where}: out / resume are set by the sweep")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise UsageError(f"sweep config: grid.{k} must be a non-empty list")
    n_grid = math.prod(len(v) for v in grid.values()) if grid else 0
    if n_grid + len(explicit) > MAX_TRIALS:
        raise UsageError(f"sweep config: {n_grid:,} grid combinations and {len(explicit)} trials; at most "
                         f"{MAX_TRIALS:,} trials per sweep")
    for k in ("max_concurrent", "cpus_per_trial"):
        v = cfg.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < (0 if k == "max_concurrent" else 1)):
            raise UsageError(f"sweep config: {k} {v!r}: must be an integer >= {0 if k == 'max_concurrent' else 1}")
    trials = []
    if grid:
        keys = list(grid)
        for combo in itertools.product(*(grid[k] for k in keys)):
            trials.append({**base, **dict(zip(keys, combo))})
    trials += [{**base, **t} for t in explicit]
    if not trials:
        trials = [base]
    for k, t in enumerate(trials):
        check_trial(t, f"trial {k}")
    return trials


def check_trial(t: dict[str, Any], where: str) -> None:
    """A trial's values under TrainConfig's one rule (:meth:`agents.config.TrainConfig.validate`:
    types, ranges, combinations): a trial with ``timesteps: -5`` is refused here, not "completed"."""
    from agents.config import TrainConfig, coerce
    from uavgbs_env.errors import ArgumentError

    try:
        TrainConfig(**{k: coerce(k, v, f"sweep config: {where}") for k, v in t.items()}).validate()
    except ArgumentError as exc:
        msg = str(exc)
        raise UsageError(msg if msg.startswith("sweep config") else f"sweep config: {where}: {msg}") from None


def _trial(space: dict[str, Any]) -> None:
    """One Tune trial: train with the reporting callback (runs in a Ray worker)."""
    from ray import tune

    config = space["trial"]
    from agents import training
    from agents.config import TrainConfig

    class _Reporting(training._Callback):
        def evaluate_now(self, model, tag: str = "") -> dict:
            row = super().evaluate_now(model, tag)
            step = row.get("timesteps") if row else None
            if row and step != getattr(self, "_reported", None):
                assert step is not None  # evaluate_now's rows always carry "timesteps"
                self._reported = step
                m = {k: (float(row[k]) if row.get(k) is not None and math.isfinite(float(row[k])) else None)
                     for k in METRICS}
                tune.report({**{k: v for k, v in m.items() if v is not None}, "objective": objective(m),
                             "timesteps": int(step), "wall_seconds": float(row.get("wall_seconds", 0.0)),
                             "tag": tag, "out": config["out"]})
            return row

    # this trial's process only (see the module docstring); setattr: rebinding a class name on purpose
    setattr(training, "_Callback", _Reporting)  # noqa: B010
    cfg = TrainConfig.from_dict({**config["train"], "out": config["out"], "progress": False,
                                          "resume": False})
    training.train(cfg, log=lambda *a, **k: None)


def run_sweep(cfg: dict[str, Any], out: str | Path | None = None, workers: int | None = None,
              address: str | None = None) -> dict[str, Any]:
    from uavgbs_env.paths import atomic_write, atomic_write_text, check_output_files, make_output_dir

    from .backends import init_ray, require_ray

    trials = expand(cfg)
    out_arg = out or cfg.get("out") or "runs/sweep"
    if not isinstance(out_arg, (str, Path)):
        raise UsageError(f"sweep config: out {out_arg!r} must be a folder name")
    check_output_files(out_arg, OUTPUT_FILES, "--out")  # before any trial runs
    require_ray()
    from ray import tune

    out = make_output_dir(out_arg, "--out").resolve()
    cpus = int(cfg.get("cpus_per_trial", 1))
    init_ray(workers or min(len(trials), os.cpu_count() or 1), address)
    space = [{"train": t, "out": str(out / f"trial-{k:03d}"), "index": k} for k, t in enumerate(trials)]
    tuner = tune.Tuner(
        tune.with_resources(_trial, {"cpu": cpus}),
        param_space={"trial": tune.grid_search(space)},
        tune_config=tune.TuneConfig(metric="objective", mode="min",
                                    max_concurrent_trials=int(cfg.get("max_concurrent", 0)) or None),
        run_config=tune.RunConfig(name=str(cfg.get("name", "sweep")), storage_path=str(out / "tune"), verbose=0),
    )
    grid = tuner.fit()
    rows = []
    # ray's ResultGrid has __len__/__getitem__ (iterable at run time) but declares no __iter__
    for res in grid:  # type: ignore[attr-defined]
        t = res.config["trial"]
        hist = res.metrics_dataframe.to_dict("records") if res.metrics_dataframe is not None else []
        objs = [h["objective"] for h in hist if h.get("objective") is not None]
        last = res.metrics or {}
        rows.append({"trial": t["index"], "out": t["out"], **{k: t["train"].get(k) for k in sorted(t["train"])},
                     "reports": len(hist), "timesteps": last.get("timesteps"),
                     "last_objective": last.get("objective"), "best_objective": min(objs) if objs else None,
                     "success_rate": last.get("success_rate"), "mean_count_gap": last.get("mean_count_gap"),
                     "mean_length_gap": last.get("mean_length_gap"),
                     "best_model": str(Path(t["out"]) / "best_model.zip"),
                     "error": error_line(res.error) if res.error else ""})
    rows.sort(key=lambda r: r["trial"])
    ok = [r for r in rows if r["best_objective"] is not None and not r["error"]]
    best = min(ok, key=lambda r: (r["best_objective"], r["trial"])) if ok else None
    summary = {"name": cfg.get("name", "sweep"), "out": str(out), "trials": rows,
               "best": best, "best_checkpoint": best["best_model"] if best else None}
    atomic_write_text(out / "sweep_results.json", json.dumps(summary, indent=1, default=str), "--out")
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with atomic_write(out / "sweep_results.csv", "w", "--out", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    return summary


def error_line(error: BaseException | str) -> str:
    """A failed trial's error as one line: its last line that names the exception (Ray's first
    line is ``ray::ImplicitFunc.train() (pid=..)``), colour codes stripped, at most 200 characters."""
    from uavgbs_env.errors import one_line

    lines = [one_line(x).strip() for x in str(error).splitlines()]
    lines = [x for x in lines if x]
    named = [m for m in (re.search(r"\b[A-Za-z_][\w.]*(Error|Exception|Interrupt)\b.*", x) for x in lines) if m]
    return (named[-1].group(0) if named else lines[0] if lines else type(error).__name__)[:200]


def results_table(summary: dict[str, Any]) -> str:
    rows = summary["trials"]
    varied = [k for k in (rows[0] if rows else {}) if k not in (
        "trial", "out", "reports", "timesteps", "last_objective", "best_objective", "success_rate", "mean_count_gap",
        "mean_length_gap", "best_model", "error") and len({json.dumps(r.get(k), default=str) for r in rows}) > 1]

    def f(x, spec=".4g"):
        return "-" if x is None else format(x, spec) if isinstance(x, (int, float)) else str(x)
    head = ["trial", *varied, "reports", "timesteps", "success", "count gap", "length gap %", "objective (last)",
            "objective (best)", "error"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([str(r["trial"]), *[f(r.get(k)) for k in varied], str(r["reports"]),
                                        f(r["timesteps"], "d") if r["timesteps"] is not None else "-",
                                        f(r["success_rate"]), f(r["mean_count_gap"]), f(r["mean_length_gap"]),
                                        f(r["last_objective"]), f(r["best_objective"]), r["error"] or ""]) + " |")
    return "\n".join(lines)


def register(subparsers) -> None:
    p = subparsers.add_parser("sweep", help="training sweep on Ray Tune: one trial per configuration",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, metavar="FILE.yaml|FILE.json")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: the config's out)")
    from .args import positive

    p.add_argument("--workers", type=positive, default=None, metavar="W", help="CPUs of the local Ray")
    p.add_argument("--ray-address", default=None, metavar="ADDR", help="join this Ray cluster")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args) -> int:
    cfg = load_config(args.config)
    summary = run_sweep(cfg, args.out, args.workers, args.ray_address)
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        print(results_table(summary))
        print(f"best checkpoint: {summary['best_checkpoint']}")
        print(f"results: {Path(summary['out']) / 'sweep_results.csv'}")
    return 0 if summary["best"] is not None else 3
