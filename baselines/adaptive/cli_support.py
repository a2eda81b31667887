"""``uavgbs solve --adaptive``: the command-line function (kept here until the CLI layer takes it)."""

from __future__ import annotations

from uavgbs_env.instance import Instance

from .driver import solve_adaptive

TEXT_TREE_BRANCHES, TEXT_TREE_DEPTH = 64, 3  # the text tree is cut for policies larger than this


def solve_adaptive_cli(instance: Instance, args) -> int:
    """Run ``uavgbs solve --adaptive (--budget K | --p-min P) [--json] [--time-limit S] [--plot F]``.
    Exit status 0: optimal; 1: infeasible or time limit without an answer."""
    import json

    from uavgbs_env.errors import UsageError

    budget, p_min = getattr(args, "budget", None), getattr(args, "p_min", None)
    if (budget is None) == (p_min is None):
        raise UsageError("--adaptive needs exactly one of --budget K or --p-min P")
    if budget is not None and budget < 0:
        raise UsageError(f"--budget {budget}: must be a non-negative integer (stations per branch)")
    if getattr(args, "method", "labels") != "labels":
        raise UsageError("--adaptive has its own exact solver; drop --method")
    if getattr(args, "prob_model", "exact") != "exact":
        raise UsageError("--adaptive uses the true failure model (rule 6); drop --prob-model paper")
    if getattr(args, "order", "count-first") != "count-first":
        raise UsageError("--adaptive maximises P(success), then minimises the expected length; drop --order")
    tl = getattr(args, "time_limit", None)
    if tl is not None and tl <= 0:
        raise UsageError(f"--time-limit {tl}: must be positive")
    res = solve_adaptive(instance, budget=budget, p_min=p_min, time_limit=tl)
    plot = getattr(args, "plot", None)
    if getattr(args, "json", False):
        print(json.dumps(res.to_dict()))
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
    if plot and res.policy is not None and res.success_probability:
        from uavgbs_env.render import save_route_figure

        route, failed, _, prob = max((lf for lf in res.policy.leaves() if not lf[2].is_abort), key=lambda lf: lf[3])
        save_route_figure(instance, route, plot, failed=failed,
                          title=f"{instance.name}: adaptive, most likely branch (prob {prob:.3g})")
        if not getattr(args, "json", False):
            print(f"figure of the most likely branch written to {plot}")
    return 0 if res.status == "optimal" else 1
