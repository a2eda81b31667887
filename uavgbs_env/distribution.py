"""A training distribution of instances: several layouts, sizes and mission parameters.

One policy meant for any instance has to see many: :class:`InstanceDistribution` draws
an instance from a mixture of station layouts (the generator's ``uniform``,
``clustered`` and ``corridor`` families, ``long`` missions in a longer box, and ``tight``
boxes: uniform stations at a sparse density with their own station counts), station
counts from ``n_range``, box sizes, V/H mix and problem share, and *mission parameters*
sampled around and between the two contest presets:

- the five error limits interpolate ``ds1 + t (ds2 - ds1)`` with ``t ~ U(t_range)``
  (``t`` outside [0, 1] extrapolates), each then scaled by ``U(1 - jitter, 1 + jitter)``;
- ``delta`` is scaled by ``U(1 - jitter, 1 + jitter)``; ``p ~ U(p_range)``,
  ``cap ~ U(cap_range)``.

:data:`FAILURE_HEAVY` is the failure-heavy family: tight boxes and long missions with dataset
2's parameters exactly and a high problem share, where the closed loop matters (the best
closed-loop policy's success probability is often well below 1 and the heuristics fall
short of it). Its instances come in three splits that never meet, each from its own seed
streams (:func:`failure_heavy_rng`): ``train``, ``validation`` and ``held_out`` (the
``failure-heavy`` suite of :mod:`uavgbs.suites`).

Randomness comes only from the ``numpy.random.Generator`` passed to :meth:`sample`, so a
seeded stream gives the same instances on any machine. The observation scales distances
by ``L = E / delta`` and errors by ``E`` (the largest limit) and carries every limit's
slack, ``p`` and ``cap / E`` (see :mod:`uavgbs_env.env`), so a policy sees every
parameter it needs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import ArgumentError
from .generator import SUITE_FAMILIES, GenerationError, GeneratorConfig, Reliability
from .instance import Instance
from .params import PRESETS, Params

LIMITS = ("alpha1", "alpha2", "beta1", "beta2", "theta")
FAMILIES = ("uniform", "clustered", "corridor", "long")
EXTRA_FAMILIES = ("tight",)  # drawn only where named (the default mixture keeps its streams)


@dataclass(frozen=True)
class InstanceDistribution:
    """See the module docstring; every range is ``(low, high)``, sampled uniformly."""

    families: tuple[str, ...] = FAMILIES
    n_range: tuple[int, int] = (100, 800)
    side_km: tuple[float, float] = (70.0, 130.0)       # box x of uniform / clustered / corridor
    long_km: tuple[float, float] = (140.0, 200.0)      # box x of ``long`` missions
    aspect: tuple[float, float] = (0.6, 1.0)           # box y / box x
    height_km: float = 10.0
    density: tuple[float, float] = (0.015, 0.08)       # stations per km^2 (contest: 0.03-0.06)
    v_ratio: tuple[float, float] = (0.35, 0.65)
    problem_ratio: tuple[float, float] = (0.1, 0.4)
    t_range: tuple[float, float] = (-0.25, 1.25)
    jitter: float = 0.15
    p_range: tuple[float, float] = (0.6, 1.0)
    cap_range: tuple[float, float] = (2.0, 8.0)
    presets: tuple[str, str] = field(default=("ds1", "ds2"))
    reliability: str | None = None  # per-station p_j of problem stations ("beta:A,B", "uniform:LO,HI")
    tight_n: tuple[int, int] = (120, 200)              # station counts of ``tight`` boxes
    tight_density: tuple[float, float] = (0.02, 0.03)  # their stations per km^2 (sparse: few ways to B)

    def __post_init__(self) -> None:
        unknown = [f for f in self.families if f not in FAMILIES + EXTRA_FAMILIES]
        if not self.families or unknown:
            raise ArgumentError(f"families={self.families!r}: expected some of {FAMILIES + EXTRA_FAMILIES}")
        for name in ("n_range", "tight_n"):
            lo, hi = getattr(self, name)
            if not 1 <= lo <= hi:
                raise ArgumentError(f"{name}={getattr(self, name)!r}: expected 1 <= low <= high")
        if not 0.0 <= self.jitter < 1.0:
            raise ArgumentError(f"jitter={self.jitter!r} must be in [0, 1)")
        if self.reliability is not None:
            Reliability.parse(self.reliability)  # a bad spec fails here, not at the first draw

    @property
    def max_stations(self) -> int:
        """The largest station count :meth:`sample` can draw (over the families named)."""
        return max(self.tight_n[1] if f == "tight" else self.n_range[1] for f in self.families)

    def sample_params(self, rng: np.random.Generator) -> Params:
        a, b = (PRESETS[k].to_dict() for k in self.presets)
        t = rng.uniform(*self.t_range)
        j = self.jitter
        values = {k: max(1e-3, (a[k] + t * (b[k] - a[k])) * rng.uniform(1 - j, 1 + j)) for k in LIMITS}
        values["delta"] = a["delta"] * rng.uniform(1 - j, 1 + j)
        values["p"] = rng.uniform(*self.p_range)
        values["cap"] = rng.uniform(*self.cap_range)
        return Params(**values)

    def sample(self, rng: np.random.Generator, name: str = "distribution") -> Instance:
        """One instance (layout, size, parameters) drawn from ``rng``."""
        family = self.families[int(rng.integers(len(self.families)))]
        tight = family == "tight"
        params = self.sample_params(rng)
        lo, hi = self.tight_n if tight else self.n_range
        n = int(rng.integers(lo, hi + 1))
        side = rng.uniform(*(self.long_km if family == "long" else self.side_km))
        y = side * rng.uniform(*self.aspect)
        # the box follows the station count where the density would leave the range
        dens = n / (side * y)
        d_lo, d_hi = self.tight_density if tight else self.density
        if not d_lo <= dens <= d_hi:
            scale = np.sqrt(dens / np.clip(dens, d_lo, d_hi))
            side, y = side * scale, y * scale
        cfg = GeneratorConfig(n_stations=n, box=(side * 1000.0, y * 1000.0, self.height_km * 1000.0),
                              v_ratio=float(rng.uniform(*self.v_ratio)),
                              problem_ratio=float(rng.uniform(*self.problem_ratio)))
        sampler = SUITE_FAMILIES["uniform" if family in ("long", "tight") else family]
        inst = sampler(cfg, rng, params, f"{name}:{family}:{n}")
        if self.reliability is not None:  # drawn after the layout: without it, the stream is unchanged
            inst = Reliability.parse(self.reliability).draw(inst, rng)
        return inst

    def sample_routable(self, rng: np.random.Generator, name: str = "distribution", tries: int = 100) -> Instance:
        """:meth:`sample`, redrawn from ``rng`` (at most ``tries`` times) until B is reachable in
        the relaxed leg graph (a finite hop bound from A): an instance without one teaches nothing."""
        for _ in range(tries):
            inst = self.sample(rng, name)
            if np.isfinite(inst.rules.graph.hop_bounds()[inst.start]):
                return inst
        raise GenerationError(f"{name}: {tries} drawn instances in a row without a relaxed route to B")


# -- the failure-heavy family and its splits ---------------------------------------------------------
FAILURE_HEAVY = InstanceDistribution(
    families=("tight", "long"), n_range=(400, 600), long_km=(120.0, 150.0), density=(0.035, 0.06),
    problem_ratio=(0.5, 0.7), t_range=(1.0, 1.0), jitter=0.0, p_range=(0.8, 0.8), cap_range=(5.0, 5.0))
"""Tight boxes (120-200 stations at 0.02-0.03 per km^2) and long missions (400-600 stations in a
120-150 km box), dataset 2's parameters exactly (t = 1, no jitter, p = 0.8, cap = 5), half to
seven tenths of the stations problem stations."""

FAILURE_HEAVY_TAG = 30_030  # first word of every failure-heavy seed: no other stream of the project starts so
SPLITS = {"train": 1, "validation": 2, "held_out": 3}


def failure_heavy_rng(split: str, index: int) -> np.random.Generator:
    """The stream of instance ``index`` of a failure-heavy split: ``default_rng([TAG, split, index])``.
    Three words, the first :data:`FAILURE_HEAVY_TAG`: distinct from every other split's and from the
    project's other streams (training slots ``default_rng([seed, k])``, evaluation ``default_rng(seed)``)."""
    if split not in SPLITS:
        raise ArgumentError(f"split={split!r}: expected one of {', '.join(SPLITS)}")
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise ArgumentError(f"index={index!r} must be a non-negative integer")
    return np.random.default_rng([FAILURE_HEAVY_TAG, SPLITS[split], int(index)])


def failure_heavy_instance(split: str, index: int, require: Callable[[Instance], bool] | None = None,
                           family: str | None = None, tries: int = 100) -> Instance:
    """Instance ``index`` of a failure-heavy split: :data:`FAILURE_HEAVY`'s routable draws from
    :func:`failure_heavy_rng` (``family``: only that family of it), redrawn from the same stream
    until ``require`` holds (e.g. ``baselines.labels.is_feasible``: passed in, this layer never
    imports the solvers)."""
    if family is not None and family not in FAILURE_HEAVY.families:
        raise ArgumentError(f"family={family!r}: the failure-heavy families are {', '.join(FAILURE_HEAVY.families)}")
    dist = FAILURE_HEAVY if family is None else replace(FAILURE_HEAVY, families=(family,))
    rng = failure_heavy_rng(split, index)
    name = f"failure-heavy:{split}:{index}"
    for _ in range(tries):
        inst = dist.sample_routable(rng, name)
        if require is None or require(inst):
            return inst
    raise GenerationError(f"{name}: {tries} draws in a row without a route")
