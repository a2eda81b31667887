"""MILP solver backends: HiGHS through Pyomo's APPSI interface, any other Pyomo solver
through ``SolverFactory``, the solver check and the model export."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

from uavgbs_env.errors import ArgumentError, UAVGBSError

from .model import _Built

HIGHS_NAMES = ("highs", "appsi_highs")

# Option names of other Pyomo solvers for the time limit, relative MIP gap and threads.
_OPTION_NAMES: dict[str, tuple[str | None, str | None, str | None]] = {
    "gurobi": ("TimeLimit", "MIPGap", "Threads"),
    "gurobi_direct": ("TimeLimit", "MIPGap", "Threads"),
    "gurobi_persistent": ("TimeLimit", "MIPGap", "Threads"),
    "cplex": ("timelimit", "mip_tolerances_mipgap", "threads"),
    "cplex_direct": ("timelimit", "mip_tolerances_mipgap", "threads"),
    "cplex_persistent": ("timelimit", "mip_tolerances_mipgap", "threads"),
    "cbc": ("sec", "ratio", "threads"),
    "scip": ("limits/time", "limits/gap", "parallel/maxnthreads"),
    "glpk": ("tmlim", "mipgap", None),
    "xpress": ("maxtime", "miprelstop", "threads"),
}


class SolverUnavailable(UAVGBSError, ValueError):
    """The requested MILP solver is not installed or not known to Pyomo."""



@dataclass
class StageResult:
    status: str  # optimal, infeasible, time_limit, feasible (gap left)
    objective: float | None
    bound: float | None
    gap: float | None
    seconds: float
    has_solution: bool
    termination: str
    reported_objective: float | None = None  # what the solver said, when it differs from c x


def _quiet_pyomo():
    """Pyomo logs a warning before we can say the solver is missing: silence it briefly."""
    logger = logging.getLogger("pyomo")

    class _Ctx:
        def __enter__(self):
            self.level = logger.level
            logger.setLevel(logging.CRITICAL)

        def __exit__(self, *a):
            logger.setLevel(self.level)

    return _Ctx()


def check_solver(solver: str) -> None:
    """Raise :class:`SolverUnavailable` with a clear message unless ``solver`` can run."""
    if solver in HIGHS_NAMES:
        from pyomo.contrib.appsi.solvers import Highs

        if not Highs().available():
            raise SolverUnavailable("MILP solver 'highs' is not available: pip install highspy")
        return
    from pyomo.environ import SolverFactory

    with _quiet_pyomo():
        try:
            opt = SolverFactory(solver)
            ok = opt is not None and bool(opt.available(exception_flag=False))
        except Exception:  # noqa: BLE001 - any failure here means "cannot run it"
            ok = False
    if not ok:
        raise SolverUnavailable(f"MILP solver {solver!r} is not available to Pyomo (not installed, not on PATH, "
                                f"or no licence); the default 'highs' needs only `pip install highspy`")


def _gap(obj: float | None, bound: float | None) -> float | None:
    if obj is None or bound is None or not math.isfinite(bound):
        return None
    return max(0.0, obj - bound) / max(abs(obj), 1e-10)


def _proven(objective: str, obj: float | None, bound: float | None) -> bool:
    """Optimality claimed only when the bound meets the incumbent (counts are integers)."""
    if obj is None or bound is None:
        return False
    if objective == "count":
        return math.ceil(bound - 1e-6) >= round(obj)
    return obj - bound <= 1e-6 * max(1.0, abs(obj))


_HIGHS_THREADS: int | None = None  # the thread count HiGHS's scheduler runs with (0: its default)


def run_highs(built: _Built, time_limit: float | None, mip_gap: float | None, threads: int | None,
               warm: bool, log: bool) -> StageResult:
    from pyomo.contrib.appsi.base import TerminationCondition as TC
    from pyomo.contrib.appsi.solvers import Highs

    opt = Highs()
    opt.config.stream_solver = bool(log)
    opt.config.load_solution = False
    opt.config.warmstart = bool(warm)
    if time_limit is not None:
        opt.config.time_limit = max(0.01, float(time_limit))
    opt.config.mip_gap = 0.0 if mip_gap is None else float(mip_gap)
    opts: dict[str, Any] = {}
    global _HIGHS_THREADS
    if threads is not None:
        opts["threads"] = int(threads)
    if _HIGHS_THREADS != opts.get("threads", 0):
        # HiGHS keeps one thread scheduler per process: another thread count needs a reset
        import highspy

        highspy.Highs.resetGlobalScheduler(True)
        _HIGHS_THREADS = opts.get("threads", 0)
    opt.highs_options = opts
    t0 = time.perf_counter()
    res = opt.solve(built.model)
    secs = time.perf_counter() - t0
    tc = res.termination_condition
    obj, bound = res.best_feasible_objective, res.best_objective_bound
    has = obj is not None
    reported = None
    if has:
        from pyomo.environ import value

        res.solution_loader.load_vars()
        # HiGHS 1.16 can report a wrong objective (and bound) after a MIP start whose value is
        # already optimal (seen on dataset 2, length-first, p_min 0.64): trust c x, and let the
        # caller re-solve without the start when they disagree
        computed = float(value(built.model.obj))
        if abs(computed - obj) > 1e-6 * max(1.0, abs(computed)):
            reported, obj = obj, computed
    if bound is not None and not math.isfinite(bound):
        bound = None
    if tc == TC.optimal:
        status = "optimal" if _proven(built.objective, obj, bound) else "feasible"
    elif tc in (TC.infeasible, TC.infeasibleOrUnbounded):
        status = "infeasible"
    elif tc in (TC.maxTimeLimit, TC.interrupted, TC.maxIterations):
        status = "time_limit"
    else:
        raise RuntimeError(f"milp: HiGHS stopped with {tc.name}")
    return StageResult(status, obj, bound, _gap(obj, bound), secs, has, tc.name, reported)


def run_pyomo(built: _Built, solver: str, time_limit: float | None, mip_gap: float | None,
               threads: int | None, warm: bool, log: bool) -> StageResult:
    """Any solver Pyomo's ``SolverFactory`` knows (legacy interface)."""
    from pyomo.environ import SolverFactory, value
    from pyomo.opt import SolutionStatus
    from pyomo.opt import TerminationCondition as TC

    with _quiet_pyomo():
        opt = SolverFactory(solver)
    names = _OPTION_NAMES.get(solver, (None, None, None))
    options: dict[str, Any] = {}
    for key, val in zip(names, (time_limit, 0.0 if mip_gap is None else mip_gap, threads)):
        if key is not None and val is not None:
            options[key] = val
    kw: dict[str, Any] = {"tee": bool(log), "load_solutions": False}
    from pyomo.solvers.plugins.solvers.persistent_solver import PersistentSolver

    if isinstance(opt, PersistentSolver):  # gurobi_persistent, cplex_persistent, ...
        opt.set_instance(built.model)
    if warm and getattr(opt, "warm_start_capable", lambda: False)():
        kw["warmstart"] = True
    if options:
        kw["options"] = options
    t0 = time.perf_counter()
    res = opt.solve(built.model, **kw)
    secs = time.perf_counter() - t0
    tc = res.solver.termination_condition
    has = len(getattr(res, "solution", [])) > 0 and res.solution(0).status in (
        SolutionStatus.optimal, SolutionStatus.feasible, SolutionStatus.stoppedByLimit, SolutionStatus.locallyOptimal)
    if has:
        built.model.solutions.load_from(res)
    obj = float(value(built.model.obj)) if has else None
    lb = getattr(res.problem, "lower_bound", None)
    bound = float(lb) if lb is not None and math.isfinite(float(lb)) else None
    if tc == TC.optimal:
        status = "optimal" if bound is None or _proven(built.objective, obj, bound) else "feasible"
    elif tc in (TC.infeasible, TC.infeasibleOrUnbounded):
        status = "infeasible"
    elif tc in (TC.maxTimeLimit, TC.maxIterations, TC.maxEvaluations, TC.userInterrupt):
        status = "time_limit"
    else:
        raise RuntimeError(f"milp: solver {solver!r} stopped with {tc}")
    return StageResult(status, obj, bound, _gap(obj, bound), secs, has, str(tc))


def export_model(built: _Built, path: str) -> None:
    """Write the model as ``.lp`` or ``.mps`` with readable names."""
    if not (path.endswith(".lp") or path.endswith(".mps")):
        raise ArgumentError(f"--export {path!r}: the file name must end in .lp or .mps")
    built.model.write(path, io_options={"symbolic_solver_labels": True})

