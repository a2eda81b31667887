"""``uavgbs suites``, ``uavgbs suite export``, ``uavgbs label`` and ``uavgbs benchmark``."""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from .args import positive, remaining, seconds, seconds_or_zero, seed


def _workers(value: str) -> int:
    from .backends import MAX_WORKERS

    k = positive(value)
    if k > MAX_WORKERS:
        raise argparse.ArgumentTypeError(f"{value!r} must be at most {MAX_WORKERS}")
    return k


def _add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", required=True, metavar="NAME|DIR",
                   help="suite name (see `uavgbs suites`) or a folder of .json/.csv/.xlsx instance files "
                        "(optional suite.yaml; docs/benchmark.md)")
    p.add_argument("--preset", default=None, metavar="NAME",
                   help="folder suites: parameter preset of the CSV/XLSX files that suite.yaml gives none")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                   help="folder suites: override one parameter of every file (repeatable)")
    p.add_argument("--skip-bad", action="store_true",
                   help="folder suites: leave out files that cannot be read (each reported) and run the others")
    p.add_argument("--limit", type=positive, default=None, metavar="N", help="only the first N instances")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: this process (--workers 1) or a process pool; ray: Ray tasks (default: local)")
    p.add_argument("--workers", type=_workers, default=1, metavar="W", help="processes / Ray CPUs (default 1)")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="join this Ray cluster (e.g. ray://head:10001 or auto) instead of starting a local Ray")
    p.add_argument("--batch-size", type=positive, default=None, metavar="B",
                   help="instances per task (default: about four tasks per worker)")
    p.add_argument("--store", default=None, metavar="FILE.sqlite",
                   help="reference store (default: $UAVGBS_STORE, else ~/.cache/uavgbs/references.sqlite)")
    p.add_argument("--adaptive-time-limit", type=seconds_or_zero, default=5.0, metavar="S",
                   help="time limit of each adaptive reference; over it the reference is skipped with the reason "
                        "recorded, and computed again by a later run with a larger S (0: skip all; default 5)")
    p.add_argument("--time-limit", type=seconds, default=None, metavar="S",
                   help="stop building references after S seconds, keeping those done (exit status 3)")


def register(subparsers) -> None:
    p = subparsers.add_parser("suites", help="list the benchmark suites (name, version, size, families, parameters)")
    p.add_argument("--json", action="store_true", help="print one JSON list")
    p.set_defaults(func=_cmd_suites)

    p = subparsers.add_parser("suite", help="benchmark suite tools: export")
    ss = p.add_subparsers(dest="suite_command", required=True, metavar="ACTION")
    e = ss.add_parser("export", help="write a suite's instances (JSON with parameters, CSV) and a manifest")
    e.add_argument("name", help="suite name or a folder suite")
    e.add_argument("--out", required=True, metavar="DIR")
    e.add_argument("--limit", type=positive, default=None, metavar="N")
    e.add_argument("--format", default="json,csv", help="json, csv or json,csv (default)")
    e.set_defaults(func=_cmd_export)

    p = subparsers.add_parser("label", help="compute (or reuse) a suite's certified references in the store")
    _add_run_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_label)

    p = subparsers.add_parser(
        "benchmark", help="leaderboard of any policies on a suite against its certified optima",
        description="Score policies (built-ins greedy, slack_greedy, to_go_greedy, to_go_length_greedy, robust_length_greedy, random, beamN; agent:PATH or agent:pretrained (with decision-time search), agent-net:PATH (the network alone); "
                    "module.path:Class or file.py:Class with act(obs, info)) on a suite; write leaderboard.md, "
                    "leaderboard.json, per_instance.csv and figures.")
    _add_run_args(p)
    p.add_argument("--policies", required=True, help="comma-separated, e.g. greedy,beam16,agent:runs/x,mymod:MyPolicy")
    p.add_argument("--failures", action="store_true", help="also fly K closed-loop episodes under failures")
    p.add_argument("--episodes", type=positive, default=None, metavar="K",
                   help="failure episodes per instance and policy (with --failures; default 100; at most 100 000)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the failure draws (default 0)")
    p.add_argument("--decision-time-limit", type=seconds, default=10.0, metavar="S",
                   help="seconds one decision (act / reset) of a user's policy may take; past it the policy is "
                        "rejected on that instance (default 10)")
    p.add_argument("--out", default="leaderboard", metavar="DIR", help="output folder (default: leaderboard)")
    p.add_argument("--json", action="store_true", help="print leaderboard.json's summary as one JSON object")
    p.set_defaults(func=_cmd_benchmark)


