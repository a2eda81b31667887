"""``UAVGBSVectorEnv``: N episodes of ``UAVGBS-v0`` stepped at once in numpy.

``gym.make_vec("UAVGBS-v0", num_envs=N, vectorization_mode="vector_entry_point", **kwargs)``
takes the same keyword arguments as ``gym.make("UAVGBS-v0", ...)`` and returns, step for
step, the observations, rewards, terminations, truncations and infos of
``gym.make_vec(..., vectorization_mode="sync")`` (tested in lockstep), without a Python
loop over the sub-environments in ``step``:

- each node's flyable legs come from :mod:`uavgbs_env.leggraph`, padded to the largest
  out-degree D and listed closest to B first, so the feasibility of every next node of
  every episode is one (N, D) comparison (:func:`rules.leg_ok_gathered`, the exact
  comparison of the scalar env's mask, on the targets' limits gathered once per
  instance) and the candidate list is "the first K feasible slots";
- what depends only on a leg (the candidate features other than the eight error-dependent
  ones) is a per-leg float32 table built once per instance (84 bytes per padded leg: 3.6
  MB on dataset 1), so a candidate's features are one row gather plus the scalar env's
  float32 arithmetic on the errors; the (N, n) action mask is a scatter of the feasible
  legs into a reused buffer (only the previous step's entries are cleared: O(N D) per
  step, not O(N n)), and ``action_masks()`` returns a copy of it;
- corrections go through :meth:`Rules.correct_batch`, failures through
  :meth:`Rules.draw_failure` with uniforms from per-episode generators seeded as
  Gymnasium seeds sub-environments (``seed + i``), drawn ahead in blocks of the same
  stream, so the failures equal the sync vector env's;
- autoreset: Gymnasium 1.x's default ``AutoresetMode.NEXT_STEP``.

``generator=True`` (or a :class:`GeneratorConfig`) gives each episode slot its own
instance stream (the slot's generator, as the scalar env). All instances then have the
same node count (fixed ``n_stations``); the padded tables are widened when a new
instance has a larger out-degree. Drawing an instance is per-slot Python work (the
only loop over slots, over the slots being reset). Nothing is ``n x n``: compact mode
works on the (n, D) padded leg tables only; ``observation="full"`` computes each step's
(N, n) distance rows from the coordinates (``O(N n)`` per step, as the observation itself).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .env import (
    FEATURE_NAMES,
    GLOBAL_NAMES,
    OBS_BOUND,
    UAVGBSEnv,
    _length_planes,
    _robust_completion,
    _safe_planes,
    _Static,
    _to_go_planes,
    relaxed_keys,
)
from .errors import ArgumentError
from .flight import start_from
from .generator import sample_reachable
from .leggraph import LENGTH_GRID, ROBUST_GRID, TO_GO_LEVELS, gather_to_go, leg_graph, length_bins, to_go_counts
from .rules import StackedRules, leg_ok_gathered

F, G = len(FEATURE_NAMES), len(GLOBAL_NAMES)
REASONS = np.array(["", "success", "dead_end", "", "max_steps", "", "", "", "invalid_action"], dtype=object)
R_NONE, R_SUCCESS, R_DEAD, R_MAXSTEPS, R_INVALID = 0, 1, 2, 4, 8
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

    def generator(self, e: int) -> np.random.Generator:
        rng = self.rngs[e]
        assert rng is not None  # seed() runs for every slot at reset
        if self.ptr[e] < DRAW_BLOCK:
            rng.bit_generator.state = self.saved[e]
            rng.random(int(self.ptr[e]))
            self.ptr[e] = DRAW_BLOCK
        return rng

    def take(self, idx: np.ndarray) -> np.ndarray:
        for e in idx[self.ptr[idx] >= DRAW_BLOCK]:  # one refill per DRAW_BLOCK draws of a slot
            rng = self.rngs[e]
            self.saved[e] = rng.bit_generator.state
            self.buf[e] = rng.random(DRAW_BLOCK)
            self.ptr[e] = 0
        u = self.buf[idx, self.ptr[idx]]
        self.ptr[idx] += 1
        return u


class UAVGBSVectorEnv(VectorEnv):
    """``num_envs`` episodes of :class:`UAVGBSEnv` in one batched numpy env (see the module
    docstring). Keyword arguments are :class:`UAVGBSEnv`'s (``render_mode`` excepted).

    ``action_masks()`` returns the (N, n) bool mask (rows of finished episodes all False,
    as the scalar env); ``call("action_masks")`` returns the same. Infos are Gymnasium
    vector infos (arrays plus ``_key`` masks) with the scalar env's keys; ``route``,
    ``failed`` and ``errors`` are object arrays of lists / tuples, as the sync vector env
    builds them (``full_info=False`` leaves those three out: they are the one per-slot
    Python work of a step). ``reset(options={"reset_mask": mask})`` resets only the
    masked slots, as ``SyncVectorEnv``.

    Exploring starts: ``reset(options={"reset_mask": mask, "start_routes": {slot: route}})``
    starts those (reset) slots after flying ``route`` (node indices, A first) through the
    flight model with every correction held; ``"branch": True`` then flies one more leg to
    a uniformly random candidate (among the first ``max_candidates``, never B) after which
    a move is left, drawn from the slot's generator (:meth:`start_route` says where each
    slot started). A route that breaks a rule, reaches B or leaves no move is refused.
    ``reset(options={"copy_from": {slot: source}})`` starts a (reset) slot where another
    slot's live episode is now, as of before this reset (node, errors, visited stations,
    length, stations, steps, route so far): the same state as ``start_routes`` with the
    source's route, without flying it again (a search that branches, such as stochastic beam
    search, copies parents instead of replaying them). The source must be a live episode of
    the same instance that has flown without a failed correction; the random stream is not
    copied.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, full_info: bool = True, render_mode: str | None = None,
                 **kwargs: Any) -> None:
        if render_mode is not None:
            raise ValueError("UAVGBSVectorEnv does not render; use gym.make_vec(..., vectorization_mode='sync')")
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} must be a positive integer")
        N = self.num_envs = int(num_envs)
        self.full_info = bool(full_info)
        proto = self._proto = UAVGBSEnv(**kwargs)  # validates the arguments, draws the first instance
        self.weights = proto.weights
        self.failures = proto.failures
        self.invalid_action = proto.invalid_action
        self.observation_mode = proto.observation_mode
        self.max_candidates = proto.max_candidates
        self.to_go_features = proto.to_go_features
        self.candidate_order = proto.candidate_order
        self._relaxed = self.candidate_order == "relaxed"
        self.max_steps = proto.max_steps
        self.generator_config = proto.generator_config
        self._params = proto._params
        self.failure_penalty = proto.failure_penalty
        self.render_mode = None
        self.single_observation_space = proto.observation_space
        self.single_action_space = proto.action_space
        self.observation_space = batch_space(self.single_observation_space, N)
        self.action_space = batch_space(self.single_action_space, N)
        # a spaces.Dict at run time; gymnasium types Dict as Space[dict[str, Space]], so no isinstance narrowing
        self._obs_keys = tuple(self.single_observation_space.spaces)  # type: ignore[attr-defined]
        s0 = proto._s
        self.n = n = s0.n
        self.E, self.L = s0.E, s0.L
        self._delta = s0.rules.delta
        self.lims_e = np.array(s0.lims_e)
        self.p, self.cap_over_e = s0.p, s0.cap_over_e
        self.start, self.dest = s0.start, s0.dest
        self.P = N if self.generator_config is not None else 1
        self._pool = np.arange(N) if self.P > 1 else np.zeros(N, dtype=np.int64)
        self._base = self._pool * n  # flat node index offset of each slot
        self._alloc_pool(leg_graph(s0.inst).max_degree)
        for k in range(self.P):
            self._set_entry(k, s0)
        self._draws = _Draws(N)
        self._rows = np.arange(N)
        self._gbuf: np.ndarray | None = None
        self._init_state()

    # -- per-instance tables ------------------------------------------------------------
    def _alloc_pool(self, D: int) -> None:
        P, n = self.P, self.n
        self.D = D = max(int(D), 1)
        self._T = np.full((P * n, D), -1, dtype=np.int64)    # targets (node index), -1 pad
        self._Gr = np.full((P * n, D), np.inf)               # growth, inf pad
        self._Dm = np.zeros((P * n, D))                      # metres
        self._Ds = np.zeros((P * n, D), dtype=np.float32)    # distance / L
        self._Ge = np.zeros((P * n, D), dtype=np.float32)    # growth / E
        # per row: (growth, lim_v, lim_h) of the legs (limits of the targets, tolerance in,
        # -inf pad), one gather for the feasibility of a slot
        self._GL = np.full((P * n, 3, D), -np.inf)
        self._TV = np.zeros((P * n, D), dtype=np.int64)      # targets, padded with A (always visited)
        f32 = np.float32
        # per leg (row, slot): every candidate feature that does not depend on the errors
        # (float32, as the scalar env computes them), growth / E in the place of feature 10
        # (overwritten), so a candidate's row is one gather; per node, the planes of
        # ``_Static.dyn`` the error-dependent features need. One more all-zero row / column
        # each: the empty candidate slots gather zeros.
        self._LF = np.zeros((P * n * D + 1, F), f32)
        self._dyn_z = np.zeros((9, P * n + 1), f32)
        # per flat node, the stations-to-go tables (``_Static.to_go_e``: best / E, via in the
        # instance's own numbering, second / E); the extra row (empty slots) is +inf, via -1:
        # 0 stations to go, no dead end, so zeros as features
        L1 = TO_GO_LEVELS + 1
        self._to_go: tuple[np.ndarray, np.ndarray, np.ndarray] = (
            np.full((P * n + 1, L1), np.inf, f32), np.full((P * n + 1, L1), -1, np.int64),
            np.full((P * n + 1, L1), np.inf, f32))
        self._safe_to_go: tuple[np.ndarray, np.ndarray, np.ndarray] = (  # the same, safe=True
            self._to_go[0].copy(), self._to_go[1].copy(), self._to_go[2].copy())
        self._to_go_scale = np.zeros(P, f32)
        # per flat node, the relaxed lengths to B / |AB| and E / grid step (``_Static.length_to_go``);
        # the extra row is 0: the empty slots' to_go_length is 0 (their excess is zeroed)
        self._len_t = np.zeros((P * n + 1, LENGTH_GRID), f32)
        self._len_inv = np.zeros(P * n + 1, f32)
        self._l_over_ab = np.zeros(P, f32)
        # failures on: the robust tables (``_Static.robust_length``), the extra row 0 as above
        # (failures off never reads them: one row)
        rows_r = P * n + 1 if self.failures else 1
        self._rob_f = np.zeros((rows_r, ROBUST_GRID), f32)
        self._rob_s = np.zeros((rows_r, ROBUST_GRID), f32)
        self._rob_inv = np.zeros(rows_r, f32)
        self._rob_pr = np.zeros(rows_r, f32)
        self._cap32 = np.float32(0.0)
        # per flat node, float64 copies for the global features
        self._dist_b_s64 = np.zeros(P * n)
        self._b_reach64 = np.zeros(P * n)
        self._is_station_f = np.zeros(P * n, bool)
        self._dist_b_f = np.zeros(P * n)
        self._xyz_s = np.zeros((3, P * n), f32)  # feature-major, flat node index
        self._xyz = np.zeros((P, n, 3))                      # metres (full mode's distance rows)
        self._dist_b_s = np.zeros((P, n), f32)
        self._dist_b = np.zeros((P, n))
        self._static = np.zeros((F, P * n), f32)
        self._pos01 = np.zeros((P, n, 3), f32)
        self._is_station = np.zeros((P, n), bool)
        self._ids = np.zeros((P, n), np.int64)
        self._ab = np.zeros(P)
        self._legs_needed = np.zeros(P)
        self._length_w = np.zeros(P)
        self._clip_f = np.zeros(P, bool)
        self._clip_g = np.zeros(P, bool)
        self._statics: list[_Static | None] = [None] * P
        self._rules: StackedRules | None = None

    def _widen(self, D: int) -> None:
        old = (self._T, self._Gr, self._Dm, self._Ds, self._Ge)
        statics = list(self._statics)
        self._alloc_pool(D)
        for k, s in enumerate(statics):
            if s is not None:
                self._set_entry(k, s)
        del old
        if hasattr(self, "_feas"):  # the per-slot feasibility of the (now wider) rows
            feas = np.zeros((self.num_envs, self.D), bool)
            feas[:, :self._feas.shape[1]] = self._feas
            self._feas: np.ndarray = feas

    def _set_entry(self, k: int, s: _Static) -> None:
        n = self.n
        g = leg_graph(s.inst)
        if g.max_degree > self.D:
            self._widen(g.max_degree)
        T, Gr, Dm = g.padded(self.D)
        rows = slice(k * n, (k + 1) * n)
        self._T[rows], self._Gr[rows], self._Dm[rows] = T, Gr, Dm
        real = T >= 0
        # the dense (dist / L) and (growth / E) float32 values, per leg (bit for bit)
        self._Ds[rows] = np.where(real, (Dm / s.L).astype(np.float32), 0)
        self._Ge[rows] = np.where(real, (np.where(real, Gr, 0.0) / s.E).astype(np.float32), 0)
        Tc = np.where(real, T, s.start)
        r = s.rules
        ok = real & r.target[Tc]
        self._GL[rows, 0] = Gr
        self._GL[rows, 1] = np.where(ok, r.lim_v[Tc], -np.inf)
        self._GL[rows, 2] = np.where(ok, r.lim_h[Tc], -np.inf)
        self._TV[rows] = Tc
        # the scalar env's float32 arithmetic (``_candidate_features``), per leg
        lf = self._LF[:-1].reshape(self.P, n, self.D, F)[k]
        lf[...] = s.cand_static.T[Tc]
        for a in range(3):
            np.subtract(s.xyz_s[a][Tc], s.xyz_s[a][:, None], out=lf[:, :, a])
        lf[:, :, 3] = self._Ds[rows]
        det = np.add(self._Ds[rows], s.dist_b_s[Tc])
        det -= s.dist_b_s[:, None]
        lf[:, :, 18] = det
        lf[:, :, 10] = self._Ge[rows]
        self._dyn_z[:, rows] = s.dyn[[0, 1, 2, 3, 4, 5, 6, 7, 10]]
        # cap / E is the same for every node: a float32 scalar in the minimum (exact)
        assert np.all(s.dyn[8:10] == s.dyn[8, 0])
        self._cap32 = s.dyn[8, 0] if n else np.float32(0.0)
        if self.to_go_features:
            (best, via, second), (s_best, s_via, s_second) = self._to_go, self._safe_to_go
            best[rows], via[rows], second[rows] = s.to_go_e
            s_best[rows], s_via[rows], s_second[rows] = s.safe_to_go_e
            self._len_t[rows], self._len_inv[rows] = s.length_to_go
            self._l_over_ab[k] = s.l_over_ab
            if self.failures:
                self._rob_f[rows], self._rob_s[rows], self._rob_inv[rows], self._rob_pr[rows] = s.robust_length
        self._to_go_scale[k] = s.to_go_scale
        self._dist_b_s64[rows] = s.dist_b_s
        self._b_reach64[rows] = s.dyn[10]
        self._is_station_f[rows] = s.is_station
        self._dist_b_f[rows] = s.dist_b
        self._xyz[k] = s.inst.xyz
        self._xyz_s[:, rows], self._dist_b_s[k], self._dist_b[k] = s.xyz_s, s.dist_b_s, s.dist_b
        self._static[:, rows] = s.static
        self._pos01[k] = s.pos01
        self._is_station[k], self._ids[k] = s.is_station, s.ids
        self._ab[k], self._legs_needed[k] = s.ab, s.legs_needed
        w = self.weights.length
        self._length_w[k] = self.weights.station / s.length_bound if w is None else float(w)
        self._clip_f[k], self._clip_g[k] = s.clip_features, s.clip_global
        self._statics[k] = s
        if self._rules is None:
            full = [x for x in self._statics if x is not None]
            if len(full) == len(self._statics):
                self._rules = StackedRules([x.rules for x in full])
        else:
            self._rules.set_block(k, s.rules)

    @property
    def instance(self):
        """The instance of slot 0 (all slots' when not in generator mode)."""
        s = self._statics[int(self._pool[0])]
        assert s is not None  # every pooled slot has its entry
        return s.inst

    def instances(self) -> list:
        out = []
        for k in self._pool:
            s = self._statics[int(k)]
            assert s is not None  # every pooled slot has its entry
            out.append(s.inst)
        return out

    # -- state ----------------------------------------------------------------------------
    def _init_state(self) -> None:
        N, n, D = self.num_envs, self.n, self.D
        self._cur = np.full(N, self.start, dtype=np.int64)
        self._v = np.zeros(N)
        self._h = np.zeros(N)
        self._visited = np.zeros((N, n), bool)
        self._length = np.zeros(N)
        self._count = np.zeros(N, np.int64)
        self._steps = np.zeros(N, np.int64)
        self._done = np.zeros(N, bool)
        self._success = np.zeros(N, bool)
        self._reason = np.zeros(N, np.int8)
        self._last_failed = np.zeros(N, bool)
        self._routes: list[list[int]] = [[] for _ in range(N)]  # node ids, as the scalar env's info
        self._failed_ids: list[list[int]] = [[] for _ in range(N)]
        self._start_routes: list[list[int]] = [[self.start] for _ in range(N)]
        self._feas = np.zeros((N, D), bool)
        self._mask = np.zeros((N, n), bool)
        self._mask_pos = np.zeros(0, np.int64)
        self._col = np.zeros((N, n), np.int64)  # column (slot) of each feasible target in its padded row
        self._autoreset = np.zeros(N, bool)
        self._cand_trunc = np.zeros(N, bool)
        self._reset_slots(np.arange(N), draw=False)  # as the scalar env: instances are drawn at reset
        self._observe()  # the mask (action_masks() before the first reset)

    def _reset_slots(self, idx: np.ndarray, draw: bool = True, feasible: bool = True) -> None:
        if draw and self.generator_config is not None:
            assert self._params is not None  # set together with generator_config
            for e in idx:  # drawing an instance: per-slot work by nature
                rng = self._draws.generator(int(e))
                inst = sample_reachable(self.generator_config, rng, self._params,
                                        f"generated:{self.generator_config.n_stations}:reset")
                self._set_entry(int(self._pool[e]), _Static(inst))
        self._cur[idx] = self.start
        self._v[idx] = 0.0
        self._h[idx] = 0.0
        self._visited[idx] = False
        self._visited[idx, self.start] = True
        self._length[idx] = 0.0
        self._count[idx] = 0
        self._steps[idx] = 0
        self._done[idx] = False
        self._success[idx] = False
        self._reason[idx] = R_NONE
        self._last_failed[idx] = False
        a_ids = self._ids[self._pool[idx], self.start].tolist()
        for e, a in zip(idx.tolist(), a_ids):
            self._routes[e] = [a]
            self._failed_ids[e] = []
            self._start_routes[e] = [self.start]
        if feasible:
            self._update_feasible(idx)

    def _update_feasible(self, idx: np.ndarray, at_dest: np.ndarray | None = None) -> np.ndarray:
        """Feasibility of the legs out of each slot's node (the scalar env's ``_mask``), in
        the (N, D) slot space; the (N, n) mask is scattered from it once per step
        (:meth:`_scatter_mask`)."""
        every = idx.size == self.num_envs  # idx is then arange(N): slices, no gathers
        row = self._base + self._cur if every else self._base[idx] + self._cur[idx]
        gl = np.take(self._GL, row, axis=0)
        v, h = (self._v, self._h) if every else (self._v[idx], self._h[idx])
        feas = leg_ok_gathered(gl[:, 0], gl[:, 1], gl[:, 2], v[:, None], h[:, None])
        # rule 5; padding slots point at A, which is always visited
        vi = np.take(self._TV, row, axis=0)
        vi += (self._rows[:, None] if every else idx[:, None]) * self.n
        vis = np.take(self._visited.reshape(-1), vi)
        np.greater(feas, vis, out=feas)  # feas & ~visited
        if at_dest is not None and at_dest.any():
            feas[at_dest] = False
        if every:
            self._feas = feas
        else:
            self._feas[idx] = feas
        return feas

    def _scatter_mask(self, r: np.ndarray, tgt: np.ndarray, c: np.ndarray) -> None:
        """The raw (N, n) mask (feasible next nodes, finished rows included, as the scalar
        env's ``_mask``) from the feasible (slot, target, column) triples: the previous
        step's entries are cleared, so the work is O(feasible legs), not O(N n). The column
        of each feasible target is kept for :meth:`_move`."""
        flat = self._mask.reshape(-1)
        flat[self._mask_pos] = False
        pos = r * self.n + tgt
        flat[pos] = True
        self._mask_pos = pos
        self._col.reshape(-1)[pos] = c

    # -- Gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        N = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * N
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(N)]
        else:
            seeds = list(seed)
            if len(seeds) != N:
                raise ValueError(f"seed list of length {len(seeds)}, expected num_envs={N}")
        mask = np.ones(N, bool)
        options = dict(options or {})
        if "reset_mask" in options:
            mask = np.asarray(options.pop("reset_mask"))
            if mask.shape != (N,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({N},) with a True value")
        starts = dict(options.pop("start_routes", None) or {})
        copies = {int(d): int(c) for d, c in dict(options.pop("copy_from", None) or {}).items()}
        branch = bool(options.pop("branch", False))
        if options:  # a typo must not pass silently
            raise ArgumentError(f"reset(options=...): unknown option(s) {sorted(map(str, options))}; "
                                "expected reset_mask, start_routes, copy_from, branch")
        snap = self._snapshot(copies, mask, starts)  # before the reset clears the sources
        idx = np.flatnonzero(mask)
        for e in idx:
            self._draws.seed(int(e), seeds[e])
        self._reset_slots(idx, feasible=False)
        for d, src in copies.items():
            self._copy_into(d, snap[src])
        for e, route in starts.items():
            if not (0 <= int(e) < N and mask[int(e)]):
                raise ArgumentError(f"reset(options={{'start_routes': ...}}): slot {e} is not reset here")
            self._start_from(int(e), [int(j) for j in route], branch)
        self._update_feasible(idx)  # once, after the starts have moved their slots
        self._autoreset[idx] = False
        obs = self._observe()
        return obs, self._info(idx)

    def _snapshot(self, copies: dict[int, int], mask: np.ndarray, starts: dict) -> dict[int, tuple]:
        """The state of each ``copy_from`` source, checked (see the class docstring)."""
        N = self.num_envs
        snap: dict[int, tuple] = {}
        if copies and self.generator_config is not None:
            raise ArgumentError("reset(options={'copy_from': ...}): the generator draws a new instance at every "
                                "reset, so there is no state to copy into it")
        for d, src in copies.items():
            if not (0 <= d < N and mask[d]):
                raise ArgumentError(f"reset(options={{'copy_from': ...}}): slot {d} is not reset here")
            if any(int(k) == d for k in starts):
                raise ArgumentError(f"reset(options=...): slot {d} has both a start route and a copy_from source")
            if not 0 <= src < N:
                raise ArgumentError(f"copy_from[{d}]: no slot {src} (num_envs={N})")
            if self._done[src] or self._autoreset[src]:
                raise ArgumentError(f"copy_from[{d}]: slot {src}'s episode is over: no state to copy")
            if self._failed_ids[src]:
                raise ArgumentError(f"copy_from[{d}]: slot {src} flew with a failed correction; copies start "
                                    "from failure-free states, as start routes do")
            if self._pool[src] != self._pool[d]:
                raise ArgumentError(f"copy_from[{d}]: slot {src} flies another instance")
            if src not in snap:
                snap[src] = (int(self._cur[src]), float(self._v[src]), float(self._h[src]),
                             self._visited[src].copy(), float(self._length[src]), int(self._count[src]),
                             int(self._steps[src]), list(self._routes[src]))
        return snap

    def _copy_into(self, e: int, state: tuple) -> None:
        """Slot ``e`` (just reset) at a snapshot of :meth:`_snapshot`; the caller updates the
        feasibility."""
        cur, v, h, visited, length, count, steps, route_ids = state
        self._cur[e], self._v[e], self._h[e] = cur, v, h
        self._visited[e] = visited
        self._length[e], self._count[e], self._steps[e] = length, count, steps
        self._routes[e] = list(route_ids)
        s = self._statics[int(self._pool[e])]
        assert s is not None  # every pooled slot has its entry
        self._start_routes[e] = s.inst.indices_of(route_ids)

    def _start_from(self, e: int, route: list[int], branch: bool) -> None:
        """Slot ``e`` (just reset) at :func:`uavgbs_env.flight.start_from` of ``route`` (flown
        from A, nothing failed); the branch is drawn from the slot's generator. The caller
        updates the feasibility."""
        s = self._statics[int(self._pool[e])]
        assert s is not None  # every pooled slot has its entry
        rng = self._draws.generator(e) if branch else None
        try:
            state = start_from(s.rules, route, rng, self.max_candidates, self.max_steps)
        except ValueError as err:
            raise ArgumentError(f"start_routes[{e}]: {err}") from None
        self._cur[e] = state.node
        self._v[e], self._h[e] = state.v, state.h
        self._visited[e, list(state.visited)] = True
        self._length[e] = state.length
        self._count[e] = state.stations
        self._steps[e] = len(state.route) - 1
        self._routes[e] = self._ids[self._pool[e], list(state.route)].tolist()
        self._start_routes[e] = list(state.route)

    def start_route(self, e: int) -> list[int]:
        """The route (node indices, A first) slot ``e``'s episode started from: ``[A]`` unless
        ``reset(options={"start_routes": ...})`` set it."""
        return list(self._start_routes[e])

    def action_masks(self) -> np.ndarray:
        """(N, n) bool: the valid next nodes of each episode (all False once it is over)."""
        m = self._mask.copy()
        done = np.flatnonzero(self._done)
        if done.size:
            m[done] = False
        return m

    def call(self, name: str, *args: Any, **kwargs: Any):
        attr = getattr(self, name)
        return attr(*args, **kwargs) if callable(attr) else attr

    def get_attr(self, name: str):
        return getattr(self, name)

    def step(self, actions):
        N, n = self.num_envs, self.n
        actions = np.asarray(actions)
        if actions.shape != (N,):
            raise ValueError(f"actions of shape {actions.shape}, expected ({N},)")
        j_all = actions.astype(np.int64)
        ar = self._autoreset.copy()
        act = np.flatnonzero(~ar)
        if np.any(self._done[act]):
            raise RuntimeError("step() on a finished episode outside autoreset")
        j = j_all[act]
        if np.any((j < 0) | (j >= n)) or np.any(j_all[act] != actions[act]):
            bad = int(act[np.flatnonzero((j < 0) | (j >= n))[0]]) if np.any((j < 0) | (j >= n)) else int(act[0])
            raise ValueError(f"env {bad}: action {actions[bad]!r} out of range: expected a node index in 0..{n - 1}")
        valid = self._mask[act, j]
        rewards = np.zeros(N)
        term = np.zeros(N, bool)
        trunc = np.zeros(N, bool)
        if not valid.all():
            inv = act[~valid]
            if self.invalid_action == "raise":
                e = int(inv[0])
                raise ValueError(f"invalid action {int(j_all[e])} in env {e} (node id "
                                 f"{self._ids[self._pool[e], j_all[e]]}) from node id "
                                 f"{self._ids[self._pool[e], self._cur[e]]}: not in the action mask; "
                                 "use action_masks() to pick a valid node")
            self._steps[inv] += 1
            self._done[inv] = True
            self._reason[inv] = R_INVALID
            rewards[inv] = -self._failure_cost(self._steps[inv])
            term[inv] = True
        mv = act[valid]
        moved = self._move(mv, j_all[mv]) if mv.size else None
        if ar.any():
            self._reset_slots(np.flatnonzero(ar), feasible=False)
        # one feasibility update for every slot (moved, reset, or unchanged after an invalid
        # action: the same state, so the same feasibility)
        feas = self._update_feasible(self._rows, self._cur == self.dest)
        if moved is not None:
            self._finish(*moved, feas, rewards, term, trunc)
        self._autoreset = term | trunc
        obs = self._observe()
        return obs, rewards, term, trunc, self._info(self._rows)

    def _move(self, e: np.ndarray, j: np.ndarray):
        """Fly the legs of the slots ``e`` to ``j``; returns ``(e, reward so far, at B)``
        (:meth:`_finish` completes the step once the feasibility is updated)."""
        rules, w, n = self._rules, self.weights, self.n
        assert rules is not None  # built once every slot has its entry
        pool = self._pool[e]
        i = self._cur[e]
        row = self._base[e] + i
        col = np.take(self._col, e * n + j)  # j is feasible: its column was kept with the mask
        leg = row * self.D + col
        g = np.take(self._Gr, leg)
        d = np.take(self._Dm, leg)
        fj = self._base[e] + j  # flat node index (StackedRules)
        va, ha = self._v[e] + g, self._h[e] + g  # rule 1 (as Rules.leg: v + growth)
        failed = np.zeros(len(e), bool)
        if self.failures and rules.p < 1.0:
            draw = rules.problem[fj]  # Rules.can_fail: a uniform is drawn only there
            if draw.any():
                u = self._draws.take(e[draw])
                failed[draw] = rules.draw_failure(fj[draw], u)
        vo, ho = rules.correct_batch(fj, va, ha, failed)
        self._v[e], self._h[e] = vo, ho
        self._length[e] += d
        self._steps[e] += 1
        self._cur[e] = j
        self._visited.reshape(-1)[e * n + j] = True
        if self.full_info:  # the info's Python lists: an append per moving slot
            routes = self._routes
            for k, x in zip(e.tolist(), self._ids[pool, j].tolist()):
                routes[k].append(x)
        self._last_failed[e] = failed
        fe = e[failed]
        if fe.size:
            for k, x in zip(fe.tolist(), self._ids[pool[failed], j[failed]].tolist()):
                self._failed_ids[k].append(x)
        lw = self._length_w[0] if self.P == 1 else self._length_w[pool]
        r = -lw * d
        st = np.take(self._is_station_f, fj)
        self._count[e] += st
        r = np.where(st, r - w.station, r)
        if w.shaping:
            ab = self._ab[0] if self.P == 1 else self._ab[pool]
            r = r + w.shaping * (np.take(self._dist_b_f, row) - np.take(self._dist_b_f, fj)) / ab
        at_b = j == self.dest
        r = np.where(at_b, r + w.success, r)
        return e, r, at_b

    def _failure_cost(self, steps: np.ndarray) -> np.ndarray:
        """:meth:`UAVGBSEnv.failure_cost` per slot (the same float64 arithmetic)."""
        left = np.maximum(self.max_steps - steps, 0).astype(float)
        return self.failure_penalty + self.weights.failure_per_step_left * left

    def _finish(self, e, r, at_b, feas, rewards, term, trunc) -> None:
        any_feas = feas.any(axis=1)
        dead = ~(any_feas if e.size == self.num_envs else any_feas[e])
        dead &= ~at_b
        r = np.where(dead, r - self._failure_cost(self._steps[e]), r)
        maxed = self._steps[e] >= self.max_steps
        maxed &= ~at_b
        maxed &= ~dead
        self._success[e] = at_b
        # the reasons are exclusive: R_SUCCESS = 1, R_DEAD = 2, R_MAXSTEPS = 4
        self._reason[e] = at_b.view(np.int8) + 2 * dead.view(np.int8) + 4 * maxed.view(np.int8)
        rewards[e] = r
        term[e] = at_b | dead
        trunc[e] = maxed
        self._done[e] = at_b | dead | maxed

    # -- observations -------------------------------------------------------------------------
    def _observe(self) -> dict[str, np.ndarray]:
        N, K, D = self.num_envs, self.max_candidates, self.D
        f32 = np.float32
        pool, cur = self._pool, self._cur
        # every feasible leg, row-major: per slot, in row order (targets closest to B first)
        feas = self._feas
        n_feas = feas.sum(axis=1)
        self._cand_trunc = n_feas > K
        fl = np.flatnonzero(feas)
        r = np.repeat(self._rows, n_feas)
        c = fl - r * D
        fi = self._base + cur  # flat index of each slot's node
        leg = fi[r] * D + c    # flat (row, slot) index of each feasible leg
        tgt = np.take(self._T, leg)
        self._scatter_mask(r, tgt, c)
        # the candidates: the first K feasible slots of each row, at positions r * K + rank
        # (N K, past the end, for the others)
        NK = N * K
        rank = np.arange(r.size) - np.repeat(np.cumsum(n_feas) - n_feas, n_feas)
        pos = r * K + rank
        pos[rank >= K] = NK
        cand = np.zeros(NK + 1, np.int64)
        cand[pos] = tgt
        cm = np.zeros(NK + 1, np.int8)
        cm[pos] = 1
        candidates = cand[:NK].reshape(N, K)
        cmask = cm[:NK].reshape(N, K)
        ve = self._v / self.E
        he = self._h / self.E
        ve32 = ve.astype(f32)
        he32 = he.astype(f32)
        # candidate features: each candidate's leg row (every feature that does not depend
        # on the errors), then the scalar env's float32 arithmetic (``_candidate_features``)
        # on the error-dependent ones, contiguous per feature. Most slots filled (the
        # training K = 16): gathered straight into the (N K, F) output, the empty slots from
        # the zero row; few filled (K = 64): computed on the candidates only, then scattered.
        # "relaxed" order: every feasible leg's features first (the sparse path), ranked below
        kept = rank < K if not self._relaxed else np.ones(r.size, dtype=bool)
        M = int(np.count_nonzero(kept))
        dense = 5 * M >= 3 * NK and not self._relaxed
        if dense:
            legs = np.full(NK + 1, self._LF.shape[0] - 1)
            legs[pos] = leg
            legs = legs[:NK]
            node = np.full(NK + 1, self._dyn_z.shape[1] - 1)
            node[pos] = tgt if self.P == 1 else self._base[r] + tgt  # flat node index of each candidate
            node = node[:NK]
            # errors / E per slot; +0 in the empty slots (errors are >= 0, so x * 0 == +0,
            # and every error-dependent feature of a zero row with zero errors is +0)
            cmf = cm[:NK]
            vs = np.repeat(ve32, K)
            vs *= cmf
            hs = np.repeat(he32, K)
            hs *= cmf
        else:
            if M < r.size:
                r, leg, tgt, pos = r[kept], leg[kept], tgt[kept], pos[kept]
            legs = leg
            node = tgt if self.P == 1 else self._base[r] + tgt
            vs = ve32[r]
            hs = he32[r]
        cf = np.take(self._LF, legs, axis=0)  # (slots, F); growth / E in column 10
        np.add(vs, cf[:, 10], out=vs)  # errors on arrival / E (ge + v, as the scalar env)
        np.add(hs, cf[:, 10], out=hs)
        dyn = np.empty((18, cf.shape[0]), f32)  # planes 10-17 (rows 0-9 unused)
        self._fill_dynamic(dyn, np.take(self._dyn_z, node, axis=1), vs, hs)
        cf[:, 10:18] = dyn[10:].T
        # stations to go (planes 21-23): the scalar env's to_go_counts on gathered thresholds
        fewest, best, best_r = np.zeros(N, np.int64), np.full(N, np.inf, f32), np.full(N, np.inf, f32)
        if self.to_go_features:
            fewest, best, best_r = self._to_go_fill(cf, node, cm, r, pool, dense)
        if self._clip_f.any():
            clip = np.repeat(self._clip_f[pool], K) if dense else self._clip_f[pool[r]]
            cf[clip] = np.clip(cf[clip], -OBS_BOUND, OBS_BOUND)
        if self._relaxed and r.size:
            # rank each slot's feasible legs (r is sorted: the slots stay grouped, and the sort
            # is stable on the row order, closest to B first), then keep the first K per slot
            o = np.lexsort((*relaxed_keys(cf.T, self.failures), r))
            cf, tgt = cf[o], tgt[o]
            cand[pos] = tgt  # `candidates` is a view of cand: it now lists them in this order
            top = pos < NK
            cf, pos = cf[top], pos[top]
        if dense:
            cfeat = cf.reshape(N, K, F)
        else:
            cfeat = np.zeros((N, K, F), f32)
            cfeat.reshape(NK, F)[pos] = cf
        ve32 = ve32[:, None]
        he32 = he32[:, None]
        obs: dict[str, np.ndarray] = {}
        if self.observation_mode == "full":
            obs["nodes"] = self._nodes(ve32, he32, (fewest, best, best_r) if self.to_go_features else None)
            obs["visited"] = self._visited.view(np.int8).copy()
        obs["position"] = np.take(self._pos01.reshape(-1, 3), fi, axis=0)
        err = np.empty((N, 2), f32)
        err[:, 0] = ve
        err[:, 1] = he
        obs["errors"] = err
        obs["candidates"] = candidates
        obs["candidate_mask"] = cmask
        obs["candidate_features"] = cfeat
        obs["global"] = self._global(n_feas, ve, he)
        return {key: obs[key] for key in self._obs_keys}

    def _to_go_fill(self, cf, node, cm, r, pool, dense) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Planes 21-29 of the candidate rows ``cf`` (``node``: their flat node indices);
        returns, per slot, the fewest stations to go over its candidates (0 without any),
        the least relaxed length among the candidates with that many (inf without any) and
        the least robust length (failures on; inf without any)."""
        N, K = self.num_envs, self.max_candidates
        NK = N * K
        e = np.maximum(cf[:, 14], cf[:, 15])
        prev = np.repeat(self._cur, K) if dense else self._cur[r]  # the leg's source, per candidate row
        n_go, dead = to_go_counts(gather_to_go(*self._to_go, prev, node), e)
        est = self._len_t[node, length_bins(e, self._len_inv[node])]
        big = TO_GO_LEVELS + 1
        inf = np.float32(np.inf)
        if dense:
            real = cm[:NK].reshape(N, K) > 0
            fewest = np.where(real, n_go.reshape(N, K), big).min(axis=1)
            few, scale = np.repeat(fewest, K), np.repeat(self._to_go_scale[pool], K)
            est += cf[:, 3] * np.repeat(self._l_over_ab[pool], K)
            best = np.where(real & (n_go.reshape(N, K) == fewest[:, None]), est.reshape(N, K), inf).min(axis=1)
            bst = np.repeat(best, K)
        else:
            fewest = np.full(N, big, np.int64)
            np.minimum.at(fewest, r, n_go)
            few, scale = fewest[r], self._to_go_scale[pool[r]]
            est += cf[:, 3] * self._l_over_ab[pool[r]]
            best = np.full(N, inf, np.float32)
            np.minimum.at(best, r, np.where(n_go == few, est, inf))
            bst = best[r]
        planes = np.empty((F, cf.shape[0]), np.float32)
        _to_go_planes(planes, n_go, dead, few, scale)
        _length_planes(planes, est, bst)
        if dense:
            planes[25][cm[:NK] == 0] = 0.0  # the empty slots: zeros, as the scalar env pads
        _safe_planes(planes, *to_go_counts(gather_to_go(*self._safe_to_go, prev, node), e), scale)
        best_r = np.full(N, inf, np.float32)
        if self.failures:
            est_r = self._robust_at(node, e, dead)
            if dense:
                est_r += cf[:, 3] * np.repeat(self._l_over_ab[pool], K)
                best_r = np.where(cm[:NK].reshape(N, K) > 0, est_r.reshape(N, K), inf).min(axis=1)
                _length_planes(planes, est_r, np.repeat(best_r, K), 28)
                planes[29][cm[:NK] == 0] = 0.0
            else:
                est_r += cf[:, 3] * self._l_over_ab[pool[r]]
                np.minimum.at(best_r, r, est_r)
                _length_planes(planes, est_r, best_r[r], 28)
        else:
            planes[28:30] = 0.0
        cf[:, 21:30] = planes[21:30].T
        fewest = np.where(fewest == big, 0, fewest)
        return fewest, best, best_r

    def _fill_dynamic(self, out, d, arr_v, arr_h) -> None:
        """Feature planes 10-17 (``out[k]``) from the arrival errors / E; ``d[k]`` are the
        planes 0-7 and 10 of ``_Static.dyn`` for the same nodes (the scalar env's
        arithmetic; its planes 8-9, cap / E, are the same at every node: ``_cap32``)."""
        np.multiply(arr_v, d[0], out=out[10])
        np.multiply(arr_h, d[1], out=out[11])
        np.subtract(d[2], arr_v, out=out[12])
        np.subtract(d[3], arr_h, out=out[13])
        np.multiply(arr_v, d[4], out=out[14])
        np.multiply(arr_h, d[5], out=out[15])
        np.maximum(out[14], out[15], out=out[16])
        np.subtract(d[8], out[16], out=out[16])
        np.minimum(arr_v, self._cap32, out=arr_v)
        arr_v *= d[6]
        np.minimum(arr_h, self._cap32, out=arr_h)
        arr_h *= d[7]
        np.add(arr_v, arr_h, out=out[17])

    def _nodes(self, ve32, he32, to_go) -> np.ndarray:
        """Full mode: (N, n, F) features of every node (a view of a feature-major buffer,
        as the scalar env's Fortran-ordered ``nodes``); ``to_go``: ``None`` without the to-go
        planes, else per slot the fewest stations to go over its candidates (0 without any)
        and the least relaxed length among those candidates (``_to_go_fill``)."""
        N, n = self.num_envs, self.n
        pool, cur = self._pool, self._cur
        blk = (self._base[:, None] + np.arange(n)[None, :])  # (N, n) flat node indices
        out = np.take(self._static, blk, axis=1)  # (F, N, n)
        fi = self._base + cur
        np.subtract(np.take(self._xyz_s, blk, axis=1), self._xyz_s[:, fi][:, :, None], out=out[0:3])
        # (N, n) distances from each slot's node, as Instance.distances (xyz[i] - xyz[j])
        diff = (self._xyz[pool, cur][:, None, :] - self._xyz[pool]).reshape(-1, 3)
        dm = np.sqrt(np.einsum("ij,ij->i", diff, diff)).reshape(N, n)
        ds = (dm / self.L).astype(np.float32)
        out[3] = ds
        np.add(ds, self._dist_b_s[pool], out=out[18])
        out[18] -= self._dist_b_s[pool, cur][:, None]
        out[20, self._rows, cur] = 1.0
        out[9] = self._mask
        ge = ((self._delta * dm) / self.E).astype(np.float32)
        self._fill_dynamic(out, np.take(self._dyn_z, blk, axis=1), ge + ve32, ge + he32)
        out[19] = self._visited
        if to_go is not None:
            self._to_go_nodes(out, blk, *to_go)
        if self._clip_f.any():
            clip = self._clip_f[pool]
            out[:, clip] = np.clip(out[:, clip], -OBS_BOUND, OBS_BOUND)
        return out.transpose(1, 2, 0)

    def _robust_at(self, node: np.ndarray, e: np.ndarray, dead: np.ndarray) -> np.ndarray:
        """float32 robust completions / |AB| after the flat nodes ``node`` leaving ``e`` (errors
        / E), proven dead ends ``inf`` (the scalar env's ``_Static.robust_est`` arithmetic,
        before the leg's own length is added)."""
        rb = length_bins(e, self._rob_inv[node], ROBUST_GRID)
        est = _robust_completion(self._rob_f[node, rb], self._rob_s[node, rb], self._rob_pr[node])
        est[dead] = np.inf
        return est

    def _to_go_nodes(self, out, blk, fewest, best, best_r) -> None:
        """Full mode: planes 21-29 of every node (``out`` (F, N, n), ``blk`` flat node indices)."""
        N, n = blk.shape
        pool = self._pool
        flat = blk.reshape(-1)
        e32 = np.maximum(out[14], out[15]).reshape(-1)
        prev = np.repeat(self._cur, n)
        n_go, dead = to_go_counts(gather_to_go(*self._to_go, prev, flat), e32)
        est = self._len_t[flat, length_bins(e32, self._len_inv[flat])]
        est += out[3].reshape(-1) * np.repeat(self._l_over_ab[pool], n)
        planes = np.empty((F, n_go.size), np.float32)
        scale = np.repeat(self._to_go_scale[pool], n)
        _to_go_planes(planes, n_go, dead, np.repeat(fewest, n), scale)
        _length_planes(planes, est, np.repeat(best, n))
        _safe_planes(planes, *to_go_counts(gather_to_go(*self._safe_to_go, prev, flat), e32), scale)
        if self.failures:
            est_r = self._robust_at(flat, e32, dead)
            est_r += out[3].reshape(-1) * np.repeat(self._l_over_ab[pool], n)
            _length_planes(planes, est_r, np.repeat(best_r, n), 28)
        else:
            planes[28:30] = 0.0
        out[21:30] = planes[21:30].reshape(9, N, n)

    def _global(self, n_feas, ve, he) -> np.ndarray:
        """(N, G) float32: the scalar env's float64 values, cast once (a feature-major
        float64 buffer, so each feature is one contiguous vector operation; the constant
        features are filled once)."""
        N, K = self.num_envs, self.max_candidates
        pool = self._pool
        fi = self._base + self._cur
        g = self._gbuf
        if g is None:
            g = self._gbuf = np.empty((G, N))
            g[15] = self.p if self.failures else 1.0
            g[16] = self.cap_over_e
            self._lims6 = np.array(self.lims_e)[[0, 1, 2, 3, 4, 4], None]
        g[0] = ve
        g[1] = he
        np.take(self._dist_b_s64, fi, out=g[2])
        np.take(self._b_reach64, fi, out=g[3])
        g[3] -= np.maximum(ve, he)
        np.divide(self._steps, self.max_steps, out=g[4])
        if self.P == 1:
            np.divide(self._count, self._legs_needed[0], out=g[5])
            np.divide(self._length, self._ab[0], out=g[6])
        else:
            np.divide(self._count, self._legs_needed[pool], out=g[5])
            np.divide(self._length, self._ab[pool], out=g[6])
        np.minimum(n_feas, K, out=g[7])
        g[7] /= K
        np.greater(n_feas, K, out=g[8])
        # (alpha1 - v, alpha2 - h, beta1 - v, beta2 - h, theta - v, theta - h)
        np.subtract(self._lims6, g[[0, 1, 0, 1, 0, 1]], out=g[9:15])
        g[17] = self._last_failed
        out = np.empty((N, G), np.float32)
        out[...] = g.T
        if self._clip_g.any():
            clip = self._clip_g[pool]
            out[clip] = np.clip(out[clip], -OBS_BOUND, OBS_BOUND)
        return out

    # -- infos ------------------------------------------------------------------------------
    def _info(self, idx: np.ndarray) -> dict[str, Any]:
        N = self.num_envs
        sel = np.zeros(N, bool)
        sel[idx] = True
        info: dict[str, Any] = {}

        def put(key, arr):
            info[key] = arr
            info["_" + key] = sel.copy()

        if self.full_info:
            if idx.size == N:
                route = np.fromiter((x.copy() for x in self._routes), dtype=object, count=N)
                failed = np.fromiter((x.copy() for x in self._failed_ids), dtype=object, count=N)
                errors = np.fromiter(zip(self._v.tolist(), self._h.tolist()), dtype=object, count=N)
            else:
                route = np.full(N, None, dtype=object)
                failed = np.full(N, None, dtype=object)
                errors = np.full(N, None, dtype=object)
                for e in idx.tolist():
                    route[e] = self._routes[e].copy()
                    failed[e] = self._failed_ids[e].copy()
                    errors[e] = (float(self._v[e]), float(self._h[e]))
            put("route", route)
        length = np.where(sel, self._length, 0.0)
        put("length", length)
        put("count", np.where(sel, self._count, 0))
        if self.full_info:
            put("errors", errors)
            put("failed", failed)
        put("is_success", self._success & sel)
        reason = np.full(N, None, dtype=object)
        if idx.size == N:
            reason[:] = ""
            ended = np.flatnonzero(self._reason)
            reason[ended] = REASONS[self._reason[ended]]
        else:
            reason[idx] = REASONS[self._reason[idx]]
        put("reason", reason)
        mask = self.action_masks()
        if idx.size < N:
            mask[~sel] = False
        put("action_mask", mask)
        put("candidates_truncated", self._cand_trunc & sel)
        return info

    def close_extras(self, **kwargs: Any) -> None:
        self._proto.close()
