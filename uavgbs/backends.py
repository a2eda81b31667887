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
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from uavgbs_env.errors import UsageError

BACKENDS = ("local", "ray")
MAX_WORKERS = 1024  # --workers: processes / Ray CPUs (a pool never starts more than it has batches)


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
    if address:
        check_ray_address(address)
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


def _worker_init(parent: int) -> None:
    """Pool workers: Ctrl-C is the parent's to handle (it stops them), and a worker dies with
    its parent, even a SIGKILLed one (Linux: ``PR_SET_PDEATHSIG``; elsewhere a watchdog thread)."""
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the prctl
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="uavgbs-parent-watch").start()


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and kill the workers this pool started (a worker in a long
    reference or a sleeping user policy would otherwise run on)."""
    procs = list(getattr(pool, "_processes", {}).values())  # the executor's own worker processes
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.kill()
    for p in procs:
        p.join(timeout=5)


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """A ``--ray-address`` that answers: ``auto``/``local``, or ``[ray://]host:port`` whose port
    accepts a TCP connection within ``timeout`` s (one line, exit status 2, instead of Ray's
    minutes of retries)."""
    import re
    import socket

    if address in ("auto", "local"):
        return
    m = re.fullmatch(r"(?:ray://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9._-]+):(\d{1,5})", address)
    if m is None or not 0 < int(m.group(2)) < 65536:
        raise UsageError(f"--ray-address {address!r}: expected auto, HOST:PORT or ray://HOST:PORT")
    host = m.group(1).strip("[]")
    try:
        with socket.create_connection((host, int(m.group(2))), timeout=timeout):
            pass
    except OSError as exc:
        raise UsageError(f"--ray-address {address}: no Ray cluster answers there within {timeout:g} s "
                         f"({exc.strerror or exc})") from None


def run_batches(fn: Callable[..., Any], work: Sequence[list[Any]], args: tuple = (), backend: str = "local",
                workers: int = 1, address: str | None = None, progress: Callable[[int, int], None] | None = None,
                on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
    """``[fn(batch, *args) for batch in work]``, computed by ``backend`` with ``workers``;
    ``on_result(k, result)`` runs in this process as each batch's result arrives (streaming:
    what is done is kept even when a later batch fails or Ctrl-C stops the run). On Ctrl-C or
    an error the workers are stopped before the exception goes on."""
    if backend not in BACKENDS:
        raise UsageError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if not 1 <= workers <= MAX_WORKERS:
        raise UsageError(f"--workers {workers}: must be in 1..{MAX_WORKERS}")
    total = len(work)
    out: list[Any] = [None] * total

    def arrived(k: int, result: Any, done: int) -> None:
        out[k] = result
        if on_result:
            on_result(k, result)
        if progress:
            progress(done, total)

    if backend == "local" and (workers == 1 or total <= 1):
        for k, b in enumerate(work):
            arrived(k, fn(b, *args), k + 1)
        return out
    if backend == "local":
        from concurrent.futures import as_completed

        pool = ProcessPoolExecutor(max_workers=min(workers, total), initializer=_worker_init,
                                   initargs=(os.getpid(),))
        try:
            futs = {pool.submit(fn, b, *args): k for k, b in enumerate(work)}
            for done, f in enumerate(as_completed(futs), 1):
                arrived(futs[f], f.result(), done)
        except BaseException:
            _stop_pool(pool)
            raise
        pool.shutdown(wait=True)
        return out
    ray = init_ray(workers, address)
    remote = ray.remote(num_cpus=1, max_retries=2)(fn)
    arg_refs = tuple(ray.put(a) for a in args)
    pending = {remote.remote(b, *arg_refs): k for k, b in enumerate(work)}
    done = 0
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for r in ready:
                k = pending.pop(r)
                done += 1
                arrived(k, ray.get(r), done)
    except BaseException:
        for r in pending:
            ray.cancel(r, force=True)
        raise
    return out
