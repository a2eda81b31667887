"""``uavgbs fly``: K closed-loop episodes of one policy under random correction failures.

    uavgbs fly --policy agent:pretrained --instance data.csv --preset ds1 --episodes 1000 --seed 0

``--policy``: ``route:"0 503 ... 612"`` (a fixed route flown open loop: it stops where a
failure breaks it), ``agent:pretrained`` / ``agent:PATH`` (the network with decision-time search,
:class:`agents.search.RolloutSearch`; ``agent-net:PATH``: the network alone), ``greedy``, ``slack_greedy``, ``to_go_greedy``, ``to_go_length_greedy``, ``robust_length_greedy``,
``replan_optimum`` (the exact optimum re-solved after each failure), ``beamN`` (e.g. ``beam16``), ``adaptive:K`` (the exact closed-loop optimum with budget K,
:mod:`baselines.adaptive`). Episode ``e`` draws its failures from
:func:`baselines.heuristics.failure_draws` with ``--seed``, so every policy flown with the
same seed meets the same failure at the same station (common random numbers).

Prints ``episodes``, ``successes``, ``success_rate`` with its Wilson 95 % interval, and
``mean_length`` / ``mean_stations`` over the successes (``null`` with none). Exit 0; 3 when
``--time-limit`` stopped it (the episodes flown are reported). A budget ``adaptive:K`` must be
>= 1; above the station count it means the station count.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np

from uavgbs_env.errors import UsageError
from uavgbs_env.instance import Instance

from .args import (
    add_instance_args,
    check_budget,
    check_plot,
    check_seed,
    deadline,
    instance_from_args,
    parse_route,
    remaining,
    time_limit,
)
from .policies import Outcome, Runner, make_runner


class RouteRunner(Runner):
    """A fixed route flown open loop (:func:`baselines.heuristics.fly_route`)."""

    def __init__(self, text: str, instance: Instance):
        from uavgbs_env.route import simulate

        self.name = "route"
        self.route = parse_route(text, "--policy route:")
        trace = simulate(instance, self.route)
        if not trace.feasible:
            raise UsageError(f"--policy route:...: the route breaks a rule without any failure ({trace.reason})")

    def fly(self, instance: Instance, u: np.ndarray | None, episode: int = -1) -> Outcome:
        from baselines.heuristics import fly_route

        t0 = time.perf_counter()
        ep = fly_route(instance, self.route, u)
        return Outcome(ep.success, list(ep.route), list(ep.failed), ep.reason, time.perf_counter() - t0)


class AdaptiveRunner(Runner):
    """The exact adaptive optimum with budget K, flown as a choice rule."""

    def __init__(self, budget: int, instance: Instance, time_limit: float | None):
        from baselines.adaptive import AdaptiveChoice, solve_adaptive

        self.name = f"adaptive:{budget}"
        res = solve_adaptive(instance, budget=budget, time_limit=time_limit)
        if res.status == "time_limit":
            from uavgbs_env.errors import LimitError

            raise LimitError(f"--policy adaptive:{budget}: the exact search ran out of the --time-limit "
                             f"({time_limit:.3g} s of it were left for the search) before a policy")
        if res.policy is None:
            raise UsageError(f"--policy adaptive:{budget}: no policy ({res.status}); "
                             f"the budget may be below the fewest stations of any route")
        self.result = res
        self.choice = AdaptiveChoice(res.policy)

    def fly(self, instance: Instance, u: np.ndarray | None, episode: int = -1) -> Outcome:
        from baselines.heuristics import fly_closed_loop

        t0 = time.perf_counter()
        ep = fly_closed_loop(instance, self.choice, u)
        return Outcome(ep.success, list(ep.route), list(ep.failed), ep.reason, time.perf_counter() - t0)


def make_fly_runner(spec: str, instance: Instance, time_limit: float | None = None) -> Runner:
    if spec.startswith("route:"):
        return RouteRunner(spec[len("route:"):].strip().strip('"'), instance)
    if spec.startswith("adaptive:"):
        try:
            k = int(spec[len("adaptive:"):])
        except ValueError:
            raise UsageError(f"--policy {spec!r}: expected adaptive:K with K a station budget") from None
        return AdaptiveRunner(check_budget(k, f"--policy {spec}"), instance, time_limit)
    return make_runner(spec)


MAX_EPISODES = 10_000_000  # --episodes: drawn in blocks (no gigabytes), stopped by --time-limit
FLY_SLICE = 1024  # episodes a batched runner flies between two looks at the deadline (one at a time: 1)


def fly(instance: Instance, runner: Runner, episodes: int, seed: int = 0,
        deadline: float | None = None) -> dict[str, Any]:
    """Fly ``episodes`` episodes of ``runner`` under the common failure draws of ``seed``
    (drawn in blocks, :func:`baselines.heuristics.failure_draw_chunks`). At ``deadline``
    (``time.perf_counter()`` seconds) it stops: the result covers the episodes flown and says
    ``"stopped": "time_limit"``. A success the rules reject counts as a failure
    (``resim_rejected``)."""
    from baselines.heuristics import failure_draw_chunks
    from uavgbs_env.probability import wilson_interval
    from uavgbs_env.route import simulate

    t0 = time.perf_counter()
    ok_len: list[float] = []
    ok_count: list[int] = []
    flown, rejected, stopped = 0, 0, None
    batched = type(runner).fly_many is not Runner.fly_many
    # the agent flies a slice at once in the batched env (Runner.fly_many): under a deadline the
    # first slice is one episode and the next ones are sized from the time per episode so far, so a
    # slice ends before the deadline (1 024 agent episodes on 200 stations: 2-6 s on 2 cores)
    step = FLY_SLICE if batched and deadline is None else 1  # the first slice also loads the kernels
    for _, block in failure_draw_chunks(instance, episodes, seed):
        lo = 0
        while lo < block.shape[0]:
            t_slice = time.perf_counter()
            if deadline is not None and t_slice > deadline:
                stopped = "time_limit"
                break
            chunk = block[lo:lo + step]
            lo += len(chunk)
            for out in runner.fly_many(instance, chunk):
                flown += 1
                if not out.success:
                    continue
                tr = simulate(instance, out.route, failed=out.failed)  # every success re-checked by the rules
                if not tr.feasible:
                    rejected += 1
                    continue
                ok_len.append(tr.length)
                ok_count.append(tr.count)
            if batched and deadline is not None:
                per = (time.perf_counter() - t_slice) / max(len(chunk), 1)
                left = deadline - time.perf_counter()
                fit = int(min(FLY_SLICE, max(1, 0.5 * left / max(per, 1e-9))))
                step = 1 << (fit.bit_length() - 1)  # a power of 2: the runner reuses its batched env per size
        if stopped:
            break
    s = len(ok_len)
    ci = wilson_interval(s, flown) if flown else None
    return {"policy": runner.name, "instance": instance.name, "episodes": flown, "episodes_asked": episodes,
            "seed": seed, "successes": s, "success_rate": s / flown if flown else None,
            "ci_low": ci.low if ci else None, "ci_high": ci.high if ci else None,
            "mean_length": float(np.mean(ok_len)) if s else None,
            "mean_stations": float(np.mean(ok_count)) if s else None, "resim_rejected": rejected,
            "stopped": stopped, "seconds": time.perf_counter() - t0}


def _cmd_fly(args: argparse.Namespace) -> int:
    from baselines.plan import strict_json
    from uavgbs_env.errors import EXIT_LIMIT

    if not 1 <= args.episodes <= MAX_EPISODES:
        raise UsageError(f"--episodes {args.episodes}: must be in 1..{MAX_EPISODES:,}")
    check_seed(args.seed)
    tl = time_limit(args)  # of the whole run, from the start of the command line (uavgbs.args)
    plot = check_plot(args.plot)
    inst = instance_from_args(args)
    runner = make_fly_runner(args.policy, inst, remaining(tl))
    res = fly(inst, runner, args.episodes, args.seed, deadline=deadline(tl))
    if args.json:
        print(strict_json(res))
    elif res["episodes"]:
        ml = f"{res['mean_length']:,.1f} m" if res["mean_length"] is not None else "-"
        ms = f"{res['mean_stations']:.2f}" if res["mean_stations"] is not None else "-"
        print(f"{res['policy']} on {inst.name}: {res['successes']}/{res['episodes']} episodes reach B, "
              f"success rate {res['success_rate']:.4f} (95 % Wilson [{res['ci_low']:.4f}, {res['ci_high']:.4f}]); "
              f"over the successes: mean length {ml}, mean stations {ms} (seed {args.seed}, {res['seconds']:.1f} s)")
    if res["stopped"]:
        print(f"uavgbs fly: stopped by --time-limit {tl:g} s after {res['episodes']:,} of {args.episodes:,} "
              f"episodes (exit status 3)", file=sys.stderr)
        return EXIT_LIMIT
    if plot is not None:
        _plot(inst, runner, args.seed, plot)
        if not args.json:
            print(f"figure written to {plot}")
    return 0


def _plot(inst: Instance, runner: Runner, seed: int, path) -> None:
    """The route of the first episode (its failures marked) as the route figure."""
    from baselines.heuristics import failure_draws
    from uavgbs_env.render import save_route_figure

    out = runner.fly(inst, failure_draws(inst, 1, seed)[0])
    save_route_figure(inst, out.route, path, failed=out.failed,
                      title=f"{inst.name}: {runner.name}, episode 0 of seed {seed} "
                            f"({'reaches B' if out.success else 'fails: ' + out.reason})")


def register(subparsers) -> None:
    p = subparsers.add_parser("fly", help="closed-loop episodes of a policy under random correction failures")
    add_instance_args(p)
    p.add_argument("--policy", required=True,
                   help='route:"0 503 ... 612", agent:pretrained, agent:PATH, agent-net:PATH, greedy, slack_greedy, to_go_greedy, to_go_length_greedy, robust_length_greedy, replan_optimum, beamN, adaptive:K')
    p.add_argument("--episodes", type=int, default=1000, help="episodes (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the failure draws (the same for every policy)")
    p.add_argument("--time-limit", type=float, default=600.0, metavar="S",
                   help="time limit of the whole run: the exact search of adaptive:K and the episodes (default "
                        "600; past it the episodes flown are reported, exit status 3)")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="the first episode's route and error profile")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_fly)



