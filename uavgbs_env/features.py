"""What the env core computes from an instance alone: the feature and global names, the
feature planes' float32 arithmetic that both candidate orders rank by, the reward weights,
the per-instance precomputed tables (:class:`_Static`) and the validation of the env's
keyword arguments (:func:`configure`, shared by the scalar and the vector env)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from .errors import ArgumentError
from .generator import GeneratorConfig, sample
from .instance import Instance, InstanceError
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
# reliability_feature=True appends this column (last) to the node and candidate features:
# 1 - p_j at problem stations with failures on (Rules.draw_failure's chance of failing), else 0
RELIABILITY_FEATURE = "fail_prob"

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


assert len(GLOBAL_NAMES) == 18 and GLOBAL_NAMES[9] == "slack_v_at_v" and GLOBAL_NAMES[17] == "last_failed"

# Finite observation bounds: features are clipped to +-OBS_BOUND (reached only by nodes
# hundreds of reaches away; _Static decides per instance whether clipping is needed).
OBS_BOUND = 1000.0

_F = {name: k for k, name in enumerate(FEATURE_NAMES)}
_F_LEN, _F_TO_GO, _F_DEAD, _F_IS_B = _F["to_go_length"], _F["to_go"], _F["dead_end"], _F["is_b"]
_F_ROBUST = _F["robust_length"]
_F_SAFE, _F_SAFE_DEAD = _F["safe_to_go"], _F["safe_dead_end"]

CANDIDATE_ORDERS = ("relaxed", "b")  # "b": closest to B first; "distance" is read as "b"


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


def safe_keys(planes: np.ndarray) -> tuple[np.ndarray, ...]:
    """Sort keys as :func:`relaxed_keys`' for the failure-averse ranking: B first, the proven dead
    ends last, then the nodes after which B stays reachable without a problem station
    (``safe_dead_end`` last), the fewest ``safe_to_go``, the shortest ``to_go_length``. No built-in
    heuristic flies it; the decision-time search (:mod:`agents.search`) rolls it out as one of its
    continuations."""
    return (planes[_F_LEN], planes[_F_SAFE], planes[_F_SAFE_DEAD], planes[_F_DEAD],
            np.float32(1.0) - planes[_F_IS_B])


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
        # the chance that a correction there fails (rule 6's 1 - p_j; 0 where it cannot fail)
        self.fail_prob = np.where(r.problem, 1.0 - r.p_success, 0.0).astype(f32)
        self.lims_e = tuple(float(x) / self.E for x in lims)  # Python floats: scalar maths in the step
        self.p, self.cap_over_e = float(pr.p), float(pr.cap) / self.E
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

    def static_planes(self, reliability: bool, failures: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(static, cand_static)``, with the ``fail_prob`` plane appended when ``reliability``
        (zeros when ``failures`` is off: nothing can fail)."""
        if not reliability:
            return self.static, self.cand_static
        fp = self.fail_prob[None, :] if failures else np.zeros((1, self.n), np.float32)
        return np.concatenate([self.static, fp]), np.concatenate([self.cand_static, fp])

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

    @property
    def robust_length(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(after_failure / |AB|, after_success / |AB|, E / step, pr)`` float32
        (``LegGraph.robust_length_to_go``; ``pr``: ``p_j`` where the correction can fail
        (``Rules.risky``), else 0), computed on first use (an env without failures never pays for them)."""
        t = self.__dict__.get("_robust")
        if t is None:
            fail, succ, step = self.rules.graph.robust_length_to_go()
            r = self.rules
            pr = np.where(r.risky, r.p_success, 0.0).astype(np.float32)  # each station's own p_j
            t = self.__dict__["_robust"] = ((fail / self.ab).astype(np.float32), (succ / self.ab).astype(np.float32),
                                            (self.E / step).astype(np.float32), pr)
        return t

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


DRAW_BLOCK = 64


class _Draws:
    """Per-slot ``np_random`` generators, read ahead in blocks. ``random(k)`` yields the
    same doubles as ``k`` calls of ``random()``, so a slot's failures are those its
    scalar env would draw; :meth:`generator` rewinds to the logical position when the
    generator itself is needed (drawing an instance)."""

    def __init__(self, n: int) -> None:
        self.rngs: list[np.random.Generator | None] = [None] * n
        self.saved: list[Any] = [None] * n
        self.buf = np.zeros((n, DRAW_BLOCK))
        self.ptr = np.full(n, DRAW_BLOCK, dtype=np.int64)

    def seed(self, e: int, seed: int | None) -> None:
        if seed is not None or self.rngs[e] is None:
            self.rngs[e], _ = seeding.np_random(seed)
            self.ptr[e] = DRAW_BLOCK

    def attach(self, e: int, rng: np.random.Generator) -> None:
        """Slot ``e`` draws from ``rng`` from now on (the scalar env's ``np_random``)."""
        self.rngs[e] = rng
        self.ptr[e] = DRAW_BLOCK

    def generator(self, e: int) -> np.random.Generator:
        rng = self.rngs[e]
        assert rng is not None  # seed() runs for every slot at reset
        if self.ptr[e] < DRAW_BLOCK:
            rng.bit_generator.state = self.saved[e]
            rng.random(int(self.ptr[e]))
            self.ptr[e] = DRAW_BLOCK
        return rng

    def refill(self, e: int) -> None:
        rng = self.rngs[e]
        assert rng is not None  # seed() runs for every slot at reset
        self.saved[e] = rng.bit_generator.state
        self.buf[e] = rng.random(DRAW_BLOCK)
        self.ptr[e] = 0

    def take(self, idx: np.ndarray) -> np.ndarray:
        for e in idx[self.ptr[idx] >= DRAW_BLOCK]:  # one refill per DRAW_BLOCK draws of a slot
            self.refill(e)
        u = self.buf[idx, self.ptr[idx]]
        self.ptr[idx] += 1
        return u


_INT_TYPES = frozenset({int, np.int64, np.int32, np.intp})


def node_index(action) -> int:
    """The action as an int: integer types only (a Python/NumPy int or a 0-d / one-element
    integer array); a bool, a float such as 1.5, a string or anything else is an
    :class:`ArgumentError` (a ``ValueError``). The one rule of both envs."""
    if type(action) in _INT_TYPES:  # the common case, first (bool's type is not int)
        return int(action)
    a = action
    if isinstance(a, np.ndarray) and a.size == 1:
        a = a.reshape(()).item() if np.issubdtype(a.dtype, np.integer) else a.reshape(())[()]
    if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, np.integer)):
        raise ArgumentError(f"action {action!r} is not a node index (expected an integer in the action space)")
    return int(a)


