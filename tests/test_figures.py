"""The report's and the leaderboard's figures can be read: drawn, no two texts (titles, axis labels,
ticks, legend entries) overlap in their rendered bounding boxes; a far-off point goes past a broken
axis; every marker kind is in a legend."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from matplotlib.figure import Figure

from agents.figures import failures_figure, learning_curve_figure, route_figure, split_outliers, text_overlaps
from baselines.labels import solve
from uavgbs.leaderboard import figures as leaderboard_figures
from uavgbs_env.loaders import resolve_instance


def _legend_texts(fig: Figure) -> list[str]:
    legs = [*fig.legends, *(ax.get_legend() for ax in fig.axes)]
    return [t.get_text() for leg in legs if leg is not None for t in leg.get_texts()]


def test_the_overlap_check_finds_overlapping_text():
    fig = Figure(figsize=(3, 2))
    ax = fig.subplots()
    ax.set_xlim(0, 200_000)
    ax.set_xticks(np.arange(0, 200_001, 25_000))  # "0 25000 50000 ..." run together in 3 inches
    assert text_overlaps(fig)
    fig = Figure(figsize=(4, 3))
    ax = fig.subplots()
    ax.text(0.5, 0.5, "one label")
    ax.text(0.5, 0.5, "another label")
    assert ("one label", "another label") in text_overlaps(fig)
    fig = Figure(figsize=(6, 4), layout="constrained")
    fig.subplots().set(title="fine", xlabel="x", ylabel="y")
    assert text_overlaps(fig) == []


def _failure_rows():
    def row(name, kind, rate, km, n=200):
        k = int(round(rate * n))
        return {"name": name, "kind": kind, "failures": {"episodes": n, "successes": k, "success_rate": rate,
                                                         "ci_low": max(0.0, rate - 0.05), "ci_high": min(1.0, rate + 0.03),
                                                         "mean_length": km * 1000}}
    return [row("agent (best)", "agent", 1.0, 112.1), row("agent (final) regressed", "agent", 0.93, 113.0),
            row("pretrained", "agent", 1.0, 112.1), row("greedy", "heuristic", 0.0, float("nan")),
            row("slack_greedy", "heuristic", 0.72, 116.2), row("to_go_greedy", "heuristic", 0.99, 113.9),
            row("to_go_length_greedy", "heuristic", 0.99, 112.1), row("robust_length_greedy", "heuristic", 1.0, 119.6),
            row("beam16", "heuristic", 0.99, 112.1), row("random", "heuristic", 0.01, 311.0),
            row("optimum", "exact plan", 0.41, 112.1), row("p_min 1 (exact)", "exact plan", 1.0, 120.8),
            row("adaptive K=9", "adaptive", 0.63, 116.2), row("adaptive K=10", "adaptive", 0.86, 118.9),
            row("adaptive K=11", "adaptive", 1.0, 120.8)]


def test_success_vs_length_reads_and_breaks_the_axis_for_the_outlier():
    assert split_outliers([112, 113, 116, 311]) is not None and split_outliers([112, 113, 116, 120]) is None
    fig = failures_figure(_failure_rows(), "generated:200:4:problem-0.5: 200 failure episodes, common random numbers")
    assert len(fig.axes) == 2  # the random policy's 311 km past a broken axis
    assert fig.axes[0].get_xlim()[1] < 130 and fig.axes[1].get_xlim()[0] > 200
    legend = " ".join(_legend_texts(fig))
    for name in ("agent (best)", "random", "adaptive K=9", "optimum"):
        assert name in legend
    for kind in ("agent", "heuristic", "exact plan", "adaptive"):
        assert f"= {kind}" in legend  # what each marker means
    assert text_overlaps(fig) == []


@pytest.fixture(scope="module")
def main_job():
    inst = resolve_instance("generated:200:4:problem-0.5")
    return inst, solve(inst)


def test_route_figure_reads_and_explains_every_marker(main_job):
    inst, opt = main_job
    o = {"route": opt.route, "count": opt.count, "length": opt.length}
    row = {"route": opt.route, "feasible": True, "count_gap": 0, "length_gap": 0.0}
    fig = route_figure(inst, row, o, "agent (best)")
    legend = _legend_texts(fig)
    assert any("problem station" in t for t in legend) and any(t.startswith("optimum") for t in legend)
    assert "agent (best)" in legend
    assert text_overlaps(fig) == []


def test_learning_curve_ticks_read(tmp_path):
    keys = ["timesteps", "wall_seconds", "success_rate", "mean_count_gap", "mean_length_gap", "mean_length_ratio",
            "failure_success_rate"]
    rows = [{"timesteps": str(t), "wall_seconds": str(t / 1000), "success_rate": "1", "mean_count_gap": "0",
             "mean_length_gap": "0.5", "mean_length_ratio": "1.005", "failure_success_rate": "0.99"}
            for t in range(0, 200_705, 4096 * 3)]
    run = tmp_path / "agent"
    (run / "logs" / "run-1").mkdir(parents=True)
    with open(run / "logs" / "run-1" / "progress.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time/total_timesteps", "rollout/ep_rew_mean"])
        w.writerows([[t, -5 + t / 1e5] for t in range(4096, 200_705, 4096)])
    fig = learning_curve_figure(rows, run / "eval.csv")
    assert text_overlaps(fig) == []
    assert len(keys) == 7


def test_leaderboard_figures_read():
    names = ["greedy", "beam16", "agent:pretrained", "to_go_length_greedy", "mod:MyVeryOwnPolicyClassName"]
    rng = np.random.default_rng(0)
    board = {"policies": {n: {"per_instance": [
        {"count_gap": int(rng.integers(0, 3)), "length_gap_pct": float(rng.uniform(0, 5)), "n_stations": int(s),
         "seconds": float(rng.uniform(1e-3, 1.0))} for s in (100, 200, 400, 800) for _ in range(5)]} for n in names}}
    for stem, fig in leaderboard_figures(board).items():
        assert text_overlaps(fig) == [], stem
