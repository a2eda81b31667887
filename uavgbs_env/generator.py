"""Seeded random instances shaped like the contest data.

The contest boxes are 100 km x 100 km x 10 km, A sits at the middle of the x = 0 face,
B on the far face, about half the stations correct v and about a quarter are problem
stations; :func:`generate` reproduces that by default at any size (a fixed box: denser
with more stations). ``density="contest"`` instead grows the box with the station count
(x and y by ``sqrt(n / 611)``, z fixed) so that station density and leg degree stay
those of contest dataset 1 (611 stations in 100 km x 100 km x 10 km, about 48 legs per
node under ``ds1``): regional networks of any size, A and B on opposite faces
(``density="generator"``: the default box's 200 stations per 100 km square). Randomness comes only
from ``numpy.random.default_rng(seed)`` (PCG64), so the same seed gives the same
instance on any machine and NumPy version that keeps PCG64's stream.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .errors import ArgumentError, UAVGBSError
from .instance import Instance
from .params import Params, get_preset

DEFAULT_STATIONS = 200
DEFAULT_SEED = 0
# density presets: stations per ``box[0] x box[1]`` of the default box (100 km x 100 km)
DENSITIES = {"contest": 611, "generator": DEFAULT_STATIONS}


class GenerationError(UAVGBSError, RuntimeError):
    """No instance meeting the request was drawn (e.g. ``--feasible`` with too few stations)."""


@dataclass(frozen=True)
class GeneratorConfig:
    """How to draw an instance. ``box`` is (x, y, z) in metres; A is at
    ``(0, a_y * y, a_z * z)``, B at ``(x, U(b_y) * y, a_z * z)``.

    ``density``: ``None`` (default: the box as given), or a key of :data:`DENSITIES`
    (``"contest"``: 611 stations per box, dataset 1's density; ``"generator"``: 200):
    x and y of ``box`` are then scaled by ``sqrt(n_stations / DENSITIES[density])``
    (z unchanged), see :attr:`effective_box`. The random stream is the same: only the
    scale of the coordinates changes."""

    n_stations: int = DEFAULT_STATIONS
    box: tuple[float, float, float] = (100_000.0, 100_000.0, 10_000.0)
    v_ratio: float = 0.5
    problem_ratio: float = 0.24
    a_y: float = 0.5
    a_z: float = 0.5
    b_y: tuple[float, float] = (0.5, 0.8)
    density: str | None = None

    def __post_init__(self) -> None:
        if self.density is not None and self.density not in DENSITIES:
            raise ArgumentError(f"density={self.density!r}: expected None or one of {sorted(DENSITIES)}")
        if int(self.n_stations) != self.n_stations or self.n_stations < 0:
            raise ArgumentError(f"n_stations={self.n_stations!r} must be a non-negative integer")
        if len(self.box) != 3 or min(self.box) <= 0:
            raise ArgumentError(f"box={self.box!r} must be three positive lengths (x, y, z) in metres")
        for name in ("v_ratio", "problem_ratio", "a_y", "a_z"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ArgumentError(f"{name}={getattr(self, name)!r} must be in [0, 1]")
        lo, hi = self.b_y
        if not 0.0 <= lo <= hi <= 1.0:
            raise ArgumentError(f"b_y={self.b_y!r} must satisfy 0 <= lo <= hi <= 1")

    @property
    def effective_box(self) -> tuple[float, float, float]:
        """The box the stations are drawn in (``box``, scaled for ``density``)."""
        if self.density is None:
            return tuple(self.box)  # type: ignore[return-value]
        s = math.sqrt(max(int(self.n_stations), 1) / DENSITIES[self.density])
        return (self.box[0] * s, self.box[1] * s, self.box[2])


def sample(config: GeneratorConfig, rng: np.random.Generator, params: Params, name: str) -> Instance:
    """One instance drawn from ``rng`` (the generator used by the env at each reset)."""
    n = int(config.n_stations)
    stations = rng.uniform(0.0, 1.0, size=(n, 3)) * np.array(config.effective_box)
    return _with_endpoints(config, rng, params, name, stations)


def sample_reachable(config: GeneratorConfig, rng: np.random.Generator, params: Params, name: str,
                     tries: int = 100) -> Instance:
    """:func:`sample`, redrawn (at most ``tries`` times) until some station is reachable from
    A: what the env and the vector env draw at each reset in generator mode."""
    for _attempt in range(tries):
        inst = sample(config, rng, params, name)
        if inst.rules.next_mask(inst.start, 0.0, 0.0).any():
            return inst
    raise GenerationError(f"generator: {tries} instances in a row with no station reachable from A; "
                          f"use more stations, a smaller box or looser limits")


# -- per-station reliability (rule 6's p_j) ------------------------------------------------------
RELIABILITY_KINDS = ("beta", "uniform")
P_FLOOR = 1e-6  # drawn p_j are clipped to [P_FLOOR, 1 - P_FLOOR]: in (0, 1) and a problem station still


@dataclass(frozen=True)
class Reliability:
    """How to draw each problem station's own success probability ``p_j``: ``beta:A,B``
    (``p_j ~ Beta(A, B)``, mean ``A / (A + B)``) or ``uniform:LO,HI`` (``p_j ~ U(LO, HI)``)."""

    kind: str
    a: float
    b: float

    def __post_init__(self) -> None:
        if self.kind not in RELIABILITY_KINDS:
            raise ArgumentError(f"reliability {self.kind!r}: expected one of {', '.join(RELIABILITY_KINDS)}")
        if self.kind == "beta" and not (self.a > 0 and self.b > 0 and math.isfinite(self.a + self.b)):
            raise ArgumentError(f"reliability beta:{self.a:g},{self.b:g}: A and B must be positive numbers")
        if self.kind == "uniform" and not 0.0 < self.a <= self.b <= 1.0:
            raise ArgumentError(f"reliability uniform:{self.a:g},{self.b:g}: expected 0 < LO <= HI <= 1")

    @classmethod
    def parse(cls, text: str | Reliability) -> Reliability:
        """``beta:A,B`` or ``uniform:LO,HI`` (the CLI's ``--reliability``)."""
        if isinstance(text, Reliability):
            return text
        kind, sep, rest = str(text).partition(":")
        parts = rest.split(",")
        try:
            if not sep or len(parts) != 2:
                raise ValueError
            a, b = float(parts[0]), float(parts[1])
        except ValueError:
            raise ArgumentError(f"reliability {text!r}: expected beta:A,B or uniform:LO,HI, e.g. beta:8,2") from None
        return cls(kind.strip().lower(), a, b)

    def __str__(self) -> str:
        return f"{self.kind}:{self.a:g},{self.b:g}"

    def draw(self, instance: Instance, rng: np.random.Generator) -> Instance:
        """``instance`` with a ``p_j`` drawn from ``rng`` for each problem station (index order)."""
        k = int(instance.problem.sum())
        q = rng.beta(self.a, self.b, size=k) if self.kind == "beta" else rng.uniform(self.a, self.b, size=k)
        ps = np.full(instance.n, np.nan)
        ps[instance.problem] = np.clip(q, P_FLOOR, 1.0 - P_FLOOR)
        return instance.with_reliability(ps)


def with_reliability(instance: Instance, reliability: str | Reliability, seed: int) -> Instance:
    """``instance`` with per-station ``p_j`` drawn by ``reliability`` from its own stream
    (``default_rng([seed, 1])``: the layout's stream is untouched), named ``...:p-<spec>``."""
    spec = Reliability.parse(reliability)
    inst = spec.draw(instance, np.random.default_rng([int(seed), 1]))
    return inst.renamed(f"{instance.name}:p-{spec}")


def generate(n_stations: int = DEFAULT_STATIONS, seed: int = DEFAULT_SEED, params: Params | None = None,
             config: GeneratorConfig | None = None,
             require_feasible: Callable[[Instance], bool] | None = None,
             max_tries: int = 100, density: str | None = None,
             reliability: str | Reliability | None = None) -> Instance:
    """A seeded instance with ``n_stations`` stations (A = id 0, B = id n+1).

    ``density`` (without ``config``): as :attr:`GeneratorConfig.density` (``"contest"``:
    the box grows with the station count, contest dataset 1's density). The instance is
    named ``generated:N:SEED`` (``generated:N:SEED:contest`` with a density).

    With ``require_feasible`` (a predicate, e.g. ``baselines.labels.is_feasible``, the
    exact solver) the instance is redrawn from the same random stream until the predicate
    holds (at most ``max_tries`` draws). The predicate is passed in: this layer never
    imports the solvers. ``reliability`` (``beta:A,B``, ``uniform:LO,HI``): each problem
    station then gets its own ``p_j`` (:func:`with_reliability`, seeded by ``seed``).
    """
    cfg = config if config is not None else GeneratorConfig(n_stations=n_stations, density=density)
    if config is not None and n_stations != cfg.n_stations and n_stations != DEFAULT_STATIONS:
        raise ArgumentError("give the station count either as n_stations or in config, not both")
    if config is not None and density is not None and density != config.density:
        raise ArgumentError("give the density either as density or in config, not both")
    params = params if params is not None else get_preset("ds1")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ArgumentError(f"seed={seed!r}: the seed must be a non-negative integer")
    rng = np.random.default_rng(seed)
    name = f"generated:{cfg.n_stations}:{seed}" + (f":{cfg.density}" if cfg.density else "")
    for _ in range(max_tries):
        inst = sample(cfg, rng, params, name)
        if require_feasible is None or require_feasible(inst):
            return inst if reliability is None else with_reliability(inst, reliability, seed)
    raise GenerationError(f"{name}: no instance with a feasible route in {max_tries} draws; "
                       f"use more stations, a smaller box or looser limits")


# -- station-layout families of the benchmark suites (uavgbs.suites) ------------------------------
# New samplers only: ``sample`` and ``generate`` above keep their streams. Each family draws
# A and B exactly as ``sample`` does, then the stations from its own layout.
def sample_clustered(config: GeneratorConfig, rng: np.random.Generator, params: Params, name: str,
                     clusters: int | None = None, spread: float = 0.06) -> Instance:
    """Stations in Gaussian clusters: ``clusters`` centres (default ``max(3, n // 25)``)
    uniform in the box, each station a centre plus N(0, (spread * box side)^2) per axis,
    clipped to the box."""
    n = int(config.n_stations)
    box = np.array(config.box, dtype=float)
    k = max(3, n // 25) if clusters is None else int(clusters)
    centres = rng.uniform(0.0, 1.0, size=(k, 3)) * box
    which = rng.integers(0, k, size=n)
    stations = np.clip(centres[which] + rng.normal(0.0, 1.0, size=(n, 3)) * (spread * box), 0.0, box)
    return _with_endpoints(config, rng, params, name, stations)


def sample_corridor(config: GeneratorConfig, rng: np.random.Generator, params: Params, name: str,
                    width: float = 0.08) -> Instance:
    """Stations along the A-B corridor: x uniform, y = the A-B line's y at that x plus
    N(0, (width * box y)^2), z uniform, clipped to the box."""
    n = int(config.n_stations)
    bx, by, bz = config.box
    b_y = rng.uniform(*config.b_y) * by
    a_y = config.a_y * by
    x = rng.uniform(0.0, bx, size=n)
    y = np.clip(a_y + (b_y - a_y) * x / bx + rng.normal(0.0, width * by, size=n), 0.0, by)
    z = rng.uniform(0.0, bz, size=n)
    return _with_endpoints(config, rng, params, name, np.column_stack([x, y, z]), b_y=b_y)


def _with_endpoints(config: GeneratorConfig, rng: np.random.Generator, params: Params, name: str,
                    stations: np.ndarray, b_y: float | None = None) -> Instance:
    n = len(stations)
    bx, by, bz = config.effective_box
    a = np.array([0.0, config.a_y * by, config.a_z * bz])
    b = np.array([bx, rng.uniform(*config.b_y) * by if b_y is None else b_y, config.a_z * bz])
    is_v = rng.uniform(size=n) < config.v_ratio
    problem = rng.uniform(size=n) < config.problem_ratio
    xyz = np.vstack([a, stations, b])
    kinds = np.array(["A"] + ["V" if x else "H" for x in is_v] + ["B"])
    flags = np.concatenate([[False], problem, [False]])
    return Instance(np.arange(n + 2), xyz, kinds, flags, params, name=name)


SUITE_FAMILIES: dict[str, Callable[..., Instance]] = {
    "uniform": sample, "clustered": sample_clustered, "corridor": sample_corridor,
}


def generate_family(family: str, n_stations: int, seed: int, params: Params,
                    require_feasible: Callable[[Instance], bool] | None = None, max_tries: int = 100,
                    name: str | None = None, reliability: str | Reliability | None = None) -> Instance:
    """A seeded instance of one of :data:`SUITE_FAMILIES` (``uniform`` is exactly
    :func:`generate`'s stream), redrawn from the same stream until ``require_feasible``;
    with ``reliability``, per-station ``p_j`` drawn as in :func:`generate` (the name kept)."""
    try:
        sampler = SUITE_FAMILIES[family]
    except KeyError:
        raise ArgumentError(f"unknown family {family!r}; known: {', '.join(SUITE_FAMILIES)}") from None
    cfg = GeneratorConfig(n_stations=n_stations)
    rng = np.random.default_rng(seed)
    label = name or f"{family}:{n_stations}:{seed}"
    for _ in range(max_tries):
        inst = sampler(cfg, rng, params, label)
        if require_feasible is None or require_feasible(inst):
            return inst if reliability is None else with_reliability(inst, reliability, seed).renamed(label)
    raise RuntimeError(f"{label}: no instance with a feasible route in {max_tries} draws")
