"""Mission-success probability of a fixed route (PROBLEM.md, "Chance constraint").

``exact``: the probability over independent failures of every problem station on the
route. The two errors evolve independently (a V station's correction never touches
``h`` and vice versa, and each arrival condition is one test on ``v`` and one on ``h``),
so success = (every v test holds) and (every h test holds), two independent events. Per
axis we carry the distribution of the current error over the surviving failure patterns
as a few *atoms* (value, mass): a correction sends an atom to 0 with probability ``p``
and to ``min(e, cap)`` otherwise, and equal values merge, so the cost is linear in the
route length in practice instead of ``2^m`` for ``m`` problem stations.

``paper``: the seed paper's figure, ``p ** b`` with ``b`` the number of problem
stations whose failure alone (every other correction succeeding) breaks the route.
It is never below ``exact``.

The same atom arithmetic drives the chance-constrained label solver, so the solver and
the evaluator cannot disagree about a route's probability.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from .errors import ArgumentError
from .instance import Instance
from .route import simulate, simulate_batch
from .rules import Rules

Atoms = tuple[tuple[float, float], ...]  # (error value, probability mass), sorted by value
MODELS = ("exact", "paper")  # the probability models of PROBLEM.md: the one list
EPS_P = 1e-12  # probability comparisons: 0.8 ** 2 is 0.6400000000000001, 0.8 * 0.8 + 0.2 * 0.8 is not 0.8


# -- atom arithmetic (one axis) ----------------------------------------------------------
def atoms_leg(atoms: Atoms, growth: float, limit: float) -> Atoms:
    """Fly a leg adding ``growth`` and arrive under ``limit`` (tolerance included): the
    atoms whose error breaks the limit are dropped (those failure patterns fail there)."""
    return tuple((e + growth, m) for e, m in atoms if e + growth <= limit)


def atoms_correct(atoms: Atoms, rules: Rules, j: int) -> Atoms:
    """Correct this axis at station ``j`` (rules 2/3 and 6)."""
    total = sum(m for _, m in atoms)
    if not rules.can_fail(j):
        return ((0.0, total),) if total > 0 else ()
    p = rules.p
    merged: dict[float, float] = {0.0: p * total} if p > 0 else {}
    for e, m in atoms:
        r = float(rules.residual(e))
        merged[r] = merged.get(r, 0.0) + (1.0 - p) * m
    return tuple(sorted((e, m) for e, m in merged.items() if m > 0))


def atoms_mass(atoms: Atoms) -> float:
    return sum(m for _, m in atoms)


def atoms_dominate(a: Atoms, b: Atoms, eps: float = 1e-12) -> bool:
    """First-order stochastic dominance of sub-probability measures: for every t,
    mass of ``a`` on [0, t] >= mass of ``b`` on [0, t]. The future success of one axis
    is a non-increasing function of its error, so ``a`` is at least as good as ``b``."""
    ia, fa, fb = 0, 0.0, 0.0
    for e, m in b:
        fb += m
        while ia < len(a) and a[ia][0] <= e:
            fa += a[ia][1]
            ia += 1
        if fa < fb - eps:
            return False
    return True


# -- route probabilities -----------------------------------------------------------------------
def exact_probability(instance: Instance, route: Sequence[int], ids: bool = True) -> float:
    """The true success probability of ``route`` (0 when it is infeasible without failures)."""
    trace = simulate(instance, route, ids=ids)
    if not trace.feasible:
        return 0.0
    rules = instance.rules
    idx = instance.indices_of(route) if ids else list(route)
    per_axis = []
    for axis, limits in ((0, rules.lim_v), (1, rules.lim_h)):
        atoms: Atoms = ((0.0, 1.0),)
        for i, j in zip(idx, idx[1:]):
            atoms = atoms_leg(atoms, float(rules.leg_growth(i, j)), float(limits[j]))
            if rules.corr_axis[j] == axis:
                atoms = atoms_correct(atoms, rules, j)
        per_axis.append(atoms_mass(atoms))
    return float(min(1.0, per_axis[0] * per_axis[1]))


def breaking_stations(instance: Instance, route: Sequence[int], ids: bool = True) -> list[int]:
    """The problem stations on the route whose failure alone breaks it (addressed like ``route``)."""
    rules = instance.rules
    idx = instance.indices_of(route) if ids else list(route)
    out = []
    for k in idx:
        if rules.can_fail(k) and not simulate(instance, idx, failed=[k], ids=False).feasible:
            out.append(int(instance.ids[k]) if ids else k)
    return out


def paper_breaks_allowed(p: float, p_min: float) -> float:
    """The paper model's chance constraint as a count: the largest number ``b`` of stations
    whose lone failure breaks the route with ``p ** b >= p_min`` (``inf``: any number)."""
    if p >= 1.0 or p_min <= 0:
        return math.inf
    if p <= 0.0 or p_min >= 1.0:
        return 0
    return math.floor(math.log(p_min) / math.log(p) + 1e-9)


def paper_probability(instance: Instance, route: Sequence[int], ids: bool = True) -> float:
    """The seed paper's figure: ``p ** (number of stations whose lone failure breaks the route)``."""
    if not simulate(instance, route, ids=ids).feasible:
        return 0.0
    return float(instance.params.p ** len(breaking_stations(instance, route, ids=ids)))


# -- Monte Carlo ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Estimate:
    """A binomial estimate with its Wilson score interval."""

    successes: int
    trials: int
    low: float
    high: float
    confidence: float

    @property
    def value(self) -> float:
        return self.successes / self.trials if self.trials else float("nan")

    def __contains__(self, x: float) -> bool:
        return self.low <= x <= self.high


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> Estimate:
    """Wilson score interval for a binomial proportion."""
    if trials <= 0:
        return Estimate(successes, trials, 0.0, 1.0, confidence)
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    phat = successes / trials
    den = 1 + z * z / trials
    centre = (phat + z * z / (2 * trials)) / den
    half = z * math.sqrt(phat * (1 - phat) / trials + z * z / (4 * trials * trials)) / den
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends: no rounding residue
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return Estimate(successes, trials, low, high, confidence)


def monte_carlo_probability(instance: Instance, route: Sequence[int], samples: int = 100_000, seed: int = 0,
                            confidence: float = 0.95, ids: bool = True) -> Estimate:
    """Estimate the success probability by sampling failures with the env's convention
    (:meth:`Rules.draw_failure`), vectorised over samples."""
    if samples <= 0:
        raise ArgumentError(f"samples={samples} must be positive")
    idx = instance.indices_of(route) if ids else list(route)
    rules = instance.rules
    u = np.random.default_rng(seed).random((samples, len(idx)))
    failed = np.column_stack([rules.draw_failure(j, u[:, k]) for k, j in enumerate(idx)])
    ok = simulate_batch(instance, idx, failed, ids=False)
    return wilson_interval(int(ok.sum()), samples, confidence)
