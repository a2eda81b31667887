"""The evaluation report's figures (:func:`agents.evaluate.evaluate`, ``train.py``'s closing report)
and a check that a figure's text does not overlap (:func:`text_overlaps`, used by the tests).

- the route figure: the map with every station kind in the legend (outside the map, so no station
  hides under it), the agent's route and the optimum's (drawn dashed on top, so a shared leg shows
  both), and both error profiles;
- success against length under failures: one legend entry per policy (its marker says the kind),
  no text in the plot; a policy far longer than the rest (the random one) goes to a second panel
  past a broken axis, so it does not squeeze the others together;
- the learning curve: steps in thousands (``k``), few ticks, the run folder's name as title.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.text import Text
from matplotlib.ticker import FuncFormatter, MaxNLocator

from uavgbs_env.instance import Instance
from uavgbs_env.paths import atomic_savefig
from uavgbs_env.render import plot_error_profile, plot_route, plot_stations, station_legend_handles
from uavgbs_env.route import simulate

from .rollout import Agent

KIND_MARKERS = {"agent": "*", "heuristic": "o", "exact plan": "s", "adaptive": "D"}
OPTIMUM_COLOR = "#009E73"


def plt_color(k: int) -> str:
    """The ``k``-th of 20 distinct colours (matplotlib's tab20, dark shades first)."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    return to_hex(colormaps["tab20"]((2 * k) % 20 + (k // 10) % 2))


def safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


# -- overlap check ------------------------------------------------------------------------------------------
def _texts(fig: Figure) -> list[Text]:
    """Every visible, non-empty text the figure draws: titles, axis labels, the tick labels inside the
    view, offset texts, annotations, legend texts, figure texts."""
    out: list[Text] = list(fig.texts)
    for attr in ("_suptitle", "_supxlabel", "_supylabel"):
        if getattr(fig, attr, None) is not None:
            out.append(getattr(fig, attr))
    for leg in fig.legends:
        out += list(leg.get_texts())
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        out += [ax.title, getattr(ax, "_left_title", ax.title), getattr(ax, "_right_title", ax.title),
                ax.xaxis.label, ax.yaxis.label,
                ax.xaxis.get_offset_text(), ax.yaxis.get_offset_text(), *ax.texts]
        for axis, lim in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            lo, hi = min(lim), max(lim)
            tol = 1e-9 * max(1.0, abs(hi - lo))
            for loc, lab in zip(axis.get_majorticklocs(), axis.get_majorticklabels()):
                if lo - tol <= loc <= hi + tol:
                    out.append(lab)
        ax_legend = ax.get_legend()
        if ax_legend is not None:
            out += list(ax_legend.get_texts())
    unique = list({id(t): t for t in out}.values())  # a suptitle is also in fig.texts
    return [t for t in unique if t.get_visible() and t.get_text().strip()]


def text_overlaps(fig: Figure, pad: float = 1.0) -> list[tuple[str, str]]:
    """Pairs of the figure's texts whose rendered bounding boxes overlap (shrunk by ``pad`` pixels),
    as their strings; empty when every label, tick, title and legend entry can be read."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    boxes = []
    for t in _texts(fig):
        bb = t.get_window_extent(renderer)
        if bb.width > 0 and bb.height > 0:
            boxes.append((t.get_text(), bb.x0 + pad, bb.y0 + pad, bb.x1 - pad, bb.y1 - pad))
    hits = []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i], boxes[j]
            if a[1] < b[3] and b[1] < a[3] and a[2] < b[4] and b[2] < a[4]:
                hits.append((a[0], b[0]))
    return hits


# -- the route figure ---------------------------------------------------------------------------------------
def route_figure(inst: Instance, row: dict[str, Any], opt: dict[str, Any], agent_name: str) -> Figure:
    """Map (stations, the agent's route, the optimum's), the agent's and the optimum's error profiles."""
    route = row["route"] or row.get("partial_route") or []
    fig = Figure(figsize=(17, 5.6), layout="constrained")
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.1, 1.1]})
    plot_stations(axes[0], inst, legend=False)
    handles = station_legend_handles()
    if len(route) > 1:
        handles.append(plot_route(axes[0], inst, route, label=agent_name, color="#222222", lw=1.6, annotate=False,
                                  zorder=4))
    if opt["route"]:
        handles.append(plot_route(axes[0], inst, opt["route"], annotate=False, color=OPTIMUM_COLOR, lw=1.6, ls="--",
                                  marker=None, zorder=4.5,
                                  label=f"optimum ({opt['count']} st, {opt['length']:,.0f} m; dashed, on top)"))
    axes[0].legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=7.5,
                   frameon=False)
    axes[0].set_title(f"{inst.name}: {agent_name} vs optimum", fontsize=10)
    if len(route) > 1:
        tr = simulate(inst, route)
        plot_error_profile(axes[1], tr, legend=False, annotate=False)
        status = "reaches B" if row["feasible"] else f"does not reach B ({row.get('reason', '')})"
        gap = ""
        if row["feasible"]:
            gap = f", count gap {row['count_gap']:+.0f}" + (
                f", length gap {row['length_gap']:.2f}%" if math.isfinite(row["length_gap"]) else "")
        axes[1].set_title(f"{agent_name}: {tr.count} stations, {tr.length:,.0f} m\n{status}{gap}", fontsize=9)
    if opt["route"]:
        plot_error_profile(axes[2], simulate(inst, opt["route"]), legend=True, annotate=False)
        axes[2].set_title(f"optimum: {opt['count']} stations, {opt['length']:,.0f} m", fontsize=9)
    return fig


# -- success against length under failures -------------------------------------------------------------------
def split_outliers(xs: Sequence[float], factor: float = 2.0) -> float | None:
    """Where to break the length axis: past the widest gap between sorted values, when that gap is
    more than ``factor`` times the span of the values below it (else None: one axis)."""
    v = np.sort(np.asarray(xs, dtype=float))
    if v.size < 3:
        return None
    gaps = np.diff(v)
    k = int(np.argmax(gaps))
    span = v[k] - v[0]
    if gaps[k] > factor * max(span, 1e-9 * abs(v[-1])) and k < v.size - 1:
        return float((v[k] + v[k + 1]) / 2)
    return None


def failures_figure(rows: list[dict[str, Any]], title: str) -> Figure | None:
    """Success rate (Wilson interval) against the mean length of the successes, one legend entry per
    policy (identical results share one); None when no row has a finite length."""
    groups: dict[tuple, list[dict]] = {}
    for x in rows:  # identical results of one kind (e.g. the same route from two models) share one entry
        fs = x["failures"]
        if math.isfinite(fs["mean_length"]):
            groups.setdefault((round(fs["mean_length"], 3), fs["successes"], x["kind"]), []).append(x)
    if not groups:
        return None
    lengths = [xs[0]["failures"]["mean_length"] / 1000 for xs in groups.values()]
    cut = split_outliers(lengths)
    fig = Figure(figsize=(10, 5.0 + 0.12 * len(groups)), layout="constrained")
    if cut is None:
        axes = [fig.subplots()]
    else:
        axes = list(fig.subplots(1, 2, sharey=True, gridspec_kw={"width_ratios": [4, 1], "wspace": 0.02}))
    palette = [plt_color(k) for k in range(20)]
    handles = []
    for k, xs in enumerate(sorted(groups.values(), key=lambda g: (-g[0]["failures"]["success_rate"],
                                                                  g[0]["failures"]["mean_length"]))):
        fs, kind = xs[0]["failures"], xs[0]["kind"]
        x, y = fs["mean_length"] / 1000, fs["success_rate"]
        ax = axes[0] if cut is None or x < cut else axes[1]
        color = palette[k % len(palette)]  # one colour per entry; the marker says the kind
        ax.errorbar([x], [y], yerr=[[y - fs["ci_low"]], [fs["ci_high"] - y]], fmt=KIND_MARKERS[kind], color=color,
                    ms=10 if kind == "agent" else 6, capsize=3)
        names = ", ".join(r["name"] for r in xs)
        handles.append(Line2D([], [], ls="", marker=KIND_MARKERS[kind], color=color, ms=8 if kind == "agent" else 6,
                              label=f"{names} ({kind}): {100 * y:.0f} %, {x:,.1f} km"))
    for ax in axes:
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5 if ax is axes[0] else 2))
    if cut is not None:  # the broken axis: the outliers' panel past a gap, marked on both spines
        axes[0].spines["right"].set_visible(False)
        axes[1].spines["left"].set_visible(False)
        axes[1].tick_params(axis="y", left=False)
        for ax, xpos in ((axes[0], 1.0), (axes[1], 0.0)):
            for ypos in (0.0, 1.0):
                ax.plot([xpos - 0.015, xpos + 0.015], [ypos - 0.02, ypos + 0.02], transform=ax.transAxes,
                        color="k", lw=0.8, clip_on=False)
        axes[1].set_title("far longer", fontsize=8)
    axes[0].set_ylabel("success rate under failures (95 % Wilson interval)")
    axes[0].set_xlabel("mean length of the successful episodes (km)" + ("; the axis is broken" if cut else ""))
    fig.suptitle(title, fontsize=10)
    kinds = sorted({x["kind"] for x in rows}, key=list(KIND_MARKERS).index)
    handles.append(Line2D([], [], ls="", label="markers: " + ", ".join(
        f"{dict(agent='star', heuristic='circle', **{'exact plan': 'square'}, adaptive='diamond')[k]} = {k}"
        for k in kinds)))
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=7.5, frameon=False)
    return fig


# -- the learning curve --------------------------------------------------------------------------------------
def training_returns(csv_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, mean episode return) from SB3's logs next to ``eval.csv`` (every run-K)."""
    t, r = [], []
    for prog in sorted(csv_path.parent.glob("logs/run-*/progress.csv")):
        with open(prog, newline="") as fh:
            for row in csv.DictReader(fh):
                if row.get("rollout/ep_rew_mean") not in (None, "") and row.get("time/total_timesteps"):
                    t.append(float(row["time/total_timesteps"]))
                    r.append(float(row["rollout/ep_rew_mean"]))
    order = np.argsort(t, kind="stable")
    return np.asarray(t)[order], np.asarray(r)[order]


def _steps(x: float, _pos: Any = None) -> str:
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    return f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"


def learning_curve_figure(rows: list[dict[str, str]], csv_path: Path) -> Figure:
    def col(k):
        return np.array([float(x[k]) if x.get(k) not in (None, "") else np.nan for x in rows])

    t = col("timesteps")
    succ, cg, lg = col("success_rate"), col("mean_count_gap"), col("mean_length_gap")
    ratio = col("mean_length_ratio") if rows and "mean_length_ratio" in rows[0] else np.full(len(rows), np.nan)
    fig = Figure(figsize=(19, 4.2), layout="constrained")
    axes = fig.subplots(1, 4)
    axes[0].plot(t, succ, "o-", ms=3, label="deterministic route reaches B")
    axes[0].set_ylabel("rate")
    axes[0].set_ylim(-0.03, 1.03)
    axes[1].plot(t, cg, "o-", ms=3)
    axes[1].axhline(0, color="0.6", lw=0.8)
    axes[1].set_ylabel("count gap (stations)")
    # the length at ANY count (the ratio to the optimum's) moves even while the count gap is not 0
    axes[2].plot(t, 100 * (ratio - 1), "o-", ms=3, label="length / optimum's, any count")
    axes[2].plot(t, lg, "s--", ms=3, label="at equal count")
    axes[2].axhline(0, color="0.6", lw=0.8)
    axes[2].set_ylabel("length above the optimum (%)")
    axes[2].legend(fontsize=8)
    tr, ret = training_returns(csv_path)
    if tr.size:
        axes[3].plot(tr, ret, "-", lw=1)
    else:
        axes[3].text(0.5, 0.5, "no SB3 progress.csv next to eval.csv", ha="center", transform=axes[3].transAxes)
    axes[3].set_ylabel("mean training episode return")
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 2.5, 5, 10]))
        ax.xaxis.set_major_formatter(FuncFormatter(_steps))
        ax.grid(True, lw=0.3, alpha=0.5)
    fs = col("failure_success_rate")
    if np.isfinite(fs).any():
        axes[0].plot(t, fs, "s-", ms=3, label="success under failures")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"learning curve of {csv_path.parent.name} (its eval.csv)", fontsize=10)
    return fig


def instance_figures(inst: Instance, r: dict, out: Path, agents: Sequence[Agent]) -> list[str]:
    """The route figure of each agent and the failures figure of one evaluated instance, as PNGs."""
    files = []
    for agent in agents:
        row = next(x for x in r["rows"] if x["name"] == agent.name)
        fig = route_figure(inst, row, r["optimum"], agent.name)
        f = f"route_{safe(inst.name)}_{safe(agent.name)}.png"
        atomic_savefig(fig, out / f, 130, "--out")
        files.append(f)
    rows = [x for x in r["rows"] if "failures" in x and x["failures"]["episodes"] > 0]
    fig2 = failures_figure(rows, f"{inst.name}: {r['episodes']} failure episodes, common random numbers")
    if fig2 is not None:
        f = f"failures_{safe(inst.name)}.png"
        atomic_savefig(fig2, out / f, 130, "--out")
        files.append(f)
    return files
