"""The env core's observation: candidate features, the full node table and the global
features of every slot at once, as batched numpy kernels over the (N, ...) state of
:class:`uavgbs_env.core.EnvCore` (a mixin of it: the one place the features are computed)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from . import kernels
from .features import (
    FEATURE_NAMES,
    GLOBAL_NAMES,
    OBS_BOUND,
    _length_planes,
    _robust_completion,
    _safe_planes,
    _to_go_planes,
    relaxed_keys,
)
from .geometry import norms
from .leggraph import ROBUST_GRID, TO_GO_LEVELS, gather_to_go, length_bins, to_go_counts

F, G = len(FEATURE_NAMES), len(GLOBAL_NAMES)


class Observer:
    """The observation kernels of :class:`uavgbs_env.core.EnvCore` (read its state only)."""

    _to_go: tuple[np.ndarray, np.ndarray, np.ndarray]
    _safe_to_go: tuple[np.ndarray, np.ndarray, np.ndarray]
    _gbuf: np.ndarray | None
    _pending: tuple | None
    _obs_plain: bool  # compact, no mask: the kernels' arrays are the whole observation

    if TYPE_CHECKING:  # the other state and tables are EnvCore's
        def __getattr__(self, name: str) -> Any: ...

    def _observe(self, squeeze: bool = False) -> dict[str, np.ndarray]:
        """Every slot's observation ((N, ...) arrays); ``squeeze`` (N = 1): the slot's own."""
        if self._compiled:
            return self._observe_compiled(squeeze)
        if squeeze:
            return {k: v[0] for k, v in self._observe().items()}
        N, K, D = self.num_envs, self.max_candidates, self.D
        f32 = np.float32
        pool, cur = self._pool, self._cur
        # every feasible leg, row-major: per slot, in row order (targets closest to B first)
        feas = self._feas
        n_feas = feas.sum(axis=1)
        np.greater(n_feas, K, out=self._cand_trunc)
        fl = np.flatnonzero(feas)
        r = np.repeat(self._rows, n_feas)
        c = fl - r * D
        fi = self._base + cur  # flat index of each slot's node
        leg = fi[r] * D + c    # flat (row, slot) index of each feasible leg
        tgt = np.take(self._T, leg)
        self._scatter_mask(r, tgt)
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
            cfeat = cf.reshape(N, K, self._nf)
        else:
            cfeat = np.zeros((N, K, self._nf), f32)
            cfeat.reshape(NK, self._nf)[pos] = cf
        err = np.empty((N, 2), f32)
        err[:, 0] = ve
        err[:, 1] = he
        obs = {"position": np.take(self._pos01, fi, axis=0), "errors": err, "candidates": candidates,
               "candidate_mask": cmask, "candidate_features": cfeat, "global": self._global(n_feas, ve, he)}
        return self._complete(obs, (fewest, best, best_r))

    def _complete(self, obs: dict[str, np.ndarray], to_go) -> dict[str, np.ndarray]:
        """The full mode's planes and the mask where asked, in the space's key order."""
        if self.observation_mode == "full":
            err = obs["errors"]
            obs["nodes"] = self._nodes(err[:, :1], err[:, 1:], to_go if self.to_go_features else None)
            obs["visited"] = self._visited.view(np.int8).copy()
        if self.mask_in_observation:
            obs["action_mask"] = self.action_masks().view(np.int8)
        return {key: obs[key] for key in self._obs_keys}

    def _observe_compiled(self, squeeze: bool = False) -> dict[str, np.ndarray]:
        """The observation from :func:`uavgbs_env.kernels.observe` (or the step's, when it ran
        :func:`~uavgbs_env.kernels.step`), then numpy's log2 of planes 25 and 29."""
        pending = self._pending
        self._pending = None
        if pending is None:
            k, out, out0 = self._obs_buffers()
            kernels.observe(*self._kargs, *self._oarena, k)
        else:
            out, out0 = pending
        if self.to_go_features:
            lg = self._lg
            np.log2(lg, out=lg)
            kernels.log_scale(out[2], lg)
        fast = self._obs_plain
        cand, cm, cf, glob, pos, err = out0 if squeeze and fast else out
        # the space's key order (gymnasium's Dict sorts them)
        obs = {"candidate_features": cf, "candidate_mask": cm, "candidates": cand, "errors": err, "global": glob,
               "position": pos}
        if fast:
            return obs
        obs = self._complete(obs, (self._outi[0], *self._outf))
        return {k: v[0] for k, v in obs.items()} if squeeze else obs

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
        arithmetic; its planes 8-9, cap / E, are the same at every node: ``_pool32[3]``)."""
        np.multiply(arr_v, d[0], out=out[10])
        np.multiply(arr_h, d[1], out=out[11])
        np.subtract(d[2], arr_v, out=out[12])
        np.subtract(d[3], arr_h, out=out[13])
        np.multiply(arr_v, d[4], out=out[14])
        np.multiply(arr_h, d[5], out=out[15])
        np.maximum(out[14], out[15], out=out[16])
        np.subtract(d[8], out[16], out=out[16])
        np.minimum(arr_v, self._pool32[3, 0], out=arr_v)
        arr_v *= d[6]
        np.minimum(arr_h, self._pool32[3, 0], out=arr_h)
        arr_h *= d[7]
        np.add(arr_v, arr_h, out=out[17])

    def _nodes(self, ve32, he32, to_go) -> np.ndarray:
        """Full mode: (N, n, F) features of every node (a view of a feature-major buffer,
        as the scalar env's Fortran-ordered ``nodes``); ``to_go``: ``None`` without the to-go
        planes, else per slot the fewest stations to go over its candidates (0 without any)
        and the least relaxed length among those candidates (``_to_go_fill``)."""
        n = self.n
        pool, cur = self._pool, self._cur
        blk = (self._base[:, None] + np.arange(n)[None, :])  # (N, n) flat node indices
        out = np.take(self._static, blk, axis=1)  # (F, N, n)
        fi = self._base + cur
        np.subtract(np.take(self._xyz_s, blk, axis=1), self._xyz_s[:, fi][:, :, None], out=out[0:3])
        # (N, n) distances from each slot's node, as Instance.distances (xyz[i] - xyz[j])
        dm = norms(self._xyz[pool, cur][:, None, :] - self._xyz[pool])  # (N, n)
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