def node_indices(actions, num_envs: int) -> np.ndarray:
    """The vector env's (N,) int64 actions under :func:`node_index`'s rule: an integer array
    (or a sequence of ints); floats, bools and strings are refused."""
    a = np.asarray(actions)
    if a.shape != (num_envs,):
        raise ArgumentError(f"actions of shape {a.shape}, expected ({num_envs},)")
    if a.dtype == object:
        return np.array([node_index(x) for x in a], dtype=np.int64)
    if not np.issubdtype(a.dtype, np.integer) or a.dtype == np.bool_:
        raise ArgumentError(f"actions of dtype {a.dtype} are not node indices (expected integers)")
    return a.astype(np.int64, copy=False)


@dataclass(frozen=True)
class EnvConfig:
    """The validated keyword arguments of ``UAVGBS-v1`` (:func:`configure`)."""

    first: Instance
    generator_config: GeneratorConfig | None
    params: Params | None
    failures: bool
    invalid_action: str
    observation_mode: str
    max_candidates: int
    to_go_features: bool
    candidate_order: str
    weights: RewardWeights
    max_steps: int
    mask_in_observation: bool
    reliability_feature: bool
    observation_space: spaces.Dict
    action_space: spaces.Discrete

    @property
    def feature_names(self) -> tuple[str, ...]:
        """The node / candidate feature columns: :data:`FEATURE_NAMES`, then ``fail_prob``
        with ``reliability_feature``."""
        return FEATURE_NAMES + ((RELIABILITY_FEATURE,) if self.reliability_feature else ())


def _reward_weights(reward) -> RewardWeights:
    if reward is None:
        return RewardWeights()
    if isinstance(reward, Mapping):
        unknown = sorted(set(reward) - set(RewardWeights.__dataclass_fields__))
        if unknown:
            raise ArgumentError(f"reward: unknown weight(s) {unknown}; known: "
                                f"{sorted(RewardWeights.__dataclass_fields__)}")
        return RewardWeights(**reward)
    if not isinstance(reward, RewardWeights):
        raise ArgumentError(f"reward={reward!r}: expected a RewardWeights or a mapping of its fields")
    return reward


