"""The training configuration: :class:`TrainConfig`, the one source of every training option
and its default, recipes (``recipes/*.yaml``), ``key=value`` overrides and :func:`build_model`.

``train.py`` builds its few command-line options from the fields marked ``flag`` here and
reads everything else from a recipe (``--config``) or ``--set key=value``; a saved model's
``uavgbs.json`` carries its ``TrainConfig`` (:mod:`agents.modelio`), which
:func:`build_model` turns back into a policy. This module imports nothing else of
:mod:`agents` but :mod:`agents.envs` and :mod:`agents.policy`, so every other module can
import it.
"""

from __future__ import annotations

import math
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from uavgbs_env.distribution import InstanceDistribution
from uavgbs_env.env import CANDIDATE_ORDERS, default_candidate_order
from uavgbs_env.errors import ArgumentError, UsageError
from uavgbs_env.generator import Reliability
from uavgbs_env.params import PRESETS

from .envs import TRAIN_MAX_STEPS

TEACHERS = ("greedy", "beam", "to_go_length", "optimum")  # behaviour-cloning teachers (agents.imitation)
FAILURE_TEACHERS = ("none", "robust_length", "adaptive")  # teachers of the episodes flown with failures
VEC_ENVS = ("native", "dummy", "subproc")
DEVICES = ("auto", "cpu", "cuda")
MAIN_JOB_INSTANCE = "generated:200:4:problem-0.5"  # recipes/main.yaml: half the stations are problem stations


def opt(default: Any, help: str, flag: str | None = None, choices: tuple | None = None,
        low: float | None = None, high: float | None = None, low_open: bool = False, high_open: bool = False) -> Any:
    """A :class:`TrainConfig` field: its default, its help text, the ``train.py`` flag (only
    for the few options a user changes; the rest through a recipe or ``--set``) and its range."""
    meta = {"help": help, "flag": flag, "choices": choices, "low": low, "high": high, "low_open": low_open,
            "high_open": high_open}
    return field(default=default, metadata=meta)


