"""The command line's argument rules, one home for every command (``uavgbs.cli`` and the
modules that add commands import them from here; nothing here imports a command).

A ``--time-limit`` of the whole run counts from :data:`uavgbs.STARTED` (when the package
was imported, before any heavy import): imports and instance loading count against it.
"""

from __future__ import annotations

import argparse
import sys
import time

from uavgbs_env.errors import UsageError
from uavgbs_env.instance import Instance
from uavgbs_env.params import PRESETS, parse_overrides

from . import STARTED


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


def parse_route(text: str, option: str = "--route") -> list[int]:
    """Node ids separated by spaces or commas."""
    parts = text.replace(",", " ").split()
    try:
        return [int(x) for x in parts]
    except ValueError:
        example = '"0 503 294 612"' if option == "--route" else '"503,294"'
        raise UsageError(f"{option} {text!r}: expected node ids separated by spaces or commas, e.g. {example}") from None


def p_min_type(value: str) -> float:
    """argparse type of ``--p-min``: a probability in [0, 1]."""
    try:
        p = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"{value!r} must be a probability in [0, 1]")
    return p


def time_limit(args: argparse.Namespace) -> float | None:
    """``args.time_limit`` by :func:`baselines.plan.check_time_limit`."""
    from baselines.plan import check_time_limit

    return check_time_limit(args.time_limit, "--time-limit")


# What the interpreter needs before :data:`STARTED` and after the work (start-up, printing,
# freeing a large search, module teardown at exit): measured 0.2-0.45 s with the exact search
# on dataset 1 and 2 (``fly --policy adaptive:<huge> --time-limit 10``) and up to 0.6 s for
# ``fly`` / ``label`` at load 3 (5.08 s / 3.04 s with 0.5 s kept), and 0.6-0.9 s more once
# torch is loaded (an agent run: ``import torch, sb3_contrib`` exits 0.6-0.9 s slower than with
# ``os._exit``, load 3-4); the work stops this much early, at most a fifth of the limit.
EXIT_RESERVE = 1.0
TORCH_EXIT_RESERVE = 1.0


def exit_reserve(limit: float) -> float:
    """The seconds the work of a ``limit``-second run leaves for the exit (see above)."""
    need = EXIT_RESERVE + (TORCH_EXIT_RESERVE if "torch" in sys.modules else 0.0)
    return min(need, 0.2 * limit)


def deadline(limit: float | None) -> float | None:
    """The ``time.perf_counter()`` instant the work of a ``--time-limit`` of the whole run must
    stop: ``limit`` after :data:`STARTED`, less :func:`exit_reserve`."""
    return None if limit is None else STARTED + limit - exit_reserve(limit)


def remaining(limit: float | None, floor: float = 1e-3) -> float | None:
    """The seconds left until :func:`deadline` (at least ``floor``)."""
    end = deadline(limit)
    return None if end is None else max(floor, end - time.perf_counter())


def check_plot(path: str | None, what: str = "--plot"):
    if path is None:
        return None
    from uavgbs_env.render import check_figure_path

    return check_figure_path(path, what)


def check_budget(k: int, option: str) -> int:
    """The one rule of a station budget on the command line (``solve --adaptive --budget K``,
    ``fly --policy adaptive:K``): an integer >= 1 (a budget of 0 is refused, not flown at 0 %).
    A budget above the instance's station count means that count (the solvers cap it)."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise UsageError(f"{option}: a station budget must be an integer >= 1 (got {k})")
    return k


def check_seed(k, option: str = "--seed") -> int:
    """The one rule of a seed (``fly``, ``generate``, ``evaluate``, ``solve --method agent``,
    ``benchmark``): an integer >= 0."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise UsageError(f"{option} {k}: the seed must be a non-negative integer")
    return k


def _integer(value: str, low: int, what: str) -> int:
    try:
        k = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not an integer") from None
    if k < low:
        raise argparse.ArgumentTypeError(f"{value!r}{what}")
    return k


def positive(value: str) -> int:
    """argparse type: an integer >= 1."""
    return _integer(value, 1, " must be >= 1")


def seed(value: str) -> int:
    """argparse type: a non-negative integer seed."""
    return _integer(value, 0, ": the seed must be a non-negative integer")


def _seconds_type(allow_zero: bool):
    def parse(value: str) -> float:
        from baselines.plan import check_time_limit

        try:
            x = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
        try:
            out = check_time_limit(x, "seconds", allow_zero=allow_zero)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{value!r}: {str(exc).split(': ', 1)[1]}") from None
        assert out is not None
        return out

    parse.__name__ = "seconds_or_zero" if allow_zero else "seconds"
    return parse


seconds = _seconds_type(False)  # argparse type: a time limit (finite seconds > 0), baselines.plan's rule
seconds_or_zero = _seconds_type(True)  # the same, 0 accepted (skip)
