"""``UAVGBSVectorEnv``: N episodes of ``UAVGBS-v1`` stepped at once.

``gym.make_vec("UAVGBS-v1", num_envs=N, vectorization_mode="vector_entry_point", **kwargs)``
takes the same keyword arguments as ``gym.make("UAVGBS-v1", ...)`` (and ``max_episode_steps``,
read as ``max_steps``) and returns, step for step, the observations, rewards, terminations,
truncations and infos of ``gym.make_vec(..., vectorization_mode="sync")`` (tested in lockstep):
it is the env core (:class:`uavgbs_env.core.EnvCore`) with Gymnasium's vector API, no Python
loop over the sub-environments in ``step``.

``autoreset_mode`` (an :class:`AutoresetMode` or its name or value): ``"next_step"`` (Gymnasium's default: the step after an episode ends
resets that slot and ignores its action), ``"same_step"`` (the slot is reset in the step
that ends it; ``info["final_obs"]`` (an object array of obs dicts) and ``info["final_info"]``
hold what that step returned for the ended slots, as ``SyncVectorEnv`` does) or ``"disabled"`` (reset the finished slots yourself with
``reset(options={"reset_mask": ...})``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .core import REASONS, EnvCore
from .errors import ArgumentError
from .features import configure, node_indices


def _seeds(seed, N: int) -> list[int | None]:
    if seed is None:
        return [None] * N
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
        return [int(seed) + i for i in range(N)]
    if isinstance(seed, (str, bytes, bool, np.bool_)) or not hasattr(seed, "__len__"):
        raise ArgumentError(f"seed={seed!r}: expected an int, None or a list of num_envs={N} ints")
    seeds = list(seed)
    if len(seeds) != N:
        raise ArgumentError(f"seed list of length {len(seeds)}, expected num_envs={N}")
    for s in seeds:
        if s is not None and (isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer))):
            raise ArgumentError(f"seed list entry {s!r}: expected an int or None")
    return [None if s is None else int(s) for s in seeds]


class UAVGBSVectorEnv(EnvCore, VectorEnv):
    """``num_envs`` episodes of :class:`~uavgbs_env.env.UAVGBSEnv` in one batched env (see the
    module docstring). Keyword arguments are :class:`UAVGBSEnv`'s (``render_mode`` excepted).

    ``action_masks()`` returns the (N, n) bool mask (rows of finished episodes all False,
    as the scalar env); ``call("action_masks")`` returns the same. Infos are Gymnasium
    vector infos (arrays plus ``_key`` masks) with the scalar env's keys; ``route``,
    ``failed`` and ``errors`` are object arrays of lists / tuples, as the sync vector env
    builds them (``full_info=False`` leaves those three and the ``reason`` text out, as the
    scalar env's ``full_info=False``: fixed-shape numeric arrays only, ``reason_code`` in place
    of the text). ``reset(options={"reset_mask": mask})`` resets only the
    masked slots, as ``SyncVectorEnv``; ``"failure_draws": u`` ((N, n) uniforms, or the
    rows of the reset slots) fixes their failures as the scalar env's option does.

    Exploring starts: ``reset(options={"reset_mask": mask, "start_routes": {slot: route}})``
    starts those (reset) slots after flying ``route`` (node indices, A first) through the
    flight model with every correction held; ``"branch": True`` then flies one more leg to
    a uniformly random candidate (among the first ``max_candidates``, never B) after which
    a move is left, drawn from the slot's generator (:meth:`start_route` says where each
    slot started). A route that breaks a rule, reaches B or leaves no move is refused.
    ``reset(options={"copy_from": {slot: source}})`` starts a (reset) slot where another
    slot's live episode is now, as of before this reset (node, errors, visited stations,
    length, stations, steps, route so far): the same state as ``start_routes`` with the
    source's route, without flying it again. The source must be a live episode of the same
    instance that has flown without a failed correction; the random stream is not copied.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, full_info: bool = True, render_mode: str | None = None,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 max_episode_steps: int | None = None, compiled: bool | None = None, **kwargs: Any) -> None:
        if render_mode is not None:
            raise ArgumentError("UAVGBSVectorEnv does not render; use gym.make_vec(..., vectorization_mode='sync')")
        if isinstance(num_envs, (bool, np.bool_)) or int(num_envs) != num_envs or num_envs < 1:
            raise ArgumentError(f"num_envs={num_envs!r} must be a positive integer")
        modes = {**{m.value: m for m in AutoresetMode}, **{m.name.lower(): m for m in AutoresetMode}}
        if isinstance(autoreset_mode, AutoresetMode):
            self.autoreset_mode = autoreset_mode
        elif autoreset_mode in modes:
            self.autoreset_mode = modes[autoreset_mode]
        else:
            raise ArgumentError(f"autoreset_mode={autoreset_mode!r}: expected one of {sorted(modes)}")
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        if max_episode_steps is not None:
            if kwargs.get("max_steps") not in (None, max_episode_steps):
                raise ArgumentError("give max_steps or max_episode_steps, not both")
            kwargs["max_steps"] = max_episode_steps
        cfg = configure(**kwargs)
        self._setup(cfg, int(num_envs), full_info, compiled)
        self.feature_names = cfg.feature_names
        self.render_mode = None
        self.single_observation_space = cfg.observation_space
        self.single_action_space = cfg.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        N = self.num_envs
        seeds = _seeds(seed, N)
        mask = np.ones(N, bool)
        options = dict(options or {})
        if "reset_mask" in options:
            mask = np.asarray(options.pop("reset_mask"))
            if mask.shape != (N,) or mask.dtype != np.bool_ or not mask.any():
                raise ArgumentError(f"options['reset_mask'] must be a bool array of shape ({N},) with a True value")
        starts = dict(options.pop("start_routes", None) or {})
        copies = {int(d): int(c) for d, c in dict(options.pop("copy_from", None) or {}).items()}
        branch = bool(options.pop("branch", False))
        draws = options.pop("failure_draws", None)
        if options:  # a typo must not pass silently
            raise ArgumentError(f"reset(options=...): unknown option(s) {sorted(map(str, options))}; "
                                "expected reset_mask, failure_draws, start_routes, copy_from, branch")
        snap = self._snapshot(copies, mask, starts)  # before the reset clears the sources
        idx = np.flatnonzero(mask)
        for e in idx:
            self._draws.seed(int(e), seeds[e])
        self._reset_slots(idx, feasible=False)
        if draws is not None:
            u = np.asarray(draws, dtype=float)
            self.set_failure_draws(idx, u[idx] if u.shape == (N, self.n) and idx.size < N else u)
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

    def call(self, name: str, *args: Any, **kwargs: Any):
        attr = getattr(self, name)
        return attr(*args, **kwargs) if callable(attr) else attr

    def get_attr(self, name: str):
        return getattr(self, name)

    def step(self, actions):
        N, n = self.num_envs, self.n
        j_all = node_indices(actions, N)
        ar = self._autoreset.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros(N, bool)
        act = np.flatnonzero(~ar)
        if np.any(self._done[act]):
            raise RuntimeError("step() on a finished episode outside autoreset; reset it with "
                               "reset(options={'reset_mask': ...})")
        j = j_all[act]
        out = (j < 0) | (j >= n)
        if out.any():
            bad = int(act[np.flatnonzero(out)[0]])
            raise ArgumentError(f"env {bad}: action {j_all[bad]!r} out of range: expected a node index in 0..{n - 1}")
        rewards, term, trunc = (x.copy() for x in self._advance(act, j, np.flatnonzero(ar)))
        ended = term | trunc
        self._autoreset = ended.copy()
        obs = self._observe()
        info = self._info(self._rows)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and ended.any():
            idx = np.flatnonzero(ended)
            final_obs = np.full(N, None, dtype=object)  # as SyncVectorEnv: one obs dict per ended slot
            for e in idx.tolist():
                final_obs[e] = {k: x[e] for k, x in obs.items()}
            final_info = self._info(idx)
            for e in idx:
                self._draws.seed(int(e), None)
            self._reset_slots(idx)
            self._autoreset[idx] = False
            obs = self._observe()
            info = self._info(self._rows)
            info["final_obs"], info["_final_obs"] = final_obs, ended.copy()
            info["final_info"], info["_final_info"] = final_info, ended.copy()
        return obs, rewards, term, trunc, info

    def _snapshot(self, copies: dict[int, int], mask: np.ndarray, starts: dict) -> dict[int, tuple]:
        """The state of each ``copy_from`` source, checked (see the class docstring: ``copy_from``)."""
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
            route, failed, errors = self._object_infos(idx)
            put("route", route)
        put("length", np.where(sel, self._length, 0.0))
        put("count", np.where(sel, self._count, 0))
        if self.full_info:
            put("errors", errors)
            put("failed", failed)
        put("is_success", self._success & sel)
        if self.full_info:
            reason = np.full(N, None, dtype=object)
            if idx.size == N:
                reason[:] = ""
                ended = np.flatnonzero(self._reason)
                reason[ended] = REASONS[self._reason[ended]]
            else:
                reason[idx] = REASONS[self._reason[idx]]
            put("reason", reason)
        put("reason_code", np.where(sel, self._reason, 0).astype(np.int64))
        mask = self.action_masks()
        if idx.size < N:
            mask[~sel] = False
        put("action_mask", mask)
        put("candidates_truncated", self._cand_trunc & sel)
        return info

    def _object_infos(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The route, failed and errors infos: object arrays of Python lists / tuples."""
        N = self.num_envs
        if idx.size == N:
            route = np.fromiter((x.copy() for x in self._routes), dtype=object, count=N)
            failed = np.fromiter((x.copy() for x in self._failed_ids), dtype=object, count=N)
            errors = np.fromiter(zip(self._v.tolist(), self._h.tolist()), dtype=object, count=N)
            return route, failed, errors
        route = np.full(N, None, dtype=object)
        failed = np.full(N, None, dtype=object)
        errors = np.full(N, None, dtype=object)
        for e in idx.tolist():
            route[e] = self._routes[e].copy()
            failed[e] = self._failed_ids[e].copy()
            errors[e] = (float(self._v[e]), float(self._h[e]))
        return route, failed, errors
