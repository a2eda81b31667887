"""The env core: N episodes of ``UAVGBS-v1`` as one batched numpy state, the one
implementation of the transition, the action mask, failures, rewards and episode ends
(and, through :class:`~uavgbs_env.observe.Observer`, of the observation).

:class:`~uavgbs_env.vector_env.UAVGBSVectorEnv` is this core with Gymnasium's vector API;
:class:`~uavgbs_env.env.UAVGBSEnv` is a view of it at N = 1.

- each node's flyable legs come from :mod:`uavgbs_env.leggraph`, padded to the largest
  out-degree D and listed closest to B first, so the feasibility of every next node of
  every episode is one (N, D) comparison (:func:`rules.leg_ok_gathered` on the targets'
  limits gathered once per instance) and the candidate list is "the first K feasible slots";
- what depends only on a leg (the candidate features other than the error-dependent
  ones) is a per-leg float32 table built once per instance, so a candidate's features are
  one row gather plus float32 arithmetic on the errors; the (N, n) action mask is a
  scatter of the feasible legs into a reused buffer (O(N D) per step, not O(N n));
- corrections go through :meth:`Rules.correct_batch`, failures through
  :meth:`Rules.draw_failure` with uniforms from per-slot generators (seeded as Gymnasium
  seeds sub-environments), drawn ahead in blocks of the same stream, or from the
  ``failure_draws`` a reset gave the slot (common random numbers).

With a generator each slot has its own instance stream; all instances then have the
same node count, and the padded tables are widened when a new instance has a larger
out-degree. Nothing is ``n x n``.
"""

from __future__ import annotations

import sys

import numpy as np

from . import kernels
from .errors import ArgumentError
from .features import DRAW_BLOCK, FEATURE_NAMES, GLOBAL_NAMES, EnvConfig, _Draws, _Static
from .flight import fly, start_from
from .generator import sample_reachable
from .leggraph import LENGTH_GRID, ROBUST_GRID, TO_GO_LEVELS, leg_graph
from .observe import Observer
from .rules import H_AXIS, V_AXIS, StackedRules, leg_ok_gathered

F = len(FEATURE_NAMES)
REASONS = np.array(["", "success", "dead_end", "", "max_steps", "", "", "", "invalid_action"], dtype=object)
R_NONE, R_SUCCESS, R_DEAD, R_MAXSTEPS, R_INVALID = 0, 1, 2, 4, 8


def _pool_free(pool: tuple) -> bool:
    """Whether nothing but the pool holds an observation pool's buffer (a view made from it) or its cached
    views (the observations handed out)."""
    cached = 0  # each cached view holds the buffer once
    for hit in pool[3]:
        for views in hit or ():
            for a in views or ():
                if sys.getrefcount(a) > 3:  # the cache's tuple, ``a`` and the call's argument
                    return False
                cached += 1
    return sys.getrefcount(pool[0][0]) == pool[2] + cached


