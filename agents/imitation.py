"""Behaviour cloning of a heuristic before PPO (``train.py --bc greedy|beam|to_go_length``).

The teacher is a heuristic from :mod:`baselines.heuristics` (greedy, a width-16 beam
search re-planned from each state, or ``to_go_length_greedy``: the fewest stations to go,
then the shortest relaxed completion), never the exact solver. Data: ``bc_episodes``
episodes in the training env where the teacher flies with probability 0.7 and a random
candidate with probability 0.3 (so states off the teacher's own route are covered),
every visited state labelled with the teacher's choice from that state (DAgger-style
relabelling), except, with the stations-to-go columns, states whose candidates are all dead
ends (B is lost from every one of them: any label would be arbitrary). The candidate logits are fitted by cross-entropy and the value head by
regression on the observed returns-to-go, so PPO starts from a policy and critic that
agree.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

from baselines.heuristics import FlightState, GreedyChoice, ToGoLengthChoice, beam_route
from uavgbs_env.env import FEATURE_NAMES, UAVGBSEnv
from uavgbs_env.errors import ArgumentError
from uavgbs_env.generator import GeneratorConfig
from uavgbs_env.instance import Instance

from .envs import make_env
from .policy import REQUIRED_KEYS, CandidatePolicy

EXPLORE = 0.3
DEAD_END = FEATURE_NAMES.index("dead_end")  # states where every candidate is one: labels would be arbitrary
TEACHERS = ("greedy", "beam", "to_go_length")


def env_state(env) -> FlightState:
    """The env's UAV state, as the flight model's state (``UAVGBSEnv.flight_state``)."""
    return env.unwrapped.flight_state()


def teacher(name: str, width: int = 16) -> Callable[[Instance, FlightState], int | None]:
    if name == "greedy":
        return GreedyChoice()
    if name == "to_go_length":
        return ToGoLengthChoice()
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


def collect_parallel(cfg, inst: Instance | None, gcfg: GeneratorConfig | None, episodes: int, workers: int,
                     seed: int = 12345) -> dict[str, Any]:
    """:func:`collect` split over ``workers`` processes (contiguous episode ranges, each with
    its own exploration stream); the same data for the same ``workers``."""
    if workers <= 1 or episodes < 2:
        return collect(cfg, inst, gcfg, episodes, seed)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    cuts = np.linspace(0, episodes, min(workers, episodes) + 1).astype(int)
    with ProcessPoolExecutor(len(cuts) - 1, mp_context=mp.get_context("fork")) as pool:
        parts = list(pool.map(_collect_part, [(cfg, inst, gcfg, int(b - a), seed, int(a))
                                              for a, b in zip(cuts[:-1], cuts[1:])]))
    return {"obs": {k: np.concatenate([p["obs"][k] for p in parts]) for k in REQUIRED_KEYS},
            "slot": np.concatenate([p["slot"] for p in parts]),
            "return": np.concatenate([p["return"] for p in parts])}


def _collect_part(args) -> dict[str, Any]:
    th.set_num_threads(1)
    cfg, inst, gcfg, episodes, seed, first = args
    return collect(cfg, inst, gcfg, episodes, seed, first)


def collect(cfg, inst: Instance | None, gcfg: GeneratorConfig | None, episodes: int,
            seed: int = 12345, first: int = 0) -> dict[str, Any]:
    """Teacher-labelled states: observation arrays, teacher slot, return-to-go, for the
    episodes ``first, ..., first + episodes - 1``. With ``cfg.distribution`` every episode
    flies its own instance of the training distribution (``default_rng([seed, ep])``,
    failures off: the teacher plans the deterministic problem)."""
    dist = None
    if getattr(cfg, "distribution", False):
        from uavgbs_env.distribution import InstanceDistribution

        dist = InstanceDistribution()
        env = None
    else:
        env = make_env(instance=inst, generator=gcfg, failures=cfg.failures, seed=seed, max_steps=cfg.max_steps,
                       max_candidates=cfg.max_candidates, to_go_features=cfg.to_go_features)
    rng = np.random.default_rng(seed if first == 0 else [seed, first])
    choose = teacher(cfg.bc)
    obs_l: dict[str, list] = {k: [] for k in REQUIRED_KEYS}
    slots: list[int] = []
    rtg: list[float] = []
    for ep in range(first, first + episodes):
        if dist is not None:
            drawn = dist.sample_routable(np.random.default_rng([seed, ep]), name=f"bc:{ep}")
            env = make_env(instance=drawn, failures=False, max_steps=cfg.max_steps, max_candidates=cfg.max_candidates,
                           to_go_features=cfg.to_go_features)
        assert env is not None
        obs, _ = env.reset(seed=seed + ep)
        rewards: list[float] = []
        steps_recorded: list[int] = []  # the step index of each state recorded in this episode
        for t in range(cfg.max_steps):
            e = env.unwrapped
            assert isinstance(e, UAVGBSEnv)  # make_env builds a UAVGBSEnv
            a_t = choose(e.instance, env_state(env))
            cand, cmask = obs["candidates"], obs["candidate_mask"].astype(bool)
            hit: np.ndarray | list[int] = np.flatnonzero((cand == a_t) & cmask) if a_t is not None else []
            if len(hit) and not (cfg.to_go_features and np.all(obs["candidate_features"][cmask, DEAD_END] > 0)):
                for k in REQUIRED_KEYS:
                    obs_l[k].append(np.array(obs[k]))
                slots.append(int(hit[0]))
                steps_recorded.append(t)
            valid = np.flatnonzero(cmask)
            if a_t is not None and len(hit) and rng.random() >= EXPLORE:
                a = a_t
            else:
                a = int(cand[rng.choice(valid)])
            obs, r, term, trunc, _ = env.step(a)
            rewards.append(float(r))
            if term or trunc:
                break
        togo = np.cumsum(rewards[::-1])[::-1]  # togo[t] = rewards from step t to the end
        rtg.extend(float(togo[t]) for t in steps_recorded)
    if not slots:  # nothing labelled (e.g. every state a dead end): empty arrays of the right shapes
        spaces = env.observation_space.spaces if env is not None else {}  # type: ignore[attr-defined]
        empty = {k: np.zeros((0, *spaces[k].shape), dtype=spaces[k].dtype) for k in REQUIRED_KEYS if k in spaces}
        return {"obs": empty, "slot": np.zeros(0, dtype=np.int64), "return": np.zeros(0, dtype=np.float32)}
    return {"obs": {k: np.stack(v) for k, v in obs_l.items()}, "slot": np.array(slots, dtype=np.int64),
            "return": np.array(rtg, dtype=np.float32)}


def behaviour_clone(model, cfg, inst: Instance | None, gcfg: GeneratorConfig | None, epochs: int = 100,
                    batch: int = 256, lr: float = 1e-3, log=print) -> dict[str, Any]:
    """Fit ``model.policy`` (a :class:`CandidatePolicy`) to the teacher; returns stats."""
    policy = model.policy
    if not isinstance(policy, CandidatePolicy):
        raise ArgumentError("--bc needs the candidate policy")
    data = collect_parallel(cfg, inst, gcfg, cfg.bc_episodes, getattr(cfg, "bc_workers", 1))
    n = len(data["slot"])
    if n == 0:
        return {"samples": 0}
    obs = {k: th.as_tensor(v) for k, v in data["obs"].items()}
    slot = th.as_tensor(data["slot"])
    ret = th.as_tensor(data["return"])
    opt = th.optim.Adam(policy.parameters(), lr=lr)
    g = th.Generator().manual_seed(0)
    policy.set_training_mode(True)
    for _ep in range(epochs):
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
    policy.set_training_mode(False)
    stats = {"samples": n, "teacher": cfg.bc, "episodes": cfg.bc_episodes, "final_ce": tot / n,
             "train_accuracy": acc / n}
    log(f"behaviour cloning from {cfg.bc}: {n} states, accuracy {100 * acc / n:.1f}%, cross-entropy {tot / n:.3f}")
    return stats