@dataclass
class TrainConfig:
    """Every knob of :func:`agents.training.train`. ``TrainConfig()`` is the plain default;
    the main job (``python train.py``) is ``recipes/main.yaml`` on top of it."""

    # what to train on
    instance: str | None = opt(None, "training instance: a file or generated[:N[:SEED[:problem-R]]] (None: the "
                                     "env's generated default)", flag="--instance")
    preset: str | None = opt(None, "parameters (required for .csv / .xlsx instances)", flag="--preset",
                             choices=tuple(sorted(PRESETS)))
    generator: bool = opt(False, "train on a fresh generated instance every episode", flag="--generator")
    generator_stations: int = opt(200, "generator: stations per instance", low=1)
    distribution: bool = opt(False, "the generalist: instances drawn from uavgbs_env.distribution",
                             flag="--distribution")
    episodes_per_instance: int = opt(16, "distribution: episodes before a slot draws a new instance", low=1)
    failure_share: float = opt(0.5, "distribution: share of training instances flown with failures", low=0, high=1)
    reliability: str | None = opt(None, "distribution: each problem station's own p_j, drawn for every training "
                                        "and evaluation instance: beta:A,B or uniform:LO,HI (uavgbs generate's "
                                        "--reliability; None: the instance's one p)")
    failures: bool = opt(False, "sample correction failures during training", flag="--failures")
    init: str = opt("none", "start from a model's network weights: none, pretrained or a model path", flag="--init")
    # budget and run
    timesteps: int = opt(200_000, "total environment steps (PPO trains whole rollouts of n_steps x n_envs)",
                         flag="--timesteps", low=1)
    time_limit: float | None = opt(None, "also stop after this many seconds of wall time (not reproducible "
                                         "elsewhere: recipes budget in timesteps)", flag="--time-limit",
                                   low=0, low_open=True)
    n_envs: int = opt(128, "parallel environments (native vector env: one batched numpy step)", flag="--n-envs",
                      low=1)
    vec: str = opt("native", "vector env: native (UAVGBSVectorEnv), dummy or subproc (SB3's, over scalar envs: "
                             "the training-speed benchmark's baseline)", choices=VEC_ENVS)
    device: str = opt("auto", "torch device of the policy (auto: CUDA when torch sees one)", flag="--device",
                      choices=DEVICES)
    threads: int = opt(0, "torch threads (0: auto, the idle cores by the load average)", flag="--threads", low=0)
    seed: int = opt(0, "random seed", flag="--seed", low=0)
    out: str = opt("runs/agent", "output folder", flag="--out")
    resume: bool = opt(False, "continue the run in out from checkpoint.zip", flag="--resume")
    progress: bool = opt(True, "progress bar", flag="--progress")
    # behaviour cloning
    bc: str = opt("none", "behaviour-clone a teacher before PPO", flag="--bc", choices=("none", *TEACHERS))
    bc_episodes: int = opt(200, "bc: episodes of cloning data", low=1)
    bc_workers: int = opt(1, "bc: processes labelling the cloning data, and torch threads of the fit", low=1)
    bc_epochs: int = opt(100, "bc: passes over the cloning data", low=1)
    bc_validation: float = opt(0.05, "bc: share of cloning episodes held out (the clone's accuracy on unseen "
                                     "states)", low=0, high=1, high_open=True)
    bc_failures: str = opt("none", "bc: teacher of the episodes flown with failures", choices=FAILURE_TEACHERS)
    bc_adaptive_time: float = opt(3.0, "bc_failures adaptive: seconds per training instance", low=0, low_open=True)
    bc_learning_rate: float = opt(3e-4, "PPO's learning rate after bc (gentler, so it refines the clone)", low=0,
                                  low_open=True)
    bc_replay: int = opt(0, "bc: cloning minibatches fitted after every PPO update (DAPG-style anchor; 0: off)",
                         low=0)
    bc_ent_coef: float = opt(0.001, "PPO's entropy coefficient after bc", low=0)
    # evaluation and model selection
    eval_freq: int = opt(10_000, "steps between gap evaluations", flag="--eval-freq", low=1)
    eval_instances: int = opt(16, "generator / distribution: held-out instances of the periodic evaluation", low=1)
    eval_episodes: int = opt(100, "failure episodes per periodic evaluation (failures on)", low=0)
    eval_failure_instances: int = opt(8, "distribution: held-out instances also flown with failures at each "
                                         "evaluation (then the best model maximises optimal-count rate + failure "
                                         "success rate)", low=0)
    eval_failure_episodes: int = opt(16, "distribution: failure episodes per such instance", low=0)
    report_episodes: int = opt(2000, "failure episodes of train.py's final report (0: failures off; -1: no report)",
                               low=-1)
    # PPO
    learning_rate: float = opt(1e-3, "learning rate", flag="--lr", low=0, low_open=True)
    n_steps: int = opt(32, "rollout steps per env (128 x 32 = 4096 samples: benchmarks/results/training_speed.md)",
                       low=1)
    batch_size: int = opt(1024, "PPO minibatch", low=1)
    n_epochs: int = opt(4, "PPO epochs per rollout", low=1)
    gamma: float = opt(1.0, "discount", low=0, high=1)
    gae_lambda: float = opt(0.95, "GAE lambda", low=0, high=1)
    ent_coef: float = opt(0.01, "entropy coefficient", low=0)
    clip_range: float = opt(0.2, "PPO clip range", low=0, low_open=True)
    length_weight: float = opt(1.0, "training reward: W / |AB| per metre flown (a station costs 1)", low=0)
    max_steps: int = opt(TRAIN_MAX_STEPS, "episode cap while training", low=1)
    # observation and network
    to_go_features: bool = opt(True, "the observation's stations-to-go columns (off: left 0)")
    candidate_order: str | None = opt(None, "which K feasible nodes the observation keeps: relaxed or b (None: "
                                            "relaxed with to_go_features, else b)", choices=(None, *CANDIDATE_ORDERS))
    reliability_feature: bool = opt(False, "the observation's fail_prob column (1 - p_j of each problem station; "
                                           "off: not there, the shipped model's observation)")
    max_candidates: int = opt(16, "candidate slots K the policy scores", low=1)
    embed_dim: int = opt(64, "candidate embedding width", low=1)
    attention_layers: int = opt(0, "self-attention layers over the candidates", low=0)

    def __post_init__(self) -> None:
        if self.candidate_order is None:  # resolved here, so a saved config names the order it trained with
            self.candidate_order = default_candidate_order(self.to_go_features)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The config of a saved run or model (fields this version lacks are ignored: a model
        trained with a removed option at its default loads unchanged)."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def validate(self) -> TrainConfig:
        """Every range and combination rule, once: an :class:`ArgumentError` naming the key."""
        hints = typing.get_type_hints(TrainConfig)
        for f in fields(self):
            v, m = getattr(self, f.name), f.metadata
            if not _fits_type(v, hints[f.name]):
                raise ArgumentError(f"{f.name} = {v!r}: expected {_type_name(hints[f.name])}")
            if m.get("choices") is not None and v is not None and v not in m["choices"]:
                raise ArgumentError(f"{f.name} = {v!r}: expected one of {', '.join(map(str, m['choices']))}")
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                lo, hi = m.get("low"), m.get("high")
                if not math.isfinite(v) or (lo is not None and (v < lo or (m["low_open"] and v == lo))) or \
                        (hi is not None and (v > hi or (m["high_open"] and v == hi))):
                    raise ArgumentError(f"{f.name} = {v!r}: expected a number in {_range_text(m)}")
        if self.candidate_order not in CANDIDATE_ORDERS:
            raise ArgumentError(f"candidate_order = {self.candidate_order!r}: expected one of {CANDIDATE_ORDERS}")
        if self.generator and self.instance is not None:
            raise ArgumentError("generator trains on fresh generated instances: give no instance")
        if self.distribution and (self.instance is not None or self.generator):
            raise ArgumentError("distribution trains on instances it draws: give no instance / generator")
        if self.reliability is not None:
            Reliability.parse(self.reliability)  # a bad spec: one ArgumentError naming it
            if not self.distribution:
                raise ArgumentError(f"reliability {self.reliability}: draws p_j for the distribution's instances: "
                                    f"needs distribution (an instance file carries its own p column)")
        if self.bc == "none":
            for name in ("bc_replay", "bc_failures"):
                if getattr(self, name) not in (0, "none"):
                    raise ArgumentError(f"{name} needs bc (a teacher of the episodes without failures)")
        if self.bc_failures != "none" and not (self.distribution or self.failures):
            raise ArgumentError(f"bc_failures {self.bc_failures} needs failure episodes: distribution or failures")
        if self.candidate_order == "relaxed" and not self.to_go_features:
            raise ArgumentError("candidate_order relaxed needs to_go_features (the order ranks by them)")
        return self


