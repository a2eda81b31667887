"""Where the batches of a suite run: in this process, a local process pool, or Ray.

:func:`run_batches` maps a picklable function over batches of work items and returns the
results in the order of the batches, whatever the backend, so a leaderboard never
depends on where it was computed (only its timing columns do).

- ``local``: ``workers=1`` runs inline; more uses ``concurrent.futures.ProcessPoolExecutor``
  (the standard library; no extra dependency).
- ``ray``: one Ray task per batch. Ray is imported only here and only for this backend
  (``pip install -e ".[distributed]"``). Without ``address`` a local Ray starts with
  ``num_cpus=workers``; with ``address`` (``ray://host:10001``, ``auto``) the tasks go to
  that cluster, whose nodes need this package installed.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from uavgbs_env.errors import UsageError

BACKENDS = ("local", "ray")


def require_ray():
    """``import ray``, or a one-line error naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise UsageError("Ray is not installed: pip install -e \".[distributed]\" (or pip install \"ray[tune]>=2.9\")") \
            from None
    return ray


def init_ray(workers: int | None = None, address: str | None = None):
    """Start (or join) Ray once per process. A local Ray gets ``num_cpus=workers`` and this
    process's ``sys.path`` / data folder, so user modules and the contest data resolve."""
    ray = require_ray()
    if ray.is_initialized():
        return ray
    env_vars = {k: os.environ[k] for k in ("UAVGBS_DATA", "UAVGBS_STORE") if k in os.environ}
    if address:
        ray.init(address=address, runtime_env={"env_vars": env_vars} if env_vars else None,
                 log_to_driver=False)
    else:
        env_vars["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p and os.path.isdir(p))
        ray.init(num_cpus=int(workers or os.cpu_count() or 1), include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": env_vars})
    return ray


def batches(items: Sequence[Any], workers: int, batch_size: int | None = None) -> list[list[Any]]:
    """Contiguous batches: ``batch_size`` items each (default: about four batches per worker)."""
    n = len(items)
    if n == 0:
        return []
    size = batch_size or max(1, -(-n // (4 * max(1, workers))))
    return [list(items[k:k + size]) for k in range(0, n, size)]


def run_batches(fn: Callable[..., Any], work: Sequence[list[Any]], args: tuple = (), backend: str = "local",
                workers: int = 1, address: str | None = None, progress: Callable[[int, int], None] | None = None) \
        -> list[Any]:
    """``[fn(batch, *args) for batch in work]``, computed by ``backend`` with ``workers``."""
    if backend not in BACKENDS:
        raise UsageError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if workers < 1:
        raise UsageError(f"--workers {workers}: must be >= 1")
    total = len(work)
    out: list[Any] = [None] * total
    if backend == "local" and (workers == 1 or total <= 1):
        for k, b in enumerate(work):
            out[k] = fn(b, *args)
            if progress:
                progress(k + 1, total)
        return out
    if backend == "local":
        from concurrent.futures import as_completed

        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = {pool.submit(fn, b, *args): k for k, b in enumerate(work)}
            for done, f in enumerate(as_completed(futs), 1):
                out[futs[f]] = f.result()
                if progress:
                    progress(done, total)
        return out
    ray = init_ray(workers, address)
    remote = ray.remote(num_cpus=1, max_retries=2)(fn)
    arg_refs = tuple(ray.put(a) for a in args)
    pending = {remote.remote(b, *arg_refs): k for k, b in enumerate(work)}
    done = 0
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for r in ready:
            out[pending.pop(r)] = ray.get(r)
            done += 1
            if progress:
                progress(done, total)
    return out
