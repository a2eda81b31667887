"""The immutable problem instance: nodes (A, B, V and H stations) and parameters."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .errors import UAVGBSError
from .geometry import distance, norms
from .params import Params
from .rules import Rules

KINDS = ("A", "B", "V", "H")
# Coordinates (metres) must be below this in magnitude: squared distances stay far from
# float64 overflow and distances / L stay finite in the env's float32 observations.
MAX_COORD = 1e15
# The dense (n, n) float64 distance matrix is refused beyond this many bytes.
MAX_DIST_BYTES = 2**30  # n of about 11 500 nodes; the rules keep several more (n, n) arrays


class InstanceError(UAVGBSError, ValueError):
    """An instance is malformed (raised with the file, row and column when loaded from a file)."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def distance_matrix(xyz: np.ndarray, name: str = "instance") -> np.ndarray:
    """(n, n) Euclidean distances, built row block by row block (no (n, n, 3) temporary);
    an :class:`InstanceError` with the memory estimate when the matrix would be too large."""
    n = len(xyz)
    need = 8 * n * n
    if need > MAX_DIST_BYTES:
        raise InstanceError(f"{name}: {n} nodes need a dense {n} x {n} distance matrix of {need / 2**30:.1f} GiB "
                            f"(limit {MAX_DIST_BYTES / 2**30:g} GiB); use fewer stations")
    try:
        out = np.empty((n, n))
        step = max(1, 2**22 // max(n, 1))
        for a in range(0, n, step):
            out[a:a + step] = norms(xyz[a:a + step, None, :] - xyz[None, :, :])
    except MemoryError:
        raise InstanceError(f"{name}: not enough memory for the {n} x {n} distance matrix "
                            f"({need / 2**30:.1f} GiB)") from None
    return out


@dataclass(frozen=True, eq=False)
class Instance:
    """Nodes and parameters of one routing problem.

    Nodes are addressed two ways: by *index* ``0..n-1`` (arrays, solvers, the env's
    actions) and by *id*, the node number exactly as in the source file (routes shown
    to users, the CLI). ``ids[index]`` maps one way, :meth:`index_of` the other.

    Distances: :meth:`distance` and :meth:`distances` compute legs from ``xyz`` on
    demand (``O(1)`` / ``O(len(js))``); which legs exist at all is the sparse leg graph
    (:mod:`uavgbs_env.leggraph`, ``instance.rules.graph``). The dense matrix
    :attr:`dist` is ``O(n^2)`` memory, built lazily on first use only (the MILP, the
    small-instance tools and the tests), then shared by :meth:`with_params` copies
    made after it exists. All three use the same arithmetic, so they agree bit for bit.
    """

    ids: np.ndarray  # (n,) int64, unique
    xyz: np.ndarray  # (n, 3) float64, metres
    kinds: np.ndarray  # (n,) '<U1' in KINDS
    problem: np.ndarray  # (n,) bool
    params: Params
    name: str = "instance"
    source: str | None = None
    _dist: np.ndarray | None = field(default=None, repr=False)
    # (n,) float64 per-station success probability of the correction (rule 6), NaN where the
    # station takes the instance's ``params.p``; ``None``: every station takes it (the scalar case)
    p_station: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids)
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
            raise InstanceError(f"{self.name}: node ids must be a 1-D integer array")
        n = len(ids)
        xyz = np.asarray(self.xyz, dtype=np.float64)
        kinds = np.asarray(self.kinds, dtype="<U1")
        problem = np.asarray(self.problem, dtype=bool)
        if xyz.shape != (n, 3) or kinds.shape != (n,) or problem.shape != (n,):
            raise InstanceError(f"{self.name}: ids, xyz (n, 3), kinds and problem must have n={n} rows")
        if not np.isfinite(xyz).all():
            bad = int(np.flatnonzero(~np.isfinite(xyz).all(axis=1))[0])
            raise InstanceError(f"{self.name}: node id {ids[bad]} has a non-finite coordinate")
        unknown = sorted(set(kinds.tolist()) - set(KINDS))
        if unknown:
            raise InstanceError(f"{self.name}: unknown node kind(s) {unknown}; expected one of {KINDS}")
        uniq, counts = np.unique(ids, return_counts=True)
        if (counts > 1).any():
            raise InstanceError(f"{self.name}: duplicate node id(s) {uniq[counts > 1].tolist()}")
        for k in ("A", "B"):
            c = int((kinds == k).sum())
            if c != 1:
                raise InstanceError(f"{self.name}: expected exactly one {k} node, found {c}")
        if problem[(kinds == "A") | (kinds == "B")].any():
            raise InstanceError(f"{self.name}: A and B cannot be problem stations")
        if not isinstance(self.params, Params):
            raise InstanceError(f"{self.name}: params must be a Params object")
        p_station = self._check_p_station(ids, problem)
        if p_station is not None:
            problem = problem & ~(p_station == 1.0)  # a station is a problem station iff its p < 1
            p_station = np.where(problem, p_station, np.nan)
            if np.isnan(p_station).all():
                p_station = None
        object.__setattr__(self, "p_station", None if p_station is None else _readonly(p_station))
        object.__setattr__(self, "ids", _readonly(ids.astype(np.int64)))
        object.__setattr__(self, "xyz", _readonly(xyz))
        object.__setattr__(self, "kinds", _readonly(kinds))
        object.__setattr__(self, "problem", _readonly(problem))
        big = np.abs(xyz) >= MAX_COORD
        if big.any():
            bad = int(np.flatnonzero(big.any(axis=1))[0])
            raise InstanceError(f"{self.name}: node id {ids[bad]} has a coordinate of magnitude >= {MAX_COORD:g} m "
                                f"(the bound keeps distances and observations finite)")

    def _check_p_station(self, ids: np.ndarray, problem: np.ndarray) -> np.ndarray | None:
        """The per-station p as float64, validated: each NaN (the instance's p) or in (0, 1],
        and below 1 only at problem stations."""
        if self.p_station is None:
            return None
        ps = np.asarray(self.p_station, dtype=np.float64)
        if ps.shape != (len(ids),):
            raise InstanceError(f"{self.name}: p_station must have n={len(ids)} entries")
        given = ~np.isnan(ps)
        bad = given & ~((ps > 0.0) & (ps <= 1.0))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InstanceError(f"{self.name}: node id {ids[k]}: p={ps[k]!r} must be in (0, 1]")
        bad = given & (ps < 1.0) & ~problem
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InstanceError(f"{self.name}: node id {ids[k]}: p={ps[k]!r} < 1 on a station that is not a "
                                f"problem station (problem = 0)")
        return ps

    @cached_property
    def reliability(self) -> np.ndarray:
        """(n,) read-only: the probability that the correction at each node succeeds (rule 6):
        the station's own ``p`` (:attr:`p_station`), else ``params.p``, at problem stations;
        1 everywhere else. The one source of the per-station ``p`` for every layer."""
        r = np.where(self.problem, self.params.p, 1.0)
        if self.p_station is not None:
            r = np.where(np.isnan(self.p_station), r, self.p_station)
        return _readonly(r)

    @property
    def heterogeneous(self) -> bool:
        """Whether some station's ``p`` differs from the instance's (a per-station ``p`` is set)."""
        return self.p_station is not None and bool((self.reliability[self.problem] != self.params.p).any())

    # -- basic facts -------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of nodes (A, B and stations)."""
        return len(self.ids)

    @property
    def n_stations(self) -> int:
        return self.n - 2

    @property
    def dist(self) -> np.ndarray:
        """(n, n) Euclidean distances in metres, read-only: ``O(n^2)`` memory (80 MB at
        3 000 nodes, 80 GB at 10^5), built on first use. For small instances only (the
        MILP, tests); everything that runs at scale uses :meth:`distance`,
        :meth:`distances` and the leg graph."""
        if self._dist is None:  # row blocks, no (n, n, 3) temporary; too large: an InstanceError with the estimate
            object.__setattr__(self, "_dist", _readonly(distance_matrix(self.xyz, self.name)))
        assert self._dist is not None
        return self._dist

    def distances(self, i: int, js=None) -> np.ndarray:
        """Distances in metres from node ``i`` to the nodes ``js`` (an index array; ``None``:
        every node), equal bit for bit to ``dist[i, js]`` (the one formula,
        :mod:`uavgbs_env.geometry`) without building :attr:`dist`."""
        xyz = self.xyz
        return norms(xyz[i] - (xyz if js is None else xyz[np.asarray(js, dtype=np.int64)]))

    def distance(self, i, j):
        """``d(i, j)`` in metres (``dist[i, j]`` bit for bit); ``i`` and ``j`` may be index
        arrays of one shape (pairwise)."""
        if np.ndim(i) == 0 and np.ndim(j) == 0:
            pts = self._points
            return distance(pts[int(i)], pts[int(j)])
        i, j = np.broadcast_arrays(np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64))
        return norms(self.xyz[i.ravel()] - self.xyz[j.ravel()]).reshape(i.shape)

    @cached_property
    def _points(self) -> list[list[float]]:
        """``xyz`` as Python floats, for :meth:`distance` of one pair."""
        return self.xyz.tolist()

    @cached_property
    def start(self) -> int:
        """Index of A."""
        return int(np.flatnonzero(self.kinds == "A")[0])

    @cached_property
    def dest(self) -> int:
        """Index of B."""
        return int(np.flatnonzero(self.kinds == "B")[0])

    @cached_property
    def is_v(self) -> np.ndarray:
        return _readonly(self.kinds == "V")

    @cached_property
    def is_h(self) -> np.ndarray:
        return _readonly(self.kinds == "H")

    @cached_property
    def is_station(self) -> np.ndarray:
        return _readonly(self.is_v | self.is_h)

    @cached_property
    def _index(self) -> dict[int, int]:
        return {int(i): k for k, i in enumerate(self.ids)}

    def index_of(self, node_id: int) -> int:
        """Index of the node with this file id (``KeyError`` with a clear message)."""
        try:
            return self._index[int(node_id)]
        except KeyError:
            raise KeyError(f"{self.name}: no node with id {node_id}") from None

    def indices_of(self, node_ids: Iterable[int]) -> list[int]:
        return [self.index_of(i) for i in node_ids]

    def ids_of(self, indices: Sequence[int]) -> list[int]:
        return [int(self.ids[i]) for i in indices]

    @cached_property
    def rules(self) -> Rules:
        """The correction rules bound to this instance (see :mod:`uavgbs_env.rules`; the
        rules module never imports this one: imports point instance -> rules -> leggraph)."""
        return Rules(self)

    def with_params(self, params: Params) -> Instance:
        """The same nodes under other parameters (the dense distance matrix, if built, is shared)."""
        return Instance(self.ids, self.xyz, self.kinds, self.problem, params, self.name, self.source, self._dist,
                        self.p_station)

    def renamed(self, name: str) -> Instance:
        """The same instance under another name (the dense distance matrix, if built, is shared)."""
        return Instance(self.ids, self.xyz, self.kinds, self.problem, self.params, name, self.source, self._dist,
                        self.p_station)

    def with_reliability(self, p_station) -> Instance:
        """The same nodes with per-station ``p`` (``(n,)``, NaN: the instance's ``p``; ``None``: all)."""
        return Instance(self.ids, self.xyz, self.kinds, self.problem, self.params, self.name, self.source,
                        self._dist, p_station)

    def summary(self) -> str:
        nv, nh, npb = int(self.is_v.sum()), int(self.is_h.sum()), int(self.problem.sum())
        het = ""
        if self.heterogeneous:
            rp = self.reliability[self.problem]
            het = f", p {rp.min():.3g}..{rp.max():.3g}"
        return (f"{self.name}: {self.n_stations} stations ({nv} V, {nh} H, {npb} problem{het}), "
                f"A={self.ids[self.start]} B={self.ids[self.dest]}, |AB|={self.distance(self.start, self.dest):.1f} m")

    def __repr__(self) -> str:
        return f"Instance({self.summary()})"