def _fits_type(v: Any, tp: Any) -> bool:
    args = typing.get_args(tp)
    if args:  # X | None
        return any(_fits_type(v, a) for a in args)
    if tp is type(None):
        return v is None
    if tp is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if tp is int:
        return isinstance(v, int) and not isinstance(v, bool)
    return isinstance(v, tp)


def _type_name(tp: Any) -> str:
    args = typing.get_args(tp)
    return " or ".join(_type_name(a) for a in args) if args else ("null" if tp is type(None) else tp.__name__)


def _range_text(m: typing.Mapping[str, Any]) -> str:
    lo = "-inf" if m.get("low") is None else f"{m['low']:g}"
    hi = "inf" if m.get("high") is None else f"{m['high']:g}"
    return f"{'(' if m.get('low_open') or m.get('low') is None else '['}{lo}, {hi}" \
           f"{')' if m.get('high_open') or m.get('high') is None else ']'}"


def markdown_table() -> str:
    """The table of every key (docs/training.md shows it; a test keeps the two equal)."""
    hints = typing.get_type_hints(TrainConfig)
    rows = []
    for f in fields(TrainConfig):
        m = f.metadata
        rng = (", ".join(map(str, m["choices"])) if m.get("choices") else
               _range_text(m) if m.get("low") is not None or m.get("high") is not None else "")
        flag = f"`{m['flag']}`" if m.get("flag") else ""
        rows.append(f"| `{f.name}` | {_type_name(hints[f.name])} | `{field_default(f.name)}` | {flag} | {rng} | "
                    f"{m['help']} |")
    return "\n".join(rows)


def field_default(name: str) -> Any:
    f = TrainConfig.__dataclass_fields__[name]
    return None if f.default is MISSING else f.default


