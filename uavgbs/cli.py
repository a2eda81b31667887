"""The ``uavgbs`` command line: solve, check, generate (and the commands other modules add).

Errors in what the user gave (files, parameters, routes) are printed as one line on
stderr with exit status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import importlib.util
import math
import sys
from collections.abc import Callable, Sequence

from uavgbs_env.errors import EXIT_INTERRUPTED, EXIT_LIMIT, EXIT_USAGE, LimitError, UAVGBSError, UsageError, one_line
from uavgbs_env.instance import Instance
from uavgbs_env.params import PRESETS, parse_overrides

from .args import (
    add_instance_args,
    check_budget,
    check_plot,
    check_seed,
    instance_from_args,
    p_min_type,
    parse_route,
    remaining,
    time_limit,
)

TEXT_TREE_BRANCHES, TEXT_TREE_DEPTH = 64, 3  # the text tree of --adaptive is cut for larger policies


def _print_json(obj) -> None:
    from baselines.plan import strict_json

    print(strict_json(obj))


# -- solve -----------------------------------------------------------------------------
DEFAULT_ADAPTIVE_TIME_LIMIT = 600.0  # seconds: --adaptive can search for a long time


def _cmd_solve(args: argparse.Namespace) -> int:
    from baselines.plan import exit_status

    tl = time_limit(args)
    plot = check_plot(args.plot)
    if args.adaptive:
        if args.max_stations is not None:
            raise UsageError("--max-stations is for the fixed-route solvers; with --adaptive use --budget K")
        if args.export is not None:
            raise UsageError("--export is for --method milp; drop it with --adaptive")
        inst = instance_from_args(args)
        return _solve_adaptive(inst, args, tl, plot)
    if args.budget is not None:
        raise UsageError("--budget needs --adaptive")
    from .solvers import SOLVERS, check_options

    check_options(args.method, args)
    if args.export is not None:
        from uavgbs_env.paths import check_output_file

        check_output_file(args.export, "--export")
    inst = instance_from_args(args)
    plan = SOLVERS[args.method].run(inst, args, remaining(tl))  # the limit is of the whole run
    code = exit_status(plan.status, plan.found)
    if args.json:
        print(plan.to_json())
    else:
        print(plan.summary())
        if plan.status == "no_route":
            print(f"  no route found by {plan.method}: not a proof that none exists (a route may exist; "
                  f"try --method labels; exit status 4)")
        if plan.status == "time_limit":
            print("  stopped by the time limit: " + ("the route above is the best found, not proven optimal"
                                                      if plan.found else "no route found yet (exit status 3)"))
        if plan.found:
            from uavgbs_env.route import simulate

            print()
            print(simulate(inst, plan.route).table())
    if plot is not None and plan.found:
        from uavgbs_env.render import save_route_figure

        written = save_route_figure(inst, plan.route, plot, title=f"{inst.name}: {plan.method}, {plan.count} "
                                                                  f"stations, {plan.length:.1f} m")
        if not args.json:
            print(f"figure written to {written}")
    return code


def _solve_adaptive(instance: Instance, args: argparse.Namespace, tl: float | None, plot) -> int:
    """``uavgbs solve --adaptive (--budget K | --p-min P)``: the closed-loop optimum.

    With ``--p-min 1`` the label solver decides first (an adaptive policy succeeds on every
    branch iff some fixed route survives every failure: the all-failures branch is such a
    route, as errors only grow with failures), so an unreachable P = 1 is proven
    infeasible at once. The search runs under ``--time-limit`` (default
    :data:`DEFAULT_ADAPTIVE_TIME_LIMIT`, printed) and prints a line per budget tried."""
    import time

    from baselines.adaptive import solve_adaptive
    from uavgbs_env.errors import EXIT_INFEASIBLE, EXIT_LIMIT, EXIT_OK

    budget, p_min = args.budget, args.p_min
    if (budget is None) == (p_min is None):
        raise UsageError("--adaptive needs exactly one of --budget K or --p-min P")
    if budget is not None:
        check_budget(budget, "--budget")
    if args.method != "labels":
        raise UsageError("--adaptive has its own exact solver; drop --method")
    if args.prob_model != "exact":
        raise UsageError("--adaptive uses the true failure model (rule 6); drop --prob-model paper")
    if args.order != "count-first":
        raise UsageError("--adaptive maximises P(success), then minimises the expected length; drop --order")
    for opt, val in (("--mip-gap", args.mip_gap), ("--threads", args.threads)):
        if val is not None:
            raise UsageError(f"{opt} is for --method milp")
    if tl is None:
        tl = DEFAULT_ADAPTIVE_TIME_LIMIT
        print(f"uavgbs: --adaptive: time limit {tl:g} s (default; set --time-limit S)", file=sys.stderr)
    limit, tl = tl, remaining(tl)  # of the whole run: what the imports and loading left
    assert tl is not None
    t0 = time.perf_counter()
    max_budget = None
    if p_min is not None and p_min >= 1.0:
        from baselines.labels import solve

        fixed = solve(instance, p_min=1.0, prob_model="exact", time_limit=tl)
        if fixed.status == "infeasible":
            msg = "no policy reaches B on every failure branch: no fixed route survives all failures (label solver)"
            if args.json:
                _print_json({"status": "infeasible", "success_probability": None, "budget": None,
                             "p_min": p_min, "seconds": time.perf_counter() - t0, "reason": msg})
            else:
                print(f"adaptive [p_min=1] on {instance.name}: infeasible in {time.perf_counter() - t0:.3f} s\n"
                      f"  {msg}")
            return EXIT_INFEASIBLE
        if fixed.found:
            max_budget = fixed.count  # a P = 1 policy needs no more stations than that route
        tl = max(1e-3, tl - (time.perf_counter() - t0))

    def progress(level: dict) -> None:
        print(f"  budget {level['budget']}: P = {level['success_probability']:.6g} "
              f"({level['seconds']:.1f} s)", file=sys.stderr, flush=True)

    res = solve_adaptive(instance, budget=budget, p_min=p_min, time_limit=tl, max_budget=max_budget,
                         progress=None if args.json else progress)
    if args.json:
        d = res.to_dict()
        if res.status == "time_limit":
            d.setdefault("reason", f"stopped by the time limit ({limit:g} s) without an answer")
        _print_json(d)
    else:
        print(res.summary())
        if res.levels and p_min is not None:
            print("  budgets tried: " + ", ".join(f"{lv['budget']}: P={lv['success_probability']:.6g}"
                                                  for lv in res.levels))
        if res.policy is not None and res.success_probability:
            print()
            big = res.branches > TEXT_TREE_BRANCHES
            print(res.policy.render(max_depth=TEXT_TREE_DEPTH if big else None))
            if big:
                print(f"(tree cut at depth {TEXT_TREE_DEPTH} of {res.branches} branches; --json prints all of it)")
    if plot is not None and res.policy is not None and res.success_probability:
        from uavgbs_env.render import save_route_figure

        route, failed, _, prob = max((lf for lf in res.policy.leaves() if not lf[2].is_abort), key=lambda lf: lf[3])
        written = save_route_figure(instance, route, plot, failed=failed,
                                    title=f"{instance.name}: adaptive, most likely branch (prob {prob:.3g})")
        if not args.json:
            print(f"figure of the most likely branch written to {written}")
    if res.status == "optimal":
        return EXIT_OK
    return EXIT_INFEASIBLE if res.status == "infeasible" else EXIT_LIMIT


# -- check -----------------------------------------------------------------------------
def _cmd_check(args: argparse.Namespace) -> int:
    from uavgbs_env.errors import EXIT_INFEASIBLE, EXIT_OK
    from uavgbs_env.probability import breaking_stations, exact_probability, paper_probability
    from uavgbs_env.route import simulate

    plot = check_plot(args.plot)
    route = parse_route(args.route, "--route")
    failed = parse_route(args.fail, "--fail") if args.fail else []
    inst = instance_from_args(args)
    trace = simulate(inst, route, failed=failed)
    nominal_ok = simulate(inst, route).feasible if failed else trace.feasible
    p_exact = exact_probability(inst, route) if nominal_ok else 0.0
    p_paper = paper_probability(inst, route) if nominal_ok else 0.0
    if args.json:
        legs = [dict(r.__dict__) for r in trace.legs]
        for leg in legs:  # an unreachable leg has infinite errors: null plus the reason (strict JSON)
            bad = [k for k, v in leg.items() if isinstance(v, float) and not math.isfinite(v)]
            if bad:
                leg["non_finite"] = bad
                leg.setdefault("note", "non-finite values (" + ", ".join(bad) + ") are null: the leg cannot be flown")
        out = {"feasible": trace.feasible, "reason": trace.reason, "broken_at": trace.broken_at,
               "count": trace.count, "length": trace.length, "route": trace.route, "failed": failed,
               "success_probability": p_exact, "paper_probability": p_paper,
               "breaking_stations": breaking_stations(inst, route) if nominal_ok else [],
               "legs": legs}
        _print_json(out)
    else:
        label = f" with failures at {', '.join(map(str, failed))}" if failed else ""
        print(f"{inst.summary()}\nroute{label}:")
        print(trace.table())
        if nominal_ok:
            print(f"success probability (all corrections at risk): exact {p_exact:.6g}, paper {p_paper:.6g}")
            br = breaking_stations(inst, route)
            print("stations whose failure alone breaks the route: " + (", ".join(map(str, br)) or "none"))
    if plot is not None:
        from uavgbs_env.render import save_route_figure

        written = save_route_figure(inst, route, plot, failed=failed, title=f"{inst.name}: route check")
        if not args.json:
            print(f"figure written to {written}")
    return EXIT_OK if trace.feasible else EXIT_INFEASIBLE


# -- generate --------------------------------------------------------------------------
def _cmd_generate(args: argparse.Namespace) -> int:
    from uavgbs_env.generator import generate
    from uavgbs_env.loaders import save_instance
    from uavgbs_env.params import get_preset
    from uavgbs_env.paths import check_output_file

    if args.stations < 0:
        raise UsageError(f"--stations {args.stations}: must be >= 0")
    check_seed(args.seed)
    out = check_output_file(args.out, "--out")
    if out.suffix.lower() not in (".csv", ".json"):
        raise UsageError(f"--out {out}: cannot write {out.suffix or 'a file without extension'!r}; use .csv or .json")
    params = get_preset(args.preset or "ds1").with_overrides(parse_overrides(args.overrides))
    from baselines.labels import is_feasible

    inst = generate(args.stations, seed=args.seed, params=params, require_feasible=is_feasible if args.feasible else None,
                    density=args.density, reliability=args.reliability)
    save_instance(inst, out)
    print(f"{inst.summary()}\nwritten to {out}")
    return 0


# -- parser ----------------------------------------------------------------------------
Command = Callable[[argparse.Namespace], int]


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``uavgbs solve: error: ... (see uavgbs solve --help)``,
    exit status 2 (every subcommand's parser is one of these)."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


# errno values that name a path the user gave (a long name, a link loop, a missing or unreadable file)
_PATH_ERRNOS = {errno.ENAMETOOLONG, errno.ELOOP, errno.ENOENT, errno.EACCES, errno.ENOTDIR, errno.EISDIR,
                errno.EROFS, errno.EPERM}


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="uavgbs", description="UAV routing under navigation drift with "
                                     "ground-based correction stations (PROBLEM.md).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("solve", help="exact lexicographic optimum (labels or MILP), or the adaptive optimum")
    add_instance_args(p)
    p.add_argument("--p-min", type=p_min_type, default=None, help="chance constraint: success probability >= P")
    p.add_argument("--prob-model", choices=("exact", "paper"), default="exact",
                   help="probability model of the chance constraint (default: exact)")
    p.add_argument("--order", choices=("count-first", "length-first"), default="count-first",
                   help="lexicographic order (default: count-first, the seed paper's)")
    from .solvers import SOLVERS

    p.add_argument("--method", choices=tuple(SOLVERS), default="labels",
                   help="; ".join(f"{k}: {v.help}" for k, v in SOLVERS.items()))
    p.add_argument("--model", default=None, metavar="PATH|pretrained",
                   help="--method agent: a model .zip or train.py folder (default: the shipped pretrained model)")
    p.add_argument("--samples", type=int, default=0, metavar="K",
                   help="--method agent: K stochastic rollouts besides the deterministic one; the best is kept")
    p.add_argument("--sampling", choices=("distinct", "iid"), default="distinct",
                   help="--method agent: how the K rollouts are drawn: distinct (default), without replacement "
                        "(stochastic beam search: no route twice); iid, independently")
    p.add_argument("--temperature", type=float, default=None, metavar="T",
                   help="--method agent: the --samples K rollouts draw each move from softmax(logits / T) "
                        "(default: agents.solver.TEMPERATURE: 0.25 for distinct samples, 1 for iid)")
    p.add_argument("--multistart", type=int, default=0, metavar="K",
                   help="--method agent: also one greedy rollout from each of the first K candidates at A "
                        "(POMO-style multi-start, deterministic); the best is kept")
    p.add_argument("--seed", type=int, default=0, help="--method agent: seed of the sampled rollouts")
    p.add_argument("--max-stations", type=int, default=None, metavar="K",
                   help="station budget (labels): e.g. with --order length-first, the shortest route with <= K stations")
    p.add_argument("--solver", default="highs", help="Pyomo solver for --method milp (default: highs)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="time limit of the whole run in seconds (start-up and loading count)")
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
    p.add_argument("--reliability", default=None, metavar="beta:A,B|uniform:LO,HI",
                   help="draw each problem station's own success probability p_j (seeded by --seed), "
                        "e.g. beta:8,2; written as the p column / field")
    p.set_defaults(func=_cmd_generate)

    for module in EXTRA_COMMANDS:
        if importlib.util.find_spec(module) is not None:
            importlib.import_module(module).register(sub)
    return parser


# Commands contributed by other modules: each has ``register(subparsers)`` adding a
# parser whose ``func`` runs it (kept out of this file so heavy imports stay lazy).
EXTRA_COMMANDS: list[str] = ["uavgbs.evaluate_cli", "uavgbs.reproduce.cli", "uavgbs.benchmark_cli", "uavgbs.sweep",
                             "uavgbs.fly"]


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UAVGBSError as exc:
        print(f"uavgbs: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # e.g. `uavgbs solve | head`: the reader left, nothing to report
        sys.stderr.close()
        return 0
    except OSError as exc:
        if exc.errno not in _PATH_ERRNOS or exc.filename is None:
            raise
        from uavgbs_env.paths import quote

        name = quote(str(exc.filename)[:60] + "..." if len(str(exc.filename)) > 120 else exc.filename)
        print(f"uavgbs: error: {one_line(name)}: {exc.strerror}", file=sys.stderr)
        return EXIT_USAGE
    except LimitError as exc:
        print(f"uavgbs: stopped: {one_line(exc)}", file=sys.stderr)
        return EXIT_LIMIT
    except KeyboardInterrupt:
        print("uavgbs: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