class EnvCore(Observer):
    """``num_envs`` episodes in one batched state (see the module docstring), built from the
    validated arguments ``cfg`` (:func:`uavgbs_env.features.configure`)."""

    _prev: np.ndarray

    def _setup(self, cfg: EnvConfig, num_envs: int, full_info: bool, compiled: bool | None = None) -> None:
        """``compiled``: run the candidate kernel compiled (:mod:`uavgbs_env.kernels`; None:
        when numba is installed and ``UAVGBS_NUMBA`` is not 0) or in numpy (False)."""
        if compiled and not kernels.AVAILABLE:
            raise ArgumentError("compiled=True needs numba (pip install 'uavgbs[fast]')")
        self._compiled = kernels.ENABLED if compiled is None else bool(compiled)
        N = self.num_envs = int(num_envs)
        self.full_info = bool(full_info)
        self.weights = cfg.weights
        self.failures = cfg.failures
        self.invalid_action = cfg.invalid_action
        self.observation_mode = cfg.observation_mode
        self.max_candidates = cfg.max_candidates
        self.to_go_features = cfg.to_go_features
        self.candidate_order = cfg.candidate_order
        self._relaxed = self.candidate_order == "relaxed"
        self.max_steps = cfg.max_steps
        self.generator_config = cfg.generator_config
        self._params = cfg.params
        self.mask_in_observation = cfg.mask_in_observation
        self._obs_plain = cfg.observation_mode == "compact" and not cfg.mask_in_observation  # nothing to add
        self.reliability_feature = cfg.reliability_feature
        self._nf = F + cfg.reliability_feature  # feature columns (fail_prob last, Observer reads _nf)
        # a spaces.Dict at run time; gymnasium types Dict as Space[dict[str, Space]], so no isinstance narrowing
        self._obs_keys = tuple(cfg.observation_space.spaces)
        s0 = _Static(cfg.first)
        self.n = s0.n
        self.E, self.L = s0.E, s0.L
        self._delta = s0.rules.delta
        self._params_cap = s0.rules.cap
        self.lims_e = np.array(s0.lims_e)
        self.p, self.cap_over_e = s0.p, s0.cap_over_e
        self.start, self.dest = s0.start, s0.dest
        self.P = N if self.generator_config is not None else 1
        self._alloc_pool(leg_graph(s0.inst).max_degree)
        for k in range(self.P):
            self._set_entry(k, s0)
        self._draws = _Draws(N)
        self._rows = np.arange(N)
        self._gbuf = None
        self._pending = None  # the compiled step's observation, not yet read
        self._obs_k = self._obs_steps = 0  # the next step of the observation pool (_obs_buffers), its size
        self._opools: list[tuple] = []
        self._init_state()

    def _set_max_steps(self, max_steps: int) -> None:
        """The truncation, the failure penalty that depends on it and the kernels' settings."""
        self.max_steps = int(max_steps)
        w = self.weights
        self.failure_penalty = float(w.station * self.max_steps + 1) if w.failure is None else float(w.failure)
        self._kcfg[:] = [self._relaxed, self.failures, self.to_go_features, TO_GO_LEVELS, LENGTH_GRID, ROBUST_GRID,
                         self.dest, self.max_steps, V_AXIS, H_AXIS]
        self._kcfgf[:] = [self._params_cap, w.station, w.shaping, w.success, self.failure_penalty,
                          w.failure_per_step_left]

    # -- per-instance tables ------------------------------------------------------------
    def _alloc_pool(self, D: int) -> None:
        P, n, N, f32 = self.P, self.n, self.num_envs, np.float32
        self.D = D = max(int(D), 1)
        R, rows, L1 = P * n, P * n + 1, TO_GO_LEVELS + 1  # rows: one more (zero / inf) row for the empty slots
        # the compiled kernels' tables, in one buffer (kernels.arena); per flat node row, D legs: targets
        # (padded -1 / with A, always visited), metres, (growth (inf pad), lim_v, lim_h) of the targets
        # (tolerance in, -inf pad: one gather for a slot's feasibility); per leg, every candidate feature
        # that does not depend on the errors (float32, growth / E in the place of feature 10: a candidate's
        # row is one gather; the last row zeros). Node-major per flat node (a leg reads one cache line):
        # the planes of _Static.dyn the error-dependent features need (0-8), E / grid step of the relaxed
        # (9) and robust (10) lengths, the robust mixing p (11); the stations-to-go tables (_Static.to_go_e:
        # best / E, second / E, plain then safe; via in the instance's numbering), the relaxed lengths to
        # B / |AB| and (failures on) the robust ones after failure / success; the extra row (empty slots):
        # inf, via -1, lengths 0 (zeros as features). Per instance: L / |AB|, 1 / legs needed, the clip
        # flag, cap / E (float32), legs needed, |AB|, the global clip flag (float64), the penalty per metre.
        # Per flat node, float64: the global features', the reward's, StackedRules' corr_axis, problem,
        # p_success, risky. Per slot: its instance and first row.
        self._tarena, views = kernels.arena(kernels.TABLES, {
            "_T": ((R, D), -1), "_TV": ((R, D), 0), "_Dm": ((R, D), 0), "_GL": ((R, 3, D), -np.inf),
            "_LF": ((R * D + 1, self._nf), 0), "_nodef": ((rows, 12), 0), "_thr": ((rows, L1, 4), np.inf),
            "_via": ((rows, L1, 2), -1), "_len_t": ((rows, LENGTH_GRID), 0),
            "_rob": ((rows if self.failures else 1, ROBUST_GRID, 2), 0), "_pool32": ((4, P), 0),
            "_pool64": ((3, P), 0), "_length_w": ((P,), 0), "_node64": ((8, R), 0), "_gconst": ((9,), 0),
            "_base": ((N,), 0), "_pool": ((N,), 0), "_pos01": ((R, 3), 0), "_ids": ((P, n), 0),
            "_kcfg": ((10,), 0), "_kcfgf": ((6,), 0)})  # the kernels' settings (_set_max_steps)
        self.__dict__.update(views)
        self._set_max_steps(self.max_steps)
        self._pool[:] = np.arange(N) if P > 1 else 0
        self._base[:] = self._pool * n
        self._gconst[:] = [*np.array(self.lims_e)[[0, 1, 2, 3, 4, 4]], self.p if self.failures else 1.0,
                           self.cap_over_e, self.E]
        self._Gr = self._GL[:, 0]
        self._dyn_z = self._nodef[:, :9].T
        self._len_inv, self._rob_inv, self._rob_pr = self._nodef[:, 9], self._nodef[:, 10], self._nodef[:, 11]
        self._to_go = (self._thr[..., 0], self._via[..., 0], self._thr[..., 1])
        self._safe_to_go = (self._thr[..., 2], self._via[..., 1], self._thr[..., 3])
        self._rob_f, self._rob_s = self._rob[..., 0], self._rob[..., 1]
        self._l_over_ab, self._to_go_scale = self._pool32[0], self._pool32[1]
        self._dist_b_s64, self._b_reach64, self._dist_b_f = self._node64[0], self._node64[1], self._node64[2]
        self._legs_needed, self._ab = self._pool64[0], self._pool64[1]
        self._is_station_f = np.zeros(R, bool)
        self._xyz_s = np.zeros((3, R), f32)  # feature-major, flat node index
        self._xyz = np.zeros((P, n, 3))                      # metres (full mode's distance rows)
        self._dist_b_s = np.zeros((P, n), f32)
        self._static = np.zeros((self._nf, R), f32)
        self._clip_f = np.zeros(P, bool)
        self._clip_g = np.zeros(P, bool)
        self._statics: list[_Static | None] = [None] * P
        self._rules: StackedRules | None = None

    def _widen(self, D: int) -> None:
        statics = list(self._statics)
        self._alloc_pool(D)
        for k, s in enumerate(statics):
            if s is not None:
                self._set_entry(k, s)
        if hasattr(self, "_sarena"):  # the per-slot feasibility and last targets, in the wider rows
            self._alloc_state(keep=True)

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
        ds = np.where(real, (Dm / s.L).astype(np.float32), 0)  # distance / L, growth / E
        ge = np.where(real, (np.where(real, Gr, 0.0) / s.E).astype(np.float32), 0)
        Tc = np.where(real, T, s.start)
        r = s.rules
        ok = real & r.target[Tc]
        self._GL[rows, 1] = np.where(ok, r.lim_v[Tc], -np.inf)
        self._GL[rows, 2] = np.where(ok, r.lim_h[Tc], -np.inf)
        self._TV[rows] = Tc
        # the scalar env's float32 arithmetic (``_candidate_features``), per leg
        static, cand_static = s.static_planes(self.reliability_feature, self.failures)
        lf = self._LF[:-1].reshape(self.P, n, self.D, self._nf)[k]
        lf[...] = cand_static.T[Tc]
        for a in range(3):
            np.subtract(s.xyz_s[a][Tc], s.xyz_s[a][:, None], out=lf[:, :, a])
        lf[:, :, 3] = ds
        det = np.add(ds, s.dist_b_s[Tc])
        det -= s.dist_b_s[:, None]
        lf[:, :, 18] = det
        lf[:, :, 10] = ge
        self._dyn_z[:, rows] = s.dyn[[0, 1, 2, 3, 4, 5, 6, 7, 10]]
        # cap / E is the same for every node: a float32 scalar in the minimum (exact)
        assert np.all(s.dyn[8:10] == s.dyn[8, 0])
        self._pool32[3, k] = s.dyn[8, 0] if n else np.float32(0.0)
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
        self._node64[3, rows] = s.is_station
        self._dist_b_f[rows] = s.dist_b
        self._xyz[k] = s.inst.xyz
        self._xyz_s[:, rows], self._dist_b_s[k] = s.xyz_s, s.dist_b_s
        self._static[:, rows] = static
        self._pos01[rows] = s.pos01
        self._node64[4:8, rows] = r.corr_axis, r.problem, r.p_success, r.risky
        self._ids[k] = s.ids
        self._ab[k], self._legs_needed[k] = s.ab, s.legs_needed
        w = self.weights.length
        self._length_w[k] = self.weights.station / s.length_bound if w is None else float(w)
        self._clip_f[k], self._clip_g[k] = s.clip_features, s.clip_global
        self._pool64[2, k] = s.clip_global
        self._pool32[2, k] = s.clip_features
        self._statics[k] = s
        if self._rules is None:
            full = [x for x in self._statics if x is not None]
            if len(full) == len(self._statics):
                self._rules = StackedRules([x.rules for x in full])
        else:
            self._rules.set_block(k, s.rules)
        # some correction can fail (then a uniform is drawn at each such station; monotone)
        self._any_risky = getattr(self, "_any_risky", False) or bool(s.rules.risky.any())

    @property
    def instance(self):
        """The instance of slot 0 (all slots' when not in generator mode)."""
        s = self._statics[int(self._pool[0])]
        assert s is not None  # every pooled slot has its entry
        return s.inst

    def instances(self) -> list:
        return [s.inst for s in (self._statics[k] for k in self._pool.tolist()) if s is not None]  # all there

    # -- state ----------------------------------------------------------------------------
    def _alloc_state(self, keep: bool = False) -> None:
        """The per-slot state (and the compiled kernels' outputs) in one buffer (kernels.arena);
        ``keep``: copy the state over (a row keeps its columns, padding is appended: ``_widen``)."""
        N, n, D, K = self.num_envs, self.n, self.D, self.max_candidates
        old = {name: getattr(self, name) for name, _, _ in kernels.STATE} if keep else {}
        self._sarena, views = kernels.arena(kernels.STATE, {
            "_cur": ((N,), self.start), "_v": ((N,), 0), "_h": ((N,), 0), "_length": ((N,), 0),
            "_count": ((N,), 0), "_steps": ((N,), 0), "_last_failed": ((N,), 0), "_visited": ((N, n), 0),
            "_feas": ((N, D), 0), "_mask": ((N, n), 0),
            "_prev": ((N, D), -1),  # the compiled kernel's mask_pos: last feasible targets
            "_done": ((N,), 0), "_success": ((N,), 0), "_reason": ((N,), 0), "_last_invalid": ((N,), -1),
            "_dbuf": ((N, DRAW_BLOCK), 0), "_dptr": ((N,), DRAW_BLOCK),  # the _Draws' blocks
            "_crn": ((N, n), 0), "_crn_on": ((N,), 0),  # reset(options={"failure_draws": u}) per slot
            "_need": ((N,), 0),  # the compiled step's slots whose draw buffer is empty
            # the step's outputs: rewards, terminated, truncated; per moving slot the failure flag and the id
            "_rew": ((N,), 0), "_term": ((N,), 0), "_trunc": ((N,), 0), "_fl": ((N,), 0), "_mid": ((N,), 0),
            # the observation's: candidates_truncated, 1 + |x| of planes 25 and 29, the to-go summaries
            "_cand_trunc": ((N,), 0), "_lg": ((N, K, 2), 0), "_outi": ((2, N), 0), "_outf": ((2, N), 0),
            # observe()'s scratch: the feasible legs' rows, lengths, (target, to go, order, two keys), key bits
            "_krows": ((D, self._nf), 0), "_kest": ((2, D), 0), "_kint": ((5, D), 0), "_kbits": ((4,), 0)})
        for name, v in views.items():
            if name in old:
                v[tuple(slice(0, x) for x in old[name].shape)] = old[name]
        self.__dict__.update(views)
        self._draws.buf, self._draws.ptr = self._dbuf, self._dptr
        self._kargs = (*self._sarena, *self._tarena)  # the kernels' arguments (_widen calls this after _alloc_pool)

    def _init_state(self) -> None:
        N = self.num_envs
        self._alloc_state()
        self._routes: list[list[int]] = [[] for _ in range(N)]  # node ids, as the scalar env's info
        self._failed_ids: list[list[int]] = [[] for _ in range(N)]
        self._start_routes: list[list[int]] = [[self.start] for _ in range(N)]
        self._mask_pos, self._autoreset = np.zeros(0, np.int64), np.zeros(N, bool)
        self._reset_slots(np.arange(N), draw=False)  # as the scalar env: instances are drawn at reset
        self._observe()  # the mask (action_masks() before the first reset)

    def _reset_slots(self, idx: np.ndarray, draw: bool = True, feasible: bool = True) -> None:
        self._pending = None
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
        self._crn_on[idx] = False
        self._last_invalid[idx] = -1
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
        if self._compiled:
            assert at_dest is None  # the compiled step updates its own feasibility
            kernels.feasible(idx, *self._kargs)
            return self._feas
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
            self._feas[...] = feas
        else:
            self._feas[idx] = feas
        return feas

    def _scatter_mask(self, r: np.ndarray, tgt: np.ndarray) -> None:
        """The raw (N, n) mask (feasible next nodes, finished rows included, as the scalar
        env's ``_mask``) from the feasible (slot, target) pairs: the previous step's entries
        are cleared, so the work is O(feasible legs), not O(N n)."""
        flat = self._mask.reshape(-1)
        flat[self._mask_pos] = False
        pos = r * self.n + tgt
        flat[pos] = True
        self._mask_pos = pos

    def set_failure_draws(self, idx: np.ndarray, u) -> None:
        """The (just reset) slots ``idx`` draw their failures from ``u`` (one uniform on
        [0, 1) per node and slot: (len(idx), n), or (n,) for all of them) this episode."""
        if not self.failures:
            raise ArgumentError("reset(options={'failure_draws': u}) needs failures=True")
        u = np.asarray(u, dtype=float)
        n = self.n
        if u.shape == (n,):
            u = np.broadcast_to(u, (idx.size, n))
        if u.shape != (idx.size, n) or not np.all((u >= 0.0) & (u < 1.0)):
            want = f"({n},)" if idx.size == 1 else f"({idx.size}, {n}) (or ({n},))"
            raise ArgumentError(f"reset(options={{'failure_draws': u}}): u must be {want} uniforms in [0, 1), "
                                "one per node")
        self._crn[idx] = u
        self._crn_on[idx] = True

    def _start_from(self, e: int, route: list[int], branch: bool, label: str = "") -> None:
        """Slot ``e`` (just reset) at :func:`uavgbs_env.flight.start_from` of ``route`` (flown
        from A, nothing failed); the branch is drawn from the slot's generator. The caller
        updates the feasibility."""
        s = self._statics[int(self._pool[e])]
        assert s is not None  # every pooled slot has its entry
        rng = self._draws.generator(e) if branch else None
        try:
            state = start_from(s.rules, route, rng, self.max_candidates, self.max_steps)
        except ValueError as err:
            raise ArgumentError(f"{label or f'start_routes[{e}]'}: {err}") from None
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

    # -- transition ---------------------------------------------------------------------------
    def _advance(self, act: np.ndarray, j: np.ndarray, reset_idx: np.ndarray | None = None):
        """One step of the slots ``act`` to the nodes ``j`` (in range, their episodes live);
        the slots ``reset_idx`` are reset in the same pass (autoreset). Returns (N,) rewards,
        terminations and truncations (zeros elsewhere): the core's buffers, which the next step
        overwrites."""
        if self._compiled:
            return self._advance_compiled(act, j, reset_idx)
        rewards, term, trunc = self._rew, self._term, self._trunc
        rewards[:] = 0.0
        term[:] = False
        trunc[:] = False
        valid = self._mask[act, j]
        if not valid.all():
            bad = np.flatnonzero(~valid)
            if self.invalid_action == "raise":
                raise ArgumentError(self._why_invalid(int(act[bad[0]]), int(j[bad[0]])))
            inv = act[bad]
            self._steps[inv] += 1
            self._done[inv] = True
            self._reason[inv] = R_INVALID
            self._last_invalid[inv] = j[bad]
            rewards[inv] = -self._failure_cost(self._steps[inv])
            term[inv] = True
        mv, jm = (act, j) if valid.all() else (act[valid], j[valid])
        moved = self._move(mv, jm) if mv.size else None
        if reset_idx is not None and reset_idx.size:
            self._reset_slots(reset_idx, feasible=False)
        # one feasibility update for every slot (moved, reset, or unchanged after an invalid
        # action: the same state, so the same feasibility)
        feas = self._update_feasible(self._rows, self._cur == self.dest)
        if moved is not None:
            e, r, at_b = moved
            self._finish(e, r, at_b, feas, rewards, term, trunc)
        return rewards, term, trunc

    def _obs_buffers(self) -> tuple:
        """``(k, arrays, squeezed)``: step k of a pool of observation arrays (kernels.OBS) allocated at once (six
        allocations a step were ~3 us of a ~35 us single-env step), never written again while handed out: a
        used-up pool (of the last two) is taken again, hot in the cache (the kernels write every entry of a
        step), only once nothing else holds any of its arrays (its buffer's reference count is the pool's own
        and its cached views'). A step's views (and, at N = 1, the slot's: ``squeezed``, else None) are made
        once per pool, on first use (twelve views a step were ~2.5 us of a single-env step)."""
        k, N, K = self._obs_k, self.num_envs, self.max_candidates
        if k == self._obs_steps:  # S: the steps in 4 MB (at most 256; 1 at N = 1024); 64 KB measured slower
            pool = next((p for p in self._opools[::-1] if _pool_free(p)), None)
            if pool is None:
                S = self._obs_steps = int(np.clip(2 ** 22 // (N * (K * (9 + 4 * self._nf) + 92)), 1, 256))
                arena, views = kernels.arena(kernels.OBS, {
                    "cand": ((S, N, K), 0), "cm": ((S, N, K), 0), "cf": ((S, N, K, self._nf), 0),
                    "glob": ((S, N, len(GLOBAL_NAMES)), 0), "pos": ((S, N, 3), 0), "err": ((S, N, 2), 0)})
                pool = (arena, tuple(views.values()), sys.getrefcount(arena[0]), [None] * S)
            self._opools = [p for p in self._opools if p is not pool][-1:] + [pool]
            self._oarena, self._opool, self._ocache, k = pool[0], pool[1], pool[3], 0
        self._obs_k = k + 1
        hit = self._ocache[k]
        if hit is None:
            out = tuple(a[k] for a in self._opool)
            hit = self._ocache[k] = (out, tuple(a[0] for a in out) if N == 1 else None)
        return k, hit[0], hit[1]

    def _advance_compiled(self, act, j, reset_idx):
        """:meth:`_advance` in :func:`uavgbs_env.kernels.step` (the slots reset here are not
        the ones that move, so they are reset first); its observation waits in ``_pending``."""
        if self.invalid_action == "raise":
            bad = np.flatnonzero(~self._mask[act, j])
            if bad.size:
                raise ArgumentError(self._why_invalid(int(act[bad[0]]), int(j[bad[0]])))
        if reset_idx is not None and reset_idx.size:
            self._reset_slots(reset_idx, feasible=False)
        k, out, out0 = self._obs_buffers()
        while (rc := kernels.step(act, j, *self._kargs, *self._oarena, k)) < 0:
            for e in np.flatnonzero(self._need).tolist():  # a failure to draw from an empty buffer
                self._draws.refill(e)
            self._need[:] = False
        self._pending = (out, out0)
        if act.size == 1:  # the scalar env's step: _move_infos without arrays
            x = self._mid.item(0)
            if x >= 0:
                if self.full_info:
                    self._routes[act.item(0)].append(x)
                if rc & 1:
                    self._failed_ids[act.item(0)].append(x)
        elif rc & 1 or self.full_info:  # some moved slot failed a correction (1); -1 ids: invalid actions (2)
            mid, fl = self._mid[:act.size], self._fl[:act.size]
            self._move_infos(act, mid, fl > 0 if rc & 1 else None)
        return self._rew, self._term, self._trunc

    def _why_invalid(self, e: int, j: int) -> str:
        """Why node ``j`` is not a valid action of slot ``e`` (the strict mode's message)."""
        s = self._statics[int(self._pool[e])]
        assert s is not None  # every pooled slot has its entry
        ids, cur = s.ids, int(self._cur[e])
        v, h = float(self._v[e]), float(self._h[e])
        where = f"invalid action {j} (node id {ids[j]}, kind {s.inst.kinds[j]}) from node id {ids[cur]}"
        if self.num_envs > 1:
            where += f" in env {e}"
        if j == s.start:
            why = "A cannot be flown to"
        elif j == cur:
            why = "it is the current node"
        elif self._visited[e, j]:
            why = "the station was already visited (rule 5)"
        else:
            bad = fly(s.rules, cur, j, v, h).violation
            why = ("arrival limit broken: " + bad.describe(int(ids[j]))) if bad else "not in the action mask"
        return f"{where}: {why}; use action_masks() to pick a valid node"

    def _move(self, e: np.ndarray, j: np.ndarray):
        """Fly the legs of the slots ``e`` to ``j``; returns ``(e, reward so far, at B)``
        (:meth:`_finish` completes the step once the feasibility is updated)."""
        rules, w, n = self._rules, self.weights, self.n
        assert rules is not None  # built once every slot has its entry
        pool = self._pool[e]
        fj = self._base[e] + j  # flat node index (StackedRules)
        failed = np.zeros(len(e), bool)
        if self.failures and self._any_risky:
            draw = rules.risky[fj]  # Rules.can_fail: a uniform is drawn only there
            if draw.any():
                ed, jd = e[draw], j[draw]
                crn = self._crn_on[ed]
                if crn.any():  # reset(options={"failure_draws": u}): the slot's own uniforms
                    u = np.empty(ed.size)
                    u[crn] = self._crn[ed[crn], jd[crn]]
                    if not crn.all():
                        u[~crn] = self._draws.take(ed[~crn])
                else:
                    u = self._draws.take(ed)
                failed[draw] = rules.draw_failure(fj[draw], u)
        row = self._base[e] + self._cur[e]
        col = (np.take(self._T, row, axis=0) == j[:, None]).argmax(axis=1)  # j's leg (feasible: it is there)
        g = np.take(self._GL.reshape(-1), row * (3 * self.D) + col)  # _GL[row, 0, col]
        d = np.take(self._Dm, row * self.D + col)
        va, ha = self._v[e] + g, self._h[e] + g  # rule 1 (as Rules.leg: v + growth)
        vo, ho = rules.correct_batch(fj, va, ha, failed)
        self._v[e], self._h[e] = vo, ho
        self._length[e] += d
        self._steps[e] += 1
        self._cur[e] = j
        self._visited.reshape(-1)[e * n + j] = True
        self._move_infos(e, self._ids[pool, j], failed)
        self._last_failed[e] = failed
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

    def _move_infos(self, e: np.ndarray, ids: np.ndarray, failed: np.ndarray | None) -> None:
        """The info's Python lists: an append per slot ``e`` that moved to the node id ``ids``
        (-1: it did not; the route only with full_info), ``failed``: its correction failed."""
        if self.full_info:
            routes = self._routes
            for k, x in zip(e.tolist(), ids.tolist()) if e.size != 1 else ((e.item(0), ids.item(0)),):
                if x >= 0:
                    routes[k].append(x)
        if failed is not None and failed.any():
            for k, x in zip(e[failed].tolist(), ids[failed].tolist()):
                self._failed_ids[k].append(x)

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
