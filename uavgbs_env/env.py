"""The Gymnasium environment ``UAVGBS-v0``: fly from A to B choosing correction stations.

Every rule (error growth, arrival limits, corrections, failures) is applied through
:class:`uavgbs_env.rules.Rules`; this module only keeps the state, builds observations
and hands out rewards. See :class:`UAVGBSEnv` for the full specification.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .errors import ArgumentError
from .flight import FlightState, fly, start_from
from .generator import GeneratorConfig, sample, sample_reachable
from .instance import Instance, InstanceError
from .leggraph import ROBUST_GRID, gather_to_go, length_bins, to_go_counts
from .params import Params, get_preset
from .rules import H_AXIS, TOL, V_AXIS

FEATURE_NAMES: tuple[str, ...] = (
    "dx", "dy", "dz",            # position relative to the current node / L
    "dist",                      # distance from the current node / L
    "dist_to_b",                 # distance to B / L
    "is_v", "is_h", "is_b",      # kind one-hot (A is all zeros)
    "problem",                   # problem station (its correction may fail)
    "feasible",                  # in the action mask now
    "v_arr_ratio", "h_arr_ratio",  # errors on arrival / that node's arrival limits
    "slack_v", "slack_h",        # (limit - arrival error) / E; >= 0 iff that axis is admissible
    "v_after", "h_after",        # errors after a successful correction there / E
    "b_margin_after",            # (theta - max(v_after, h_after) - growth to B) / E: >= 0 iff B is then reachable
    "fail_residual",             # corrected error after a failed correction there / E (0 if it cannot fail)
    "detour",                    # (d(cur, j) + d(j, B) - d(cur, B)) / L: extra length of the detour via j
    "visited",                   # already on the route
    "is_current",                # the node the UAV is at
    "to_go",                     # stations still needed after a successful correction there / (|AB| / L)
    "to_go_excess",              # those stations minus the fewest over the candidates (capped at 4)
    "dead_end",                  # B is unreachable after a correction there (even with rule 5 relaxed, as in to_go)
    "to_go_length",              # (d(cur, j) + relaxed length from j to B, LegGraph.length_to_go) / |AB| (capped at 4)
    "to_go_length_excess",       # log2(1 + 100 x) of x = that length minus the least over the candidates of the fewest to_go, % of |AB| (signed, +-10)
    "safe_to_go",                # stations still needed after it when no later station may be a problem one / (|AB| / L)
    "safe_dead_end",             # no such route (even with rule 5 relaxed): a later correction must risk failing
    "robust_length",             # failures on: (d(cur, j) + failure-robust completion, LegGraph.robust_length_at) / |AB| (capped at 4); 0 off
    "robust_length_excess",      # failures on: that length minus the least over the candidates, signed log2 scale as to_go_length_excess; 0 off
)

GLOBAL_NAMES: tuple[str, ...] = (
    "v", "h",                    # current errors / E
    "dist_to_b",                 # distance from the current node to B / L
    "b_margin",                  # (theta - max(v, h) - growth to B) / E: >= 0 iff B is reachable now
    "steps",                     # steps taken / max_steps
    "count",                     # stations visited / (|AB| / L)
    "length",                    # metres flown / |AB|
    "n_feasible",                # min(feasible next nodes, max_candidates) / max_candidates
    "truncated",                 # more feasible nodes than max_candidates
    "slack_v_at_v", "slack_h_at_v",  # (alpha1 - v) / E, (alpha2 - h) / E
    "slack_v_at_h", "slack_h_at_h",  # (beta1 - v) / E, (beta2 - h) / E
    "slack_v_at_b", "slack_h_at_b",  # (theta - v) / E, (theta - h) / E
    "p",                         # success probability of a problem correction (0 effective if failures off)
    "cap",                       # residual after a failed correction / E
    "last_failed",               # the last correction failed
)

assert len(FEATURE_NAMES) == 30 and FEATURE_NAMES[20] == "is_current" and FEATURE_NAMES[9] == "feasible"
assert FEATURE_NAMES[21:] == ("to_go", "to_go_excess", "dead_end", "to_go_length", "to_go_length_excess",
                              "safe_to_go", "safe_dead_end", "robust_length", "robust_length_excess")
TO_GO_EXCESS_CAP = 4
TO_GO_LENGTH_CAP = 4.0   # plane 24 (in |AB|): also where the relaxation has no route
LENGTH_EXCESS_CAP = 10.0  # plane 25 (log2 scale, about 10 % of |AB|), both ways: also where no candidate of the fewest has a length


def _to_go_planes(out: np.ndarray, n_go: np.ndarray, dead: np.ndarray, fewest, scale) -> None:
    """Feature planes 21-23 (``out[k]``, float32) from :func:`leggraph.to_go_counts` (``fewest``:
    the fewest stations to go over the candidates, a scalar or broadcastable array)."""
    np.multiply(n_go.astype(np.float32), scale, out=out[21])
    np.minimum(np.maximum(n_go - fewest, 0), TO_GO_EXCESS_CAP, out=out[22], casting="unsafe")
    out[23] = dead


def _length_planes(out: np.ndarray, est: np.ndarray, best, k: int = 24) -> None:
    """Feature planes ``k``, ``k + 1`` (``out[k]``, float32; 24-25, or 28-29 for the robust
    lengths) from the completion lengths ``est``
    (``d(cur, j) / |AB|`` plus :meth:`_Static.length_to_go` at the state after ``j``) and
    ``best``, the least of them over the candidates with the fewest stations to go (for the
    robust planes: over every candidate; a scalar or broadcastable array; ``inf`` when there
    is none). Plane ``k + 1`` is the excess ``x`` in %
    of |AB| on a signed log scale, ``sign(x) log2(1 + 100 |x|)`` (0.01 % -> 1, 0.1 % -> 3.5,
    1 % -> 6.7), so the small differences that decide the length still read as whole units."""
    np.minimum(est, np.float32(TO_GO_LENGTH_CAP), out=out[k])
    with np.errstate(invalid="ignore"):  # inf - inf: no length on either side, capped below
        x = np.subtract(est, best, dtype=np.float32)
    x *= np.float32(1e4)  # 100 x in % of |AB|
    y = np.log2(np.float32(1.0) + np.abs(x))
    np.copysign(y, x, out=y)
    y[~np.isfinite(y)] = LENGTH_EXCESS_CAP
    np.clip(y, -LENGTH_EXCESS_CAP, LENGTH_EXCESS_CAP, out=out[k + 1])


def _robust_completion(f: np.ndarray, s: np.ndarray, pr: np.ndarray) -> np.ndarray:
    """float32 failure-aware completions (``LegGraph.robust_length_at`` on float32 copies):
    ``pr s + (1 - pr) f`` where ``pr > 0`` (``p`` at a problem station when ``p < 1``), else ``f``;
    ``f`` / ``s``: the after-failure / after-success tables at the state after each candidate."""
    with np.errstate(invalid="ignore"):  # 0 * inf where pr = 0: not taken
        mix = pr * s + (np.float32(1.0) - pr) * f
    return np.where(pr > 0, mix, f)


def _safe_planes(out: np.ndarray, n_go: np.ndarray, dead: np.ndarray, scale) -> None:
    """Feature planes 26-27 from :func:`leggraph.to_go_counts` on the safe thresholds."""
    np.multiply(n_go.astype(np.float32), scale, out=out[26])
    out[27] = dead


def _fewest_best(est: np.ndarray, n_go: np.ndarray, fewest) -> np.float32:
    """The least ``est`` among the candidates whose stations to go are ``fewest`` (inf: none)."""
    pick = est[n_go == fewest]
    return pick.min() if pick.size else np.float32(np.inf)


assert len(GLOBAL_NAMES) == 18 and GLOBAL_NAMES[9] == "slack_v_at_v" and GLOBAL_NAMES[17] == "last_failed"

BASE_CACHE_BYTES = 64 * 2**20
# Finite observation bounds: features are clipped to +-OBS_BOUND (reached only by nodes
# hundreds of reaches away; _Static decides per instance whether clipping is needed).
OBS_BOUND = 1000.0

_F = {name: k for k, name in enumerate(FEATURE_NAMES)}
_F_LEN, _F_TO_GO, _F_DEAD, _F_IS_B = _F["to_go_length"], _F["to_go"], _F["dead_end"], _F["is_b"]
_F_ROBUST = _F["robust_length"]

CANDIDATE_ORDERS = ("relaxed", "b")


def default_candidate_order(to_go_features: bool) -> str:
    """``"relaxed"`` where the stations-to-go features exist to rank by, else ``"b"``."""
    return "relaxed" if to_go_features else "b"


def relaxed_keys(planes: np.ndarray, failures: bool) -> tuple[np.ndarray, ...]:
    """The sort keys of the ``"relaxed"`` candidate order, least significant first (for
    ``np.lexsort``), from the feature planes ``planes[k]`` of the feasible nodes (any column
    layout): B first, then (failures on) the shortest ``robust_length``, then the proven dead
    ends last, the fewest ``to_go``, the shortest ``to_go_length``: the ranking of
    ``robust_length_greedy`` (failures on) or ``to_go_length_greedy`` (off), read off the
    features; a stable sort of nodes listed closest to B first keeps that as the last tie-break."""
    keys: tuple[np.ndarray, ...] = (planes[_F_LEN], planes[_F_TO_GO], planes[_F_DEAD])
    if failures:
        keys += (planes[_F_ROBUST],)
    return (*keys, np.float32(1.0) - planes[_F_IS_B])


COMPACT_KEYS = ("position", "errors", "candidates", "candidate_mask", "candidate_features", "global")
FULL_KEYS = ("position", "errors", "visited", "nodes", "candidates", "candidate_mask", "candidate_features", "global")


@dataclass(frozen=True)
class RewardWeights:
    """Reward weights (see :class:`UAVGBSEnv`, "Rewards"). ``None`` means the proven automatic value."""

    station: float = 1.0            # penalty per station visited
    length: float | None = None     # penalty per metre; None: station / route-length bound of the instance
    success: float = 0.0            # bonus on reaching B
    failure: float | None = None    # penalty on a dead end / invalid action; None: station * max_steps + 1
    shaping: float = 0.0            # potential-based shaping weight toward B (Phi = -shaping * d(., B) / |AB|)
    failure_per_step_left: float = 0.0  # extra failure penalty per step left before max_steps

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if v is None and name in ("length", "failure"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(v):
                raise ArgumentError(f"reward weight {name}={v!r}: must be a finite number"
                                    + (" (or None: automatic)" if name in ("length", "failure") else ""))


class _Static:
    """What the env precomputes once per instance (a pure function of the instance).

    Feature inputs are stored float32 and pre-scaled (distances / L, errors / E) in the
    (feature, node) layout, so a step is a dozen contiguous vector operations. Nothing
    here is ``n x n``: which legs exist is the sparse leg graph (``inst.rules.graph``),
    and the distances from the current node are computed per step from the coordinates,
    only for the candidates in compact mode (``O(degree)``), for every node in full mode
    (``O(n)``)."""

    def __init__(self, inst: Instance) -> None:
        r = inst.rules
        n = inst.n
        pr = inst.params
        f32 = np.float32
        self.inst, self.rules, self.n = inst, r, n
        self.start, self.dest = inst.start, inst.dest
        self.ids = inst.ids
        lims = np.array([pr.alpha1, pr.alpha2, pr.beta1, pr.beta2, pr.theta], dtype=float)
        # E: error scale; L: the distance that grows the errors by E (so d / L = growth / E).
        self.E = float(lims.max())
        # diam: an upper bound on the largest distance (the bounding box's diagonal), used
        # only by the clipping bounds below; without drift (delta = 0, every pair a leg)
        # L is the exact diameter, as before (an O(n^2) matrix: such instances are dense).
        span3 = np.ptp(inst.xyz, axis=0) if n else np.zeros(3)
        diam = float(np.sqrt(np.dot(span3, span3)))
        self.L = self.E / pr.delta if pr.delta > 0 else max(float(inst.dist.max()), 1.0)
        self.ab = max(float(inst.distance(self.start, self.dest)), 1e-9)
        self.legs_needed = max(1.0, self.ab / self.L)
        self.theta_tol = pr.theta + TOL
        self.dist_b = inst.distances(self.dest)  # == dist[:, dest] bit for bit
        self.growth_b = r.delta * self.dist_b   # == growth[:, dest]
        self.is_station = inst.is_station
        self.lims = lims
        # scaled float32 inputs of the features
        self.dist_b_s = (self.dist_b / self.L).astype(f32)
        self.xyz_s = np.ascontiguousarray((inst.xyz / self.L).T).astype(f32)  # (3, n)
        lo = inst.xyz.min(axis=0)
        span = max(float(np.ptp(inst.xyz, axis=0).max()), 1e-9)
        self.pos01 = ((inst.xyz - lo) / span).astype(f32)    # (n, 3) in [0, 1]
        lim = np.ascontiguousarray(np.where(np.isfinite(r.lim), r.lim, 0.0).T)  # (2, n); A: 0 keeps features finite
        self.lim_e = (lim / self.E).astype(f32)
        self.ratio_scale = np.where(lim > 0, self.E / np.where(lim > 0, lim, 1.0), 0.0).astype(f32)
        keep = np.ones((2, n))
        keep[V_AXIS, r.corr_axis == V_AXIS] = 0.0
        keep[H_AXIS, r.corr_axis == H_AXIS] = 0.0
        self.keep = keep.astype(f32)                          # 0 on the axis a node corrects
        corr = 1.0 - keep
        self.fail_corr = (corr * r.problem[None, :]).astype(f32)  # corrected axis of problem stations
        self.b_reach_e = ((self.theta_tol - self.growth_b) / self.E).astype(f32)
        self.cap_e = np.full((2, n), pr.cap / self.E, dtype=f32)  # an array: ufuncs with scalars are slower
        # the same inputs stacked, for one gather per step in compact mode
        self.dyn = np.concatenate([self.ratio_scale, self.lim_e, self.keep, self.fail_corr, self.cap_e,
                                   self.b_reach_e[None, :]]).astype(f32)  # (11, n)
        # Candidates are listed closest to B first, B itself first of all.
        order = np.argsort(self.dist_b, kind="stable")
        self.order_b = np.concatenate([[self.dest], order[order != self.dest]]).astype(np.int64)
        static = np.zeros((len(FEATURE_NAMES), n), dtype=f32)
        static[_F["dist_to_b"]] = self.dist_b_s
        static[_F["is_v"]] = inst.is_v
        static[_F["is_h"]] = inst.is_h
        static[_F["is_b"], self.dest] = 1.0
        static[_F["problem"]] = inst.problem
        self.static = static
        # Compact mode gathers candidates from this copy: feasible = 1 preset (visited and
        # is_current are 0 for every candidate by definition).
        self.cand_static = static.copy()
        self.cand_static[_F["feasible"]] = 1.0
        # Per current node, the columns that do not depend on the errors (lazily cached while
        # the cache stays under BASE_CACHE_BYTES; beyond, recomputed at each step).
        self._base: dict[int, np.ndarray] = {}
        self._cache_base = n * static.nbytes <= BASE_CACHE_BYTES
        self.lims_e = tuple(float(x) / self.E for x in lims)  # Python floats: scalar maths in the step
        self.p, self.cap_over_e = float(pr.p), float(pr.cap) / self.E
        self.dist_b_list = self.dist_b_s.tolist()  # Python floats: scalar access in the step
        self.b_reach_list = self.b_reach_e.tolist()
        # Longest leg any route can fly: both errors start >= 0 and grow by the same amount,
        # so a leg i -> j needs growth <= min(limit_v(j), limit_h(j)): the leg graph's legs.
        self.max_leg = r.graph.max_leg
        self.to_go_scale = f32(1.0 / self.legs_needed)
        self.l_over_ab = f32(self.L / self.ab)
        # An elementary route has at most n_stations + 1 legs.
        self.length_bound = max((inst.n_stations + 1) * self.max_leg, 1.0)
        # A bound on |feature| (see the docstring's derivation); clip only when it can bind.
        min_lim = float(lims.min())
        extent = (1.0 + 2.0 * diam / self.L) * max(1.0, self.E / min_lim) + pr.cap / self.E
        self.clip_features = extent >= OBS_BOUND
        # global: count / legs_needed <= n_stations / legs_needed, length / |AB| <= Lbound / |AB|
        g_extent = max(1.0 + diam / self.L, inst.n_stations / self.legs_needed, self.length_bound / self.ab)
        self.clip_global = g_extent >= OBS_BOUND

    def scaled_rows(self, i: int, js=None) -> tuple[np.ndarray, np.ndarray]:
        """``(d(i, js) / L, delta d(i, js) / E)`` as float32 (``js=None``: every node, O(n)),
        the values the dense ``(dist / L)`` and ``(growth / E)`` matrices held, bit for bit."""
        d = self.inst.distances(i, js)
        return (d / self.L).astype(np.float32), ((self.rules.delta * d) / self.E).astype(np.float32)

    def base(self, i: int) -> np.ndarray:
        """(F, n) features at node ``i`` that do not depend on the errors (read-only use)."""
        b = self._base.get(i)
        if b is not None:
            return b
        b = self.static.copy()
        np.subtract(self.xyz_s, self.xyz_s[:, i:i + 1], out=b[0:3])
        b[3] = self.scaled_rows(i)[0]
        np.add(b[3], self.dist_b_s, out=b[18])
        b[18] -= self.dist_b_s[i]
        b[20, i] = 1.0
        if self._cache_base:
            self._base[i] = b
        return b

    @property
    def length_to_go(self) -> tuple[np.ndarray, np.ndarray]:
        """``((n, grid) float32 relaxed lengths to B / |AB|, (n,) float32 E / grid step)``
        (``LegGraph.length_to_go``), computed on first use; with the errors / E of a
        state, ``length_bins(e, inv)`` is the grid point the graph's float64 reader uses."""
        t = self.__dict__.get("_len_to_go")
        if t is None:
            length, _, step = self.rules.graph.length_to_go()
            t = self.__dict__["_len_to_go"] = ((length / self.ab).astype(np.float32),
                                               (self.E / step).astype(np.float32))
        return t

    def length_est(self, js: np.ndarray, d_l: np.ndarray, e: np.ndarray) -> np.ndarray:
        """(k,) float32: ``d(cur, j) / |AB|`` (from ``d_l = d / L``) plus the relaxed length
        from ``j`` after a correction leaving ``e`` (errors / E) on the other axis, / |AB|."""
        t, inv = self.length_to_go
        return d_l * self.l_over_ab + t[js, length_bins(e, inv[js])]

    @property
    def robust_length(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(after_failure / |AB|, after_success / |AB|, E / step, pr)`` float32
        (``LegGraph.robust_length_to_go``; ``pr``: ``p`` at problem stations when ``p < 1``,
        else 0), computed on first use (an env without failures never pays for them)."""
        t = self.__dict__.get("_robust")
        if t is None:
            fail, succ, step = self.rules.graph.robust_length_to_go()
            r = self.rules
            pr = np.where(r.problem.astype(bool) & (r.p < 1.0), r.p, 0.0).astype(np.float32)
            t = self.__dict__["_robust"] = ((fail / self.ab).astype(np.float32), (succ / self.ab).astype(np.float32),
                                            (self.E / step).astype(np.float32), pr)
        return t

    def robust_est(self, js: np.ndarray, d_l: np.ndarray, e: np.ndarray) -> np.ndarray:
        """(k,) float32: ``d(cur, j) / |AB|`` plus the failure-aware robust completion after
        ``j`` (:func:`_robust_completion`) leaving ``e`` (errors / E) on the other axis, / |AB|."""
        f, sc, inv, pr = self.robust_length
        b = length_bins(e, inv[js], ROBUST_GRID)
        return d_l * self.l_over_ab + _robust_completion(f[js, b], sc[js, b], pr[js])

    def _thresholds_e(self, safe: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = "_safe_to_go_e" if safe else "_to_go_e"
        t = self.__dict__.get(key)
        if t is None:
            best, via, second = self.rules.graph.to_go_tables(safe=safe)
            t = self.__dict__[key] = ((best / self.E).astype(np.float32), via,
                                      (second / self.E).astype(np.float32))
        return t

    @property
    def to_go_e(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(best / E, via, second / E)``: the stations-to-go tables (``LegGraph.to_go_tables``),
        thresholds float32, computed on first use (an env without the to-go columns never pays
        for them); :func:`~uavgbs_env.leggraph.gather_to_go` reads a leg's thresholds."""
        return self._thresholds_e(False)

    @property
    def safe_to_go_e(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The same for ``LegGraph.to_go_tables(safe=True)`` (no problem station after the current one)."""
        return self._thresholds_e(True)

    def to_go_rows(self, i: int, js: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The (k, levels + 1) float32 thresholds / E of the legs ``i -> js`` (``None``: every
        node), plain and safe."""
        return gather_to_go(*self.to_go_e, i, js), gather_to_go(*self.safe_to_go_e, i, js)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_base"] = {}  # a cache: not worth pickling to subprocesses
        return state


def _node_index(action) -> int:
    """The action as an int: integer types only (a Python/NumPy int or a 0-d / one-element
    integer array); a bool, a float such as 1.5 or anything else is a :class:`ValueError`."""
    a = action
    if isinstance(a, np.ndarray) and a.size == 1:
        a = a.reshape(()).item() if np.issubdtype(a.dtype, np.integer) else a.reshape(())[()]
    if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, np.integer)):
        raise ArgumentError(f"action {action!r} is not a node index (expected an integer in the action space)")
    return int(a)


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
    - ``nodes`` (n, F): per-node features, columns named by :attr:`feature_names`
      ("full" only; a fresh array each step, stored feature-major, i.e. Fortran order:
      ``np.ascontiguousarray`` it if C order matters):

      ========================  ============================================================
      ``dx, dy, dz``            position relative to the current node / L
      ``dist``                  distance from the current node / L
      ``dist_to_b``             distance to B / L
      ``is_v, is_h, is_b``      kind one-hot (A: all zeros)
      ``problem``               1 at problem stations
      ``feasible``              1 where the action mask is true
      ``v_arr_ratio``           v on arrival / that node's v limit (0 at A)
      ``h_arr_ratio``           h on arrival / that node's h limit (0 at A)
      ``slack_v, slack_h``      (limit - arrival error) / E; >= 0 iff that axis admits
      ``v_after, h_after``      errors after a *successful* correction there / E
      ``b_margin_after``        (theta - max(v_after, h_after) - delta d(j, B)) / E: >= 0 iff
                                B is reachable straight from j after a successful correction
      ``fail_residual``         the corrected axis after a *failed* correction / E (0 if j cannot fail)
      ``detour``                (d(cur, j) + d(j, B) - d(cur, B)) / L
      ``visited``               1 for nodes already on the route
      ``is_current``            1 for the current node
      ``to_go``                 stations still needed after a successful correction there,
                                ``LegGraph.stations_to_go`` (an exact backward relaxation that
                                ignores rule 5 but for flying straight back, so a lower bound;
                                saturated at 32) / (|AB| / L)
      ``to_go_excess``          ``to_go`` (in stations) minus the fewest over the candidates,
                                capped at 4: 0 on the candidates that keep the count bound
      ``dead_end``              1 where B is unreachable after a correction there, even with
                                rule 5 relaxed as in ``to_go`` (a proof, unlike a low ``to_go``)
      ``to_go_length``          (d(cur, j) + the relaxed length from j to B) / |AB|, capped at
                                4 (also where the relaxation has no route): the length of
                                ``LegGraph.length_to_go`` (rule 5 ignored, the errors rounded
                                down to a 16-point grid), a lower bound at its own count
      ``to_go_length_excess``   ``to_go_length`` minus the least over the candidates with the
                                fewest ``to_go``, x in % of |AB|, as sign(x) log2(1 + 100 |x|)
                                clipped to +-10: 0 on the candidate the relaxation would fly
                                next, 1 at 0.01 %, 3.5 at 0.1 %, 6.7 at 1 %
      ``safe_to_go``            as ``to_go``, but over routes whose later stations are never
                                problem stations (``to_go_tables(safe=True)``): every
                                later correction certain
      ``safe_dead_end``         1 where no such route exists (rule 5 relaxed): from there on
                                some correction must risk failing
      ``robust_length``         failures on only (else 0): ``d(cur, j)`` plus the
                                failure-robust completion after ``j``
                                (``LegGraph.robust_length_at``: later problem corrections
                                may all fail and leave ``cap``; at a problem ``j`` the
                                expectation over its own outcome), / |AB|, capped at 4
                                (also where ``dead_end``)
      ``robust_length_excess``  failures on only: that minus the least over the candidates,
                                on ``to_go_length_excess``'s signed log2 scale
      ========================  ============================================================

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

    ``observation="compact"`` keeps only ``position, errors, candidates,
    candidate_mask, candidate_features, global`` (small rollout buffers on 613 nodes).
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
    ``"max_steps"``), ``action_mask`` and ``candidates_truncated``.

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
    - ``candidate_order``: ``"relaxed"`` (the default with ``to_go_features``) or ``"b"``
      (the default without them, the only order they allow): which K feasible nodes the
      candidate list keeps and in which order (see the Observation Space).
    - ``observation``: ``"full"`` (default) or ``"compact"``.
    - ``render_mode``: ``None``, ``"human"``, ``"rgb_array"`` or ``"ansi"``.
    - ``to_go_features``: fill ``to_go``, ``to_go_excess``, ``dead_end``, ``to_go_length``,
      ``to_go_length_excess``, ``safe_to_go``, ``safe_dead_end`` and (failures on)
      ``robust_length``, ``robust_length_excess`` (default True; False leaves those nine
      columns 0, the observation of a policy trained without them).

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
    """

    metadata = {"render_modes": ["human", "rgb_array", "ansi"], "render_fps": 4}
    _s: _Static  # the current instance's precomputed arrays (set by _set_instance)

    feature_names: tuple[str, ...] = FEATURE_NAMES
    global_names: tuple[str, ...] = GLOBAL_NAMES

    def __init__(self, instance: Instance | str | os.PathLike | None = None, preset: str | None = None,
                 params: Params | None = None, overrides: Mapping[str, float] | None = None,
                 generator: bool | GeneratorConfig | None = None, failures: bool = True,
                 invalid_action: str = "terminate", max_steps: int | None = None,
                 reward: RewardWeights | Mapping[str, float] | None = None, max_candidates: int = 64,
                 observation: str = "full", render_mode: str | None = None, to_go_features: bool = True,
                 candidate_order: str | None = None) -> None:
        from .loaders import resolve_instance

        if invalid_action not in ("raise", "terminate"):
            raise ArgumentError(f"invalid_action={invalid_action!r}: expected 'raise' or 'terminate'")
        if observation not in ("full", "compact"):
            raise ArgumentError(f"observation={observation!r}: expected 'full' or 'compact'")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ArgumentError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        if int(max_candidates) != max_candidates or max_candidates < 1:
            raise ArgumentError(f"max_candidates={max_candidates!r} must be a positive integer")
        self.to_go_features = bool(to_go_features)
        if candidate_order is None:
            candidate_order = default_candidate_order(self.to_go_features)
        if candidate_order not in CANDIDATE_ORDERS:
            raise ArgumentError(f"candidate_order={candidate_order!r}: expected one of {CANDIDATE_ORDERS}")
        if candidate_order == "relaxed" and not self.to_go_features:
            raise ArgumentError("candidate_order='relaxed' ranks by the stations-to-go features: it needs "
                                "to_go_features=True (or candidate_order='b')")
        self.candidate_order = candidate_order
        if reward is None:
            reward = RewardWeights()
        elif isinstance(reward, Mapping):
            unknown = sorted(set(reward) - set(RewardWeights.__dataclass_fields__))
            if unknown:
                raise ArgumentError(f"reward: unknown weight(s) {unknown}; known: "
                                 f"{sorted(RewardWeights.__dataclass_fields__)}")
            reward = RewardWeights(**reward)
        elif not isinstance(reward, RewardWeights):
            raise ArgumentError(f"reward={reward!r}: expected a RewardWeights or a mapping of its fields")
        self.weights = reward
        if not isinstance(failures, (bool, np.bool_)):
            raise ArgumentError(f"failures={failures!r}: expected True or False")
        self.failures = bool(failures)
        self.invalid_action = invalid_action
        self.observation_mode = observation
        self.render_mode = render_mode
        self.max_candidates = int(max_candidates)

        if generator is not None and generator is not False:
            if instance is not None:
                raise ArgumentError("give either instance or generator, not both")
            self.generator_config: GeneratorConfig | None = (generator if isinstance(generator, GeneratorConfig)
                                                             else GeneratorConfig())
            if params is None:
                params = get_preset(preset or "ds1")
            if overrides:
                params = params.with_overrides(overrides)
            self._params: Params | None = params
            first = sample(self.generator_config, np.random.default_rng(0), params, "generated:reset")
        else:
            self.generator_config = None
            self._params = None
            # One rule for every entry point (resolve_instance): a JSON file keeps its own
            # parameters unless preset/params/overrides say otherwise, a CSV/XLSX needs a
            # preset (or params), a generated instance defaults to ds1.
            first = resolve_instance(instance, preset=preset, overrides=overrides, params=params)
        self._set_instance(first)
        if self.generator_config is None and not self._s.rules.next_mask(first.start, 0.0, 0.0).any():
            raise InstanceError(f"{first.name}: no node is reachable from A; the instance has no route")
        n = first.n
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise ArgumentError(f"max_steps={max_steps!r} must be a positive integer")
        self.max_steps = int(max_steps) if max_steps is not None else first.n_stations + 1

        F, G, K = len(FEATURE_NAMES), len(GLOBAL_NAMES), self.max_candidates
        B = OBS_BOUND
        space = {
            "position": spaces.Box(0.0, 1.0, (3,), np.float32),
            "errors": spaces.Box(0.0, 1.001, (2,), np.float32),  # <= (limit + TOL) / E
            "visited": spaces.MultiBinary(n),
            "nodes": spaces.Box(-B, B, (n, F), np.float32),
            "candidates": spaces.Box(0, n - 1, (K,), np.int64),
            "candidate_mask": spaces.MultiBinary(K),
            "candidate_features": spaces.Box(-B, B, (K, F), np.float32),
            "global": spaces.Box(-B, B, (G,), np.float32),
        }
        keys = FULL_KEYS if observation == "full" else COMPACT_KEYS
        # gymnasium types Dict as Space[dict[str, Any]] and Discrete as Space[np.int64]: the stubs, not the env
        self.observation_space = spaces.Dict({k: space[k] for k in keys})  # type: ignore[assignment]
        self.action_space = spaces.Discrete(n)  # type: ignore[assignment]
        self._renderer = None
        self._draws: np.ndarray | None = None  # reset(options={"failure_draws": u})
        self._reset_state()

    # -- instance and weights ------------------------------------------------------------
    def _set_instance(self, inst: Instance) -> None:
        if getattr(self, "_s", None) is not None and self._s.n != inst.n:
            raise ValueError(f"{inst.name}: {inst.n} nodes, the env's spaces are for {self._s.n}")
        self.instance = inst
        self._s = _Static(inst)
        self._renderer = None
        self._draws = None

    @property
    def length_weight(self) -> float:
        """Penalty per metre in use (the automatic value is ``w_station / length_bound``)."""
        w = self.weights.length
        return self.weights.station / self._s.length_bound if w is None else float(w)

    @property
    def failure_penalty(self) -> float:
        w = self.weights.failure
        return float(self.weights.station * self.max_steps + 1) if w is None else float(w)

    def failure_cost(self, steps: int) -> float:
        """The penalty of a dead end or an invalid action after ``steps`` steps:
        ``failure + failure_per_step_left * (max_steps - steps)`` (the second term makes
        every failure cost about the same whenever it happens, so dying early is never a
        way to save station penalties)."""
        return self.failure_penalty + self.weights.failure_per_step_left * float(max(self.max_steps - steps, 0))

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
                                f"UAVGBS-v0 takes 'failure_draws', 'start_route' and 'branch'")
        super().reset(seed=seed)
        if self.generator_config is not None:
            assert self._params is not None  # set together with generator_config
            inst = sample_reachable(self.generator_config, self.np_random, self._params,
                                    f"generated:{self.generator_config.n_stations}:reset")
            self._set_instance(inst)
        self._draws = None
        if draws is not None:
            u = np.asarray(draws, dtype=float)
            if u.shape != (self._s.n,) or not np.all((u >= 0.0) & (u < 1.0)):
                raise ArgumentError(f"reset(options={{'failure_draws': u}}): u must be ({self._s.n},) uniforms "
                                    f"in [0, 1), one per node")
            if not self.failures:
                raise ArgumentError("reset(options={'failure_draws': u}) needs failures=True")
            self._draws = u
        self._reset_state()
        if start_route is not None:
            self._start_from([int(j) for j in start_route], branch)
        obs = self._observe()
        info = self._info()
        if self.render_mode == "human":
            self.render()
        return obs, info

    def _reset_state(self) -> None:
        s = self._s
        self.current = s.start
        self.v = 0.0
        self.h = 0.0
        self.visited = np.zeros(s.n, dtype=bool)
        self.visited[s.start] = True
        self.route = [s.start]  # indices
        self.route_ids = [int(s.ids[s.start])]
        self.failed: list[int] = []  # indices
        self.failed_ids: list[int] = []
        self.length = 0.0
        self.count = 0
        self.steps = 0
        self.done = False
        self.is_success = False
        self.reason = ""
        self.last_failed = False
        self.last_invalid: int | None = None
        self._set_mask(s.rules.next_targets(self.current, self.v, self.h, self.visited, order="b"))
        self._cand_truncated = False

    def _start_from(self, route: list[int], branch: bool) -> None:
        s = self._s
        try:
            state = start_from(s.rules, route, self.np_random if branch else None, self.max_candidates,
                               self.max_steps)
        except ValueError as err:
            raise ArgumentError(f"reset(options={{'start_route': ...}}): {err}") from None
        self.current, self.v, self.h = state.node, state.v, state.h
        self.visited[list(state.visited)] = True
        self.route = list(state.route)
        self.route_ids = [int(x) for x in s.ids[self.route]]
        self.length, self.count, self.steps = state.length, state.stations, len(state.route) - 1
        self._set_mask(s.rules.next_targets(self.current, self.v, self.h, self.visited, order="b"))

    def _set_mask(self, targets: np.ndarray) -> None:
        """The feasible next nodes, closest to B first (one leg-graph row: O(degree)), and
        the (n,) action mask they make."""
        self._targets = targets
        self._mask = np.zeros(self._s.n, dtype=bool)
        self._mask[targets] = True

    def flight_state(self) -> FlightState:
        """The UAV's state as the flight model's :class:`uavgbs_env.flight.FlightState`
        (node, errors, visited set, length, stations, failed corrections, route)."""
        return FlightState(self.current, self.v, self.h, frozenset(self.route), self.length, self.count,
                           tuple(self.failed), tuple(self.route))

    def action_masks(self) -> np.ndarray:
        """Boolean (n,) mask of the valid next nodes (all False once the episode is over)."""
        if self.done:
            return np.zeros(self._s.n, dtype=bool)
        return self._mask.copy()

    def step(self, action):
        s = self._s
        if self.done:
            raise RuntimeError("step() called on a finished episode; call reset()")
        j = _node_index(action)
        if not 0 <= j < s.n:
            raise ValueError(f"action {j} out of range: expected a node index in 0..{s.n - 1}")
        i = self.current
        w = self.weights
        if not self._mask[j]:
            if self.invalid_action == "raise":
                raise ValueError(self._why_invalid(j))
            self.steps += 1
            self.last_invalid = j
            self.done, self.reason = True, "invalid_action"
            return self._observe(), -self.failure_cost(self.steps), True, False, self._info()
        failed = False
        if self.failures and s.rules.can_fail(j):
            u = self._draws[j] if self._draws is not None else self.np_random.random()
            failed = bool(s.rules.draw_failure(j, u))
        leg = fly(s.rules, i, j, self.v, self.h, failed, check=False)  # the mask checked the arrival
        self.v, self.h = leg.v_out, leg.h_out
        d = leg.d
        self.length += d
        self.steps += 1
        self.current = j
        self.visited[j] = True
        self.route.append(j)
        self.route_ids.append(int(s.ids[j]))
        self.last_failed = failed
        if failed:
            self.failed.append(j)
            self.failed_ids.append(int(s.ids[j]))
        reward = -self.length_weight * d
        if s.is_station[j]:
            self.count += 1
            reward -= w.station
        if w.shaping:
            reward += w.shaping * (s.dist_b[i] - s.dist_b[j]) / s.ab
        terminated = truncated = False
        if j == s.dest:
            self._set_mask(np.zeros(0, dtype=np.int64))
            terminated, self.is_success, self.reason = True, True, "success"
            reward += w.success
        else:
            self._set_mask(s.rules.next_targets(j, self.v, self.h, self.visited, order="b"))
            if not self._targets.size:
                terminated, self.reason = True, "dead_end"
                reward -= self.failure_cost(self.steps)
            elif self.steps >= self.max_steps:
                truncated, self.reason = True, "max_steps"
        self.done = terminated or truncated
        obs = self._observe()
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), terminated, truncated, self._info()

    def _why_invalid(self, j: int) -> str:
        s = self._s
        ids = s.ids
        where = f"action {j} (node id {ids[j]}, kind {s.inst.kinds[j]}) from node id {ids[self.current]}"
        if j == s.start:
            why = "A cannot be flown to"
        elif j == self.current:
            why = "it is the current node"
        elif self.visited[j]:
            why = "the station was already visited (rule 5)"
        else:
            bad = fly(s.rules, self.current, j, self.v, self.h).violation
            why = ("arrival limit broken: " + bad.describe(int(ids[j]))) if bad else "not in the action mask"
        return f"invalid {where}: {why}; use env.action_masks() to pick a valid node"

    # -- observation ---------------------------------------------------------------------
    def _features(self, cand: np.ndarray) -> np.ndarray:
        """(F, n) float32 features of every node from the current state (O(n): full mode);
        ``cand``: the candidate list (``to_go_excess`` is relative to its fewest)."""
        s = self._s
        i = self.current
        out = s.base(i).copy()
        out[9] = self._mask
        vh = np.array(((self.v / s.E,), (self.h / s.E,)), dtype=np.float32)
        arr = np.add(s.scaled_rows(i)[1], vh)  # (2, n) errors on arrival / E
        np.multiply(arr, s.ratio_scale, out=out[10:12])
        np.subtract(s.lim_e, arr, out=out[12:14])
        np.multiply(arr, s.keep, out=out[14:16])
        np.maximum(out[14], out[15], out=out[16])
        np.subtract(s.b_reach_e, out[16], out=out[16])
        np.minimum(arr, s.cap_e, out=arr)
        arr *= s.fail_corr
        np.add(arr[0], arr[1], out=out[17])
        out[19] = self.visited
        if self.to_go_features:
            self._to_go_columns(out, None, cand)
        if s.clip_features:
            np.clip(out, -OBS_BOUND, OBS_BOUND, out=out)
        return out

    def _to_go_columns(self, out: np.ndarray, js: np.ndarray | None, sel) -> None:
        """Planes 21-29 of ``out``, whose columns are the nodes ``js`` (``None``: every node),
        from the errors a correction there leaves (planes 14-15); ``sel`` picks the candidates'
        columns, over which ``to_go_excess`` and ``to_go_length_excess`` are taken."""
        s = self._s
        e = np.maximum(out[14], out[15])
        t, ts = s.to_go_rows(self.current, js)
        n_go, dead = to_go_counts(t, e)
        few = int(n_go[sel].min()) if n_go[sel].size else 0
        _to_go_planes(out, n_go, dead, few, s.to_go_scale)
        est = s.length_est(np.arange(s.n) if js is None else js, out[3], e)
        _length_planes(out, est, _fewest_best(est[sel], n_go[sel], few))
        _safe_planes(out, *to_go_counts(ts, e), s.to_go_scale)
        if self.failures:
            est = s.robust_est(np.arange(s.n) if js is None else js, out[3], e)
            est[dead] = np.inf  # proven dead ends are never worth it (robust_length_greedy)
            _length_planes(out, est, est[sel].min() if est[sel].size else np.float32(np.inf), 28)
        else:
            out[28:30] = 0.0

    def _candidate_features(self, cand: np.ndarray) -> np.ndarray:
        """(F, k) float32 features of the candidates only: the same float32 arithmetic as
        :meth:`_features` on gathered inputs."""
        s = self._s
        i = self.current
        # Gathered from the shared static block (kept in cache), not from the per-node base.
        out = s.cand_static[:, cand]
        np.subtract(s.xyz_s[:, cand], s.xyz_s[:, i:i + 1], out=out[0:3])
        ds, ge = s.scaled_rows(i, cand)  # O(k): the candidates' legs only
        out[3] = ds
        np.add(out[3], out[4], out=out[18])
        out[18] -= s.dist_b_s[i]
        d = s.dyn[:, cand]
        vh = np.array(((self.v / s.E,), (self.h / s.E,)), dtype=np.float32)
        arr = np.add(ge, vh)
        np.multiply(arr, d[0:2], out=out[10:12])
        np.subtract(d[2:4], arr, out=out[12:14])
        np.multiply(arr, d[4:6], out=out[14:16])
        np.maximum(out[14], out[15], out=out[16])
        np.subtract(d[10], out[16], out=out[16])
        np.minimum(arr, d[8:10], out=arr)
        arr *= d[6:8]
        np.add(arr[0], arr[1], out=out[17])
        if self.to_go_features:
            self._to_go_columns(out, cand, slice(None))
        if s.clip_features:
            np.clip(out, -OBS_BOUND, OBS_BOUND, out=out)
        return out

    def _observe(self) -> dict[str, np.ndarray]:
        s = self._s
        K = self.max_candidates
        cand = self._targets  # closest to B first (the leg graph's row order): O(degree)
        n_feas = len(cand)
        self._cand_truncated = n_feas > K
        cfeat = np.zeros((K, len(FEATURE_NAMES)), dtype=np.float32)
        obs: dict[str, np.ndarray] = {}
        full = self.observation_mode == "full"
        if self.candidate_order == "relaxed" and n_feas:
            # every feasible node's features (the excess columns over all of them), ranked, then cut to K
            nodes = self._features(cand).T if full else None
            f = nodes[cand].T if nodes is not None else self._candidate_features(cand)  # (F, n_feas)
            keep = np.lexsort(relaxed_keys(f, self.failures))[:K]
            cand = cand[keep]
            k = len(cand)
            cfeat[:k] = f[:, keep].T
        else:
            if n_feas > K:
                cand = cand[:K]
            k = len(cand)
            nodes = self._features(cand).T if full else None  # (n, F) in Fortran order: a fresh buffer
            if nodes is not None:
                cfeat[:k] = nodes[cand]
            elif k:
                cfeat[:k] = self._candidate_features(cand).T
        candidates = np.zeros(K, dtype=np.int64)
        candidates[:k] = cand
        cmask = np.zeros(K, dtype=np.int8)
        cmask[:k] = 1
        if nodes is not None:
            obs["nodes"] = nodes
            obs["visited"] = self.visited.view(np.int8).copy()
        obs["position"] = s.pos01[self.current].copy()
        obs["errors"] = np.array([self.v / s.E, self.h / s.E], dtype=np.float32)
        obs["candidates"] = candidates
        obs["candidate_mask"] = cmask
        obs["candidate_features"] = cfeat
        obs["global"] = self._global(n_feas)
        return obs

    def _global(self, n_feas: int) -> np.ndarray:
        s = self._s
        ve, he = self.v / s.E, self.h / s.E
        K = self.max_candidates
        i = self.current
        a1, a2, b1, b2, th = s.lims_e
        g = np.array([
            ve, he, s.dist_b_list[i], s.b_reach_list[i] - max(ve, he),
            self.steps / self.max_steps, self.count / s.legs_needed, self.length / s.ab,
            min(n_feas, K) / K, n_feas > K,
            a1 - ve, a2 - he, b1 - ve, b2 - he, th - ve, th - he,
            s.p if self.failures else 1.0, s.cap_over_e, self.last_failed,
        ], dtype=np.float32)
        if s.clip_global:
            np.clip(g, -OBS_BOUND, OBS_BOUND, out=g)
        return g

    def _info(self) -> dict[str, Any]:
        return {
            "route": list(self.route_ids),
            "length": self.length,
            "count": self.count,
            "errors": (self.v, self.h),
            "failed": list(self.failed_ids),
            "is_success": self.is_success,
            "reason": self.reason,
            "action_mask": self.action_masks(),
            "candidates_truncated": self._cand_truncated,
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
                f"{int(self._mask.sum())} feasible next nodes"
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
