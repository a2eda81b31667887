"""The ``uavgbs`` command line: solve, check, generate (and the commands other modules add).

Errors in what the user gave (files, parameters, routes) are printed as one line on
stderr with exit status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import sys
from typing import Callable, Sequence

from uavgbs_env.errors import EXIT_USAGE, UAVGBSError, UsageError
from uavgbs_env.instance import Instance
from uavgbs_env.params import PRESETS, parse_overrides


def add_instance_args(p: argparse.ArgumentParser, required: bool = False) -> None:
    """The instance options every command shares."""
    p.add_argument("--instance", default="generated", required=required, metavar="FILE|generated[:N[:SEED]]",
                   help="instance file (.xlsx, .csv, .json) or a generated instance (default: generated, "
                        "i.e. 200 stations, seed 0)")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help="parameter preset (required for .xlsx/.csv files; generated instances default to ds1)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                   help="override one parameter, e.g. --set alpha1=20 --set p=0.9 (repeatable)")


def instance_from_args(args: argparse.Namespace) -> Instance:
    from uavgbs_env.loaders import resolve_instance

    return resolve_instance(args.instance, preset=args.preset, overrides=parse_overrides(args.overrides))


def _parse_route(text: str) -> list[int]:
    parts = text.replace(",", " ").split()
    try:
        return [int(x) for x in parts]
    except ValueError:
        raise UsageError(f"--route {text!r}: expected node ids separated by spaces, e.g. \"0 503 294 612\"") from None


def _parse_p_min(value: str) -> float:
    try:
        p = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"{value!r} must be a probability in [0, 1]")
    return p


# -- solve -----------------------------------------------------------------------------
def _cmd_solve(args: argparse.Namespace) -> int:
    inst = instance_from_args(args)
    if args.adaptive:
        from baselines.adaptive import solve_adaptive_cli

        return solve_adaptive_cli(inst, args)
    if args.budget is not None:
        raise UsageError("--budget needs --adaptive")
    if args.method == "labels":
        from baselines.labels import solve

        plan = solve(inst, order=args.order, p_min=args.p_min, prob_model=args.prob_model,
                     time_limit=args.time_limit, max_stations=args.max_stations)
    else:
        if args.max_stations is not None:
            raise UsageError("--max-stations is supported by --method labels only")
        from baselines.milp import solve_milp

        plan = solve_milp(inst, order=args.order, p_min=args.p_min, prob_model=args.prob_model,
                          solver=args.solver, time_limit=args.time_limit, mip_gap=args.mip_gap,
                          threads=args.threads, warm_start=args.warm_start, log=args.log, export=args.export)
    if args.json:
        print(plan.to_json())
    else:
        print(plan.summary())
        if plan.found:
            from uavgbs_env.route import simulate

            print()
            print(simulate(inst, plan.route).table())
    if args.plot and plan.found:
        from uavgbs_env.render import save_route_figure

        save_route_figure(inst, plan.route, args.plot, title=f"{inst.name}: {plan.method}, {plan.count} stations, "
                                                             f"{plan.length:.1f} m")
        if not args.json:
            print(f"figure written to {args.plot}")
    return 0 if plan.status in ("optimal", "feasible", "time_limit") else 1


# -- check -----------------------------------------------------------------------------
def _cmd_check(args: argparse.Namespace) -> int:
    from uavgbs_env.probability import breaking_stations, exact_probability, paper_probability
    from uavgbs_env.route import simulate

    inst = instance_from_args(args)
    route = _parse_route(args.route)
    failed = _parse_route(args.fail) if args.fail else []
    trace = simulate(inst, route, failed=failed)
    nominal_ok = simulate(inst, route).feasible if failed else trace.feasible
    p_exact = exact_probability(inst, route) if nominal_ok else 0.0
    p_paper = paper_probability(inst, route) if nominal_ok else 0.0
    if args.json:
        out = {"feasible": trace.feasible, "reason": trace.reason, "broken_at": trace.broken_at,
               "count": trace.count, "length": trace.length, "route": trace.route, "failed": failed,
               "success_probability": p_exact, "paper_probability": p_paper,
               "breaking_stations": breaking_stations(inst, route) if nominal_ok else [],
               "legs": [r.__dict__ for r in trace.legs]}
        print(json.dumps(out))
    else:
        label = f" with failures at {', '.join(map(str, failed))}" if failed else ""
        print(f"{inst.summary()}\nroute{label}:")
        print(trace.table())
        if nominal_ok:
            print(f"success probability (all corrections at risk): exact {p_exact:.6g}, paper {p_paper:.6g}")
            br = breaking_stations(inst, route)
            print("stations whose failure alone breaks the route: " + (", ".join(map(str, br)) or "none"))
    if args.plot:
        from uavgbs_env.render import save_route_figure

        save_route_figure(inst, route, args.plot, failed=failed, title=f"{inst.name}: route check")
    return 0 if trace.feasible else 1


# -- generate --------------------------------------------------------------------------
def _cmd_generate(args: argparse.Namespace) -> int:
    from uavgbs_env.generator import generate
    from uavgbs_env.loaders import save_instance
    from uavgbs_env.params import get_preset

    params = get_preset(args.preset or "ds1").with_overrides(parse_overrides(args.overrides))
    from baselines.labels import is_feasible

    inst = generate(args.stations, seed=args.seed, params=params, require_feasible=is_feasible if args.feasible else None, density=args.density)
    save_instance(inst, args.out)
    print(f"{inst.summary()}\nwritten to {args.out}")
    return 0


# -- parser ----------------------------------------------------------------------------
Command = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uavgbs", description="UAV routing under navigation drift with "
                                     "ground-based correction stations (PROBLEM.md).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("solve", help="exact lexicographic optimum (labels or MILP), or the adaptive optimum")
    add_instance_args(p)
    p.add_argument("--p-min", type=_parse_p_min, default=None, help="chance constraint: success probability >= P")
    p.add_argument("--prob-model", choices=("exact", "paper"), default="exact",
                   help="probability model of the chance constraint (default: exact)")
    p.add_argument("--order", choices=("count-first", "length-first"), default="count-first",
                   help="lexicographic order (default: count-first, the seed paper's)")
    p.add_argument("--method", choices=("labels", "milp"), default="labels",
                   help="labels: fast exact combinatorial solver; milp: Pyomo model (the paper's method)")
    p.add_argument("--max-stations", type=int, default=None, metavar="K",
                   help="station budget (labels): e.g. with --order length-first, the shortest route with <= K stations")
    p.add_argument("--solver", default="highs", help="Pyomo solver for --method milp (default: highs)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S", help="time limit in seconds")
    p.add_argument("--mip-gap", type=float, default=None, help="relative MIP gap for --method milp")
    p.add_argument("--threads", type=int, default=None, help="solver threads for --method milp")
    p.add_argument("--warm-start", action="store_true", help="--method milp: start from the labels solver's route")
    p.add_argument("--log", action="store_true", help="--method milp: show the solver's log")
    p.add_argument("--export", default=None, metavar="FILE.lp|FILE.mps", help="--method milp: write the model")
    p.add_argument("--adaptive", action="store_true", help="closed-loop optimum under failures (see --budget)")
    p.add_argument("--budget", type=int, default=None, metavar="K", help="--adaptive: at most K stations per branch")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="save the route map and error profile")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_solve)

    p = sub.add_parser("check", help="simulate a route: feasibility, length, probabilities, error trace")
    add_instance_args(p)
    p.add_argument("--route", required=True, help='node ids, A first and B last, e.g. "0 503 294 612"')
    p.add_argument("--fail", default=None, help="comma-separated problem stations whose correction fails")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="save the route map and error profile")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("generate", help="write a seeded random instance")
    p.add_argument("--stations", type=int, required=True, help="number of stations")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output file (.csv or .json; JSON keeps the parameters)")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None, help="parameters stored in JSON (default ds1)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--feasible", action="store_true", help="redraw until a route to B exists")
    p.add_argument("--density", choices=["contest", "generator"], default=None, help="grow the box with --stations at this station density (contest: dataset 1's)")
    p.set_defaults(func=_cmd_generate)

    for module in EXTRA_COMMANDS:
        if importlib.util.find_spec(module) is not None:
            importlib.import_module(module).register(sub)
    return parser


# Commands contributed by other modules: each has ``register(subparsers)`` adding a
# parser whose ``func`` runs it (kept out of this file so heavy imports stay lazy).
EXTRA_COMMANDS: list[str] = ["uavgbs.evaluate_cli", "uavgbs.reproduce.cli"]


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UAVGBSError as exc:
        print(f"uavgbs: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("uavgbs: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `uavgbs solve | head`: the reader left, nothing to report
        sys.stderr.close()
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
