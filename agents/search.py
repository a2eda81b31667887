"""Decision-time search: the agent's next move chosen by simulated continuations.

At a true state (the route flown so far and which of its corrections failed),
:class:`RolloutSearch` takes the network's ``top`` most likely candidates and flies
each of them ``rollouts`` times to the end in the batched
:class:`~uavgbs_env.vector_env.UAVGBSVectorEnv`, the network itself (greedy) flying
the continuation. The rollouts see the true state exactly: every slot replays the
route with its stations' outcomes forced (a held correction draws ``u = 0``, a failed
one ``u`` just below 1: :meth:`Rules.draw_failure` fails iff ``u >= p_j``), and draws
fresh uniforms for the stations not yet visited, from a stream of its own seeded by
the state (the episode's own draws are never read). Rollout ``m`` uses the same draws
under every candidate (common random numbers), so candidates are compared on paired
outcomes.

The rule is lexicographic, as the closed-loop objective (success first, then length),
and conservative: the incumbent ``a0`` (the network's own choice, see below) is kept unless a candidate beats it
significantly, on success (McNemar's paired sign: ``wins - losses >= z * sqrt(wins +
losses)`` and at least ``min_wins`` more), or, at no loss of success in any rollout,
on the mean length of the rollouts both reach B in (paired difference below ``-z``
standard errors, or every paired difference negative). With failures off the
continuations are deterministic, so one rollout per candidate is exact and any strict
improvement counts.

The rollouts come in two stages: a quarter of them for every candidate, then the rest
only for the candidates that may still beat ``a0`` (more wins than losses so far, or
none lost and shorter): the others are dropped, and a state where none is left costs a
quarter of the search.

This is the rollout algorithm (Bertsekas, *Rollout, Policy Iteration, and
Distributed Reinforcement Learning*, 2020): with exact values it is never worse than
the base policy it rolls out (policy improvement); with sampled values the margin
``z`` keeps sampling noise from replacing the network's choice by chance.

**Several base policies** (``bases``, Bertsekas' rollout with multiple heuristics): the
continuations can also be flown by a ranking of the env's own over the candidate rows
(:data:`RULES`; ``"safe"``, :func:`uavgbs_env.features.safe_keys`: B first, proven dead ends
last, then B reachable without a problem station, the fewest such stations to go, the
shortest relaxed length). A candidate's value is its best base's (most successes in the first quarter of
the rollouts, then the shortest), and its later rollouts are flown by that base. Which
bases an instance's searches use is decided once, at A: the first (the network) and each
rule whose own flights from A reach B more often (4 x ``rollouts`` paired draws). A rule
that is worse from A is never rolled out there: in development, on a failure-heavy suite instance, a
weaker base's continuations mislead the choice more than they help. The search is
**fortified**: at the next state the incumbent is the move of the base whose
continuation won the last move (it is added to the candidates if the network does not
rank it among its ``top``), so a plan is followed until something beats it, not dropped
for the network's choice. With one base (``bases=("net",)``) the search is the plain
rollout of the network.

Decisions are cached per true state (route and failed stations), and the rollout
stream is seeded by that state, so the chosen move is a function of the state:
episodes that share a prefix share its searches, and a run is reproducible.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

from uavgbs_env.features import safe_keys
from uavgbs_env.instance import Instance

from .policy import REQUIRED_KEYS, candidate_logits, ranked_candidates
from .rollout import Agent

U_FAIL = float(np.nextafter(1.0, 0.0))  # the largest uniform below 1: a problem station's correction fails

# The base policies a continuation can be flown by: the network (greedy) or a ranking of the env's own
# (uavgbs_env.features) over the candidate rows of the relaxed list (K = 64), its first candidate: "safe",
# safe_keys. (The network already flies robust_length_greedy's ranking; to_go_length_greedy's, tried as a third
# base in development, did not help on the failure-heavy suite.)
RULES: dict[str, Callable[[np.ndarray], tuple[np.ndarray, ...]]] = {"safe": safe_keys}
BASES = ("net", *RULES)
_RULE_ENV = {"max_candidates": 64, "to_go_features": True, "candidate_order": "relaxed", "reliability_feature": False}


class RolloutSearch:
    """Decision-time search over the ``top`` candidates with ``rollouts`` continuations each
    (see the module docstring). ``choose(instance, route, failed, obs)`` returns the node
    index to fly to next from the true state; ``searches`` counts the searches run (cache
    misses with more than one candidate)."""

    def __init__(self, agent: Agent, top: int = 8, rollouts: int = 64, z: float = 2.0, min_wins: int = 2,
                 seed: int = 0, bases: tuple[str, ...] = BASES) -> None:
        if top < 1 or rollouts < 1:
            raise ValueError(f"top={top}, rollouts={rollouts}: both must be >= 1")
        if not bases or any(b not in BASES for b in bases):
            raise ValueError(f"bases={bases!r}: expected some of {BASES}")
        self.agent, self.top, self.rollouts, self.z, self.min_wins, self.seed = agent, top, rollouts, z, min_wins, seed
        self.bases = tuple(bases)
        self.searches = 0
        self._cache: dict[tuple, tuple[int, int]] = {}  # state -> (move, index of the base that won it)
        self._venvs: dict[tuple[int, int, bool, bool], Any] = {}
        self._instance: Instance | None = None
        self._active: dict[bool, tuple[int, ...]] = {}  # failures -> the bases this instance's searches use

    def _reset(self, instance: Instance) -> None:
        """Another instance: its own cache and batched envs."""
        for v in self._venvs.values():
            v.close()
        self._venvs, self._cache, self._instance, self._active = {}, {}, instance, {}

    def _venv(self, instance: Instance, N: int, failures: bool, base: str = "net"):
        from uavgbs_env.vector_env import UAVGBSVectorEnv

        key = (id(instance), N, failures, base == "net")
        if key not in self._venvs:
            kw = self.agent.env_kwargs if base == "net" else _RULE_ENV
            self._venvs[key] = UAVGBSVectorEnv(num_envs=N, instance=instance, failures=failures,
                                               observation="compact", full_info=False, **kw)
        return self._venvs[key]

    def choose(self, instance: Instance, route: list[int], failed: list[int], obs: dict[str, np.ndarray],
               failures: bool) -> int:
        """The next node from the true state: ``route`` (node indices, A first) flown with the
        corrections at ``failed`` (node indices) failed; ``obs`` is that state's observation."""
        if instance is not self._instance:
            self._reset(instance)
        key = (tuple(route), tuple(sorted(failed)), failures)
        hit = self._cache.get(key)
        if hit is not None:
            return hit[0]
        # fortified: the base whose continuation won the last move is the incumbent here (its move first)
        last = route[-1]
        parent = self._cache.get((key[0][:-1], tuple(f for f in key[1] if f != last), failures))
        inc = parent[1] if parent is not None else 0
        order = ranked_candidates(self.agent.policy, obs)
        if not order:
            raise ValueError("no feasible candidate in this observation")
        cands = order[: self.top]
        if inc:
            m = self._move(instance, route, failed, failures, self.bases[inc])
            cands = [m] + [c for c in cands if c != m]
        active = self.active_bases(instance, failures)
        hit = ((cands[0], inc) if len(cands) == 1 else
               self._search(instance, route, failed, cands, failures, key, active))
        self._cache[key] = hit
        return hit[0]

    def active_bases(self, instance: Instance, failures: bool) -> tuple[int, ...]:
        """The bases (indices into ``bases``) this instance's searches roll out: the first, and each other
        one whose own flights from A reach B more often than the first's (4 x ``rollouts`` paired draws;
        failures off: a better plan key), decided once per instance."""
        hit = self._active.get(failures)
        if hit is None:
            A, key = [instance.start], ((instance.start,), (), failures, "bases")
            M = 4 * self.rollouts if failures else 1
            runs = [self.continuations(instance, A, [], [self._move(instance, A, [], failures, b)], M, failures, key,
                                       base=b) for b in self.bases]
            if failures:
                hit = (0, *(b for b in range(1, len(runs)) if runs[b][0].sum() > runs[0][0].sum()))
            else:
                plan = [(not r[0][0], r[1][0], r[2][0]) for r in runs]
                hit = (0, *(b for b in range(1, len(runs)) if plan[b] < plan[0]))
            self._active[failures] = hit
        return hit

    def _move(self, instance: Instance, route: list[int], failed: list[int], failures: bool, base: str) -> int:
        """The move of the base ``base`` at the true state (the route replayed in its env)."""
        venv = self._venv(instance, 1, failures, base)
        u = _true_state_draws(np.zeros((1, instance.n)), route, failed)
        obs, _ = venv.reset(seed=0, options={"failure_draws": u} if failures else None)
        for j in route[1:]:
            obs = venv.step(np.array([j]))[0]
        rows = np.zeros(1, np.int64)
        return int((self._greedy(obs, rows) if base == "net" else _rule(obs, rows, base))[0])

    def _search(self, instance: Instance, route: list[int], failed: list[int], cands: list[int], failures: bool,
                key: tuple, active: tuple[int, ...]) -> tuple[int, int]:
        """The move among ``cands`` (the incumbent first) and the base that won it."""
        self.searches += 1
        C = len(cands)
        if not failures:  # deterministic: one continuation per candidate and base, the plan's order: reach B, fewest, shortest
            runs = [(b, self.continuations(instance, route, failed, cands, 1, False, key, base=self.bases[b]))
                    for b in active]
            keys = [min(((not ok[c], count[c], length[c]), b) for b, (ok, count, length) in runs) for c in range(C)]
            best = min(range(C), key=lambda c: (keys[c][0], c))
            best = best if keys[best][0] < keys[0][0] else 0
            return cands[best], keys[best][1]
        M, M1 = self.rollouts, max(1, self.rollouts // 4)
        u = self._stream(key, M, instance.n)
        # a quarter of the rollouts of every candidate under every base; a candidate is then its best base's
        first = {b: [x.reshape(C, M1) for x in self.continuations(instance, route, failed, cands, M1, True, key,
                                                                 u=u[:M1], base=self.bases[b])] for b in active}
        pick = [max(active, key=lambda b: _score(first[b][0][c], first[b][2][c])) for c in range(C)]
        ok = np.stack([first[pick[c]][0][c] for c in range(C)])
        length = np.stack([first[pick[c]][2][c] for c in range(C)])
        keep = [0] + [c for c in range(1, C) if self._promising(ok[c], length[c], ok[0], length[0])]
        if len(keep) == 1:
            return cands[0], pick[0]
        if M > M1:  # the survivors' remaining rollouts under their bases, on the same draws for each of them
            ok2, len2 = np.zeros((len(keep), M - M1), bool), np.zeros((len(keep), M - M1))
            for b in sorted({pick[c] for c in keep}):
                rows = [i for i, c in enumerate(keep) if pick[c] == b]
                o, _, ln = (x.reshape(len(rows), M - M1) for x in self.continuations(
                    instance, route, failed, [cands[keep[i]] for i in rows], M - M1, True, key, u=u[M1:],
                    base=self.bases[b]))
                ok2[rows], len2[rows] = o, ln
            ok = np.concatenate([ok[keep], ok2], axis=1)
            length = np.concatenate([length[keep], len2], axis=1)
        else:
            ok, length = ok[keep], length[keep]
        best = 0
        for c in range(1, len(keep)):
            if self._better(ok[c], length[c], ok[best], length[best]):
                best = c
        return cands[keep[best]], pick[keep[best]]

    @staticmethod
    def _promising(ok_c, len_c, ok_b, len_b) -> bool:
        """After the first quarter of the rollouts: whether a candidate may still beat the
        network's choice (more wins than losses, or none lost and shorter on the paired successes)."""
        wins, losses = int(np.sum(ok_c & ~ok_b)), int(np.sum(ok_b & ~ok_c))
        if wins > losses:
            return True
        both = ok_c & ok_b
        return bool(losses == 0 and both.any() and np.mean(len_c[both] - len_b[both]) < 0)

    def _better(self, ok_c, len_c, ok_b, len_b) -> bool:
        """Whether the candidate with outcomes ``(ok_c, len_c)`` beats the one with ``(ok_b, len_b)``
        (paired rollouts, failures on)."""
        wins, losses = int(np.sum(ok_c & ~ok_b)), int(np.sum(ok_b & ~ok_c))
        if wins - losses >= max(self.min_wins, self.z * np.sqrt(wins + losses)):
            return True
        if losses > 0:
            return False
        both = ok_c & ok_b
        if not both.any():
            return False
        d = len_c[both] - len_b[both]
        if np.all(d < 0):
            return True
        se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else 0.0
        return bool(d.mean() < 0 and d.mean() < -self.z * se)

    def _stream(self, key: tuple, M: int, n: int) -> np.ndarray:
        """The (M, n) uniforms of the state ``key``'s rollouts (a stream seeded by the state)."""
        return np.random.default_rng([self.seed, zlib.crc32(repr(key).encode())]).random((M, n))

    def continuations(self, instance: Instance, route: list[int], failed: list[int], cands: list[int], M: int,
                      failures: bool, key: tuple, u: np.ndarray | None = None, base: str = "net") -> tuple[np.ndarray, ...]:
        """Success flags, station counts and lengths (metres) of ``M`` continuations per candidate,
        candidate-major (slot ``c * M + m``: candidate ``c``, draws ``m``), flown by ``base`` (of
        :data:`BASES`); ``u`` (M, n): the draws of the stations not visited yet (default: the
        search's stream seeded by ``key``)."""
        C, n = len(cands), instance.n
        N = C * M
        venv = self._venv(instance, N, failures, base)
        opts: dict[str, Any] = {}
        if failures:
            u = _true_state_draws(np.reshape(self._stream(key, M, n) if u is None else u, (M, n)), route, failed)
            opts["failure_draws"] = np.tile(u, (C, 1))
        obs, _ = venv.reset(seed=0, options=opts or None)
        live = np.ones(N, dtype=bool)
        ok, count, length = np.zeros(N, dtype=bool), np.zeros(N, dtype=np.int64), np.zeros(N)
        forced = [np.full(N, j, dtype=np.int64) for j in route[1:]] + [np.repeat(np.asarray(cands, np.int64), M)]
        for t in range(n + 1):
            if t < len(forced):
                actions = forced[t]
            else:
                actions = np.zeros(N, dtype=np.int64)
                rows = np.flatnonzero(live)
                actions[live] = self._greedy(obs, rows) if base == "net" else _rule(obs, rows, base)
            obs, _, term, trunc, info = venv.step(actions)
            end = (term | trunc) & live
            ok[end] = info["is_success"][end]
            length[end] = info["length"][end]
            count[end] = info["count"][end]
            live &= ~(term | trunc)
            if not live.any():
                break
        if live.any():
            raise RuntimeError("a continuation did not end within n + 1 steps")
        return ok, count, length

    def _greedy(self, obs: dict[str, np.ndarray], rows: np.ndarray) -> np.ndarray:
        """The network's greedy node at each of ``rows``, one network call per distinct observation
        (the rollouts of a candidate share their state until a failure sets them apart)."""
        flat = np.ascontiguousarray(np.concatenate([obs[k][rows].reshape(len(rows), -1).astype(np.float32)
                                                    for k in REQUIRED_KEYS], axis=1))
        _, first, inverse = np.unique(flat.view(np.dtype((np.void, flat.shape[1] * 4))).ravel(),
                                      return_index=True, return_inverse=True)
        sel = rows[first]
        logits, idx, _ = candidate_logits(self.agent.policy, {k: obs[k][sel] for k in REQUIRED_KEYS})
        return idx.gather(1, th.argmax(logits, dim=1)[:, None]).squeeze(1).numpy()[inverse.ravel()]


def _true_state_draws(u: np.ndarray, route: list[int], failed: list[int]) -> np.ndarray:
    """A copy of the draws ``u`` (M, n) with the true state's outcomes forced: the route's corrections held
    (``u = 0``), those at ``failed`` failed (:data:`U_FAIL`)."""
    u = np.array(u, dtype=float)
    u[:, route] = 0.0
    u[:, failed] = U_FAIL
    return u


def _score(ok: np.ndarray, length: np.ndarray) -> tuple[int, float]:
    """A base's rollouts of one candidate, larger is better: successes, then the shorter mean length of them."""
    return int(ok.sum()), -float(length[ok].mean()) if ok.any() else 0.0


def _rule(obs: dict[str, np.ndarray], rows: np.ndarray, base: str) -> np.ndarray:
    """The node :data:`RULES`' ``base`` ranks first among each of ``rows``' candidates."""
    cm = obs["candidate_mask"][rows] == 0
    keys = RULES[base](np.moveaxis(obs["candidate_features"][rows], -1, 0))
    first = np.lexsort((*keys, cm), axis=-1)[:, 0]  # the empty places last
    return obs["candidates"][rows, first]


class SafeRanking:
    """The failure-averse ranking alone (:func:`uavgbs_env.features.safe_keys`, the search's rule base) as a
    leaderboard policy (``act(obs, info)`` on the compact observation, whose default candidate list is the
    relaxed one the search's rule env reads): ``uavgbs benchmark --policies agents.search:SafeRanking``."""

    observation = "compact"

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> int:
        return int(_rule({k: v[None] for k, v in obs.items()}, np.zeros(1, np.int64), "safe")[0])


def fly_with_search(search: RolloutSearch, instance: Instance, u: np.ndarray | None, env=None,
                    on_move: Callable[[list[int], list[int], dict[str, np.ndarray], int], None] | None = None):
    """One episode of the agent with decision-time search at every move (failures from ``u`` as
    :func:`agents.rollout.run_agent`); an :class:`~baselines.heuristics.Episode`. ``on_move(route,
    failed, obs, move)``, if given, sees each state (node indices) and the move chosen there."""
    from baselines.heuristics import Episode

    from .envs import eval_env

    env = env if env is not None else eval_env(instance, failures=u is not None, **search.agent.env_kwargs)
    obs, info = env.reset(seed=0, options={"failure_draws": u} if u is not None else None)
    core = env.unwrapped
    for _ in range(instance.n + 1):
        route, failed = list(core.route), list(core.failed)
        a = search.choose(instance, route, failed, obs, u is not None)
        if on_move is not None:
            on_move(route, failed, obs, a)
        obs, _, term, trunc, info = env.step(int(a))
        if term or trunc:
            break
    return Episode(bool(info["is_success"]), list(info["route"]), float(info["length"]), int(info["count"]),
                   list(info["failed"]), info["reason"])
