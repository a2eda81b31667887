"""Periodic evaluation and model selection during training: the reference solutions of the
evaluation instances, the gap evaluation of an agent, the lexicographic selection key
(:func:`score`) and the held-out instances.

Gap definitions (the same as the evaluation report): *count gap* = agent's station count
minus the optimum's; *length gap* = ``100 * (L_agent / L_opt - 1)`` in %, reported only
at equal count; *feasibility rate* = fraction of evaluated instances on which the
deterministic agent reaches B.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from baselines.heuristics import beam_search, failure_draws, greedy
from baselines.labels import is_feasible, solve
from baselines.plan import gap_to_optimum
from uavgbs_env.distribution import InstanceDistribution
from uavgbs_env.instance import Instance

from .config import TrainConfig, training_distribution
from .rollout import Agent, run_agent
from .solver import fly_episodes

HELD_OUT_SEED = 10_000  # generated evaluation instances use seeds from here (training draws from the env's rng)


# -- reference solutions ---------------------------------------------------------------------------
@dataclass
class Reference:
    """An evaluation instance with its exact optimum and heuristic routes."""

    instance: Instance
    optimum: Any  # Plan
    greedy: Any
    beam: Any

    def row(self) -> dict[str, Any]:
        def p(plan):
            return {"status": plan.status, "count": plan.count, "length": plan.length, "route": plan.route,
                    "seconds": plan.seconds}
        return {"instance": self.instance.name, "optimum": p(self.optimum), "greedy": p(self.greedy),
                "beam": p(self.beam)}


def references(instances: list[Instance]) -> list[Reference]:
    return [Reference(i, solve(i), greedy(i), beam_search(i, 16)) for i in instances]


# -- evaluation during training ---------------------------------------------------------------------
def evaluate_agent(agent: Agent, refs: list[Reference], failures: bool = False, episodes: int = 0,
                   seed: int = 0, failure_instances: list[Instance] | None = None) -> dict[str, Any]:
    """Deterministic routes on every reference instance (failures off); with ``failures``
    ``episodes`` closed-loop episodes on the first one, and with ``failure_instances``
    ``episodes`` on each of those (common random draws per instance; :func:`evaluate_failures`)."""
    rows: list[dict[str, Any]] = []
    for r in refs:
        ep = run_agent(agent, r.instance)
        cg, lg = gap_to_optimum(ep.count if ep.success else None, ep.length, r.optimum)
        ratio = ep.length / r.optimum.length if ep.success and r.optimum.found else math.nan
        rows.append({"success": ep.success, "count": ep.count if ep.success else None,
                     "length": ep.length if ep.success else None, "count_gap": cg, "length_gap": lg,
                     "length_ratio": ratio, "route": ep.route})
    out: dict[str, Any] = {
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "mean_count_gap": _nanmean([r["count_gap"] for r in rows]),
        "optimal_count_rate": float(np.mean([r["count_gap"] == 0 for r in rows])),
        "mean_length_gap": _nanmean([r["length_gap"] for r in rows]),
        # at any count: the curve moves even while the count gap is not 0
        "mean_length_ratio": _nanmean([r["length_ratio"] for r in rows]),
    }
    if len(rows) == 1:
        out.update(count=rows[0]["count"], length=rows[0]["length"], route=rows[0]["route"])
    if failures and episodes > 0:
        out.update(evaluate_failures(agent, [refs[0].instance], episodes, seed))
    elif failure_instances and episodes > 0:
        out.update(evaluate_failures(agent, failure_instances, episodes, seed))
    return out


def evaluate_failures(agent: Agent, instances: list[Instance], episodes: int, seed: int) -> dict[str, float]:
    """``episodes`` closed-loop episodes per instance with random correction failures (each
    instance's own ``p`` and ``cap``; the draws of :func:`baselines.heuristics.failure_draws`
    with ``seed``, so every model of a run meets the same failures). Pooled over the
    episodes: the success rate, the mean length and station count of the successes, and
    the mean of length / |AB| (comparable across instances)."""
    ok: list[tuple[float, int, float]] = []
    for inst in instances:
        u = failure_draws(inst, episodes, seed)
        ab = inst.distance(inst.start, inst.dest)
        for ep in fly_episodes(agent, inst, u):  # batched: run_agent's episodes
            if ep.success:
                ok.append((ep.length, ep.count, ep.length / ab))
    total = episodes * len(instances)
    return {"failure_success_rate": len(ok) / total if total else math.nan,
            "failure_mean_length": float(np.mean([o[0] for o in ok])) if ok else math.nan,
            "failure_mean_count": float(np.mean([o[1] for o in ok])) if ok else math.nan,
            "failure_mean_length_ratio": float(np.mean([o[2] for o in ok])) if ok else math.nan}


def _nanmean(xs) -> float:
    a = np.array([x for x in xs if x is not None], dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan


def score(ev: dict[str, Any], failures: bool, distribution: bool = False) -> tuple:
    """Lexicographic model-selection key (larger is better).

    - one instance with failures: failure success, then deterministic success and count gap,
      then station count and length under failures;
    - ``distribution`` (the generalist, one model for both modes) with a failure evaluation:
      the optimal-count rate of the deterministic routes plus the pooled failure success
      rate (the issue's two headline targets, equal weight), then deterministic success, then
      the length gap. Success alone first picked, in run 19, a final model at 97 % success but
      88 % optimal count over its clone's 94 % / 91 % (docs/pretrained.md);
    - otherwise: success, optimal-count rate, count gap, length gap."""
    def neg(x):
        return -x if x is not None and math.isfinite(x) else -math.inf
    if failures and "failure_success_rate" in ev:
        # the deterministic count gap before the failure figures: fine-tuned with failures only, a model
        # once kept 100 % failure success while its failures-off route grew to 39 stations (9 optimal)
        return (ev["failure_success_rate"], ev["success_rate"], neg(ev["mean_count_gap"]),
                neg(ev.get("failure_mean_count")), neg(ev.get("failure_mean_length")))
    if distribution and "failure_success_rate" in ev:
        return (round(ev["optimal_count_rate"] + ev["failure_success_rate"], 9), ev["success_rate"],
                neg(ev["mean_length_gap"]))
    return (ev["success_rate"], ev["optimal_count_rate"], neg(ev["mean_count_gap"]), neg(ev["mean_length_gap"]))


def held_out_instances(count: int, seed: int = HELD_OUT_SEED, distribution=None) -> list[Instance]:
    """``count`` instances of ``distribution`` (default: the training distribution) that training
    never draws (its slots use ``default_rng([seed, k])`` streams; these use
    ``default_rng(seed + j)``), each with a deterministic route (the exact solver decides)."""
    dist = distribution if distribution is not None else InstanceDistribution()
    out: list[Instance] = []
    j = 0
    while len(out) < count:
        inst = dist.sample(np.random.default_rng(seed + j), name=f"held-out:{seed + j}")
        j += 1
        if is_feasible(inst):
            out.append(inst)
    return out


FAILURE_EVAL_SEED = HELD_OUT_SEED + 10_000  # the failure evaluation's instances: other seeds than the routes'


def failure_eval_instances(cfg: TrainConfig) -> list[Instance]:
    """``--distribution``'s failure evaluation: ``eval_failure_instances`` held-out instances
    (seeds from :data:`FAILURE_EVAL_SEED`, apart from the deterministic evaluation's and from
    the benchmark's), flown ``eval_failure_episodes`` times each at every evaluation."""
    if not cfg.distribution or cfg.eval_failure_instances < 1 or cfg.eval_failure_episodes < 1:
        return []
    return held_out_instances(cfg.eval_failure_instances, seed=FAILURE_EVAL_SEED, distribution=training_distribution(cfg))
