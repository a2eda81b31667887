"""The report's figures (Figures 9-12 of the seed paper and the model gap), composed from
:mod:`uavgbs_env.render`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from uavgbs_env.instance import Instance
from uavgbs_env.route import simulate

from .checks import check_route
from .paper_reference import (
    PublishedResult,
)


# -- figures (composed from uavgbs_env.render) -----------------------------------------------------------
def _render():
    """:mod:`uavgbs_env.render`, imported when a figure is drawn (its figures are Agg-canvas
    ``Figure`` objects: no backend, no pyplot)."""
    from uavgbs_env import render

    return render


def _save(fig, path: Path, dpi: int) -> None:
    """Write ``fig`` as a PNG with a 256-colour palette (line art: about a third of the size,
    no visible loss)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    try:
        from PIL import Image

        buf.seek(0)
        Image.open(buf).convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(path, format="PNG", optimize=True)
    except ImportError:  # Pillow comes with matplotlib; without it, the plain PNG
        Path(path).write_bytes(buf.getvalue())


ROUTE_STYLES = ({"color": "#222222"}, {"color": "#E69F00", "ls": "--", "lw": 1.2, "ms": 3},
                {"color": "#56B4E9", "ls": ":", "lw": 1.2, "ms": 3})


def figure_route_map(instance: Instance, routes: Sequence[tuple[str, Sequence[int]]], path: Path, title: str,
                     dpi: int = 110) -> None:
    """Figures 9 and 11: the routes on the station map, 2D (left) and 3D (right)."""
    render = _render()
    fig = render.new_figure(figsize=(13.5, 5.6), layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    render.plot_stations(ax, instance)
    station_legend = ax.get_legend()
    lines = [render.plot_route(ax, instance, r, label=name, annotate=(k == 0), **ROUTE_STYLES[k % 3])
             for k, (name, r) in enumerate(routes)]
    # one legend below the map: the routes, then plot_stations' own entries
    handles, labels = list(lines), [ln.get_label() for ln in lines]
    if station_legend is not None:
        handles += list(getattr(station_legend, "legend_handles", getattr(station_legend, "legendHandles", [])))
        labels += [t.get_text() for t in station_legend.get_texts()]
    ax.legend(handles=handles, labels=labels, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2,
              fontsize=7.5, frameon=False)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    for k, (_name, r) in enumerate(routes):
        render.plot_route_3d(ax3, instance, r, stations=(k == 0), **ROUTE_STYLES[k % 3])
    ax3.view_init(elev=28, azim=-60)
    fig.suptitle(title, fontsize=10.5)
    _save(fig, path, dpi)


def failure_scenarios(instance: Instance, route: Sequence[int], max_breaking: int = 3) -> list[tuple[str, list[int]]]:
    """Figures 10 and 12: all corrections succeeding, every problem station failing, each
    station whose lone failure breaks the route, and every lone-survivable failure at once."""
    info = check_route(instance, route)
    out: list[tuple[str, list[int]]] = [("all corrections succeed", [])]
    problem, breaking, alone = info["problem_stations"], info["breaking"], info["survived_alone"]
    if problem:
        out.append(("every problem station fails (" + ", ".join(map(str, problem)) + ")", problem))
    # the stations reached (flown up to) when every problem station fails: a lone-failure
    # scenario that reaches the same failures draws the same picture, so it is not repeated
    t_all = simulate(instance, route, failed=problem) if problem else None
    reached_all = {r.node_id for r in t_all.legs if r.failed} if t_all is not None else set()
    for b in breaking[:max_breaking]:
        if reached_all == {b}:
            out[-1] = (out[-1][0] + f"; {b} alone breaks it the same way", problem)
            continue
        out.append((f"only {b} fails (breaks the route alone)", [b]))
    if alone and breaking and len(alone) > 1:
        out.append(("the failures survived alone, all at once (" + ", ".join(map(str, alone)) + ")", alone))
    return out


def figure_profiles(instance: Instance, route: Sequence[int], path: Path, title: str, dpi: int = 110) -> list[dict]:
    """The error profile under each failure scenario (one panel each); returns the scenarios'
    outcomes as the route checker reports them."""
    render = _render()
    scen = failure_scenarios(instance, route)
    fig = render.new_figure(figsize=(11, 3.3 * len(scen) + 0.9), layout="constrained")
    axes = fig.subplots(len(scen), 1, squeeze=False)
    outcomes = []
    for k, (ax, (name, failed)) in enumerate(zip(axes[:, 0], scen)):
        trace = simulate(instance, route, failed=failed)
        render.plot_error_profile(ax, trace, legend=(k == len(scen) - 1))
        if ax.get_legend() is not None:  # below the axis label, not over it
            ax.get_legend().set_bbox_to_anchor((0.5, -0.2))
        state = "mission completes" if trace.feasible else f"mission fails: {trace.reason}"
        ax.set_title(f"({chr(97 + k)}) {name}: {state}", fontsize=9, pad=24)
        outcomes.append({"scenario": name, "failed": failed, "feasible": trace.feasible, "reason": trace.reason,
                         "broken_at": trace.broken_at})
    fig.suptitle(title, fontsize=10.5)
    _save(fig, path, dpi)
    return outcomes


def figure_tradeoff(name: str, curves: dict[str, dict], pub: Sequence[PublishedResult], deterministic: dict | None,
                    path: Path, dpi: int = 110) -> None:
    """Station count and length of the optimum against the required probability, both models,
    with the paper's published points."""
    fig = _render().new_figure(figsize=(12.5, 4.6), layout="constrained")
    ax_k, ax_l = fig.subplots(1, 2)
    colors = {"exact": "#0072B2", "paper": "#D55E00"}
    for model in sorted(curves, key=lambda m: m != "exact"):  # the exact model first, the paper's dashed on top
        curve = curves[model]
        for ax, key, scale in ((ax_k, "count", 1.0), (ax_l, "length", 1e-3)):
            first = True
            for s in curve["steps"]:
                y = s[key] * scale
                ax.plot([s["lo"], s["hi"]], [y, y], color=colors[model], lw=3.0 if model == "exact" else 1.4,
                        ls="-" if model == "exact" else "--", alpha=0.6 if model == "exact" else 1.0, label=f"{model} model" if first else None,
                        solid_capstyle="butt")
                ax.plot([s["hi"]], [y], "o", color=colors[model], ms=4)
                if s["lo_open"]:
                    ax.plot([s["lo"]], [y], "o", mfc="white", mec=colors[model], ms=4)
                first = False
    pts = [r for r in pub if r.p_min is not None and r.count is not None]
    if pts:
        ax_k.plot([r.p_min for r in pts], [r.count for r in pts], "k*", ms=10, label="seed paper (Section 4)")
        ax_l.plot([r.p_min for r in pts], [r.length / 1e3 for r in pts if r.length is not None], "k*", ms=10, label="seed paper (Section 4)")
    if deterministic and deterministic.get("found"):
        ax_k.axhline(deterministic["count"], color="0.5", lw=0.8, ls=":", label="no chance constraint")
        ax_l.axhline(deterministic["length"] / 1e3, color="0.5", lw=0.8, ls=":", label="no chance constraint")
    from matplotlib.ticker import MaxNLocator

    ax_k.yaxis.set_major_locator(MaxNLocator(integer=True))
    for ax, lab in ((ax_k, "stations (corrections)"), (ax_l, "length (km)")):
        ax.set_xlabel("required success probability p_min")
        ax.set_ylabel(lab)
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.legend(fontsize=8)
    fig.suptitle(f"{name}: lexicographic optimum (fewest stations, then shortest) against p_min", fontsize=10.5)
    _save(fig, path, dpi)


def figure_model_gap(routes: Sequence[dict[str, Any]], path: Path, dpi: int = 110) -> None:
    """Exact against paper probability of every distinct route found."""
    fig = _render().new_figure(figsize=(6.2, 5.6), layout="constrained")
    ax = fig.subplots()
    marks = {"ds1": ("o", "#0072B2"), "ds2": ("s", "#D55E00")}
    for ds in sorted({r["dataset"] for r in routes}):
        rs = [r for r in routes if r["dataset"] == ds]
        m, c = marks.get(ds, ("^", "0.3"))
        ax.scatter([r["p_paper"] for r in rs], [r["p_exact"] for r in rs], marker=m, c=c, s=28, label=ds, zorder=3,
                   alpha=0.8)
        for r in rs:
            if r["p_paper"] - r["p_exact"] > 1e-9:
                ax.annotate(f"{r['count']} st.", (r["p_paper"], r["p_exact"]), xytext=(4, -10),
                            textcoords="offset points", fontsize=7)
    lo = min([0.3] + [r["p_exact"] for r in routes])
    ax.plot([lo, 1], [lo, 1], color="0.5", lw=0.8, ls="--", label="equal")
    ax.set_xlabel("paper-model probability (lone failures only)")
    ax.set_ylabel("exact probability (every failure combination)")
    ax.set_title("The two probability models on the same routes", fontsize=10)
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(fontsize=8)
    _save(fig, path, dpi)


