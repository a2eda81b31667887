"""A training distribution of instances: several layouts, sizes and mission parameters.

One policy meant for any instance has to see many: :class:`InstanceDistribution` draws
an instance from a mixture of station layouts (the generator's ``uniform``,
``clustered`` and ``corridor`` families, and ``long`` missions in a longer box), station
counts from ``n_range``, box sizes, V/H mix and problem share, and *mission parameters*
sampled around and between the two contest presets:

- the five error limits interpolate ``ds1 + t (ds2 - ds1)`` with ``t ~ U(t_range)``
  (``t`` outside [0, 1] extrapolates), each then scaled by ``U(1 - jitter, 1 + jitter)``;
- ``delta`` is scaled by ``U(1 - jitter, 1 + jitter)``; ``p ~ U(p_range)``,
  ``cap ~ U(cap_range)``.

Randomness comes only from the ``numpy.random.Generator`` passed to :meth:`sample`, so a
seeded stream gives the same instances on any machine. The observation scales distances
by ``L = E / delta`` and errors by ``E`` (the largest limit) and carries every limit's
slack, ``p`` and ``cap / E`` (see :mod:`uavgbs_env.env`), so a policy sees every
parameter it needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ArgumentError
from .generator import SUITE_FAMILIES, GenerationError, GeneratorConfig, Reliability
from .instance import Instance
from .params import PRESETS, Params

LIMITS = ("alpha1", "alpha2", "beta1", "beta2", "theta")
FAMILIES = ("uniform", "clustered", "corridor", "long")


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

    def __post_init__(self) -> None:
        unknown = [f for f in self.families if f not in FAMILIES]
        if not self.families or unknown:
            raise ArgumentError(f"families={self.families!r}: expected some of {FAMILIES}")
        lo, hi = self.n_range
        if not 1 <= lo <= hi:
            raise ArgumentError(f"n_range={self.n_range!r}: expected 1 <= low <= high")
        if not 0.0 <= self.jitter < 1.0:
            raise ArgumentError(f"jitter={self.jitter!r} must be in [0, 1)")
        if self.reliability is not None:
            Reliability.parse(self.reliability)  # a bad spec fails here, not at the first draw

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
        params = self.sample_params(rng)
        lo, hi = self.n_range
        n = int(rng.integers(lo, hi + 1))
        side = rng.uniform(*(self.long_km if family == "long" else self.side_km))
        y = side * rng.uniform(*self.aspect)
        # the box follows the station count where the density would leave the range
        dens = n / (side * y)
        d_lo, d_hi = self.density
        if not d_lo <= dens <= d_hi:
            scale = np.sqrt(dens / np.clip(dens, d_lo, d_hi))
            side, y = side * scale, y * scale
        cfg = GeneratorConfig(n_stations=n, box=(side * 1000.0, y * 1000.0, self.height_km * 1000.0),
                              v_ratio=float(rng.uniform(*self.v_ratio)),
                              problem_ratio=float(rng.uniform(*self.problem_ratio)))
        sampler = SUITE_FAMILIES["uniform" if family == "long" else family]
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
