"""The registry behind ``uavgbs solve --method NAME``: one entry per method, each a function
``(instance, args, time_limit) -> Plan`` and the options only it accepts (any other
method given them is refused, never silently ignored)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass

from baselines.plan import Plan
from uavgbs_env.errors import UsageError
from uavgbs_env.instance import Instance

from .args import check_seed


@dataclass(frozen=True)
class Solver:
    run: Callable[[Instance, argparse.Namespace, float | None], Plan]
    help: str
    own: tuple[str, ...] = ()  # option dests only this method accepts


def _labels(inst: Instance, args: argparse.Namespace, tl: float | None) -> Plan:
    from baselines.labels import solve

    return solve(inst, order=args.order, p_min=args.p_min, prob_model=args.prob_model, time_limit=tl,
                 max_stations=args.max_stations)


def _milp(inst: Instance, args: argparse.Namespace, tl: float | None) -> Plan:
    from baselines.milp import solve_milp

    return solve_milp(inst, order=args.order, p_min=args.p_min, prob_model=args.prob_model, solver=args.solver,
                      time_limit=tl, mip_gap=args.mip_gap, threads=args.threads, warm_start=args.warm_start,
                      log=args.log, export=args.export)


def _agent(inst: Instance, args: argparse.Namespace, tl: float | None) -> Plan:
    import agents
    from agents.solver import check_samples, solve_agent

    if args.p_min is not None or args.order != "count-first" or args.prob_model != "exact":
        raise UsageError("--method agent flies the deterministic problem (fewest stations, then shortest): "
                         "drop --p-min / --order / --prob-model")
    if tl is not None:
        raise UsageError("--method agent has no time limit (a rollout takes milliseconds): drop --time-limit")
    if args.samples < 0:
        raise UsageError(f"--samples {args.samples}: must be >= 0")
    if args.sampling != DEFAULTS["sampling"] and args.samples == 0:
        raise UsageError(f"--sampling {args.sampling} draws the --samples K rollouts: give --samples K (K >= 1)")
    if args.temperature is not None and args.samples == 0:
        raise UsageError(f"--temperature {args.temperature} shapes the --samples K rollouts: give --samples K (K >= 1)")
    if args.temperature is not None and not args.temperature > 0:  # also refuses nan
        raise UsageError(f"--temperature {args.temperature}: must be > 0")
    if args.multistart < 0:
        raise UsageError(f"--multistart {args.multistart}: must be >= 0 (more than the candidates at A means all)")
    check_seed(args.seed)
    if args.model is not None and not args.model.strip():
        raise UsageError("--model '': give a model .zip, a train.py folder, or pretrained")
    check_samples(inst, args.samples)
    agent = agents.load(args.model if args.model is not None else agents.PRETRAINED)
    agents.use_inference_threads()
    return solve_agent(inst, agent, samples=args.samples, seed=args.seed, multistart=args.multistart,
                       sampling=args.sampling, temperature=args.temperature)  # None: the sampling's default


SOLVERS: dict[str, Solver] = {
    "labels": Solver(_labels, "fast exact combinatorial solver (default)", ("max_stations",)),
    "milp": Solver(_milp, "Pyomo + HiGHS model (the seed paper's method)",
                   ("export", "mip_gap", "threads", "warm_start", "log", "solver")),
    "agent": Solver(_agent, "the trained policy (--model PATH|pretrained, --samples K, --multistart K): a route, "
                    "not a proof", ("model", "samples", "sampling", "temperature", "seed", "multistart")),
}
DEFAULTS = {"max_stations": None, "export": None, "mip_gap": None, "threads": None, "warm_start": False,
            "log": False, "solver": "highs", "model": None, "samples": 0, "sampling": "distinct", "seed": 0,
            "multistart": 0, "temperature": None}


def check_options(method: str, args: argparse.Namespace) -> None:
    """Refuse an option that belongs to another method."""
    for name, solver in SOLVERS.items():
        if name == method:
            continue
        for dest in solver.own:
            if dest in SOLVERS[method].own:
                continue
            if getattr(args, dest, DEFAULTS[dest]) != DEFAULTS[dest]:
                raise UsageError(f"--{dest.replace('_', '-')} is for --method {name}, not --method {method}")
