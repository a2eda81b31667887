"""Issue 33, part 2: bounds and budgets, policies as untrusted code, honest statuses and one-line
errors. The CLI runs in a subprocess where the exit code matters; hypothesis draws actions and
option values."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from uavgbs_env.errors import EXIT_LIMIT, EXIT_NO_ROUTE, EXIT_USAGE, ArgumentError, ModelError, UsageError

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
LONG = "x" * 300


def cli(*argv, timeout=300, cwd=None):
    r = subprocess.run([sys.executable, "-m", "uavgbs.cli", *map(str, argv)], capture_output=True, text=True,
                       env=ENV, timeout=timeout, cwd=str(cwd or ROOT))
    return r.returncode, r.stdout, r.stderr


def one_line(err: str, *needles: str) -> str:
    lines = [x for x in err.strip().splitlines() if not x.startswith(("uavgbs: note:", "uavgbs: --adaptive: time"))]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


POLICIES = textwrap.dedent("""
    import time
    import numpy as np

    def first(info):
        return int(np.flatnonzero(info["action_mask"])[0])

    class Raises:
        def act(self, obs, info):
            raise RuntimeError("boom")

    class Inf:
        def act(self, obs, info):
            return float("inf")

    class Frac:
        def act(self, obs, info):
            return first(info) + 0.9

    class Text:
        def act(self, obs, info):
            return str(first(info))

    class NeedsArgs:
        def __init__(self, x):
            self.x = x

        def act(self, obs, info):
            return 0

    class Sleeps:
        def act(self, obs, info):
            time.sleep(60)
            return first(info)

    class First:
        def act(self, obs, info):
            return first(info)
