"""``uavgbs evaluate``: the optimal-gap report of a trained agent (see :mod:`agents.evaluate`)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from uavgbs_env.params import PRESETS

from .args import check_seed


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="optimal-gap report: agent vs heuristics vs exact plans, nominal and under failures",
        description="Fly a trained agent, the heuristics and the exact plans (lexicographic optimum and "
                    "chance-constrained optima for p_min in {1, 0.8, 0.64}, both models) on the same instances "
                    "and failure draws; write report.md, report.json and PNG figures.")
    p.add_argument("--model", default=None, metavar="M|pretrained",
                   help="trained model (.zip, or a train.py output folder: its best_model.zip), or pretrained "
                        "(the shipped generalist); omit to evaluate only the heuristics and exact plans")
    p.add_argument("--instance", action="append", default=None, metavar="FILE|generated:N:SEED",
                   help="instance file or generated instance (repeatable; default: with --model RUN_FOLDER the "
                        "instance that run trained on, named in its state.json; else generated)")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help="parameter preset (required for .xlsx/.csv files; generated instances default to ds1)")
    p.add_argument("--episodes", type=int, default=200, metavar="K",
                   help="failure episodes per policy and plan (0: failures off only; default 200)")
    p.add_argument("--seed", type=int, default=0, help="seed of the failure draws (default 0)")
    p.add_argument("--out", default="report", metavar="DIR", help="output folder (default: report)")
    p.add_argument("--train-dir", default=None, metavar="DIR",
                   help="training output with eval.csv for the learning curve (default: the model's folder)")
    p.add_argument("--name", default="agent", help="the agent's name in the report (default: agent)")
    p.set_defaults(func=_cmd_evaluate)


MAX_EPISODES = 100_000  # --episodes: 10^5 x 613 nodes of dataset 1 is 0.5 GB of failure draws


def _run_instance(run: Path, preset: str | None) -> tuple[list[str] | None, str | None]:
    """The instance a ``train.py`` run folder trained on (its ``state.json`` config), if one."""
    from agents.training import read_state

    if not (run / "state.json").exists():
        return None, preset
    cfg = read_state(run / "state.json")["config"]
    if cfg.get("distribution") or cfg.get("generator"):
        return None, preset  # no single training instance
    spec = cfg.get("instance") or "generated"
    print(f"instance: {spec} (the one {run} trained on, from its state.json)")
    return [spec], preset or cfg.get("preset")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from agents.evaluate import evaluate
    from uavgbs_env.errors import EXIT_INFEASIBLE, EXIT_OK, UsageError
    from uavgbs_env.loaders import resolve_instance
    from uavgbs_env.paths import check_output_dir

    if not 0 <= args.episodes <= MAX_EPISODES:  # the failure draws of an instance are held at once
        raise UsageError(f"--episodes {args.episodes}: must be in 0..{MAX_EPISODES:,}")
    if args.model is not None and not args.model.strip():
        raise UsageError("--model '': give a model .zip, a train.py folder, or pretrained")
    check_seed(args.seed)
    check_output_dir(args.out, "--out")
    specs, preset = args.instance, args.preset
    if specs is None and args.model is not None and Path(args.model).is_dir():
        specs, preset = _run_instance(Path(args.model), preset)
    instances = [resolve_instance(s, preset=preset) for s in (specs or ["generated"])]
    agents = []
    train_dir = args.train_dir
    if args.model is not None:
        import agents as agents_pkg

        if args.model == agents_pkg.PRETRAINED and not Path(args.model).exists():
            agents.append(agents_pkg.load(agents_pkg.PRETRAINED, name="pretrained" if args.name == "agent"
                                          else args.name))
        else:
            mp = Path(args.model)
            if not mp.exists():
                raise UsageError(f"--model {mp}: no such file or folder")
            agents.append(agents_pkg.load(mp, name=args.name))
            if train_dir is None:
                train_dir = mp if mp.is_dir() else mp.parent
    rep = evaluate(agents, instances, args.out, episodes=args.episodes, seed=args.seed, train_dir=train_dir,
                   failures=args.episodes > 0, command="uavgbs " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    no_route = []
    for r in rep["instances"]:
        if r["optimum"]["count"] is None:
            no_route.append(r["instance"])
            print(f"{r['instance']}: no route exists ({r['optimum']['status']}): nothing to compare the agent with")
            continue
        print(f"{r['instance']}: optimum {r['optimum']['count']} stations, "
              f"{r['optimum']['length']:,.2f} m")
        for x in r["rows"]:
            if x["kind"] == "exact plan" and x["name"] != "optimum":
                continue
            if x["name"] == "random":
                desc = f"reaches B in {100 * x['nominal_success_rate']:.1f}% of {x['nominal_rollouts']} rollouts"
            elif x["feasible"]:
                desc = f"{x['count']} stations, {x['length']:,.2f} m, count gap {x['count_gap']:+.0f}"
                if x["length_gap"] == x["length_gap"]:
                    desc += f", length gap {x['length_gap']:.2f}%"
            else:
                desc = "does not reach B"
            if "failures" in x:
                f = x["failures"]
                desc += f"; under failures {f['successes']}/{f['episodes']} succeed"
            print(f"  {x['name']:<14} {desc}")
    print(f"report written to {Path(args.out) / 'report.md'}")
    if no_route and len(no_route) == len(rep["instances"]):
        return EXIT_INFEASIBLE  # no instance has a route: no gap could be measured
    return EXIT_OK