def _cmd_suites(args) -> int:
    from .suites import SUITES, suites_table

    if args.json:
        print(json.dumps([s.info() for s in SUITES.values()]))
    else:
        print(suites_table())
    return 0


def _suite(args):
    from .folder_suite import resolve_suite

    return resolve_suite(args.suite, args.preset, args.overrides, args.skip_bad)


def _cmd_export(args) -> int:
    from uavgbs_env.paths import quote

    from .folder_suite import resolve_suite
    from .suites import export_suite

    suite = resolve_suite(args.name)
    m = export_suite(suite, args.out, args.limit, [f.strip() for f in args.format.split(",") if f.strip()])
    print(f"{suite.ident}: {m['exported']} instances written to {quote(args.out)} ({', '.join(m['formats'])}; "
          f"manifest.json, manifest.csv, suite.yaml: a folder suite)")
    return 0


def _progress(stage: str, done: int, total: int) -> None:
    if sys.stderr.isatty():
        print(f"\r{stage}: {done}/{total} batches", end="" if done < total else "\n", file=sys.stderr, flush=True)


def _check_ray(args) -> None:
    from .backends import check_ray_address

    if args.ray_address is not None:
        if args.backend != "ray":
            from uavgbs_env.errors import UsageError

            raise UsageError("--ray-address needs --backend ray")
        check_ray_address(args.ray_address)


def _note(text: str) -> None:
    from uavgbs_env.errors import one_line

    print(f"uavgbs: note: {one_line(text)}", file=sys.stderr, flush=True)


def _cmd_label(args) -> int:
    from .leaderboard import label
    from .store import ReferenceStore

    suite = _suite(args)
    _check_ray(args)
    with ReferenceStore(args.store) as st:
        r = label(suite, st, args.limit, args.backend, args.workers, args.ray_address, args.adaptive_time_limit,
                  args.batch_size, lambda d, t: _progress("label", d, t), remaining(args.time_limit), _note)
        refs = [r["refs"][h] for h in r["hashes"]]
        out = {"suite": suite.ident, "instances": len(refs), "computed": r["computed"], "replaced": r["replaced"],
               "seconds": r["seconds"], "solve_seconds": r["solve_seconds"], "store": str(st.path),
               "optimal": sum(x["optimum"]["status"] == "optimal" for x in refs),
               "adaptive": sum(x["adaptive"].get("success_probability") is not None for x in refs)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['suite']}: {out['instances']} references ({out['computed']} computed now, "
              + (f"{out['replaced']} replaced, " if out["replaced"] else "") +
              f"{out['optimal']} optima proven, adaptive P on {out['adaptive']}) in {out['seconds']:.1f} s; "
              f"store {out['store']}")
    return 0


def _cmd_benchmark(args) -> int:
    from uavgbs_env.errors import UsageError

    from .leaderboard import MAX_EPISODES, agreement_table, benchmark, check_outputs, table, write_outputs
    from .policies import parse_policies

    if args.episodes is not None and not args.failures:
        raise UsageError("--episodes needs --failures")
    if args.episodes is not None and args.episodes > MAX_EPISODES:
        raise UsageError(f"--episodes {args.episodes}: at most {MAX_EPISODES:,} per instance and policy")
    episodes = (args.episodes or 100) if args.failures else 0
    check_outputs(args.out)  # before any work: a link, folder or read-only file there is refused now
    _check_ray(args)
    suite = _suite(args)
    specs = parse_policies(args.policies)
    board = benchmark(suite, specs, episodes=episodes, seed=args.seed, limit=args.limit, backend=args.backend,
                      workers=args.workers, address=args.ray_address, store=args.store,
                      adaptive_time_limit=args.adaptive_time_limit, batch_size=args.batch_size, progress=_progress,
                      time_limit=remaining(args.time_limit), decision_time_limit=args.decision_time_limit, notes=_note)
    cmd = "uavgbs " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["benchmark"] else ""
    paths = write_outputs(board, args.out, cmd)
    if args.json:
        print(json.dumps({"meta": board["meta"], "policies": {
            k: {x: v for x, v in p.items() if x != "per_instance"} for k, p in board["policies"].items()}}))
    else:
        m = board["meta"]
        print(f"{suite.ident}: {m['instances']} instances, {m['references_computed']} references computed "
              f"(store {m['store']})")
        print(table(board))
        print("same route as (share of instances):")
        print(agreement_table(board))
        print(f"leaderboard written to {paths['md']}")
    return 0
