"""Re-checking a policy with the rules: exact evaluation of every branch and Monte Carlo."""

from __future__ import annotations

import numpy as np

from uavgbs_env.flight import fly
from uavgbs_env.instance import Instance

from .policy import AdaptivePolicy, PolicyError, PolicyNode


class Evaluation:
    """What a policy achieves, computed by flying every branch through the rules."""

    __slots__ = ("success_probability", "expected_length", "expected_length_success", "branches",
                 "max_stations", "repeats")

    def __init__(self) -> None:
        self.success_probability = self.expected_length = self.expected_length_success = 0.0
        self.branches = self.max_stations = 0
        self.repeats: set[int] = set()

    @property
    def expected_length_given_success(self) -> float | None:
        p = self.success_probability
        return self.expected_length_success / p if p > 0 else None


def evaluate_policy(instance: Instance, policy: AdaptivePolicy, allow_repeats: bool = False,
                    annotate: bool = True) -> Evaluation:
    """Fly every branch of ``policy`` with :class:`uavgbs_env.rules.Rules` (rules 1-6) and return
    its success probability, expected length and expected length on successful branches.

    Raises :class:`PolicyError` when a leg breaks an arrival condition in the true state, a
    branch uses more than ``policy.budget`` stations, a segment ends at a station that cannot
    fail or passes a problem station without branching on its outcome, or (unless ``allow_repeats``: then they are collected in ``.repeats``) a branch
    visits a station twice. With ``annotate`` the nodes' ``probability`` and
    ``expected_length`` are set from this evaluation."""
    rules = instance.rules
    if policy.node_ids != [int(x) for x in instance.ids]:
        raise PolicyError(f"the policy was made for another instance ({policy.instance!r})")
    ev = Evaluation()
    start, dest = instance.start, instance.dest

    def walk(node: PolicyNode, i: int, v: float, h: float, seen: set[int], count: int) -> tuple[float, float, float]:
        if node.is_abort:
            ev.branches += 1
            ev.max_stations = max(ev.max_stations, count)
            out = (0.0, 0.0, 0.0)
        else:
            ln = 0.0
            seen = set(seen)
            idx = [instance.index_of(m) for m in node.segment]
            for t, j in enumerate(idx):
                last = t == len(idx) - 1
                if j == start:
                    raise PolicyError("a policy cannot return to A")
                if j in seen:
                    if not allow_repeats:
                        raise PolicyError(f"a branch visits node {instance.ids[j]} twice (rule 5)")
                    ev.repeats.add(j)
                seen.add(j)
                if j == dest and not last:
                    raise PolicyError("a segment continues after B")
                if instance.is_station[j]:
                    count += 1
                    if count > policy.budget:
                        raise PolicyError(f"a branch visits more than {policy.budget} stations")
                ln += float(instance.dist[i, j])
                if last and j != dest:
                    if not rules.can_fail(j):
                        raise PolicyError(f"segment ends at station {instance.ids[j]}, which cannot fail")
                    if not node.reveals:
                        raise PolicyError(f"segment ends at problem station {instance.ids[j]} without outcomes")
                    ok = fly(rules, i, j, v, h, False)
                    if ok.violation is not None:
                        raise PolicyError("policy flies an infeasible leg: "
                                          + ok.violation.describe(int(instance.ids[j])))
                    bad_leg = fly(rules, i, j, v, h, True)
                    assert node.success is not None and node.failure is not None  # reveals: both are set
                    Ps, Ls, LSs = walk(node.success, j, ok.v_out, ok.h_out, seen, count)
                    Pf, Lf, LSf = walk(node.failure, j, bad_leg.v_out, bad_leg.h_out, seen, count)
                    p = rules.p_list[j]
                    P = p * Ps + (1 - p) * Pf
                    out = (P, ln + p * Ls + (1 - p) * Lf, ln * P + p * LSs + (1 - p) * LSf)
                    break
                if rules.can_fail(j):
                    raise PolicyError(f"a segment passes problem station {instance.ids[j]} without branching "
                                      f"on its outcome")
                leg = fly(rules, i, j, v, h, False)
                if leg.violation is not None:
                    raise PolicyError("policy flies an infeasible leg: " + leg.violation.describe(int(instance.ids[j])))
                v, h = leg.v_out, leg.h_out
                i = j
            else:
                if node.reveals or idx[-1] != dest:
                    raise PolicyError("a segment without outcomes must end at B")
                ev.branches += 1
                ev.max_stations = max(ev.max_stations, count)
                out = (1.0, ln, ln)
        if annotate:
            node.probability, node.expected_length = out[0], out[1]
        return out

    P, L, LS = walk(policy.root, start, 0.0, 0.0, {start}, 0)
    ev.success_probability, ev.expected_length, ev.expected_length_success = P, L, LS
    return ev


def monte_carlo_policy(instance: Instance, policy: AdaptivePolicy, episodes: int = 10_000, seed: int = 0,
                       confidence: float = 0.95):
    """Fly the policy with failures drawn by :meth:`Rules.draw_failure` (the env's convention)
    and return the success rate as a Wilson interval (:class:`uavgbs_env.probability.Estimate`)
    and the mean length flown."""
    from uavgbs_env.probability import wilson_interval

    rules = instance.rules
    rng = np.random.default_rng(seed)
    wins, total = 0, 0.0
    for _ in range(episodes):
        route, failed = [int(instance.ids[instance.start])], list[int]()
        i, v, h = instance.start, 0.0, 0.0
        while True:
            nxt = policy.next_id(route, failed)
            if nxt is None:
                break
            j = instance.index_of(nxt)
            fail = bool(rules.draw_failure(j, rng.random()))
            leg = fly(rules, i, j, v, h, fail)
            total += float(instance.dist[i, j])
            if leg.violation is not None:
                break
            v, h = leg.v_out, leg.h_out
            route.append(nxt)
            if fail:
                failed.append(nxt)
            if j == instance.dest:
                wins += 1
                break
            i = j
    return wilson_interval(wins, episodes, confidence), total / episodes

