"""``uavgbs reproduce``: the seed paper's experiment (Table 3, Figures 9-12) and more, in one command.

Registered by :mod:`uavgbs.cli` through ``EXTRA_COMMANDS``; the work is in
:mod:`uavgbs.reproduce.run` (imported only when the command runs).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _datasets(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in text.replace(" ", "").split(",") if x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a comma-separated list of 1 and/or 2") from None
    if not out or any(d not in (1, 2) for d in out):
        raise argparse.ArgumentTypeError(f"{text!r}: each dataset must be 1 or 2")
    return tuple(dict.fromkeys(out))


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not x > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return x


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from uavgbs_env.loaders import data_dir

    from .run import Config, run

    cfg = Config(data=Path(args.data) if args.data else data_dir(), out=Path(args.out), datasets=args.datasets,
                 milp=not args.no_milp, milp_time_limit=args.milp_time_limit,
                 milp_warm_start=args.milp_warm_start, time_limit=args.time_limit, floor=args.floor,
                 mc_samples=args.mc_samples, figures=not args.no_figures, adaptive=not args.no_adaptive,
                 adaptive_time_limit=args.adaptive_time_limit, dpi=args.dpi,
                 progress=not args.quiet)
    report = run(cfg)
    if not args.quiet:
        from .markdown import TABLE_HEADER, md_table, table_rows

        print(md_table(TABLE_HEADER, table_rows(report)))
        print(f"\nreport written to {cfg.out / 'report.md'} and {cfg.out / 'report.json'} "
              f"({report['seconds']:.0f} s)")
    bad = [r for d in report["datasets"].values() for r in d["table"]
           if r.get("milp") and r["milp"]["verdict"] == "disagrees"]
    return 1 if bad else 0


def register(subparsers) -> None:
    """Add the ``reproduce`` subcommand."""
    p = subparsers.add_parser("reproduce", help="recompute the seed paper's Table 3 and Figures 9-12 with the exact "
                                                "solvers, and extend them (report.md, report.json, PNGs)")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="folder with contest2019_dataset{1,2}.csv or .xlsx (default: $UAVGBS_DATA, else "
                        "../shared/data)")
    p.add_argument("--out", default="reproduction", metavar="DIR", help="output folder (default: ./reproduction)")
    p.add_argument("--datasets", type=_datasets, default=(1, 2), metavar="1,2", help="datasets to run (default 1,2)")
    p.add_argument("--no-milp", action="store_true", help="skip the MILP confirmation")
    p.add_argument("--milp-time-limit", type=_positive, default=120.0, metavar="S",
                   help="time limit per MILP call in seconds (default 120)")
    p.add_argument("--milp-warm-start", action="store_true",
                   help="warm-start the MILP from the label route (default: cold, an independent check)")
    p.add_argument("--time-limit", type=_positive, default=600.0, metavar="S",
                   help="time limit per label-solver call (default 600)")
    p.add_argument("--floor", type=float, default=0.3, metavar="P",
                   help="lowest required probability of the trade-off curve (default 0.3)")
    p.add_argument("--mc-samples", type=int, default=100_000, metavar="N",
                   help="Monte Carlo samples per route for the cross-check (default 100000; 0: skip)")
    p.add_argument("--dpi", type=int, default=110, help="resolution of the PNGs (default 110)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    p.add_argument("--no-adaptive", action="store_true", help="skip the adaptive-vs-fixed rows")
    p.add_argument("--adaptive-time-limit", type=_positive, default=120.0, metavar="S",
                   help="time limit per budget of the adaptive solver (default 120)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table on stdout")
    p.set_defaults(func=_cmd_reproduce)