def configure(instance: Instance | str | os.PathLike | None = None, preset: str | None = None,
              params: Params | None = None, overrides: Mapping[str, float] | None = None,
              generator: bool | GeneratorConfig | None = None, failures: bool = True,
              invalid_action: str = "terminate", max_steps: int | None = None,
              reward: RewardWeights | Mapping[str, float] | None = None, max_candidates: int = 64,
              observation: str = "compact", to_go_features: bool = True, candidate_order: str | None = None,
              mask_in_observation: bool = False, reliability_feature: bool = False) -> EnvConfig:
    """Validate the env's keyword arguments (one clear :class:`ArgumentError` each), load or
    draw the first instance and build the spaces (see :class:`~uavgbs_env.env.UAVGBSEnv`)."""
    from .loaders import resolve_instance

    if invalid_action not in ("raise", "terminate"):
        raise ArgumentError(f"invalid_action={invalid_action!r}: expected 'raise' or 'terminate'")
    if observation not in ("full", "compact"):
        raise ArgumentError(f"observation={observation!r}: expected 'full' or 'compact'")
    if int(max_candidates) != max_candidates or max_candidates < 1:
        raise ArgumentError(f"max_candidates={max_candidates!r} must be a positive integer")
    to_go_features = bool(to_go_features)
    candidate_order = canonical_order(candidate_order, to_go_features)
    if not isinstance(failures, (bool, np.bool_)):
        raise ArgumentError(f"failures={failures!r}: expected True or False")
    if not isinstance(reliability_feature, (bool, np.bool_)):
        raise ArgumentError(f"reliability_feature={reliability_feature!r}: expected True or False")
    weights = _reward_weights(reward)
    if generator is not None and generator is not False:
        if instance is not None:
            raise ArgumentError("give either instance or generator, not both")
        gen = generator if isinstance(generator, GeneratorConfig) else GeneratorConfig()
        if params is None:
            params = get_preset(preset or "ds1")
        if overrides:
            params = params.with_overrides(overrides)
        first = sample(gen, np.random.default_rng(0), params, "generated:reset")
    else:
        gen, params = None, None
        # One rule for every entry point (resolve_instance): a JSON file keeps its own
        # parameters unless preset/params/overrides say otherwise, a CSV/XLSX needs a
        # preset (or params), a generated instance defaults to ds1.
        first = resolve_instance(instance, preset=preset, overrides=overrides, params=params)
        if not first.rules.next_mask(first.start, 0.0, 0.0).any():
            raise InstanceError(f"{first.name}: no node is reachable from A; the instance has no route")
    if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
        raise ArgumentError(f"max_steps={max_steps!r} must be a positive integer")
    n, K = first.n, int(max_candidates)
    F, G, B = len(FEATURE_NAMES) + bool(reliability_feature), len(GLOBAL_NAMES), OBS_BOUND
    space = {
        "position": spaces.Box(0.0, 1.0, (3,), np.float32),
        "errors": spaces.Box(0.0, 1.001, (2,), np.float32),  # <= (limit + TOL) / E
        "visited": spaces.MultiBinary(n),
        "nodes": spaces.Box(-B, B, (n, F), np.float32),
        "candidates": spaces.Box(0, n - 1, (K,), np.int64),
        "candidate_mask": spaces.MultiBinary(K),
        "candidate_features": spaces.Box(-B, B, (K, F), np.float32),
        "global": spaces.Box(-B, B, (G,), np.float32),
        "action_mask": spaces.MultiBinary(n),
    }
    keys: tuple[str, ...] = FULL_KEYS if observation == "full" else COMPACT_KEYS
    if mask_in_observation:
        keys += ("action_mask",)
    return EnvConfig(first, gen, params, bool(failures), invalid_action, observation, K, to_go_features,
                     candidate_order, weights, int(max_steps) if max_steps is not None else first.n_stations + 1,
                     bool(mask_in_observation), bool(reliability_feature), spaces.Dict({k: space[k] for k in keys}), spaces.Discrete(n))


def canonical_order(candidate_order: str | None, to_go_features: bool) -> str:
    """The candidate order's name (``"distance"`` is read as ``"b"``, closest to B first), checked."""
    if candidate_order is None:
        return default_candidate_order(to_go_features)
    if candidate_order == "distance":
        candidate_order = "b"
    if candidate_order not in CANDIDATE_ORDERS:
        raise ArgumentError(f"candidate_order={candidate_order!r}: expected one of {CANDIDATE_ORDERS}")
    if candidate_order == "relaxed" and not to_go_features:
        raise ArgumentError("candidate_order='relaxed' ranks by the stations-to-go features: it needs "
                            "to_go_features=True (or candidate_order='b')")
    return candidate_order
