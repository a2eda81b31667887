"""Training the MaskablePPO agent (``train.py``'s engine): the run, its periodic gap evaluation
and model selection (:mod:`agents.selection`), atomic checkpoints, resume. The options are
:class:`agents.config.TrainConfig`'s fields.

What a run writes to ``out/``:

- ``best_model.zip`` (best periodic evaluation so far) and ``checkpoint.zip`` (latest),
  both written to a temporary file first and moved into place with ``os.replace``; with
  ``--bc`` also ``clone.zip`` (the behaviour clone, before PPO);
- ``state.json``: timesteps, wall time, best score and the config (``--resume`` reads it);
- ``eval.csv``: one row per evaluation (timesteps, wall seconds, agent count / length,
  gaps to the exact optimum, success rates), the learning curve the report draws;
- ``logs/run-K/progress.csv`` and TensorBoard event files (SB3's logger, one folder per
  (re)start), ``reference.json``: the exact optimum and the heuristics, solved once at start.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from baselines.labels import is_feasible
from uavgbs_env.errors import ArgumentError, UsageError
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.instance import Instance
from uavgbs_env.loaders import resolve_instance
from uavgbs_env.paths import atomic_write, atomic_write_text, make_output_dir

from .config import TrainConfig, build_model, env_settings, training_distribution
from .envs import env_factory, native_vec_env
from .imitation import behaviour_clone, replay_step
from .mixture import MixtureVecEnv
from .modelio import ModelFile, load_agent, save_model
from .policy import CandidatePolicy
from .rollout import Agent
from .selection import (
    HELD_OUT_SEED,
    evaluate_agent,
    failure_eval_instances,
    held_out_instances,
    references,
    score,
)
from .vec import SB3VecEnv


def write_json_atomic(obj: Any, path: Path) -> None:
    """``obj`` as JSON (numpy numbers as numbers, non-finite floats as null), atomically."""
    atomic_write_text(path, json.dumps(obj, indent=1, default=_json_default))


def _json_default(x):
    if hasattr(x, "item"):  # numpy scalars
        return x.item()
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return str(x)


# -- the run ---------------------------------------------------------------------------------------------
def training_instances(cfg: TrainConfig) -> tuple[Instance | None, GeneratorConfig | None, list[Instance]]:
    """(training instance or None, generator config or None, evaluation instances)."""
    cfg.validate()
    if cfg.distribution:
        return None, None, held_out_instances(cfg.eval_instances, distribution=training_distribution(cfg))
    if cfg.generator:
        gcfg = GeneratorConfig(n_stations=cfg.generator_stations)
        params = resolve_instance("generated:2:0", preset=cfg.preset).params
        evals = [generate(config=gcfg, seed=HELD_OUT_SEED + k, params=params, require_feasible=is_feasible)
                 for k in range(cfg.eval_instances)]
        return None, gcfg, evals
    inst = resolve_instance(cfg.instance, preset=cfg.preset)
    return inst, None, [inst]


def init_from(model, spec: str, to_go_features: bool = True, reliability_feature: bool = False) -> dict[str, Any]:
    """Start from another model's network weights (fine-tuning): the candidate network has
    no weight that depends on the instance size, so any candidate model with the same
    architecture and K transfers. Returns what was loaded."""
    src = load_agent(spec)
    if not isinstance(src.policy, CandidatePolicy) or not isinstance(model.policy, CandidatePolicy):
        raise UsageError(f"--init {spec}: fine-tuning needs candidate policies on both sides")
    if src.to_go_features != bool(to_go_features):
        raise UsageError(f"--init {spec}: the model was trained {'with' if src.to_go_features else 'without'} the "
                         f"stations-to-go features; this run {'has' if not src.to_go_features else 'has not'} them "
                         f"(--set to_go_features={str(src.to_go_features).lower()})")
    if src.reliability_feature != bool(reliability_feature):
        raise UsageError(f"--init {spec}: the model was trained {'with' if src.reliability_feature else 'without'} "
                         f"the fail_prob column; this run {'has' if reliability_feature else 'has not'} it "
                         f"(--set reliability_feature={str(src.reliability_feature).lower()})")
    if src.max_candidates != model.policy.max_candidates:
        raise UsageError(f"--init {spec}: the model scores K={src.max_candidates} candidates, this run "
                         f"K={model.policy.max_candidates} (--set max_candidates={src.max_candidates})")
    try:
        model.policy.net.load_state_dict(src.policy.net.state_dict())
    except RuntimeError as exc:
        raise UsageError(f"--init {spec}: another architecture (embed_dim / attention_layers): "
                         f"{str(exc).splitlines()[0]}") from None
    return {"init": str(spec), "init_timesteps": int(src.model.num_timesteps)}


def make_vec_env(cfg: TrainConfig, inst: Instance | None, gcfg: GeneratorConfig | None):
    """The training vector env: the distribution's mixture, the native batched env, or SB3's
    ``DummyVecEnv`` / ``SubprocVecEnv`` over scalar envs (``vec``)."""
    kw: dict[str, Any] = dict(instance=inst, generator=gcfg, failures=cfg.failures, max_steps=cfg.max_steps,
              max_candidates=cfg.max_candidates, params=None if inst is not None else _params(cfg),
              length_weight=cfg.length_weight, to_go_features=cfg.to_go_features,
              candidate_order=cfg.candidate_order, reliability_feature=cfg.reliability_feature)
    if cfg.distribution:
        return MixtureVecEnv(cfg.n_envs, distribution=training_distribution(cfg), seed=cfg.seed,
                             max_candidates=cfg.max_candidates, episodes_per_instance=cfg.episodes_per_instance,
                             failure_share=cfg.failure_share, max_steps=cfg.max_steps,
                             length_weight=cfg.length_weight, to_go_features=cfg.to_go_features,
                             candidate_order=cfg.candidate_order, reliability_feature=cfg.reliability_feature)
    if cfg.vec == "native":
        return SB3VecEnv(native_vec_env(cfg.n_envs, **kw), seed=cfg.seed * 1000)
    fns = [env_factory(cfg.seed * 1000 + k, **kw) for k in range(cfg.n_envs)]
    if cfg.vec == "subproc" and cfg.n_envs > 1:
        return SubprocVecEnv(fns, start_method="fork" if os.name == "posix" else "spawn")
    return DummyVecEnv(fns)


def resolve_threads(threads: int) -> int:
    """Torch threads for the learner: ``threads`` when >= 1; 0 (auto): the cores this process
    may run on minus the busy ones (the 1-minute load average, rounded), at least 1.

    Measured on the 2-core machine (benchmarks/results/training_speed.md, dataset 1): 2 threads
    train at 7 005 env steps/s against 4 630 with 1 when the second core is idle, and at 763
    against 4 545 when another process keeps it busy (threads then wait for each other),
    hence the check."""
    if threads < 0:
        raise ArgumentError(f"--threads {threads}: expected auto or a count >= 1")
    if threads:
        return int(threads)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    try:
        busy = int(round(os.getloadavg()[0]))
    except OSError:
        busy = cores - 1
    return max(1, min(cores, cores - busy))


def _params(cfg: TrainConfig):
    return resolve_instance("generated:2:0", preset=cfg.preset).params


# On --resume, the options that may change (applied, recorded in state.json) and the
# command-line flag of each config field (for the messages).
RESUME_APPLIED = ("timesteps", "learning_rate", "time_limit", "eval_freq", "eval_episodes", "progress",
                  "n_envs", "vec", "threads", "report_episodes")


def flag_of(name: str) -> str:
    """How a user sets config field ``name``: its ``train.py`` flag, else ``--set name=...``."""
    flag = TrainConfig.__dataclass_fields__[name].metadata.get("flag")
    return flag or f"--set {name}"


def read_state(path: Path) -> dict[str, Any]:
    """``state.json`` of a run, checked (a :class:`UsageError` naming the file otherwise)."""
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise UsageError(f"{path}: cannot read the run state ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
        raise UsageError(f"{path}: not a run state (expected an object with a 'config' object)")
    known = {f.name for f in fields(TrainConfig)}
    try:
        TrainConfig.from_dict({k: v for k, v in state["config"].items() if k in known})
    except TypeError as exc:
        raise UsageError(f"{path}: bad 'config' ({exc})") from None
    for key in ("wall_seconds", "cpu_seconds"):
        if not isinstance(state.get(key, 0.0), (int, float)) or isinstance(state.get(key, 0.0), bool):
            raise UsageError(f"{path}: {key!r} must be a number")
    return state


def _resume_config(cfg: TrainConfig, state: dict[str, Any], given: set[str] | None,
                   state_path: Path) -> tuple[TrainConfig, list[dict[str, Any]]]:
    """The saved config with the options given now applied (where meaningful) or refused."""
    # a run from before candidate_order existed trained on the "b" order
    old = TrainConfig.from_dict({"candidate_order": "b", **state["config"]})
    defaults = TrainConfig()
    if given is None:  # a library call: the fields that differ from the defaults count as given
        given = {f.name for f in fields(TrainConfig) if getattr(cfg, f.name) != getattr(defaults, f.name)}
    changes = []
    known = {f.name for f in fields(TrainConfig)}
    for name in sorted((given & known) - {"out", "resume"}):
        new, was = getattr(cfg, name), getattr(old, name)
        if new == was:
            continue
        if name not in RESUME_APPLIED:
            raise UsageError(f"--resume: {flag_of(name)} {new!r} differs from this run's {was!r} (in {state_path}); "
                             f"it cannot change on resume: drop it or start a new run in another --out")
        setattr(old, name, new)
        if name == "learning_rate" and old.bc != "none":
            old.bc_learning_rate = new  # a cloned run trains PPO at bc_learning_rate
        changes.append({"option": flag_of(name), "from": was, "to": new, "at_timesteps": state.get("timesteps")})
    old.resume, old.out = True, cfg.out
    return old, changes


def _trim_eval_csv(path: Path, upto: int) -> int:
    """Drop the rows written after the checkpoint (an interrupted run): the resumed run
    evaluates from the checkpoint again, so a row is never duplicated. Returns how many."""
    if not path.exists():
        return 0
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return 0
    head, body = rows[0], rows[1:]
    try:
        k = head.index("timesteps")
        keep = [r for r in body if r and int(float(r[k])) <= upto]
    except (ValueError, IndexError):
        raise UsageError(f"{path}: not an eval.csv written by train.py (bad 'timesteps' column)") from None
    if len(keep) != len(body):
        with atomic_write(path, "w", newline="") as fh:
            csv.writer(fh).writerows([head, *keep])
    return len(body) - len(keep)


def _next_run_folder(out: Path, state: dict[str, Any]) -> int:
    """The next ``logs/run-K`` (after every existing one, so no progress.csv is overwritten)."""
    ks = [int(state.get("runs", 0) or 0)]
    for d in (out / "logs").glob("run-*"):
        try:
            ks.append(int(d.name[4:]))
        except ValueError:
            pass
    return max(ks) + 1


def train(cfg: TrainConfig, log=print, given: set[str] | None = None) -> dict[str, Any]:
    """Train (or resume) and return the final summary (also in ``out/state.json``).

    On resume, ``given`` names the config fields the user set now (``None``: those that
    differ from the defaults): the budget and cadence knobs (:data:`RESUME_APPLIED`) are
    applied and recorded in ``state.json`` (``resume_changes``); any other differing
    field is refused with a :class:`UsageError` naming its option."""
    cfg.validate()
    n_threads = resolve_threads(cfg.threads)
    th.set_num_threads(n_threads)
    out = Path(cfg.out)
    state_path = out / "state.json"
    state: dict[str, Any] = {}
    changes: list[dict[str, Any]] = []
    ckpt = None
    if cfg.resume:
        if not state_path.exists() or not (out / "checkpoint.zip").exists():
            raise UsageError(f"--resume {out}: nothing to resume (no state.json / checkpoint.zip)")
        state = read_state(state_path)
        cfg, changes = _resume_config(cfg, state, given, state_path)
        ckpt = ModelFile(out / "checkpoint.zip")  # read and checked before any work
    make_output_dir(out, "--out")
    inst, gcfg, eval_insts = training_instances(cfg)
    t0 = time.perf_counter()
    refs = references(eval_insts)
    ref_seconds = time.perf_counter() - t0
    if not cfg.resume:
        write_json_atomic({"solve_seconds": ref_seconds, "instances": [r.row() for r in refs]},
                          out / "reference.json")
        for f in ("eval.csv",):
            (out / f).unlink(missing_ok=True)
    if inst is not None and refs[0].optimum.status != "optimal":
        log(f"warning: {inst.name} has no feasible route ({refs[0].optimum.status}); gaps are undefined")
    venv = make_vec_env(cfg, inst, gcfg)
    run_k = _next_run_folder(out, state)
    if cfg.resume:
        assert ckpt is not None  # read above whenever resuming
        try:
            model = ckpt.build(venv)
        except BaseException:
            venv.close()
            raise
        done = int(model.num_timesteps)
        dropped = _trim_eval_csv(out / "eval.csv", done)
        state.setdefault("resume_changes", []).extend(changes)
        for c in changes:
            log(f"resume: {c['option']} {c['from']!r} -> {c['to']!r}")
        if dropped:
            log(f"resume: dropped {dropped} eval.csv row(s) written after the checkpoint at {done} steps")
    else:
        model = build_model(cfg, venv)
        if cfg.init != "none":
            state["init"] = init_from(model, cfg.init, cfg.to_go_features, cfg.reliability_feature)
        done = 0
    logger = configure(str(out / "logs" / f"run-{run_k}"), ["csv", "tensorboard"])
    per = cfg.n_steps * cfg.n_envs
    remaining = max(0, cfg.timesteps - done)
    if remaining % per:
        log(f"note: --timesteps {cfg.timesteps}: PPO trains whole rollouts of --n-steps x --n-envs = {per} steps, "
            f"so the run stops at {done + -(-remaining // per) * per} steps")
    model.set_logger(logger)
    state["torch_threads"] = n_threads
    log(f"learner: {n_threads} torch thread(s){' (auto)' if not cfg.threads else ''}, device {model.device}")
    bc_info: dict[str, Any] = state.get("bc", {})
    replay: dict[str, Any] = {}  # --bc-replay: the cloning states, kept for the anchor between PPO updates
    if cfg.bc != "none" and not cfg.resume:
        tb, tc = time.perf_counter(), time.process_time()
        bc_info = behaviour_clone(model, cfg, inst, gcfg, log=log, keep=replay if cfg.bc_replay > 0 else None)
        bc_info["seconds"] = time.perf_counter() - tb
        bc_info["cpu_seconds"] = time.process_time() - tc
        save_model(model, out / "clone.zip", cfg)  # the behaviour clone itself, before any PPO update
    # time-to-gap counts behaviour cloning (the reference solve is evaluation-only, reported apart)
    wall0 = float(state.get("wall_seconds", 0.0)) + float(bc_info.get("seconds", 0.0) if not cfg.resume else 0.0)
    if cfg.resume and cfg.bc_replay > 0:
        log("warning: --bc-replay: the cloning states are not saved, so the resumed run trains without the anchor")
    cb = _Callback(cfg, refs, out, state, wall0, log)
    cb.replay = replay
    cb.runs = run_k
    if cfg.resume:
        cb.last_eval_step = done  # the checkpoint was saved right after its evaluation row
    if not cfg.resume:
        cb.cpu0 += float(bc_info.get("cpu_seconds", 0.0))
    if cfg.bc != "none" and not cfg.resume:
        cb.evaluate_now(model, tag="after_bc")
    try:
        model.learn(remaining, callback=cb, reset_num_timesteps=not cfg.resume, progress_bar=False)
    finally:
        venv.close()
        if cb.pbar is not None:
            cb.pbar.close()
    cb.evaluate_now(model, tag="final")
    summary = cb.save_state(model, runs=run_k, bc=bc_info, final=True)
    return summary


class _Callback(BaseCallback):
    """Progress bar, periodic evaluation, atomic checkpoint + best model, time limit."""

    runs: int  # the run number, set by train() (save_state falls back to the state's)
    history: list[dict]  # every evaluation row of this process
    replay: dict[str, Any]  # --bc-replay: the cloning states (set by train())

    def __init__(self, cfg, refs, out, state, wall0, log):
        super().__init__()
        self.cfg, self.refs, self.out, self.log, self.state = cfg, refs, out, log, state
        self.wall0, self.t_start = wall0, time.perf_counter()
        # CPU seconds of this process: on a shared machine the honest companion of wall time
        self.cpu0, self.c_start = float(state.get("cpu_seconds", 0.0)), time.process_time()
        self.best = tuple(state["best_score"]) if state.get("best_score") else None
        self.best_eval = state.get("best_eval")
        self.last_eval_step = -1
        self.next_eval = 0
        self.pbar = None
        self.history = []
        self.replay = {}
        self.replay_gen = th.Generator().manual_seed(int(cfg.seed))
        # --distribution: held-out instances flown with failures at every evaluation (model selection)
        self.failure_insts = failure_eval_instances(cfg)

    # -- SB3 hooks
    def _on_training_start(self) -> None:
        if self.cfg.progress:
            from tqdm.auto import tqdm

            self.pbar = tqdm(total=self.cfg.timesteps, initial=self.model.num_timesteps, unit="step",
                             desc="train", dynamic_ncols=True, mininterval=1.0)
        self.next_eval = (self.model.num_timesteps // self.cfg.eval_freq) * self.cfg.eval_freq
        if self.model.num_timesteps == 0:
            self.evaluate_now(self.model, tag="init")
        self.next_eval += self.cfg.eval_freq

    def _on_step(self) -> bool:
        if self.pbar is not None:
            self.pbar.update(self.training_env.num_envs)
        # the final evaluation counts within the limit: stop when the last one would not fit
        # (with half as much again and 10 s for the saves after it: run 23 ended 2 s over without them)
        reserve = 1.5 * float(self.history[-1]["eval_seconds"]) + 10.0 if self.history else 0.0
        if self.cfg.time_limit is not None and self.wall() + reserve >= self.cfg.time_limit:
            self.log(f"time limit {self.cfg.time_limit:g} s reached at {self.model.num_timesteps} steps "
                     f"(with {reserve:.0f} s kept for the final evaluation)")
            return False
        return True

    def _on_rollout_start(self) -> None:
        if self.replay and self.model.num_timesteps > 0:  # after each PPO update (none before the first rollout)
            ce = replay_step(self.model.policy, self.replay, self.replay_gen, self.cfg.bc_replay)
            self.model.logger.record("train/bc_replay_ce", ce)
        # evaluations between rollouts: the policy only changes when a rollout is trained on
        if self.model.num_timesteps >= self.next_eval:
            self.evaluate_now(self.model)
            while self.next_eval <= self.model.num_timesteps:
                self.next_eval += self.cfg.eval_freq

    # -- ours
    def wall(self) -> float:
        return self.wall0 + time.perf_counter() - self.t_start

    def cpu(self) -> float:
        return self.cpu0 + time.process_time() - self.c_start

    def evaluate_now(self, model, tag: str = "") -> dict:
        if model.num_timesteps == self.last_eval_step and tag not in ("after_bc",):
            return self.history[-1] if self.history else {}
        self.last_eval_step = model.num_timesteps
        te = time.perf_counter()
        agent = Agent(model, env=env_settings(self.cfg))
        if self.failure_insts:
            ev = evaluate_agent(agent, self.refs, episodes=self.cfg.eval_failure_episodes, seed=1,
                                failure_instances=self.failure_insts)
        else:
            ev = evaluate_agent(agent, self.refs, self.cfg.failures, self.cfg.eval_episodes, seed=1)
        row = {"timesteps": model.num_timesteps, "wall_seconds": round(self.wall(), 2),
               "cpu_seconds": round(self.cpu(), 2), "tag": tag,
               "eval_seconds": round(time.perf_counter() - te, 2), **{k: v for k, v in ev.items()
                                                                        if k != "route"}}
        self.history.append(row)
        self._append_csv(row)
        sc = score(ev, self.cfg.failures, distribution=bool(self.failure_insts))
        improved = self.best is None or sc > self.best
        if improved:
            self.best, self.best_eval = sc, {**row, "route": ev.get("route")}
            save_model(model, self.out / "best_model.zip", self.cfg)
        save_model(model, self.out / "checkpoint.zip", self.cfg)
        self.save_state(model)
        for k, v in ev.items():
            if isinstance(v, (int, float)) and v is not None and math.isfinite(float(v)):
                model.logger.record(f"eval/{k}", float(v))
        msg = _describe(row)
        if self.pbar is not None:
            self.pbar.set_postfix_str(msg, refresh=False)
        else:
            self.log(f"[{model.num_timesteps} steps, {self.wall():.0f} s] {msg}")
        return row

    def _append_csv(self, row: dict) -> None:
        path = self.out / "eval.csv"
        new = not path.exists()
        keys = ["timesteps", "wall_seconds", "cpu_seconds", "tag", "eval_seconds", "success_rate", "optimal_count_rate",
                "mean_count_gap", "mean_length_gap", "mean_length_ratio", "count", "length", "failure_success_rate",
                "failure_mean_count", "failure_mean_length", "failure_mean_length_ratio"]
        with open(path, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in keys})

    def save_state(self, model, runs: int | None = None, bc: dict | None = None,
                   final: bool = False) -> dict:
        path = self.out / "state.json"
        old = json.loads(path.read_text()) if path.exists() else {}
        if "resume_changes" in self.state:
            old["resume_changes"] = self.state["resume_changes"]
        st = {**old, "config": asdict(self.cfg), "timesteps": int(model.num_timesteps),
              "wall_seconds": self.wall(), "cpu_seconds": self.cpu(), "best_score": list(self.best) if self.best else None,
              "best_eval": self.best_eval, "last_eval": self.history[-1] if self.history else None}
        st["runs"] = runs if runs is not None else getattr(self, "runs", old.get("runs", 1))
        if "torch_threads" in self.state:
            st["torch_threads"] = self.state["torch_threads"]
        if bc is not None:
            st["bc"] = bc
        st["finished"] = final
        write_json_atomic(st, path)
        return st


def _describe(row: dict) -> str:
    parts = [f"B {100 * row['success_rate']:.0f}%"]
    if row.get("count") is not None and row.get("length") is not None:
        parts.append(f"{row['count']} st {row['length']:.0f} m")
    cg, lg = row.get("mean_count_gap"), row.get("mean_length_gap")
    if cg is not None and math.isfinite(cg):
        parts.append(f"count gap {cg:+.2f}")
    if lg is not None and math.isfinite(lg):
        parts.append(f"len gap {lg:.2f}%")
    if row.get("failure_success_rate") is not None:
        parts.append(f"fail-success {100 * row['failure_success_rate']:.0f}%")
    return ", ".join(parts)
