"""``uavgbs label``: the certified references of a suite, computed where missing, checked where stored.

Every instance is built and hashed (:func:`uavgbs.suites.content_hash`) on every run, so the
suite index of the store is revalidated (an edited contest file gets a new hash, hence a new
reference, never the old one). A stored reference is re-verified against its instance
(:func:`uavgbs.store.verify_reference`); one that fails is recomputed and replaced, and the
run says which and why; a skipped adaptive reference is computed again when this run's
``--adaptive-time-limit`` is larger than the one it ran out of.

Each reference is committed by the worker that computed it as soon as it is computed (a kill
loses at most the instances in flight); ``--time-limit`` stops the run between (and inside)
references, keeping every reference already done (:class:`~uavgbs_env.errors.LimitError`,
exit status 3).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from uavgbs_env.errors import LimitError, UsageError
from uavgbs_env.instance import Instance

from .backends import batches, run_batches
from .folder_suite import resolve_suite
from .store import (
    ADAPTIVE_TIME_LIMIT,
    ReferenceStore,
    adaptive_limit_tried,
    adaptive_reference,
    ceiling_reference,
    compute_reference,
    verify_reference,
)
from .suites import Suite, content_hash


def item_instance(item: Any, suite: Suite | None) -> Instance:
    if isinstance(item, Instance):
        return item
    assert suite is not None  # index items come only with a suite (see items_of)
    return suite.instance(int(item))


def items_of(suite: Suite | Sequence[Instance] | str, limit: int | None) -> tuple[Suite | None, list]:
    if isinstance(suite, (str, Path)):
        suite = resolve_suite(str(suite))  # a built-in suite's name or a folder of instance files
    if limit is not None and limit < 1:
        raise UsageError(f"--limit {limit}: must be >= 1")
    if isinstance(suite, Suite):
        n = suite.size if limit is None else min(limit, suite.size)
        return suite, list(range(n))
    items = list(suite)
    if not all(isinstance(i, Instance) for i in items):
        raise UsageError("a suite is a suite name, a Suite, or a list of Instance objects")
    return None, items[:limit] if limit is not None else items


def worker_stats(cpu0: float) -> dict[str, Any]:
    """Which process ran a batch, its peak resident memory (the benchmark's memory per worker)
    and the batch's CPU seconds (less sensitive than wall time to a loaded machine)."""
    import resource

    return {"pid": os.getpid(), "max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "cpu_seconds": time.process_time() - cpu0}


def merge_stats(stats: list[dict[str, Any]]) -> dict[str, Any]:
    per_pid: dict[int, float] = {}
    for st in stats:
        per_pid[st["pid"]] = max(per_pid.get(st["pid"], 0.0), st["max_rss_mib"])
    return {"processes": len(per_pid), "max_rss_mib": max(per_pid.values()) if per_pid else None,
            "cpu_seconds": sum(st["cpu_seconds"] for st in stats)}


_STORES: dict[tuple[int, str, str], ReferenceStore] = {}


def _worker_store(path: str | None, version: str) -> ReferenceStore | None:
    """This process's own connection to the store (keyed by pid: never one inherited by a fork)."""
    if path is None:
        return None
    key = (os.getpid(), path, version)
    st = _STORES.get(key)
    if st is None:
        st = _STORES[key] = ReferenceStore(path, solver_version=version)
    return st


def _label_batch(items: list, suite: Suite | None, known: dict[str, dict], adaptive_time_limit: float | None,
                 store_path: str | None, solver_version: str, deadline: float | None,
                 ceiling: bool = False) -> tuple[list, dict[str, Any]]:
    """Per item ``(hash, name, reference or None if the stored one holds, replace?, note, stopped?)``;
    each new or replaced reference is committed to the store here, at once."""
    c0 = time.process_time()
    st = _worker_store(store_path, solver_version)
    out: list[tuple[str, str, dict[str, Any] | None, bool, str, bool]] = []
    for it in items:
        if deadline is not None and time.time() > deadline:
            out.append(("", str(it), None, False, "--time-limit reached", True))
            break
        inst = item_instance(it, suite)
        h = content_hash(inst)
        ref = known.get(h)
        present = ref is not None
        if ref is None and st is not None:
            present, ref = st.lookup(h)  # stored meanwhile, or under an index entry that was stale
        replace, note = False, ""
        try:
            if present and ref is None:
                note = f"{inst.name}: the stored reference does not parse; recomputed"
                ref, replace = compute_reference(inst, adaptive_time_limit, deadline, ceiling), True
            elif ref is not None:
                why = verify_reference(inst, ref)
                if why:
                    note = f"{inst.name}: the stored reference does not hold ({why}); recomputed"
                    ref, replace = compute_reference(inst, adaptive_time_limit, deadline, ceiling), True
                else:
                    tried = adaptive_limit_tried(ref["adaptive"])
                    if tried is not None and adaptive_time_limit and adaptive_time_limit > tried:
                        ad = adaptive_reference(inst, ref, adaptive_time_limit, deadline)
                        note = (f"{inst.name}: adaptive reference computed again with {adaptive_time_limit:g} s "
                                f"(skipped at {tried:g} s): {ad['status']}")
                        ref, replace = {**ref, "adaptive": ad}, True
                        if ceiling and "ceiling" not in ref:
                            ref["ceiling"] = ceiling_reference(inst, ref, deadline)
                    elif ceiling and "ceiling" not in ref:  # a suite that asks for the closed-loop ceiling
                        ref, replace = {**ref, "ceiling": ceiling_reference(inst, ref, deadline)}, True
                    else:
                        ref = None  # the stored one holds
            else:
                ref = compute_reference(inst, adaptive_time_limit, deadline, ceiling)
        except LimitError as exc:
            out.append((h, inst.name, None, False, str(exc), True))
            break
        if ref is not None and st is not None:
            st.put(h, ref, replace=replace)
        out.append((h, inst.name, ref, replace, note, False))
    return out, worker_stats(c0)


def label(suite: Suite | Sequence[Instance] | str, store: ReferenceStore, limit: int | None = None,
          backend: str = "local", workers: int = 1, address: str | None = None,
          adaptive_time_limit: float | None = ADAPTIVE_TIME_LIMIT, batch_size: int | None = None,
          progress: Callable[[int, int], None] | None = None, time_limit: float | None = None,
          notes: Callable[[str], None] | None = None, ceiling: bool | None = None) -> dict[str, Any]:
    """Certified references of the suite's instances (see the module docstring). ``ceiling``
    (default: the suite's own flag, off for a list of instances): the references must hold the
    closed-loop ceiling; a stored one without it gains it and is replaced. Returns
    ``{"hashes": [...], "refs": {hash: ref}, "computed": k, "replaced": r, "notes": [...],
    "seconds": ...}``; ``notes`` also gets each note as it comes (a replaced reference)."""
    from baselines.plan import check_time_limit

    adaptive_time_limit = check_time_limit(adaptive_time_limit, "--adaptive-time-limit", allow_zero=True)
    time_limit = check_time_limit(time_limit, "--time-limit")
    t0 = time.perf_counter()
    deadline = None if time_limit is None else time.time() + time_limit
    su, items = items_of(suite, limit)
    if ceiling is None:
        ceiling = bool(su is not None and su.ceiling)
    if su is not None:  # the hashes recorded by an earlier run: their references travel with the work
        cached = store.suite_hashes(su.name, su.version) if su.index_cache else {}
        hint = {k: cached[k] for k in items if k in cached}
    else:
        hint = {k: content_hash(inst) for k, inst in enumerate(items)}
    have = store.get_many(hint.values())
    work = batches(items, workers, batch_size)
    local = backend == "local" or address is None  # the workers can open the store file themselves
    offsets = [sum(len(b) for b in work[:k]) for k in range(len(work))]
    hashes: dict[int, str] = {}  # position in items -> content hash
    state: dict[str, Any] = {"computed": 0, "replaced": 0, "cpu": 0.0, "stopped": None, "notes": [], "stats": []}

    def commit(k: int, result) -> None:  # in this process, as each batch comes back
        rows, stats = result
        state["stats"].append(stats)
        for pos, (h, _name, ref, replace, note, stopped) in enumerate(rows):
            if stopped:
                state["stopped"] = state["stopped"] or note  # the first stop says where
                continue
            hashes[offsets[k] + pos] = h
            if note:
                state["notes"].append(note)
                if notes:
                    notes(note)
            if ref is not None:
                if not local:
                    store.put(h, ref, replace=replace)  # (local workers committed it themselves)
                state["replaced" if replace else "computed"] += 1
                state["cpu"] += ref["seconds"]
        if su is not None and su.index_cache:  # (a folder suite's files may change: never indexed)
            store.put_suite_hashes(su.name, su.version, {items[offsets[k] + p]: hashes[offsets[k] + p]
                                                         for p in range(len(rows)) if offsets[k] + p in hashes})

    run_batches(_label_batch, work, (su, have, adaptive_time_limit, str(store.path.resolve()) if local else None,
                                     store.solver_version, deadline, ceiling),
                backend, workers, address, progress, on_result=commit)
    if state["stopped"]:
        raise LimitError(f"{state['stopped']}; {len(hashes)} of {len(items)} references done and kept in "
                         f"the store (run again to go on)")
    hs = [hashes[k] for k in range(len(items))]
    refs = store.get_many(hs)
    missing = [h for h in hs if h not in refs]
    if missing:
        raise RuntimeError(f"references missing from the store after labelling: {missing[:3]}")
    return {"hashes": hs, "refs": refs, "computed": state["computed"], "replaced": state["replaced"],
            "notes": state["notes"], "solve_seconds": state["cpu"], "seconds": time.perf_counter() - t0,
            "workers_used": merge_stats(state["stats"])}

