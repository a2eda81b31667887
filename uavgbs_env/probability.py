"""Mission-success probability of a fixed route (PROBLEM.md, "Chance constraint").

``exact``: the probability over independent failures of every problem station on the
route. The two errors evolve independently (a V station's correction never touches
``h`` and vice versa, and each arrival condition is one test on ``v`` and one on ``h``),
so success = (every v test holds) and (every h test holds), two independent events. Per
axis we carry the distribution of the current error over the surviving failure patterns
as a few *atoms* (value, mass): a correction at station ``j`` sends an atom to 0 with
probability ``p_j`` (the station's reliability, :attr:`Instance.reliability`) and to
``min(e, cap)`` otherwise, and equal values merge, so the cost is linear in the
route length in practice instead of ``2^m`` for ``m`` problem stations.

``paper``: the seed paper's figure, the product of ``p_j`` over the problem stations
whose failure alone (every other correction succeeding) breaks the route (``p ** b``
with one scalar ``p``). It is never below ``exact``. Its chance constraint is one test
in log space, :func:`paper_log_floor`, shared by the label solver and the MILP.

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
LOG_P_TOL = 1e-9  # the paper model's log-space comparisons get this slack (0.8 ** 2 is 0.6400000000000001)


# -- atom arithmetic (one axis) ----------------------------------------------------------
def atoms_leg(atoms: Atoms, growth: float, limit: float) -> Atoms:
    """Fly a leg adding ``growth`` and arrive under ``limit`` (tolerance included): the
    atoms whose error breaks the limit are dropped (those failure patterns fail there)."""
    return tuple((e + growth, m) for e, m in atoms if e + growth <= limit)


def atoms_correct(atoms: Atoms, rules: Rules, j: int) -> Atoms:
    """Correct this axis at station ``j`` (rules 2/3 and 6; success with probability ``p_j``)."""
    total = sum(m for _, m in atoms)
    p = rules.p_list[j]
    if p >= 1.0:  # Rules.can_fail(j) is false
        return ((0.0, total),) if total > 0 else ()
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


def atoms_ratio(a: Atoms, b: Atoms) -> float:
    """``min over t`` of (mass of ``a`` on [0, t]) / (mass of ``b`` on [0, t]), over the ``t``
    where ``b`` has mass (``inf`` when ``b`` has none): the largest ``r`` with
    ``E_a[f] >= r E_b[f]`` for every non-increasing ``f >= 0`` (such an ``f`` is a non-negative
    combination of the indicators of [0, t], and the ratio of two such combinations is at
    least the smallest ratio of their terms; between ``b``'s atoms its mass is constant and
    ``a``'s can only grow, so ``b``'s atoms are the only ``t`` to check).
    :func:`atoms_dominate` is ``atoms_ratio >= 1`` up to its tolerance."""
    ia, fa, fb, r = 0, 0.0, 0.0, math.inf
    for e, m in b:
        fb += m
        while ia < len(a) and a[ia][0] <= e:
            fa += a[ia][1]
            ia += 1
        q = fa / fb
        if q < r:
            r = q
    return r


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


def paper_log_floor(p_min: float) -> float:
    """The paper model's chance constraint ``prod p_j >= p_min`` in log space: a route whose
    breaking stations' ``sum log p_j`` is at least this value meets it (``-inf``: any route;
    0: no breaking station). The one test of the label solver, the MILP and its pruning."""
    if p_min <= 0:
        return -math.inf
    if p_min >= 1.0:
        return 0.0
    return math.log(p_min) - LOG_P_TOL


def log_p(p: float) -> float:
    """``log p`` of a success probability (``-inf`` at 0: that station's break is never allowed)."""
    return math.log(p) if p > 0 else -math.inf


def paper_breaks_allowed(p_values: float | Sequence[float], p_min: float) -> float:
    """The most stations whose lone failure may break a route under the paper constraint,
    the breaking stations drawn from ``p_values`` (their success probabilities; one float:
    any number of stations of that ``p``), most reliable first (``inf``: any number). With one
    ``p`` this is the largest ``b`` with ``p ** b >= p_min``; with several, an upper bound
    on the breaking stations of any route that meets the constraint."""
    floor = paper_log_floor(p_min)
    if isinstance(p_values, (int, float)):
        if p_values >= 1.0 or floor == -math.inf:
            return math.inf
        lp = log_p(float(p_values))
        if lp == -math.inf or floor >= 0.0:
            return 0
        return math.floor(floor / lp + 1e-9)  # slack: an upper bound on what the sums allow
    ps = sorted((float(q) for q in p_values if q < 1.0), reverse=True)
    if floor == -math.inf:
        return math.inf
    total, b = 0.0, 0
    for q in ps:
        total += log_p(q)
        if total < floor - LOG_P_TOL:  # slack, as above
            break
        b += 1
    return b


def paper_product(p_values: Sequence[float]) -> float:
    """The paper model's figure from the breaking stations' ``p_j``: the product over the
    distinct values ``q`` of ``q ** (how many)``, so one scalar ``p`` gives ``p ** b`` exactly."""
    counts: dict[float, int] = {}
    for q in p_values:
        counts[float(q)] = counts.get(float(q), 0) + 1
    return math.prod(q ** c for q, c in sorted(counts.items()))


def paper_probability(instance: Instance, route: Sequence[int], ids: bool = True) -> float:
    """The seed paper's figure: the product of ``p_j`` over the stations whose lone failure
    breaks the route (``p ** b`` with one scalar ``p``)."""
    if not simulate(instance, route, ids=ids).feasible:
        return 0.0
    brk = breaking_stations(instance, route, ids=ids)
    idx = instance.indices_of(brk) if ids else brk
    return float(paper_product([instance.reliability[k] for k in idx]))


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