""")


# -- policies are untrusted code ----------------------------------------------------------------------
@pytest.fixture()
def policy_file(tmp_path):
    p = tmp_path / "pols.py"
    p.write_text(POLICIES)
    return p


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_bad_policies_are_rejected_rows_and_the_board_is_kept(tmp_path, policy_file):
    names = ["Raises", "Inf", "Frac", "Text", "NeedsArgs", "Sleeps", "First"]
    specs = ",".join(["beam4"] + [f"{policy_file}:{n}" for n in names])
    code, out, err = cli("benchmark", "--suite", "gen200-ds1", "--limit", "1", "--policies", specs, "--store",
                         tmp_path / "refs.sqlite", "--out", tmp_path / "lb", "--decision-time-limit", "0.5", "--json")
    assert code == 0, err
    board = json.loads(out)["policies"]
    assert board["beam4"]["reach_rate"] == 1.0 and board["beam4"]["rejected_instances"] == 0
    why = {n: board[f"{policy_file}:{n}"]["rejected_reason"] for n in names}
    assert "RuntimeError: boom" in why["Raises"]
    assert "inf is not an integer node index" in why["Inf"]
    assert ".9 is not an integer node index" in why["Frac"]  # not truncated to the node
    assert "is not an integer node index" in why["Text"]  # "3" is not node 3
    assert "cannot be built" in why["NeedsArgs"] and "TypeError" in why["NeedsArgs"]
    assert "--decision-time-limit" in why["Sleeps"]
    assert why["First"] == ""  # an ordinary policy is scored, not rejected
    full = json.loads((tmp_path / "lb" / "leaderboard.json").read_text())
    row = full["policies"][f"{policy_file}:Raises"]["per_instance"][0]
    assert row["reached"] is False and "boom" in row["rejected"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(a=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4), st.booleans(),
                   st.just(np.float64(3.0)), st.just(np.bool_(True)), st.none(), st.lists(st.integers(0, 3))))
def test_any_non_integer_action_is_rejected_never_truncated(a):
    from uavgbs.policies import make_runner
    from uavgbs_env.loaders import resolve_instance

    inst = resolve_instance("generated:20:1")

    class P:
        def act(self, obs, info):
            return a

    out = make_runner(P()).fly(inst, None)
    assert not out.success and out.rejected and "not an integer node index" in out.rejected
    assert out.route == [int(inst.ids[inst.start])]  # no move was made from a truncated action


@given(k=st.integers(0, 2**31))
@settings(max_examples=20, deadline=None)
def test_integer_actions_are_moves_or_misses_never_rejections(k):
    from uavgbs.policies import make_runner
    from uavgbs_env.loaders import resolve_instance

    inst = resolve_instance("generated:20:1")

    class P:
        def act(self, obs, info):
            return np.int64(k)

    out = make_runner(P()).fly(inst, None)
    assert out.rejected == ""


# -- bounds and budgets --------------------------------------------------------------------------------
@pytest.mark.parametrize("value", ["-1", "nan", "inf", "-inf", "abc"])
def test_adaptive_time_limit_must_be_finite_and_non_negative(value):
    code, _, err = cli("label", "--suite", "gen200-ds1", "--limit", "1", "--adaptive-time-limit", value)
    assert code == EXIT_USAGE
    one_line(err, "--adaptive-time-limit", "--help")
    from baselines.plan import check_time_limit

    with pytest.raises(ArgumentError, match="--adaptive-time-limit"):
        check_time_limit(float("nan"), "--adaptive-time-limit", allow_zero=True)


def test_benchmark_seed_and_episodes_bounds(tmp_path):
    for argv, needle in ((["--seed", "-1"], "--seed"), (["--failures", "--episodes", "1000000000"], "--episodes")):
        code, _, err = cli("benchmark", "--suite", "gen200-ds1", "--limit", "1", "--policies", "greedy",
                           "--store", tmp_path / "s.sqlite", "--out", tmp_path / "lb", *argv)
        assert code == EXIT_USAGE
        one_line(err, needle)
    assert not (tmp_path / "s.sqlite").exists()


def test_fly_episodes_are_bounded_and_drawn_in_blocks(monkeypatch):
    import baselines.heuristics as h
    from uavgbs_env.loaders import resolve_instance

    code, _, err = cli("fly", "--policy", "greedy", "--episodes", "1000000000")
    assert code == EXIT_USAGE
    one_line(err, "--episodes")
    inst = resolve_instance("generated:20:1")
    monkeypatch.setattr(h, "DRAW_CHUNK_BYTES", 8 * inst.n * 3)  # three episodes per block
    blocks = list(h.failure_draw_chunks(inst, 10, seed=5))
    assert [e0 for e0, _ in blocks] == [0, 3, 6, 9]
    assert np.array_equal(np.vstack([b for _, b in blocks]), h.failure_draws(inst, 10, seed=5))


def test_fly_time_limit_stops_and_reports_the_episodes_flown():
    # the limit counts from the start (imports included): 4 s leave time for some episodes
    code, out, err = cli("fly", "--policy", "greedy", "--episodes", "10000000", "--time-limit", "4", "--json")
    assert code == EXIT_LIMIT, err
    res = json.loads(out)
    assert res["stopped"] == "time_limit" and 0 < res["episodes"] < 10_000_000 and res["episodes_asked"] == 10_000_000


def test_adaptive_budget_is_capped_at_the_station_count_and_tables_stop_at_a_fixpoint():
    from baselines.adaptive import solve_adaptive
    from baselines.adaptive.search import _Reach as Reach
    from uavgbs_env.loaders import resolve_instance

    inst = resolve_instance("generated:20:1")
    res = solve_adaptive(inst, budget=10**20, time_limit=60)
    assert res.status in ("optimal", "infeasible") and res.budget == inst.n_stations
    reach = Reach(inst.rules)
    reach.table(10**9)  # a fixpoint is reached within n levels: no loop to 10^9
    assert len(reach._tables[False]) <= inst.n + 2


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_fly_adaptive_huge_budget_honours_the_time_limit():
    code, _, err = cli("fly", "--instance", "generated:20:1", "--policy", "adaptive:99999999999999999999",
                       "--episodes", "20", "--time-limit", "60", "--json")
    assert code == 0, err


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_fly_time_limit_is_of_the_whole_process_on_a_contest_dataset(data_dir):
    """``--time-limit`` counts from the start of the command line (imports, instance loading) and
    keeps a reserve for the exit: the exact search on dataset 1 with an absurd budget stops in
    time (it ran to 12.8-16.7 s for a 10 s limit when the search looked at the clock every 64
    states and the limit started after the imports). The 1.25 factor is slack for a loaded
    machine, not a speed claim."""
    import time

    from uavgbs.args import exit_reserve

    data = data_dir / "contest2019_dataset1.csv"
    t0 = time.perf_counter()
    code, _, err = cli("fly", "--instance", data, "--preset", "ds1", "--policy", "adaptive:99999999999999999999",
                       "--time-limit", "5")
    wall = time.perf_counter() - t0
    assert code == EXIT_LIMIT, err
    one_line(err, "--time-limit", "before a policy")
    assert wall < 5 * 1.25, wall
    assert exit_reserve(5) < 5


@pytest.mark.parametrize("command", [["solve"], ["solve", "--p-min", "0.8"], ["fly", "--policy", "greedy", "--episodes", "5"]])
def test_a_leg_graph_over_the_memory_budget_is_refused_before_it_is_built(command):
    """generated:20000 puts 20 000 stations in the default box: 31.7 M candidate legs, 3.6 GB
    to build (``solve --p-min 0.8 --time-limit 5`` ran 34.6 s at 3.6 GB; 100 000 stations were
    killed at 23 GB); the estimate refuses it in one line, exit 2 (``check`` builds no graph: it runs)."""
    code, _, err = cli(*command, "--instance", "generated:20000", "--time-limit", "5")
    assert code == EXIT_USAGE, err
    one_line(err, "generated:20000:0", "candidate legs", "GiB", "leg graph")


def test_the_leg_graph_estimate_is_exact_below_the_sample_and_close_above():
    from scipy.spatial import cKDTree

    from uavgbs_env import leggraph
    from uavgbs_env.errors import TooLargeError
    from uavgbs_env.loaders import resolve_instance

    for spec in ("generated:300", "generated:3000:1"):
        inst = resolve_instance(spec)
        g = inst.rules.graph
        r = inst.rules
        reach = np.where(r.target, np.minimum(r.lim_v, r.lim_h), -np.inf)
        tree, exact = cKDTree(inst.xyz), 0
        for rr in np.unique(reach[np.isfinite(reach) & (reach >= 0)]):
            t = np.flatnonzero(reach == rr)
            exact += tree.count_neighbors(cKDTree(inst.xyz[t]), float(rr) / r.delta * (1 + 1e-9) + 1e-6)
        assert g.n_legs <= exact
        budget = leggraph.MAX_GRAPH_BYTES
        try:  # a budget just below the exact need refuses it (within the estimate's sampling error)
            leggraph.MAX_GRAPH_BYTES = int(exact * leggraph.BYTES_PER_CANDIDATE * (0.999 if inst.n < 1024 else 0.8))
            with pytest.raises(TooLargeError, match="candidate legs"):
                leggraph.LegGraph(r)
            leggraph.MAX_GRAPH_BYTES = int(exact * leggraph.BYTES_PER_CANDIDATE * (1.001 if inst.n < 1024 else 1.2))
            assert leggraph.LegGraph(r).n_legs == g.n_legs
        finally:
            leggraph.MAX_GRAPH_BYTES = budget


def test_the_deadline_of_a_whole_run_counts_from_the_package_import():
    import time

    import uavgbs
    from uavgbs.args import deadline, exit_reserve, remaining

    assert deadline(None) is None and remaining(None) is None
    reserve = exit_reserve(10.0)
    assert 1.0 <= reserve <= 2.0  # 1 s, 2 s once torch is imported; at most a fifth
    assert deadline(10.0) == pytest.approx(uavgbs.STARTED + 10.0 - reserve)
    assert deadline(1.0) == pytest.approx(uavgbs.STARTED + 0.8)  # the reserve: at most a fifth
    before = time.perf_counter()
    left = remaining(1e6)  # this process imported uavgbs a while ago: a limit it has not used up
    after = time.perf_counter()
    r = exit_reserve(1e6)
    assert left is not None and 1e6 - r - (after - uavgbs.STARTED) <= left <= 1e6 - r - (before - uavgbs.STARTED)
    assert remaining(1e-9) == 1e-3  # never 0: a solver given 0 would refuse it


def test_budget_zero_refused_the_same_way_everywhere():
    for argv in (["fly", "--policy", "adaptive:0", "--episodes", "5"], ["solve", "--adaptive", "--budget", "0"]):
        code, _, err = cli(*argv)
        assert code == EXIT_USAGE, argv
        one_line(err, "station budget must be an integer >= 1")


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_agent_samples_refused_by_memory_estimate():
    from agents.solver import MEMORY_BUDGET, SAMPLE_BYTES_PER_NODE, check_samples, max_samples
    from uavgbs_env.loaders import resolve_instance

    code, _, err = cli("solve", "--method", "agent", "--samples", "1000000")
    assert code == EXIT_USAGE
    one_line(err, "--samples", "GiB")
    inst = resolve_instance("generated:20:1")
    top = max_samples(inst)
    assert top * SAMPLE_BYTES_PER_NODE * inst.n <= MEMORY_BUDGET
    check_samples(inst, top)
    with pytest.raises(ArgumentError):
        check_samples(inst, top + 1)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_sweep_grid_is_counted_before_it_is_built_and_trials_are_checked():
    from uavgbs.sweep import MAX_TRIALS, expand

    huge = {"grid": {f: list(range(10)) for f in ("seed", "n_steps", "batch_size", "n_epochs", "embed_dim",
                                                  "timesteps", "eval_freq", "n_envs", "max_steps", "bc_epochs")}}
    with pytest.raises(UsageError, match="10,000,000,000 grid combinations"):
        expand(huge)  # 10^10 trials: refused from the list lengths alone
    assert len(expand({"grid": {"seed": list(range(MAX_TRIALS))}})) == MAX_TRIALS
    for bad, needle in (({"base": [1, 2]}, "base must be a mapping"), ({"base": {"timesteps": -5}}, "timesteps"),
                        ({"trials": [{"learning_rate": float("nan")}]}, "learning_rate"),
                        ({"grid": {"length_weight": [1.0, float("inf")]}}, "length_weight"),
                        ({"base": {"seed": "0"}}, "seed"), ({"trials": {"seed": 1}}, "trials must be a list")):
        with pytest.raises(UsageError, match=needle):
            expand(bad)


def test_sweep_error_column_is_one_plain_line():
    from uavgbs.sweep import error_line

    ray_text = ("ray::ImplicitFunc.train() (pid=123, ip=10.0.0.1, actor_id=abc)\n  File \"x.py\", line 3\n"
                "\x1b[36m(pid=123)\x1b[0m \x1b[31mValueError: timesteps must be >= 1\x1b[0m\n")
    assert error_line(ray_text) == "ValueError: timesteps must be >= 1"
    assert "\x1b" not in error_line("\x1b[31mboom\x1b[0m")


def test_nan_reward_weights_refused():
    from uavgbs_env.env import RewardWeights, UAVGBSEnv

    for kw in ({"station": float("nan")}, {"length": float("inf")}, {"shaping": float("nan")}):
        with pytest.raises(ArgumentError, match="finite"):
            RewardWeights(**kw)
        with pytest.raises(ArgumentError, match="finite"):
            UAVGBSEnv(instance="generated:20:1", reward=kw)
    RewardWeights(length=None, failure=None)  # the automatic values stay allowed


# -- honest statuses -----------------------------------------------------------------------------------
@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_agent_without_a_route_says_no_route_found_with_its_own_exit_code():
    # alpha1 = 5 m: a few first legs exist, no route reaches B (the label solver proves it: exit 1)
    assert cli("solve", "--instance", "generated:30:1", "--set", "alpha1=5")[0] == 1
    code, out, err = cli("solve", "--instance", "generated:30:1", "--set", "alpha1=5", "--method", "agent", "--json")
    assert code == EXIT_NO_ROUTE, err
    assert json.loads(out)["status"] == "no_route"
    code, out, _ = cli("solve", "--instance", "generated:30:1", "--set", "alpha1=5", "--method", "agent")
    assert code == EXIT_NO_ROUTE and "no route found" in out
    assert "| 4 |" in (ROOT / "docs" / "errors.md").read_text()


def test_heuristics_report_no_route_not_infeasible():
    from baselines.heuristics import beam_search, greedy
    from baselines.plan import exit_status
    from uavgbs_env.loaders import resolve_instance

    inst = resolve_instance("generated:30:1", overrides={"alpha1": 0.001, "beta2": 0.001})
    for plan in (greedy(inst), beam_search(inst, 4)):
        assert plan.status == "no_route" and exit_status(plan.status, plan.found) == EXIT_NO_ROUTE


# -- one line, escaped ---------------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ["solve", "--bogus"], ["solve", "--p-min", "3"], [], ["benchmark", "--suite", "contest"],
    ["fly", "--episodes", "x", "--policy", "greedy"], ["label", "--suite", "contest", "--workers", "0"],
])
def test_argparse_errors_are_one_line_with_a_help_pointer(argv):
    code, _, err = cli(*argv)
    assert code == EXIT_USAGE
    one_line(err, "error:", "--help")


@pytest.mark.parametrize("argv", [
    ["solve", "--instance", f"{LONG}.csv", "--preset", "ds1"],
    ["solve", "--instance", "generated:20:1", "--plot", f"{LONG}.png"],
    ["generate", "--stations", "5", "--out", f"{LONG}.json"],
    ["label", "--suite", "gen200-ds1", "--limit", "1", "--store", f"{LONG}.sqlite"],
    ["solve", "--method", "agent", "--model", f"{LONG}.zip"],
    ["sweep", "--config", f"{LONG}.yaml"],
    ["benchmark", "--suite", "gen200-ds1", "--limit", "1", "--policies", f"{LONG}.py:X", "--out", "lb-long"],
    ["benchmark", "--suite", "gen200-ds1", "--limit", "1", "--policies", "greedy", "--out", LONG],
    ["suite", "export", "gen200-ds1", "--limit", "1", "--out", LONG],
    ["fly", "--policy", f"agent:{LONG}", "--episodes", "2"],
])
def test_names_over_255_bytes_are_one_line(tmp_path, argv):
    code, _, err = cli(*argv, "--store", tmp_path / "s.sqlite") if argv[0] == "benchmark" else cli(*argv, cwd=tmp_path)
    assert code == EXIT_USAGE, err
    one_line(err)


def test_file_names_are_escaped_in_messages(tmp_path):
    odd = tmp_path / "a\nb"
    odd.write_text("x")
    code, _, err = cli("generate", "--stations", "5", "--out", odd / "x.json")
    assert code == EXIT_USAGE
    line = one_line(err)
    assert "a\\nb" in line


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_empty_agent_and_model_names_do_not_fall_back():
    for argv, needle in ((["solve", "--method", "agent", "--model", ""], "--model"),
                         (["fly", "--policy", "agent:", "--episodes", "2"], "agent:")):
        code, _, err = cli(*argv)
        assert code == EXIT_USAGE, argv
        one_line(err, needle)


@pytest.mark.slow  # run by `pytest -m slow` (.ci/run)
def test_seed_minus_one_refused_for_the_agent_solver():
    code, _, err = cli("solve", "--method", "agent", "--seed", "-1")
    assert code == EXIT_USAGE
    one_line(err, "--seed")


def test_bad_ray_address_is_refused_quickly():
    from uavgbs.backends import check_ray_address

    for addr in ("ray://127.0.0.1:1", "127.0.0.1:1", "not an address", "ray://host:99999"):
        with pytest.raises(UsageError, match="--ray-address"):
            check_ray_address(addr, timeout=2.0)
    code, _, err = cli("label", "--suite", "gen200-ds1", "--limit", "1", "--backend", "ray", "--ray-address",
                       "ray://127.0.0.1:1", timeout=60)
    assert code == EXIT_USAGE
    one_line(err, "--ray-address")


@pytest.mark.parametrize("manifest", [{}, [], {"file": "generalist.zip"}, {"sha256": "00"},
                                      {"file": "../x.zip", "sha256": "00"}, "not json"])
def test_a_bad_pretrained_manifest_is_one_model_error(tmp_path, monkeypatch, manifest):
    import agents.pretrained as pre

    m = tmp_path / "manifest.json"
    m.write_text(manifest if isinstance(manifest, str) else json.dumps(manifest))
    monkeypatch.setattr(pre, "MANIFEST", m)
    with pytest.raises(ModelError, match="manifest"):
        pre.model_path()


@given(x=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6)))
@settings(max_examples=60, deadline=None)
def test_time_limit_options_are_finite_seconds_or_refused(x):
    import argparse

    from baselines.plan import check_time_limit
    from uavgbs.args import seconds, seconds_or_zero

    for parse, low_ok in ((seconds_or_zero, True), (seconds, False)):
        try:
            v = parse(repr(x) if isinstance(x, float) else str(x))
        except argparse.ArgumentTypeError:
            assert not (np.isfinite(x) and (x > 0 or (low_ok and x == 0)))
        else:
            assert np.isfinite(v) and (v > 0 or (low_ok and v == 0))
    try:
        v = check_time_limit(x, "--adaptive-time-limit", allow_zero=True)
    except ArgumentError:
        assert not (np.isfinite(x) and x >= 0)
    else:
        assert v is not None and np.isfinite(v) and v >= 0


@given(k=st.integers(-5, 10**30))
@settings(max_examples=40, deadline=None)
def test_station_budgets_are_integers_of_at_least_one(k):
    from uavgbs.args import check_budget

    if k < 1:
        with pytest.raises(UsageError, match=">= 1"):
            check_budget(k, "--budget")
    else:
        assert check_budget(k, "--budget") == k


def test_workers_bounded():
    code, _, err = cli("label", "--suite", "contest", "--workers", "100000")
    assert code == EXIT_USAGE
    one_line(err, "--workers")


def test_train_py_argparse_errors_are_one_line():
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "--timesteps", "0"], capture_output=True, text=True,
                       env=ENV, cwd=str(ROOT), timeout=120)
    assert r.returncode == EXIT_USAGE
    one_line(r.stderr, "timesteps", "--help")
