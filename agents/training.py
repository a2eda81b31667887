"""Training the MaskablePPO agent: configuration, periodic gap evaluation, atomic checkpoints.

What a run writes to ``out/``:

- ``best_model.zip`` (best periodic evaluation so far) and ``checkpoint.zip`` (latest),
  both written to a temporary file first and moved into place with ``os.replace``; with
  ``--bc`` also ``clone.zip`` (the behaviour clone, before PPO);
- ``state.json``: timesteps, wall time, best score and the config (``--resume`` reads it);
- ``eval.csv``: one row per evaluation (timesteps, wall seconds, agent count / length,
  gaps to the exact optimum, success rates), the learning curve the report draws;
- ``logs/run-K/progress.csv`` and TensorBoard event files (SB3's logger, one folder per
  (re)start), ``reference.json``: the exact optimum and the heuristics, solved once at start.

Gap definitions (the same as the evaluation report): *count gap* = agent's station count
minus the optimum's; *length gap* = ``100 * (L_agent / L_opt - 1)`` in %, reported only
at equal count; *feasibility rate* = fraction of evaluated instances on which the
deterministic agent reaches B.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from baselines.heuristics import beam_search, failure_draws, greedy
from baselines.labels import is_feasible, solve
from baselines.plan import gap_to_optimum
from uavgbs_env.env import default_candidate_order
from uavgbs_env.errors import ArgumentError, UsageError
from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.instance import Instance
from uavgbs_env.loaders import resolve_instance

from .envs import TRAIN_MAX_STEPS, env_factory, native_vec_env
from .rollout import Agent, run_agent
from .solver import fly_episodes

HELD_OUT_SEED = 10_000  # generated evaluation instances use seeds from here (training draws from the env's rng)


@dataclass
class TrainConfig:
    """Every knob of :func:`train` (the defaults are the ones the benchmarks use)."""

    instance: str | None = None          # file or generated[:N[:SEED]]; None: the env's default
    preset: str | None = None
    generator: bool = False              # a fresh generated instance at every reset
    generator_stations: int = 200
    init: str = "none"                   # none, pretrained or a model path: start from its network weights
    distribution: bool = False           # the generalist: instances from uavgbs_env.distribution (agents.mixture)
    episodes_per_instance: int = 16      # --distribution: episodes before a slot draws a new instance
    failure_share: float = 0.5           # --distribution: share of instances flown with failures
    failures: bool = False
    timesteps: int = 200_000             # the main job: about a minute on 2 cores at the defaults
    n_envs: int = 128                    # native vector env: one batched numpy step for all (128 x 32: see n_steps)
    vec: str = "native"                  # native (batched UAVGBSVectorEnv), dummy (DummyVecEnv) or subproc
    device: str = "auto"                 # auto (CUDA when torch sees it), cpu or cuda
    seed: int = 0
    out: str = "runs/agent"
    resume: bool = False
    policy: str = "candidate"            # candidate (pointer-style) or mlp (SB3 MultiInputPolicy)
    bc: str = "none"                     # behaviour cloning before PPO: none, greedy, beam, to_go_length or optimum
    bc_episodes: int = 200
    bc_workers: int = 1                  # processes labelling the cloning data (1: in this process); torch threads of the fit
    bc_epochs: int = 100                 # passes over the cloning data
    bc_validation: float = 0.05          # share of cloning episodes held out: the clone's accuracy on unseen states
    bc_failures: str = "none"            # teacher of the failure episodes: none (as --bc) or adaptive (agents.imitation)
    bc_adaptive_time: float = 3.0        # --bc-failures adaptive: seconds per instance for the exact adaptive optimum
    bc_learning_rate: float = 3e-4       # PPO after cloning: gentler, so it refines instead of forgetting
    bc_replay: int = 0                   # cloning minibatches fitted after every PPO update (DAPG-style anchor; 0: off)
    bc_ent_coef: float = 0.001
    dagger_rounds: int = 0               # DAgger rounds after cloning (agents.imitation.dagger; 0: off)
    dagger_episodes: int = 1000          # episodes the learner flies per DAgger round, labelled by the teacher
    dagger_epochs: int = 20              # passes over the aggregated states per round
    eval_freq: int = 10_000
    eval_instances: int = 16             # held-out generated instances (generator mode)
    eval_episodes: int = 100             # failure episodes per evaluation (failures on)
    eval_failure_instances: int = 8      # --distribution: held-out instances also flown with failures at each evaluation
    eval_failure_episodes: int = 16      # --distribution: episodes per such instance (common random numbers)
    learning_rate: float = 1e-3
    lr_schedule: str = "constant"        # constant, or linear: decays to 0 over ``timesteps``
    n_steps: int = 32                    # per env and rollout (128 x 32 = 4096 samples; 64 x 64 before 2026-12-17:
    #                                      128 x 32 ran 1.04-1.43x faster, reached <= 1 % on ds1 sooner on 4 of 5 seeds:
    #                                      benchmarks/results/training_speed_tuning*_amd.md)
    batch_size: int = 1024
    n_epochs: int = 4
    gamma: float = 1.0
    gae_lambda: float = 0.95
    ent_coef: float = 0.01
    ent_coef_end: float | None = None    # entropy schedule: linear from ent_coef to this over the run (None: constant)
    explore_starts: float = 0.0          # share of episodes started one random leg off a recent route (agents.vec)
    length_weight: float = 1.0           # training reward: length_weight / |AB| per metre (agents.envs)
    to_go_features: bool = True          # the observation's stations-to-go columns (False: left 0)
    candidate_order: str | None = None   # the envs' candidate order: relaxed or b (None: relaxed iff to_go_features)
    clip_range: float = 0.2
    embed_dim: int = 64
    attention_layers: int = 0
    logit_clip: float = 0.0              # C > 0: logits C tanh(x / C), every candidate keeps p >= exp(-2C) / K
    regularizer: str = "entropy"         # what ent_coef weighs: entropy, or log-barrier (-KL(uniform || pi), CandidatePolicy)
    max_steps: int = TRAIN_MAX_STEPS
    max_candidates: int = 16              # every optimal choice on the contest data ranks < 15 (tests/test_candidates.py)
    threads: int = 0                     # torch threads; 0: auto (the idle cores, see resolve_threads)
    progress: bool = True
    time_limit: float | None = None      # seconds of training, cloning and the final evaluation included (stops early)

    def __post_init__(self) -> None:
        if self.candidate_order is None:  # resolved here, so a saved config names the order it trained with
            self.candidate_order = default_candidate_order(self.to_go_features)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


# -- reference solutions ---------------------------------------------------------------------------
@dataclass
class Reference:
    """An evaluation instance with its exact optimum and heuristic routes."""

    instance: Instance
    optimum: Any  # Plan
    greedy: Any
    beam: Any

    def row(self) -> dict[str, Any]:
        def p(plan):
            return {"status": plan.status, "count": plan.count, "length": plan.length, "route": plan.route,
                    "seconds": plan.seconds}
        return {"instance": self.instance.name, "optimum": p(self.optimum), "greedy": p(self.greedy),
                "beam": p(self.beam)}


def references(instances: list[Instance]) -> list[Reference]:
    return [Reference(i, solve(i), greedy(i), beam_search(i, 16)) for i in instances]


# -- evaluation during training ---------------------------------------------------------------------
def evaluate_agent(agent: Agent, refs: list[Reference], failures: bool = False, episodes: int = 0,
                   seed: int = 0, failure_instances: list[Instance] | None = None) -> dict[str, Any]:
    """Deterministic routes on every reference instance (failures off); with ``failures``
    ``episodes`` closed-loop episodes on the first one, and with ``failure_instances``
    ``episodes`` on each of those (common random draws per instance; :func:`evaluate_failures`)."""
    rows: list[dict[str, Any]] = []
    for r in refs:
        ep = run_agent(agent, r.instance)
        cg, lg = gap_to_optimum(ep.count if ep.success else None, ep.length, r.optimum)
        ratio = ep.length / r.optimum.length if ep.success and r.optimum.found else math.nan
        rows.append({"success": ep.success, "count": ep.count if ep.success else None,
                     "length": ep.length if ep.success else None, "count_gap": cg, "length_gap": lg,
                     "length_ratio": ratio, "route": ep.route})
    out: dict[str, Any] = {
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "mean_count_gap": _nanmean([r["count_gap"] for r in rows]),
        "optimal_count_rate": float(np.mean([r["count_gap"] == 0 for r in rows])),
        "mean_length_gap": _nanmean([r["length_gap"] for r in rows]),
        # at any count: the curve moves even while the count gap is not 0
        "mean_length_ratio": _nanmean([r["length_ratio"] for r in rows]),
    }
    if len(rows) == 1:
        out.update(count=rows[0]["count"], length=rows[0]["length"], route=rows[0]["route"])
    if failures and episodes > 0:
        out.update(evaluate_failures(agent, [refs[0].instance], episodes, seed))
    elif failure_instances and episodes > 0:
        out.update(evaluate_failures(agent, failure_instances, episodes, seed))
    return out


def evaluate_failures(agent: Agent, instances: list[Instance], episodes: int, seed: int) -> dict[str, float]:
    """``episodes`` closed-loop episodes per instance with random correction failures (each
    instance's own ``p`` and ``cap``; the draws of :func:`baselines.heuristics.failure_draws`
    with ``seed``, so every model of a run meets the same failures). Pooled over the
    episodes: the success rate, the mean length and station count of the successes, and
    the mean of length / |AB| (comparable across instances)."""
    ok: list[tuple[float, int, float]] = []
    for inst in instances:
        u = failure_draws(inst, episodes, seed)
        ab = inst.distance(inst.start, inst.dest)
        for ep in fly_episodes(agent, inst, u):  # batched: run_agent's episodes
            if ep.success:
                ok.append((ep.length, ep.count, ep.length / ab))
    total = episodes * len(instances)
    return {"failure_success_rate": len(ok) / total if total else math.nan,
            "failure_mean_length": float(np.mean([o[0] for o in ok])) if ok else math.nan,
            "failure_mean_count": float(np.mean([o[1] for o in ok])) if ok else math.nan,
            "failure_mean_length_ratio": float(np.mean([o[2] for o in ok])) if ok else math.nan}


def _nanmean(xs) -> float:
    a = np.array([x for x in xs if x is not None], dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan


def score(ev: dict[str, Any], failures: bool, distribution: bool = False) -> tuple:
    """Lexicographic model-selection key (larger is better).

    - one instance with failures: failure success, then deterministic success and count gap,
      then station count and length under failures;
    - ``distribution`` (the generalist, one model for both modes) with a failure evaluation:
      the optimal-count rate of the deterministic routes plus the pooled failure success
      rate (the issue's two headline targets, equal weight), then deterministic success, then
      the length gap. Success alone first picked, in run 19, a final model at 97 % success but
      88 % optimal count over its clone's 94 % / 91 % (docs/pretrained.md);
    - otherwise: success, optimal-count rate, count gap, length gap."""
    def neg(x):
        return -x if x is not None and math.isfinite(x) else -math.inf
    if failures and "failure_success_rate" in ev:
        # the deterministic count gap before the failure figures: fine-tuned with failures only, a model
        # once kept 100 % failure success while its failures-off route grew to 39 stations (9 optimal)
        return (ev["failure_success_rate"], ev["success_rate"], neg(ev["mean_count_gap"]),
                neg(ev.get("failure_mean_count")), neg(ev.get("failure_mean_length")))
    if distribution and "failure_success_rate" in ev:
        return (round(ev["optimal_count_rate"] + ev["failure_success_rate"], 9), ev["success_rate"],
                neg(ev["mean_length_gap"]))
    return (ev["success_rate"], ev["optimal_count_rate"], neg(ev["mean_count_gap"]), neg(ev["mean_length_gap"]))


# -- atomic files -------------------------------------------------------------------------------------
def save_model_atomic(model, path: Path, cfg: TrainConfig) -> None:
    """The SB3 zip plus our ``uavgbs.json`` (see :mod:`agents.modelio`), moved into place atomically."""
    from .modelio import save_model

    save_model(model, path, cfg)


def write_json_atomic(obj: Any, path: Path) -> None:
    from uavgbs_env.paths import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=1, default=_json_default), "--out")


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return str(x)


# -- the run ---------------------------------------------------------------------------------------------
def training_instances(cfg: TrainConfig) -> tuple[Instance | None, GeneratorConfig | None, list[Instance]]:
    """(training instance or None, generator config or None, evaluation instances)."""
    if cfg.distribution:
        if cfg.instance is not None or cfg.generator:
            raise ArgumentError("--distribution trains on instances it draws: give no --instance / --generator")
        return None, None, held_out_instances(cfg.eval_instances)
    if cfg.generator:
        if cfg.instance is not None:
            raise ArgumentError("--generator trains on fresh generated instances: give no --instance")
        gcfg = GeneratorConfig(n_stations=cfg.generator_stations)
        params = resolve_instance("generated:2:0", preset=cfg.preset).params
        evals = [generate(config=gcfg, seed=HELD_OUT_SEED + k, params=params, require_feasible=is_feasible)
                 for k in range(cfg.eval_instances)]
        return None, gcfg, evals
    inst = main_job_instance() if cfg.instance is None else resolve_instance(cfg.instance, preset=cfg.preset)
    return inst, None, [inst]


MAIN_JOB: dict[str, Any] = {"n_stations": 200, "problem_ratio": 0.5, "seed": 4}


def main_job_instance() -> Instance:
    """``python train.py``'s default: a generated 200-station instance where failures matter
    (half the stations are problem stations; ds1 parameters). Its optimum has 9 stations and
    succeeds with probability 0.41 only; the shortest route with P = 1 has 11 stations."""
    cfg = GeneratorConfig(n_stations=MAIN_JOB["n_stations"], problem_ratio=MAIN_JOB["problem_ratio"])
    inst = generate(config=cfg, seed=MAIN_JOB["seed"])
    return Instance(inst.ids, inst.xyz, inst.kinds, inst.problem, inst.params,
                    name=f"generated:200:{MAIN_JOB['seed']}:problem-0.5")


def init_from(model, spec: str) -> dict[str, Any]:
    """Start from another model's network weights (fine-tuning): the candidate network has
    no weight that depends on the instance size, so any candidate model with the same
    architecture and K transfers. Returns what was loaded."""
    import agents

    from .policy import CandidatePolicy

    src = agents.load(spec)
    if not isinstance(src.policy, CandidatePolicy) or not isinstance(model.policy, CandidatePolicy):
        raise UsageError(f"--init {spec}: fine-tuning needs candidate policies on both sides")
    if src.to_go_features != bool(getattr(model, "to_go_features", True)):
        raise UsageError(f"--init {spec}: the model was trained {'with' if src.to_go_features else 'without'} the "
                         f"stations-to-go features; this run {'has' if not src.to_go_features else 'has not'} them "
                         f"(set --{'' if src.to_go_features else 'no-'}to-go-features)")
    if src.max_candidates != model.policy.max_candidates:
        raise UsageError(f"--init {spec}: the model scores K={src.max_candidates} candidates, this run "
                         f"K={model.policy.max_candidates} (set --max-candidates {src.max_candidates})")
    try:
        model.policy.net.load_state_dict(src.policy.net.state_dict())
    except RuntimeError as exc:
        raise UsageError(f"--init {spec}: another architecture (--embed-dim / --attention-layers): "
                         f"{str(exc).splitlines()[0]}") from None
    return {"init": str(spec), "init_timesteps": int(src.model.num_timesteps)}


def held_out_instances(count: int, seed: int = HELD_OUT_SEED, distribution=None) -> list[Instance]:
    """``count`` instances of ``distribution`` (default: the training distribution) that training
    never draws (its slots use ``default_rng([seed, k])`` streams; these use
    ``default_rng(seed + j)``), each with a deterministic route (the exact solver decides)."""
    from uavgbs_env.distribution import InstanceDistribution

    dist = distribution if distribution is not None else InstanceDistribution()
    out: list[Instance] = []
    j = 0
    while len(out) < count:
        inst = dist.sample(np.random.default_rng(seed + j), name=f"held-out:{seed + j}")
        j += 1
        if is_feasible(inst):
            out.append(inst)
    return out


FAILURE_EVAL_SEED = HELD_OUT_SEED + 10_000  # the failure evaluation's instances: other seeds than the routes'


def failure_eval_instances(cfg: TrainConfig) -> list[Instance]:
    """``--distribution``'s failure evaluation: ``eval_failure_instances`` held-out instances
    (seeds from :data:`FAILURE_EVAL_SEED`, apart from the deterministic evaluation's and from
    the benchmark's), flown ``eval_failure_episodes`` times each at every evaluation."""
    if not cfg.distribution or cfg.eval_failure_instances < 1 or cfg.eval_failure_episodes < 1:
        return []
    return held_out_instances(cfg.eval_failure_instances, seed=FAILURE_EVAL_SEED)


def _linear(lr0: float):
    """SB3 schedule: ``lr0`` times the fraction of ``timesteps`` still to go."""
    def schedule(progress_remaining: float) -> float:
        return lr0 * progress_remaining
    return schedule


def build_model(cfg: TrainConfig, venv, spaces=None):
    """A fresh MaskablePPO for ``cfg`` on ``venv``; with ``venv=None`` and ``spaces``
    (observation, action) a model that only acts (how :mod:`agents.modelio` rebuilds a
    saved model without unpickling anything)."""
    from sb3_contrib import MaskablePPO

    from .policy import CandidatePolicy

    cloned = cfg.bc != "none"
    lr = cfg.bc_learning_rate if cloned else cfg.learning_rate
    if cfg.lr_schedule == "linear":
        lr = _linear(lr)
    elif cfg.lr_schedule != "constant":
        raise ArgumentError(f"unknown lr_schedule {cfg.lr_schedule!r}; expected constant or linear")
    common: dict[str, Any] = dict(learning_rate=lr, n_steps=cfg.n_steps,
                  batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                  ent_coef=cfg.bc_ent_coef if cloned else cfg.ent_coef,
                  clip_range=cfg.clip_range, seed=cfg.seed, verbose=0, device=resolve_device(cfg.device))
    policy: type[CandidatePolicy] | str
    kw: dict[str, Any]
    if cfg.policy == "candidate":
        policy, kw = CandidatePolicy, dict(policy_kwargs=dict(
            net_kwargs=dict(embed_dim=cfg.embed_dim, attention_layers=cfg.attention_layers,
                            logit_clip=cfg.logit_clip), regularizer=cfg.regularizer))
    elif cfg.policy == "mlp":
        if cfg.regularizer != "entropy":
            raise ArgumentError(f"regularizer {cfg.regularizer!r} needs the candidate policy (the mlp policy has "
                                "only the entropy)")
        policy, kw = "MultiInputPolicy", {}
    else:
        raise ArgumentError(f"unknown policy {cfg.policy!r}; expected candidate or mlp")
    if venv is not None:
        model = MaskablePPO(policy, venv, **kw, **common)
    else:
        # sb3-contrib types env as GymEnv | str; BaseAlgorithm accepts env=None (spaces set below)
        model = MaskablePPO(policy, None, _init_setup_model=False, **kw, **common)  # type: ignore[arg-type]
        model.observation_space, model.action_space = spaces
        model.n_envs = 1
        model._setup_model()
    model.to_go_features = bool(cfg.to_go_features)  # type: ignore[attr-defined]  # read by Agent.env_kwargs
    model.candidate_order = cfg.candidate_order  # type: ignore[attr-defined]  # likewise
    return model


def make_vec_env(cfg: TrainConfig, inst: Instance | None, gcfg: GeneratorConfig | None):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    kw: dict[str, Any] = dict(instance=inst, generator=gcfg, failures=cfg.failures, max_steps=cfg.max_steps,
              max_candidates=cfg.max_candidates, params=None if inst is not None else _params(cfg),
              length_weight=cfg.length_weight, to_go_features=cfg.to_go_features,
              candidate_order=cfg.candidate_order)
    if cfg.explore_starts and (cfg.distribution or gcfg is not None or cfg.vec != "native"):
        raise ArgumentError("explore_starts needs the native vector env on one instance (its starts are routes of "
                            "that instance)")
    if cfg.distribution:
        from .mixture import MixtureVecEnv

        return MixtureVecEnv(cfg.n_envs, seed=cfg.seed, max_candidates=cfg.max_candidates,
                             episodes_per_instance=cfg.episodes_per_instance, failure_share=cfg.failure_share,
                             max_steps=cfg.max_steps, length_weight=cfg.length_weight,
                             to_go_features=cfg.to_go_features, candidate_order=cfg.candidate_order)
    if cfg.vec == "native":
        from .vec import SB3VecEnv

        return SB3VecEnv(native_vec_env(cfg.n_envs, **kw), seed=cfg.seed * 1000, explore_starts=cfg.explore_starts)
    fns = [env_factory(cfg.seed * 1000 + k, **kw) for k in range(cfg.n_envs)]
    if cfg.vec == "subproc" and cfg.n_envs > 1:
        return SubprocVecEnv(fns, start_method="fork" if os.name == "posix" else "spawn")
    if cfg.vec not in ("dummy", "subproc"):
        raise ArgumentError(f"unknown vec {cfg.vec!r}; expected native, dummy or subproc")
    return DummyVecEnv(fns)


def resolve_device(device: str) -> str:
    """``auto``: ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` without one is an error."""
    import torch as th

    if device == "auto":
        return "cuda" if th.cuda.is_available() else "cpu"
    if device == "cuda" and not th.cuda.is_available():
        raise UsageError("--device cuda: torch sees no CUDA device (use --device auto or cpu)")
    if device not in ("cpu", "cuda"):
        raise UsageError(f"--device {device!r}: expected auto, cpu or cuda")
    return device


def entropy_coefficient(cfg: TrainConfig, timesteps: int, wall: float) -> float:
    """The entropy coefficient at this point of the run: ``ent_coef`` (constant) or, with
    ``ent_coef_end``, linear from ``ent_coef`` to ``ent_coef_end`` over the run, whose
    progress is the larger of ``timesteps / cfg.timesteps`` and ``wall / cfg.time_limit``."""
    if cfg.ent_coef_end is None:
        return float(cfg.ent_coef)
    frac = timesteps / max(cfg.timesteps, 1)
    if cfg.time_limit:
        frac = max(frac, wall / cfg.time_limit)
    frac = min(max(frac, 0.0), 1.0)
    return float(cfg.ent_coef + (cfg.ent_coef_end - cfg.ent_coef) * frac)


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
                  "n_envs", "vec", "threads")
FLAGS = {"learning_rate": "--lr", "generator_stations": "--stations", "progress": "--no-progress"}


def flag_of(field: str) -> str:
    return FLAGS.get(field, "--" + field.replace("_", "-"))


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
        from uavgbs_env.paths import atomic_write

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
    import torch as th
    from stable_baselines3.common.logger import configure

    from uavgbs_env.paths import make_output_dir

    from .modelio import ModelFile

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
            state["init"] = init_from(model, cfg.init)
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
        from .imitation import behaviour_clone

        tb, tc = time.perf_counter(), time.process_time()
        bc_info = behaviour_clone(model, cfg, inst, gcfg, log=log, keep=replay if cfg.bc_replay > 0 else None)
        bc_info["seconds"] = time.perf_counter() - tb
        bc_info["cpu_seconds"] = time.process_time() - tc
        save_model_atomic(model, out / "clone.zip", cfg)  # the behaviour clone itself, before any PPO update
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
            from .imitation import replay_step

            ce = replay_step(self.model.policy, self.replay, self.replay_gen, self.cfg.bc_replay)
            self.model.logger.record("train/bc_replay_ce", ce)
        if self.cfg.ent_coef_end is not None:
            coef = entropy_coefficient(self.cfg, self.model.num_timesteps, self.wall())
            self.model.ent_coef = coef  # type: ignore[attr-defined]  # a MaskablePPO (build_model)
            self.model.logger.record("train/ent_coef", coef)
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
        agent = Agent(model)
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
            save_model_atomic(model, self.out / "best_model.zip", self.cfg)
        save_model_atomic(model, self.out / "checkpoint.zip", self.cfg)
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
