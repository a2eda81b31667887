"""Behaviour cloning of a teacher before PPO (``train.py --bc greedy|beam|to_go_length|optimum
[--bc-failures robust_length|adaptive]``).

The teacher of the deterministic problem is a rule from :mod:`baselines.heuristics`
(greedy, a width-16 beam search re-planned from each state, ``to_go_length_greedy``: the
fewest stations to go, then the shortest relaxed completion, or ``optimum``: the exact
optimum from each state, :class:`~baselines.heuristics.OptimumChoice`, one label-solver
call per state off its own plan).
With ``--bc-failures robust_length`` the episodes flown *with failures* (with
``--distribution`` a ``failure_share`` of the instances, as in PPO's mixture; else all of
them when ``--failures``) have the failure-aware heuristic ``robust_length_greedy`` as
teacher (a rule on the state, flown and relabelled like the deterministic teacher; the
observation's ``robust_length`` columns are its argmin). With ``--bc-failures adaptive``
their teacher is the exact closed-loop optimum
(:func:`baselines.adaptive.solve_adaptive`) of that instance, with the smallest station
budget whose optimum succeeds with probability 1 plus :data:`ADAPTIVE_EXTRA` (more budget
never hurts and buys a shorter policy), solved within ``bc_adaptive_time`` seconds
(instances it cannot settle in that time, or where no policy reaches P = 1 within
:data:`ADAPTIVE_MAX_EXTRA` stations above the deterministic minimum, teach nothing and are
counted). Its policy is only defined on its own branches, so those episodes fly the
teacher without random moves, :data:`ADAPTIVE_REPEATS` times per instance under fresh
failure draws (covering the branches that failures open). It is trained on the training
distribution only: the contest data are never solved here. Data: ``bc_episodes``
episodes in the training env where the teacher flies with probability 0.7 and a random
candidate with probability 0.3 (so states off the teacher's own route are covered),
every visited state labelled with the teacher's choice from that state (DAgger-style
relabelling), except, with the stations-to-go columns, states whose candidates are all dead
ends (B is lost from every one of them: any label would be arbitrary). The candidate logits are fitted by cross-entropy and the value head by
regression on the observed returns-to-go, so PPO starts from a policy and critic that
agree.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

from baselines.adaptive import AdaptiveChoice, deterministic_minimum, solve_adaptive
from baselines.heuristics import (
    FlightState,
    GreedyChoice,
    OptimumChoice,
    RobustLengthChoice,
    ToGoLengthChoice,
    beam_route,
)
from uavgbs_env.env import FEATURE_NAMES, UAVGBSEnv
from uavgbs_env.errors import ArgumentError
from uavgbs_env.generator import GeneratorConfig
from uavgbs_env.instance import Instance

from .config import FAILURE_TEACHERS, TEACHERS, training_distribution
from .envs import make_env
from .policy import REQUIRED_KEYS, CandidatePolicy

EXPLORE = 0.3
DEAD_END = FEATURE_NAMES.index("dead_end")  # states where every candidate is one: labels would be arbitrary
ADAPTIVE_EXTRA = 2       # budget above the smallest one whose adaptive optimum reaches P = 1
ADAPTIVE_MAX_EXTRA = 8   # budgets tried above the deterministic minimum for P = 1
ADAPTIVE_REPEATS = 4     # failure episodes flown per solved instance


def env_state(env) -> FlightState:
    """The env's UAV state, as the flight model's state (``UAVGBSEnv.flight_state``)."""
    return env.unwrapped.flight_state()


def teacher(name: str, width: int = 16) -> Callable[[Instance, FlightState], int | None]:
    if name == "greedy":
        return GreedyChoice()
    if name == "to_go_length":
        return ToGoLengthChoice()
    if name == "optimum":
        return OptimumChoice()
    if name == "beam":
        # per instance object; the instance is held so that its id cannot be reused by a
        # later (generator) instance while its entries are cached
        cache: dict[int, tuple[Instance, dict[tuple, int | None]]] = {}

        def beam_first(instance: Instance, s: FlightState) -> int | None:
            hit = cache.get(id(instance))
            if hit is None or hit[0] is not instance:
                hit = cache[id(instance)] = (instance, {})
            labels = hit[1]
            key = (tuple(s.route), round(s.v, 9), round(s.h, 9))
            if key not in labels:
                r = beam_route(instance, s, width)
                labels[key] = r[len(s.route)] if r is not None else None
            return labels[key]
        return beam_first
    raise ArgumentError(f"unknown teacher {name!r}; expected one of {TEACHERS}")


def adaptive_teacher(instance: Instance, time_limit: float) -> tuple[Callable[[Instance, FlightState], int | None] | None,
                                                                     dict[str, Any]]:
    """The exact adaptive optimum of ``instance`` as a choice rule (see the module docstring),
    or ``None`` with the reason; also its budget, P and ``E[L | success]``."""

    t0 = time.perf_counter()
    kmin = deterministic_minimum(instance)
    if kmin is None:
        return None, {"status": "infeasible", "seconds": time.perf_counter() - t0}
    first = solve_adaptive(instance, p_min=1.0, time_limit=time_limit, max_budget=kmin + ADAPTIVE_MAX_EXTRA)
    if first.policy is None or first.status != "optimal" or first.budget is None:
        # time_limit, or "infeasible": no policy reaches P = 1 within the budgets tried
        return None, {"status": first.status, "seconds": time.perf_counter() - t0}
    best = first
    left = time_limit - (time.perf_counter() - t0)
    if left > 0 and ADAPTIVE_EXTRA > 0:
        more = solve_adaptive(instance, budget=first.budget + ADAPTIVE_EXTRA, time_limit=left)
        if more.policy is not None and more.status == "optimal":
            best = more  # the same P (= 1) with more budget, E[L] no longer
    info = {"status": "optimal", "budget": best.budget, "success_probability": best.success_probability,
            "expected_length_given_success": best.expected_length_given_success,
            "seconds": time.perf_counter() - t0}
    assert best.policy is not None  # both branches above keep a policy
    return AdaptiveChoice(best.policy), info



def collect_parallel(cfg, inst: Instance | None, gcfg: GeneratorConfig | None, episodes: int, workers: int,
                     seed: int = 12345, progress: bool = False) -> dict[str, Any]:
    """:func:`collect` split over ``workers`` processes (contiguous episode ranges, each with
    its own exploration stream); the same data for the same ``workers``. With ``progress`` a
    bar counts the labelled episodes of all workers (on stderr)."""
    from tqdm.auto import tqdm

    bar = tqdm(total=episodes, unit="episode", desc="labelling", disable=not progress, mininterval=1.0)
    if workers <= 1 or episodes < 2:
        with bar:
            return collect(cfg, inst, gcfg, episodes, seed, tick=bar.update)
    import multiprocessing as mp
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    global _DONE
    ctx = mp.get_context("fork")
    _DONE = ctx.Value("i", 0)  # inherited by the forked workers, which count their episodes in it
    cuts = np.linspace(0, episodes, min(workers, episodes) + 1).astype(int)
    with bar, ProcessPoolExecutor(len(cuts) - 1, mp_context=ctx) as pool:
        futures = [pool.submit(_collect_part, (cfg, inst, gcfg, int(b - a), seed, int(a)))
                   for a, b in zip(cuts[:-1], cuts[1:])]
        while wait(futures, timeout=1.0, return_when=FIRST_EXCEPTION).not_done:
            bar.update(_DONE.value - bar.n)
        parts = [f.result() for f in futures]
        bar.update(_DONE.value - bar.n)
    return {"obs": {k: np.concatenate([p["obs"][k] for p in parts]) for k in REQUIRED_KEYS},
            "slot": np.concatenate([p["slot"] for p in parts]),
            "return": np.concatenate([p["return"] for p in parts]),
            "episode": np.concatenate([p["episode"] for p in parts]),
            "failures": {k: sum(p["failures"][k] for p in parts) for k in parts[0]["failures"]}}


_DONE: Any = None  # collect_parallel's shared episode counter (a multiprocessing Value)


def _count_episode() -> None:
    with _DONE.get_lock():
        _DONE.value += 1


def _collect_part(args) -> dict[str, Any]:
    th.set_num_threads(1)
    cfg, inst, gcfg, episodes, seed, first = args
    return collect(cfg, inst, gcfg, episodes, seed, first, tick=_count_episode)


def collect(cfg, inst: Instance | None, gcfg: GeneratorConfig | None, episodes: int,
            seed: int = 12345, first: int = 0, tick: Callable[[], None] | None = None) -> dict[str, Any]:
    """Teacher-labelled states: observation arrays, teacher slot, return-to-go, for the
    episodes ``first, ..., first + episodes - 1`` (and ``"failures"``: what the failure
    teacher did: episodes, states, and for the adaptive one the instances solved). With
    ``cfg.distribution`` every episode flies its own instance of the training distribution
    (``default_rng([seed, ep])``); failures off, the teacher plans the deterministic problem,
    unless ``cfg.bc_failures`` is set and draws the episode as a failure one
    (``default_rng([seed, ep, 1])``, probability ``cfg.failure_share``) for that teacher.
    ``tick`` is called after each episode (a progress bar's counter)."""
    dist = None
    if getattr(cfg, "distribution", False):
        dist = training_distribution(cfg)
        env = None
    else:
        env = make_env(instance=inst, generator=gcfg, failures=cfg.failures, seed=seed, max_steps=cfg.max_steps,
                       max_candidates=cfg.max_candidates, to_go_features=cfg.to_go_features,
                       candidate_order=cfg.candidate_order, reliability_feature=cfg.reliability_feature)
    rng = np.random.default_rng(seed if first == 0 else [seed, first])
    choose = teacher(cfg.bc)
    fail_teacher = getattr(cfg, "bc_failures", "none")
    if fail_teacher not in FAILURE_TEACHERS:
        raise ArgumentError(f"unknown failure teacher {fail_teacher!r}; expected one of {FAILURE_TEACHERS}")
    share, budget_s = float(getattr(cfg, "failure_share", 0.5)), float(getattr(cfg, "bc_adaptive_time", 3.0))
    out: dict[str, Any] = {"obs": {k: [] for k in REQUIRED_KEYS}, "slot": [], "return": [], "episode": []}
    ad = {"instances": 0, "solved": 0, "seconds": 0.0, "episodes": 0, "states": 0}
    single: tuple[Any, dict[str, Any]] | None = None  # the one training instance's adaptive rule (solved once)
    robust = RobustLengthChoice()
    for ep in range(first, first + episodes):
        if dist is not None:
            drawn = dist.sample_routable(np.random.default_rng([seed, ep]), name=f"bc:{ep}")
            failing = fail_teacher != "none" and bool(np.random.default_rng([seed, ep, 1]).random() < share)
            env = make_env(instance=drawn, failures=failing, max_steps=cfg.max_steps,
                           max_candidates=cfg.max_candidates, to_go_features=cfg.to_go_features,
                           candidate_order=cfg.candidate_order, reliability_feature=cfg.reliability_feature)
        else:
            failing = fail_teacher != "none" and bool(cfg.failures)
        assert env is not None
        if failing and fail_teacher == "robust_length":
            ad["states"] += _episode(env, robust, seed + ep, rng, EXPLORE, cfg, out, ep)  # a state rule: relabelled like --bc's
            ad["episodes"] += 1
        elif failing:
            instance = env.instance
            if single is None or dist is not None:
                ad["instances"] += 1
                single = adaptive_teacher(instance, budget_s)
                ad["seconds"] += single[1]["seconds"]
                ad["solved"] += single[0] is not None
            rule = single[0]  # None: the teacher could not settle this instance in time, it teaches nothing
            for r in range(ADAPTIVE_REPEATS if rule is not None else 0):
                ad["states"] += _episode(env, rule, seed + ep * ADAPTIVE_REPEATS + r, rng, 0.0, cfg, out, ep)
                ad["episodes"] += 1
        else:
            _episode(env, choose, seed + ep, rng, EXPLORE, cfg, out, ep)
        if tick is not None:
            tick()
    if not out["slot"]:  # nothing labelled (e.g. every state a dead end): empty arrays of the right shapes
        spaces = env.observation_space.spaces if env is not None else {}  # type: ignore[attr-defined]
        empty = {k: np.zeros((0, *spaces[k].shape), dtype=spaces[k].dtype) for k in REQUIRED_KEYS if k in spaces}
        return {"obs": empty, "slot": np.zeros(0, dtype=np.int64), "return": np.zeros(0, dtype=np.float32),
                "episode": np.zeros(0, dtype=np.int64), "failures": ad}
    return {"obs": {k: np.stack(v) for k, v in out["obs"].items()}, "slot": np.array(out["slot"], dtype=np.int64),
            "return": np.array(out["return"], dtype=np.float32), "episode": np.array(out["episode"], dtype=np.int64),
            "failures": ad}


def _episode(env, choose, reset_seed: int, rng: np.random.Generator, explore: float, cfg, out: dict[str, Any],
             episode: int = 0) -> int:
    """Fly one episode, the teacher's move with probability ``1 - explore`` (else a random
    candidate), appending every labelled state to
    ``out`` (with ``episode``, the index the validation split groups by); returns how many. With
    ``explore = 0`` (the adaptive teacher, defined only on its own branches) the episode
    ends where the teacher has no move."""
    obs, _ = env.reset(seed=reset_seed)
    rewards: list[float] = []
    recorded: list[int] = []  # the step index of each state recorded in this episode
    for t in range(cfg.max_steps):
        e = env.unwrapped
        assert isinstance(e, UAVGBSEnv)  # make_env builds a UAVGBSEnv
        a_t = choose(e.instance, env_state(env))
        cand, cmask = obs["candidates"], obs["candidate_mask"].astype(bool)
        hit: np.ndarray | list[int] = np.flatnonzero((cand == a_t) & cmask) if a_t is not None else []
        if len(hit) and not (cfg.to_go_features and np.all(obs["candidate_features"][cmask, DEAD_END] > 0)):
            for k in REQUIRED_KEYS:
                out["obs"][k].append(np.array(obs[k]))
            out["slot"].append(int(hit[0]))
            out["episode"].append(episode)
            recorded.append(t)
        if a_t is not None and len(hit) and (explore <= 0 or rng.random() >= explore):
            a = a_t
        elif explore <= 0:
            break  # the teacher aborts here (or chose outside the candidate list): nothing more to label
        else:
            a = int(cand[rng.choice(np.flatnonzero(cmask))])
        obs, r, term, trunc, _ = env.step(a)
        rewards.append(float(r))
        if term or trunc:
            break
    togo = np.cumsum(rewards[::-1])[::-1] if rewards else np.zeros(0)  # togo[t]: rewards from step t on
    # a state recorded at the step where the episode broke off has no reward after it: 0 to go
    out["return"].extend(float(togo[t]) if t < len(togo) else 0.0 for t in recorded)
    return len(recorded)


def validation_split(episode: np.ndarray, share: float, seed: int = 0) -> np.ndarray:
    """Boolean mask of the states held out for validation: whole episodes (hence, with
    ``--distribution``, whole instances), each with probability ``share``."""
    if share <= 0 or episode.size == 0:
        return np.zeros(episode.shape, dtype=bool)
    draw = np.random.default_rng(seed).random(int(episode.max()) + 1)
    return draw[episode] < share


def behaviour_clone(model, cfg, inst: Instance | None, gcfg: GeneratorConfig | None, epochs: int | None = None,
                    batch: int = 256, lr: float = 1e-3, log=print, keep: dict[str, Any] | None = None) -> dict[str, Any]:
    """Fit ``model.policy`` (a :class:`CandidatePolicy`) to the teacher; returns stats.

    ``epochs`` (default ``cfg.bc_epochs``) passes of Adam over the labelled states, less the
    ``cfg.bc_validation`` share of episodes held out (:func:`validation_split`), on which the
    accuracy and cross-entropy are reported (the clone's generalisation, not its fit). The fit
    runs on ``cfg.bc_workers`` torch threads (the cores the labelling used), then restores the
    learner's count. With ``keep`` (a dict) the fitted states are left in it (``obs``,
    ``slot``) for :func:`replay_step` during PPO."""
    policy = model.policy
    if not isinstance(policy, CandidatePolicy):
        raise ArgumentError("--bc needs the candidate policy")
    epochs = int(getattr(cfg, "bc_epochs", 100) if epochs is None else epochs)
    progress = bool(getattr(cfg, "progress", False))
    data = collect_parallel(cfg, inst, gcfg, cfg.bc_episodes, getattr(cfg, "bc_workers", 1), progress=progress)
    held = validation_split(data["episode"], float(getattr(cfg, "bc_validation", 0.0)))
    fit = np.flatnonzero(~held)
    n = len(fit)
    if n == 0:
        return {"samples": 0, "failure_episodes": data["failures"]}
    obs_all = {k: th.as_tensor(v) for k, v in data["obs"].items()}
    slot_all = th.as_tensor(data["slot"])
    ix_fit = th.as_tensor(fit)
    obs = {k: v[ix_fit] for k, v in obs_all.items()}
    slot = slot_all[ix_fit]
    ret = th.as_tensor(data["return"])[ix_fit]
    if keep is not None:
        keep.update(obs=obs, slot=slot)
    tot, acc = _fit(policy, obs, slot, ret, epochs, batch, lr, int(getattr(cfg, "bc_workers", 1)), progress)
    val = _held_out_fit(policy, obs_all, slot_all, np.flatnonzero(held), batch)
    stats = {"samples": n, "teacher": cfg.bc, "episodes": cfg.bc_episodes, "epochs": epochs, "final_ce": tot / n,
             "train_accuracy": acc / n, **val}
    ad = data["failures"]
    if getattr(cfg, "bc_failures", "none") != "none":
        stats["failure_teacher"] = cfg.bc_failures
        stats["failure_episodes"] = ad
        solved = (f"{ad['solved']} of {ad['instances']} instances solved in {ad['seconds']:.0f} s, "
                  if cfg.bc_failures == "adaptive" else "")
        log(f"failure teacher {cfg.bc_failures}: {solved}{ad['episodes']} episodes, {ad['states']} states")
    held_msg = (f"; held out {val['validation_samples']} states: accuracy {100 * val['validation_accuracy']:.1f}%, "
                f"cross-entropy {val['validation_ce']:.3f}" if val else "")
    log(f"behaviour cloning from {cfg.bc}: {n} states, accuracy {100 * acc / n:.1f}%, cross-entropy {tot / n:.3f}"
        f"{held_msg}")
    return stats


def _fit(policy, obs: dict[str, th.Tensor], slot: th.Tensor, ret: th.Tensor, epochs: int, batch: int, lr: float,
         threads_fit: int = 1, progress: bool = False) -> tuple[float, float]:
    """``epochs`` passes of Adam (fresh, ``lr``) over the states: cross-entropy on the teacher's
    slot plus half the value regression on the return-to-go, on ``threads_fit`` torch threads
    (with ``progress``, a bar over the passes); returns the last pass's summed cross-entropy and
    correct count."""
    from tqdm.auto import trange

    n = len(slot)
    threads = th.get_num_threads()
    th.set_num_threads(max(threads, threads_fit))
    opt = th.optim.Adam(policy.parameters(), lr=lr)
    g = th.Generator().manual_seed(0)
    policy.set_training_mode(True)
    tot, acc = 0.0, 0.0
    try:
        for _ep in trange(epochs, unit="epoch", desc="cloning", disable=not progress, mininterval=1.0):
            perm = th.randperm(n, generator=g)
            tot, acc = 0.0, 0.0
            for b in range(0, n, batch):
                ix = perm[b:b + batch]
                logits, value, _, _ = policy.masked_scores({k: v[ix] for k, v in obs.items()})
                ce = th.nn.functional.cross_entropy(logits, slot[ix])
                vl = th.nn.functional.mse_loss(value, ret[ix])
                loss = ce + 0.5 * vl
                opt.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
                opt.step()
                tot += float(ce.detach()) * len(ix)
                acc += float((logits.argmax(1) == slot[ix]).float().sum())
    finally:
        policy.set_training_mode(False)
        th.set_num_threads(threads)
    return tot, acc


def replay_step(policy, data: dict[str, Any], gen: th.Generator, steps: int, batch: int = 256) -> float:
    """``steps`` minibatches of the cloning cross-entropy on the kept states, through the
    policy's own (PPO's) optimizer and learning rate: DAPG-style anchoring of PPO to the
    teacher (Rajeswaran et al. 2018), alternated with PPO's updates instead of one joint
    loss. Returns the mean cross-entropy."""
    n = len(data["slot"])
    if steps <= 0 or n == 0:
        return float("nan")
    policy.set_training_mode(True)
    tot = 0.0
    for _ in range(steps):
        ix = th.randint(0, n, (min(batch, n),), generator=gen)
        logits, _, _, _ = policy.masked_scores({k: v[ix] for k, v in data["obs"].items()})
        ce = th.nn.functional.cross_entropy(logits, data["slot"][ix])
        policy.optimizer.zero_grad()
        ce.backward()
        th.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
        policy.optimizer.step()
        tot += float(ce.detach())
    policy.set_training_mode(False)
    return tot / steps


def _held_out_fit(policy, obs: dict[str, th.Tensor], slot: th.Tensor, rows: np.ndarray, batch: int) -> dict[str, Any]:
    """Accuracy and cross-entropy of ``policy`` on the validation ``rows`` ({} when none)."""
    if rows.size == 0:
        return {}
    ce_sum, hits = 0.0, 0.0
    with th.no_grad():
        for b in range(0, rows.size, 4 * batch):
            ix = th.as_tensor(rows[b:b + 4 * batch])
            logits, _, _, _ = policy.masked_scores({k: v[ix] for k, v in obs.items()})
            ce_sum += float(th.nn.functional.cross_entropy(logits, slot[ix], reduction="sum"))
            hits += float((logits.argmax(1) == slot[ix]).float().sum())
    return {"validation_samples": int(rows.size), "validation_accuracy": hits / rows.size,
            "validation_ce": ce_sum / rows.size}