def coerce(name: str, value: Any, where: str) -> Any:
    """``value`` (from YAML or ``--set``) as field ``name``'s type: ints for int fields, floats
    for float fields (YAML reads ``1e-3`` as text), an :class:`ArgumentError` naming ``where``."""
    if name not in TrainConfig.__dataclass_fields__:
        raise ArgumentError(f"{where}: unknown key {name!r} (the keys are TrainConfig's fields: "
                            f"see docs/training.md)")
    tp = typing.get_type_hints(TrainConfig)[name]
    kinds = typing.get_args(tp) or (tp,)
    if value is None and type(None) in kinds:
        return None
    if float in kinds and isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if str in kinds and isinstance(value, (int, float)) and not isinstance(value, bool):
        return str(value)
    if not _fits_type(value, tp):
        raise ArgumentError(f"{where}: {name} = {value!r}: expected {_type_name(tp)}")
    return value


def parse_set(text: str) -> tuple[str, Any]:
    """``--set key=value``: the value read as YAML (``true``, ``null``, ``3``, ``1e-3``, text)."""
    import yaml

    key, sep, raw = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or not key:
        raise ArgumentError(f"--set {text!r}: expected key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    return key, coerce(key, value, f"--set {text}")


def load_recipe(path: str | Path) -> dict[str, Any]:
    """A recipe file (YAML): a mapping of :class:`TrainConfig` fields, each checked and coerced."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"--config {p}: cannot read the recipe ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise UsageError(f"--config {p}: not YAML ({str(exc).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UsageError(f"--config {p}: a recipe is a mapping of TrainConfig keys")
    return {str(k): coerce(str(k), v, f"--config {p}") for k, v in data.items()}


# Options removed in favour of a recipe-driven config (their only record was a negative result:
# docs/pretrained.md's history in git): a saved run or model that set one off its neutral value
# is refused, since this version would train or act differently.
REMOVED_OPTIONS: dict[str, Any] = {"policy": "candidate", "logit_clip": 0.0, "regularizer": "entropy",
                                   "explore_starts": 0.0, "lr_schedule": "constant", "ent_coef_end": None,
                                   "dagger_rounds": 0}


def removed_options_used(d: dict[str, Any]) -> list[str]:
    """The removed options ``d`` (a saved config) sets off their neutral value."""
    return [f"{k}={d[k]!r}" for k, neutral in REMOVED_OPTIONS.items() if k in d and d[k] != neutral]


def env_settings(cfg: TrainConfig) -> dict[str, Any]:
    """The observation a model of ``cfg`` reads: ``eval_env(instance, **env_settings(cfg))``; saved
    in the model file's metadata (``uavgbs.json``'s ``env``) and read back by ``agents.load``."""
    return {"max_candidates": int(cfg.max_candidates), "to_go_features": bool(cfg.to_go_features),
            "candidate_order": str(cfg.candidate_order), "reliability_feature": bool(cfg.reliability_feature)}


def training_distribution(cfg: TrainConfig) -> InstanceDistribution:
    """The instances a ``distribution`` run trains, validates and is held out on: the default
    mixture, with each problem station's own ``p_j`` drawn by ``reliability`` when set (from
    each instance's own stream after its layout, so every split keeps its seeds apart)."""
    return InstanceDistribution(reliability=cfg.reliability)


# -- the model a config describes -------------------------------------------------------------------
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


def build_model(cfg: TrainConfig, venv, spaces=None):
    """A fresh MaskablePPO with the candidate policy for ``cfg`` on ``venv``; with ``venv=None``
    and ``spaces`` (observation, action) a model that only acts (how :mod:`agents.modelio`
    rebuilds a saved model without unpickling anything)."""
    from sb3_contrib import MaskablePPO

    from .policy import CandidatePolicy

    cloned = cfg.bc != "none"
    common: dict[str, Any] = dict(
        learning_rate=cfg.bc_learning_rate if cloned else cfg.learning_rate, n_steps=cfg.n_steps,
        batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
        ent_coef=cfg.bc_ent_coef if cloned else cfg.ent_coef, clip_range=cfg.clip_range, seed=cfg.seed, verbose=0,
        device=resolve_device(cfg.device),
        policy_kwargs=dict(net_kwargs=dict(embed_dim=cfg.embed_dim, attention_layers=cfg.attention_layers)))
    if venv is not None:
        return MaskablePPO(CandidatePolicy, venv, **common)
    # sb3-contrib types env as GymEnv | str; BaseAlgorithm accepts env=None (spaces set below)
    model = MaskablePPO(CandidatePolicy, None, _init_setup_model=False, **common)  # type: ignore[arg-type]
    model.observation_space, model.action_space = spaces
    model.n_envs = 1
    model._setup_model()
    return model
