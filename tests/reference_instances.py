"""Small instances for brute-force comparisons (shared by the test modules)."""

from __future__ import annotations

import numpy as np

from uavgbs_env.generator import GeneratorConfig, generate
from uavgbs_env.instance import Instance
from uavgbs_env.params import get_preset

SMALL = GeneratorConfig(n_stations=15, box=(50_000.0, 20_000.0, 3_000.0), problem_ratio=0.5)


def small_instance(seed: int, n_stations: int | None = None) -> Instance:
    """A seeded instance of 12-18 stations in a 50 x 20 x 3 km box under ds1 parameters:
    about two thirds are feasible and the chance constraint often binds."""
    n = n_stations if n_stations is not None else 12 + seed % 7
    cfg = GeneratorConfig(n_stations=n, box=SMALL.box, problem_ratio=SMALL.problem_ratio)
    return generate(config=cfg, seed=seed)


def revisit_instance(seed: int, extra: int = 8) -> Instance:
    """An instance whose best walk revisits a station (PROBLEM.md, "Not to be missed").

    In kilometres with delta = 1/km under ds1 limits: A at 0, a V station at 14, an H
    station 11 km off the axis beside it, B at 33 km. The walk A V H V B (v peaks at 22 on
    the way back to V) is feasible, but V can be used only once in an elementary route, so
    elementary routes need the extra stations, which are scattered at random with jitter.
    """
    rng = np.random.default_rng(seed)
    km = 1000.0

    def j(s):
        return rng.uniform(-s, s)

    a = [0.0, 0.0, 0.0]
    v1 = [14 * km + j(300), j(300), 0.0]
    h1 = [v1[0] + j(300), v1[1] + 11 * km + j(200), 0.0]
    b = [33 * km + j(400), j(300), 0.0]
    pts = [a, v1, h1]
    kinds = ["A", "V", "H"]
    for _ in range(extra):  # off the corridor, so that they rarely make a shortcut
        side = 1 if rng.uniform() < 0.5 else -1
        pts.append([rng.uniform(0, 36 * km), side * rng.uniform(9 * km, 16 * km), rng.uniform(-1 * km, 1 * km)])
        kinds.append("V" if rng.uniform() < 0.5 else "H")
    pts.append(b)
    kinds.append("B")
    n = len(pts)
    problem = np.zeros(n, dtype=bool)
    problem[1:-1] = rng.uniform(size=n - 2) < 0.4
    return Instance(np.arange(n), np.array(pts), np.array(kinds), problem, get_preset("ds1"),
                    name=f"revisit:{seed}")


def brute_force_adaptive(inst: Instance, K: int) -> tuple[float, float, float]:
    """(P, E[L], E[L * 1{success}]) of the lexicographic adaptive optimum with budget ``K``, by
    backward induction over full histories (every next node at every history; full visited set, no
    memo, no bounds, no segments): the outcome of each correction that can fail branched with its
    station's own weights ``p_j`` and ``1 - p_j`` (``Instance.reliability``: the instance's ``p``
    at every problem station in the scalar case), a state without any successful continuation
    worth (0, 0) (the mission is aborted there)."""
    r = inst.rules

    def V(i, v, h, k, visited):
        best = (0.0, 0.0, 0.0)
        for j in range(inst.n):
            if j in visited or j == inst.start or (inst.is_station[j] and k + 1 > K):
                continue
            va, ha = r.leg(i, j, v, h)
            if r.violation(j, va, ha) is not None:
                continue
            d = float(inst.dist[i, j])
            if j == inst.dest:
                val = (1.0, d, d)
            else:
                q = float(inst.reliability[j])
                outs = [(q, False), (1 - q, True)] if r.can_fail(j) else [(1.0, False)]
                P = L = LS = 0.0
                for w, failed in outs:
                    vo, ho = r.correct(j, va, ha, failed)
                    Pc, Lc, LSc = V(j, float(vo), float(ho), k + 1, visited | {j})
                    P, L, LS = P + w * Pc, L + w * Lc, LS + w * LSc
                val = (P, d + L, d * P + LS) if P > 0 else (0.0, 0.0, 0.0)
            if val[0] > best[0] + 1e-12 or (val[0] >= best[0] - 1e-12 and val[1] < best[1] - 1e-6):
                best = val
        return best

    return V(inst.start, 0.0, 0.0, 0, frozenset([inst.start]))
