"""The Gymnasium environment ``UAVGBS-v1``: fly from A to B choosing correction stations.

Every rule (error growth, arrival limits, corrections, failures) is applied through
:class:`uavgbs_env.rules.Rules`; the state, the transition, the observation and the rewards
are the env core's (:class:`uavgbs_env.core.EnvCore`), of which this env is the view at
N = 1. See :class:`UAVGBSEnv` for the full specification.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from .core import REASONS, EnvCore
from .errors import ArgumentError
from .features import (
    CANDIDATE_ORDERS,
    FEATURE_NAMES,
    GLOBAL_NAMES,
    OBS_BOUND,
    TO_GO_EXCESS_CAP,
    RewardWeights,
    configure,
    default_candidate_order,
    node_index,
    relaxed_keys,
)
from .flight import FlightState
from .generator import GeneratorConfig
from .instance import Instance
from .params import Params

__all__ = ["CANDIDATE_ORDERS", "FEATURE_NAMES", "GLOBAL_NAMES", "OBS_BOUND", "TO_GO_EXCESS_CAP", "RewardWeights",
           "UAVGBSEnv", "default_candidate_order", "relaxed_keys"]


class UAVGBSEnv(gym.Env[dict[str, np.ndarray], int]):
    """Fly a UAV from A to B through error-correction stations (PROBLEM.md's rules).

    ## Description

    The UAV's navigation drifts: each metre flown adds ``delta`` to its vertical error
    ``v`` and its horizontal error ``h``. At each step the agent picks the next node
    (a V station resets ``v``, an H station resets ``h``, or B ends the mission); the
    leg must satisfy the arrival limits of that node (rules 2-4), each station is used
    at most once (rule 5), and at a *problem* station the correction fails with
    probability ``1 - p``, leaving ``min(e, cap)`` (rule 6), drawn from
    ``self.np_random``. The lexicographic goal: reach B with the fewest stations, then
    the shortest length. All rules go through ``instance.rules``.

    ## Action Space

    ``Discrete(n)``: the index of the next node (B included; A and visited stations are
    never valid). :meth:`action_masks` returns the boolean (n,) mask of valid actions,
    exactly ``instance.rules.next_mask(current, v, h, visited)`` on the true state
    (failure residuals included); it is what sb3-contrib's ``MaskablePPO`` calls. An
    action in the space but outside the mask ends the episode with the failure penalty,
    ``info["reason"] == "invalid_action"`` (``invalid_action="terminate"``, the default,
    so Gymnasium's ``check_env`` and any random ``action_space.sample()`` work), or
    raises ``ValueError`` naming the node and why (``invalid_action="raise"``, the strict
    mode for debugging a planner). An action that is not an integer node index
    (``1.5``, ``True``, out of range) always raises ``ValueError``.

    ## Observation Space

    A ``Dict`` (float32 unless noted). ``E`` = the largest error limit (``max(alpha1,
    alpha2, beta1, beta2, theta)``), ``L = E / delta`` (metres that grow an error by
    ``E``), ``|AB|`` = the distance from A to B; with these scales values are O(1).

    - ``position`` (3,): the current node's coordinates, min-max scaled by the
      instance's bounding box (largest side = 1), in [0, 1].
    - ``errors`` (2,): ``(v, h) / E``.
    - ``visited`` (n,) ``MultiBinary`` (int8): 1 for A and the stations flown to ("full" only).
    - ``nodes`` (n, F): per-node features, columns named by :attr:`feature_names` (the table
      in docs/env.md, "Spaces"; "full" only; a fresh array each step, stored feature-major,
      i.e. Fortran order: ``np.ascontiguousarray`` it if C order matters).
    - ``candidates`` (K,) int64, ``K = max_candidates``: the feasible next nodes (node
      indices, i.e. actions) in the ``candidate_order`` (B first when feasible), padded with
      0. ``"relaxed"``: then (failures on) the shortest ``robust_length``, the proven dead
      ends last, the fewest ``to_go``, the shortest ``to_go_length``, the closest to B
      (:func:`relaxed_keys`; the features of every feasible node are computed first, so the
      excess columns are over all of them); ``"b"``: closest to B first (the features of the
      K kept only). When more than K are feasible the first K are kept and
      ``info["candidates_truncated"]`` is True; the action mask stays exact.
    - ``candidate_mask`` (K,) ``MultiBinary`` (int8): 1 on real candidates.
    - ``candidate_features`` (K, F): ``nodes[candidates]``, zeros on padding.
    - ``global`` (G,): context, names in :attr:`global_names`: errors / E, distance to B
      / L, the margin of flying straight to B now, steps / max_steps, stations /
      (|AB| / L), metres / |AB|, number of candidates / K, the truncation flag, the
      slacks ``(limit - error) / E`` of the six limits, ``p`` (1 when ``failures=False``),
      ``cap / E`` and whether the last correction failed.

    ``observation="compact"`` (the default) keeps only ``position, errors, candidates,
    candidate_mask, candidate_features, global`` (small rollout buffers on 613 nodes);
    ``"full"`` adds ``visited`` and ``nodes``. ``mask_in_observation=True`` adds
    ``action_mask`` (n,) ``MultiBinary`` (int8): :meth:`action_masks` inside the Dict, where
    TorchRL's ``ActionMask`` and Tianshou's masked policies read it.
    Feature boxes are ``[-1000, 1000]``: distances are O(diameter / L) and ratios
    O((1 + diameter / L) * E / min limit), a few units on contest-like data; values are
    clipped to the box only on instances where that bound could reach 1000.

    ## Rewards

    Per leg ``i -> j``: ``-w_station * [j is a station] - w_length * d(i, j)``, plus
    potential shaping ``Phi(j) - Phi(i)`` with ``Phi(k) = -w_shaping * d(k, B) / |AB|``
    (off by default). On reaching B: ``+w_success``. On a dead end or an invalid action
    (``"terminate"``): ``-w_failure``, plus ``w_failure_per_step_left`` times the steps left
    before ``max_steps`` (0 by default; the training reward sets it so that dying early
    saves no station penalties). Truncation adds nothing.

    Defaults (:class:`RewardWeights`): ``w_station = 1``, ``w_length = w_station /
    Lbound``, ``w_success = 0``, ``w_shaping = 0``, ``w_failure = w_station * max_steps
    + 1``, where ``Lbound = (n_stations + 1) * (longest leg any state can fly)`` bounds
    the length of every elementary route (at most ``n_stations + 1`` legs, and a leg
    ``i -> j`` needs ``delta d(i, j) <= min`` of ``j``'s two limits because both errors
    start at >= 0). Per-step rewards are O(1) (about ``-1`` per station) except the one
    failure penalty.

    *Ranking (count-first lexicographic), undiscounted returns.* Shaping telescopes to
    ``Phi(end) - Phi(A)``: the same ``S = w_shaping * d(A, B) / |AB|`` for every success
    (``Phi(B) = 0``) and at most ``S`` for any episode (``Phi <= 0``). A success with
    ``c`` stations and length ``l`` returns ``R = w_success + S - w_station * c -
    w_length * l`` with ``0 < w_length * l <= w_station``. (i) Successes with ``c1 <
    c2``: ``R1 - R2 = w_station (c2 - c1) - w_length (l1 - l2) >= w_station - w_length
    l1 + w_length l2 > 0`` since ``l1 <= Lbound`` and ``l2 >= |AB| > 0``. (ii) Equal
    counts: the shorter has the larger return. (iii) A success has ``c <= max_steps - 1``
    stations (``c + 1`` legs within ``max_steps``), so ``R >= w_success + S - w_station
    * max_steps``, while a failure returns at most ``S - w_failure = S - w_station *
    max_steps - 1``, less. Multiplying all weights by one positive factor keeps the
    ranking; :meth:`reward_ranking_holds` checks (i) and (iii) for any weights. With
    ``failures=True`` the same holds per realisation of the failures.

    ## Starting State

    At A with ``v = h = 0``; only A is visited. With ``generator``, a fresh instance is
    drawn at each reset from ``self.np_random`` (redrawn, at most 100 times, until some
    station is reachable from A).

    ## Episode End

    Terminated: B reached (``info["is_success"] = True``, reason ``"success"``); no
    feasible next node (``"dead_end"``: e.g. after a failed correction); invalid action
    in ``"terminate"`` mode (``"invalid_action"``). Truncated: ``max_steps`` legs
    flown (default ``n_stations + 1``, the longest elementary route, so by default an
    episode always terminates). ``info`` always has ``route`` (node ids, A first),
    ``length`` (m), ``count`` (stations), ``errors`` ``(v, h)``, ``failed`` (ids of the
    failed corrections), ``is_success``, ``reason`` (``""`` while flying, or
    ``"max_steps"``), ``reason_code`` (0 flying, 1 success, 2 dead end, 4 max steps, 8
    invalid action), ``action_mask`` and ``candidates_truncated``. Prefer ``max_steps=k`` to
    ``gym.make(..., max_episode_steps=k)``: a ``TimeLimit`` wrapper cuts without the env
    knowing (no reason, and ``steps / max_steps`` in the observation does not see it); the
    vector entry point reads ``max_episode_steps`` as ``max_steps``.

    ## Arguments

    - ``instance``: an :class:`Instance`, a path or ``"generated[:N[:SEED]]"`` (via
      ``resolve_instance``), or ``None`` for the seeded default ``generated``.
    - ``preset``, ``params``, ``overrides``: mission parameters, resolved as everywhere
      else (``resolve_instance``; ``params`` wins over ``preset``): a JSON file keeps its
      own parameters unless one of these is given; a CSV/XLSX file needs ``preset`` or
      ``params`` (an error otherwise); generated instances default to ``"ds1"``.
      Stations must have finite coordinates below ``1e15`` m in magnitude (checked at
      load time, the row named).
    - ``generator``: ``True`` or a :class:`GeneratorConfig`: a new instance per reset
      (fixed ``n_stations``, so the spaces are fixed). Excludes ``instance``.
    - ``failures``: draw failures at problem stations (default True); False flies
      every correction as a success. Must be a bool.
    - ``invalid_action``: ``"terminate"`` (default: failure penalty, reason
      ``"invalid_action"``) or ``"raise"`` (strict: ``ValueError``).
    - ``reset(options={"failure_draws": u})``: this episode's failures come from ``u``, one
      uniform on [0, 1) per node: the correction at ``j`` fails iff
      ``Rules.draw_failure(j, u[j])`` (common random numbers across policies, the same
      convention as :func:`baselines.heuristics.failure_draws`); ``self.np_random`` is not
      used for failures in that episode.
    - ``reset(options={"start_route": r, "branch": b})``: exploring starts: the episode starts
      after flying ``r`` (node indices, A first) with every correction held, with ``b`` one
      random candidate leg further (:func:`uavgbs_env.flight.start_from`, drawn from
      ``self.np_random``); a route that breaks a rule, reaches B or leaves no move is
      refused. Rewards count from there. Any other key is rejected.
    - ``max_steps``: truncation (default ``n_stations + 1``).
    - ``reward``: a :class:`RewardWeights` or a mapping of its fields.
    - ``max_candidates``: ``K`` (default 64).
    - ``candidate_order``: ``"relaxed"`` (the default with ``to_go_features``) or ``"b"`` (also
      ``"distance"``: closest to B first, the only order without them); see the Observation Space.
    - ``observation``: ``"compact"`` (default) or ``"full"``.
    - ``mask_in_observation``: add ``action_mask`` to the observation (default False).
    - ``full_info``: ``False`` keeps only the fixed-shape numeric infos (numpy scalars: below).
    - ``compiled``: the core's numba kernels (``None``: when numba is installed and ``UAVGBS_NUMBA``
      is not ``0``) or its numpy path (``False``), bit for bit equal (:mod:`uavgbs_env.kernels`).
    - ``render_mode``: ``None``, ``"human"``, ``"rgb_array"`` or ``"ansi"``.
    - ``to_go_features``: fill ``to_go``, ``to_go_excess``, ``dead_end``, ``to_go_length``,
      ``to_go_length_excess``, ``safe_to_go``, ``safe_dead_end`` and (failures on)
      ``robust_length``, ``robust_length_excess`` (default True; False leaves those nine
      columns 0, the observation of a policy trained without them).
    - ``reliability_feature``: append the column ``fail_prob`` to ``nodes`` and
      ``candidate_features`` (F 30 -> 31; default False, the shipped model's observation):
      ``1 - p_j`` at problem stations (:meth:`Rules.draw_failure`'s chance), 0 elsewhere and
      with ``failures=False``: per-station reliability, where ``global``'s ``p`` is the scalar.

    ## Version History

    - v0: initial version (unreleased). The stations-to-go features ``to_go``,
      ``to_go_excess`` and ``dead_end`` were added before the first release (F 21 -> 24);
      a model saved with the older observation is refused with a message
      (:meth:`agents.modelio.ModelFile.check_features`). The length-to-go features
      ``to_go_length``, ``to_go_length_excess``, ``safe_to_go`` and ``safe_dead_end``
      followed (F 24 -> 28), likewise, then the failure-aware ``robust_length`` and
      ``robust_length_excess`` (F 28 -> 30). The stations-to-go columns (``to_go``,
      ``to_go_excess``, ``dead_end``, ``safe_to_go``, ``safe_dead_end``) then gained
      2-cycle elimination (``LegGraph.to_go_tables``): the same features, tighter values
      (a model trained before reads them unchanged in form). ``candidate_order`` followed
      (default ``"relaxed"``; before, always ``"b"``, and a model saved before it reads
      ``"b"``).
    - v1: one env core (:mod:`uavgbs_env.core`): this env is the batched core at N = 1, so
      its steps equal the vector env's. The default observation became ``"compact"``
      (``UAVGBS-v0`` is still registered, with ``observation="full"``, its old default);
      ``mask_in_observation``, ``info["reason_code"]``, ``candidate_order="distance"`` (the
      same order as ``"b"``) and, in the vector env, ``autoreset_mode``, ``failure_draws``
      and ``max_episode_steps`` were added. Observations,
      rewards and episode ends are unchanged for the same arguments. Later,
      ``reliability_feature`` (opt-in, default off: the default observation is unchanged)
      added the per-station ``fail_prob`` column.
    """
    metadata = {"render_modes": ["human", "rgb_array", "ansi"], "render_fps": 4}

    feature_names: tuple[str, ...] = FEATURE_NAMES
    global_names: tuple[str, ...] = GLOBAL_NAMES

    def __init__(self, instance: Instance | str | os.PathLike | None = None, preset: str | None = None,
                 params: Params | None = None, overrides: Mapping[str, float] | None = None,
                 generator: bool | GeneratorConfig | None = None, failures: bool = True,
                 invalid_action: str = "terminate", max_steps: int | None = None,
                 reward: RewardWeights | Mapping[str, float] | None = None, max_candidates: int = 64,
                 observation: str = "compact", render_mode: str | None = None, to_go_features: bool = True,
                 candidate_order: str | None = None, mask_in_observation: bool = False,
                 compiled: bool | None = None, full_info: bool = True, reliability_feature: bool = False) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ArgumentError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        cfg = configure(instance, preset, params, overrides, generator, failures, invalid_action, max_steps, reward,
                        max_candidates, observation, to_go_features, candidate_order, mask_in_observation,
                        reliability_feature)
        self._core = core = EnvCore.__new__(EnvCore)
        core._setup(cfg, 1, True, compiled)
        self.full_info = bool(full_info)
        self.feature_names = cfg.feature_names
        self.render_mode = render_mode
        # gymnasium types Dict as Space[dict[str, Any]] and Discrete as Space[np.int64]: the stubs, not the env
        self.observation_space = cfg.observation_space  # type: ignore[assignment]
        self.action_space = cfg.action_space  # type: ignore[assignment]
        self._renderer = None
        self._rng_seen: np.random.Generator | None = None
        self._slot0, self._j1 = np.zeros(1, np.int64), np.zeros(1, np.int64)  # step()'s slot and action

    # -- the core's settings and state, as the scalar env's attributes -----------------------
    def __getattr__(self, name: str):
        core = self.__dict__.get("_core")
        if core is not None and name in _CORE_ATTRS:
            return getattr(core, name)
        raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")

    @property
    def _s(self):
        """The current instance's precomputed tables (:class:`uavgbs_env.features._Static`)."""
        return self._core._statics[int(self._core._pool[0])]

    @property
    def instance(self) -> Instance:
        return self._core.instance

    current = property(lambda self: int(self._core._cur[0]), doc="the node the UAV is at (index)")
    v = property(lambda self: float(self._core._v[0]), doc="the vertical error")
    h = property(lambda self: float(self._core._h[0]), doc="the horizontal error")
    visited = property(lambda self: self._core._visited[0], doc="(n,) bool: A and the nodes flown to")
    route_ids = property(lambda self: list(self._core._routes[0]), doc="the route so far (node ids, A first)")
    failed_ids = property(lambda self: list(self._core._failed_ids[0]), doc="ids of the failed corrections")
    route = property(lambda self: self.instance.indices_of(self._core._routes[0]), doc="the route (indices)")
    failed = property(lambda self: self.instance.indices_of(self._core._failed_ids[0]),
                      doc="the failed corrections (indices)")
    length = property(lambda self: float(self._core._length[0]), doc="metres flown")
    count = property(lambda self: int(self._core._count[0]), doc="stations visited")
    steps = property(lambda self: int(self._core._steps[0]), doc="steps taken")
    done = property(lambda self: bool(self._core._done[0]), doc="the episode is over")
    is_success = property(lambda self: bool(self._core._success[0]), doc="B reached")
    reason = property(lambda self: str(REASONS[self._core._reason[0]]), doc="why the episode ended ('' if not)")
    last_failed = property(lambda self: bool(self._core._last_failed[0]), doc="the last correction failed")

    @property
    def last_invalid(self) -> int | None:
        j = int(self._core._last_invalid[0])
        return None if j < 0 else j

    @property
    def length_weight(self) -> float:
        """Penalty per metre in use (the automatic value is ``w_station / length_bound``)."""
        w = self.weights.length
        return self.weights.station / self._s.length_bound if w is None else float(w)

    def failure_cost(self, steps: int) -> float:
        """The penalty of a dead end or an invalid action after ``steps`` steps:
        ``failure + failure_per_step_left * (max_steps - steps)`` (the second term makes
        every failure cost about the same whenever it happens, so dying early is never a
        way to save station penalties)."""
        return float(self._core._failure_cost(np.array([steps]))[0])

    @property
    def length_bound(self) -> float:
        """Metres no elementary route of the current instance can exceed."""
        return self._s.length_bound

    @property
    def max_leg(self) -> float:
        """The longest leg (metres) any route of the current instance can fly (its growth fits
        both arrival limits of the head); ``length_bound`` is ``n_stations + 1`` of them."""
        return self._s.max_leg

    def reward_ranking_holds(self) -> bool:
        """Whether the weights in use provably rank complete episodes count-first
        lexicographically with every success above every failure (see "Rewards")."""
        w = self.weights
        wl = self.length_weight
        if w.station <= 0 or wl <= 0 or w.shaping < 0:
            return False
        # (i): a whole route's length term never exceeds one station's penalty
        if wl * self._s.length_bound > w.station * (1 + 1e-12):
            return False
        # (iii): the worst success (max_steps - 1 stations, length Lbound) above the best failure
        s_const = w.shaping * self._s.dist_b[self._s.start] / self._s.ab
        worst_success = w.success + s_const - w.station * (self.max_steps - 1) - wl * self._s.length_bound
        best_failure = s_const - self.failure_penalty
        return bool(worst_success > best_failure)

    # -- Gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        draws = options.pop("failure_draws", None)
        start_route = options.pop("start_route", None)
        branch = bool(options.pop("branch", False))
        if options:  # a typo must not pass silently
            raise ArgumentError(f"reset(options=...): unknown option(s) {sorted(map(str, options))}; "
                                f"UAVGBS-v1 takes 'failure_draws', 'start_route' and 'branch'")
        super().reset(seed=seed)
        core = self._core
        if self.np_random is not self._rng_seen:  # a new generator (seeded, or set by the user)
            core._draws.attach(0, self.np_random)
            self._rng_seen = self.np_random
        idx = np.zeros(1, np.int64)
        core._reset_slots(idx, feasible=False)
        if draws is not None:
            core.set_failure_draws(idx, draws)
        if start_route is not None:
            core._start_from(0, [int(j) for j in start_route], branch, "reset(options={'start_route': ...})")
        core._update_feasible(idx)
        obs = core._observe(True)
        if self.render_mode == "human":
            self.render()
        return obs, self._info()

    def flight_state(self) -> FlightState:
        """The UAV's state as the flight model's :class:`uavgbs_env.flight.FlightState`
        (node, errors, visited set, length, stations, failed corrections, route)."""
        route = self.route
        return FlightState(self.current, self.v, self.h, frozenset(route), self.length, self.count,
                           tuple(self.failed), tuple(route))

    def action_masks(self) -> np.ndarray:
        """Boolean (n,) mask of the valid next nodes (all False once the episode is over)."""
        core = self._core
        if core._done[0]:
            return np.zeros(core.n, dtype=bool)
        return core._mask[0].copy()

    def step(self, action):
        core = self._core
        if core._done[0]:
            raise RuntimeError("step() called on a finished episode; call reset()")
        j = node_index(action)
        if not 0 <= j < core.n:
            raise ArgumentError(f"action {j} out of range: expected a node index in 0..{core.n - 1}")
        self._j1[0] = j
        rewards, term, trunc = core._advance(self._slot0, self._j1)
        obs = core._observe(True)
        if self.render_mode == "human":
            self.render()
        return obs, rewards.item(0), term.item(0), trunc.item(0), self._info()

    def _info(self) -> dict[str, Any]:
        core = self._core
        if not self.full_info:  # fixed shapes, numpy scalars: what replay buffers and info readers store
            return {"length": core._length[0].copy(), "count": core._count[0].copy(),
                    "is_success": core._success[0].copy(), "reason_code": np.int64(core._reason[0]),
                    "action_mask": self.action_masks(), "candidates_truncated": core._cand_trunc[0].copy()}
        reason = core._reason.item(0)  # item(): the Python float / int / bool, not a numpy scalar
        return {
            "route": list(core._routes[0]),
            "length": core._length.item(0),
            "count": core._count.item(0),
            "errors": (core._v.item(0), core._h.item(0)),
            "failed": list(core._failed_ids[0]),
            "is_success": core._success.item(0),
            "reason": REASONS[reason],
            "reason_code": reason,
            "action_mask": self.action_masks(),
            "candidates_truncated": core._cand_trunc.item(0),
        }

    # -- rendering ---------------------------------------------------------------------------
    def trace(self):
        """The route flown so far, re-simulated by the route checker with the failures drawn."""
        from .route import simulate

        return simulate(self.instance, self.route_ids, failed=self.failed_ids)

    def _title(self) -> str:
        t = f"{self.instance.name}: step {self.steps}"
        if self.reason:
            t += f", {self.reason}"
        if self.last_invalid is not None:
            t += f" (node {self._s.ids[self.last_invalid]})"
        return t

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array', 'human' or 'ansi'")
            return None
        if self.render_mode == "ansi":
            return self._ansi()
        if self._renderer is None or self._renderer.instance is not self.instance:
            from .render import FrameRenderer

            self._renderer = FrameRenderer(self.instance)
        if self.render_mode == "rgb_array":
            return self._renderer.frame(self.trace(), self._title())
        self._renderer.show(self.trace(), self._title())
        return None

    def _ansi(self) -> str:
        s = self._s
        ids = s.ids
        head = (f"{self._title()}\nat node {ids[self.current]} ({s.inst.kinds[self.current]}), "
                f"v = {self.v:.3f}, h = {self.h:.3f}, {self.count} stations, {self.length:.1f} m, "
                f"{int(self._core._mask[0].sum())} feasible next nodes"
                + (f", failed corrections: {', '.join(str(ids[k]) for k in self.failed)}" if self.failed else ""))
        if len(self.route) == 1:
            return head + "\n"
        table = self.trace().table()
        if not self.done:  # the checker's verdict line would call an unfinished route infeasible
            table = table.rsplit("\n", 1)[0]
        return head + "\n" + table + "\n"

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


_CORE_ATTRS = frozenset({"weights", "failures", "invalid_action", "observation_mode", "max_candidates",
                         "to_go_features", "candidate_order", "max_steps", "generator_config", "failure_penalty",
                         "mask_in_observation", "reliability_feature", "_params"})
