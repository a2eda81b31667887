"""Figures: the station map, routes in 2D and 3D, and the error profile.

Every function draws on a matplotlib axes the caller owns, so the pieces compose into
papers' figures; :func:`save_route_figure` is the one-call version (map + error profile,
PNG) used by the CLI's ``--plot``, and :class:`FrameRenderer` is the environment's
``render()`` backend (a figure kept open, redrawn on demand).

The error profile follows the seed paper's Figure 10: ``v`` (blue) and ``h`` (red)
against the distance flown, a saw-tooth that drops at each correction, with the
arrival limit of the next node drawn dotted over each leg. Failed corrections and a
broken arrival are marked.

No matplotlib backend is chosen at import time, and importing this module does not import
``matplotlib.pyplot``: figures are :class:`matplotlib.figure.Figure` objects drawn on an Agg
canvas (:func:`new_figure`), so files and ``rgb_array`` frames need no screen and leave
the user's pyplot state alone. Only ``render_mode="human"`` imports pyplot, lazily in
:meth:`FrameRenderer.show` (as Gymnasium's own environments import pygame inside
``render``); pyplot then picks its backend itself (Agg on a machine without a display).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from .instance import Instance
from .route import RouteTrace, simulate

# Colour-blind-safe pair (Okabe-Ito): blue for V / the v error, vermillion for H / the h error.
V_COLOR = "#0072B2"
H_COLOR = "#D55E00"
A_COLOR = "#009E73"
B_COLOR = "#000000"
ROUTE_COLOR = "#222222"
FAIL_COLOR = "#CC79A7"
KM = 1000.0
# Dotted limits with interleaved dashes: where the v and h limits coincide (theta at B) both show.
V_LIMIT_LS = (0, (1.5, 3.0))
H_LIMIT_LS = (2.25, (1.5, 3.0))


def _km(x):
    return np.asarray(x, dtype=float) / KM


def new_figure(**kwargs: Any) -> Figure:
    """A :class:`~matplotlib.figure.Figure` (``kwargs`` as for it: ``figsize``, ``dpi``,
    ``layout``, ...) on its own Agg canvas: ``savefig`` writes any format matplotlib knows,
    no backend is switched and pyplot does not track it (nothing to close)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


# -- the map ---------------------------------------------------------------------------
def plot_stations(ax, instance: Instance, size: float = 9.0, legend: bool = True, annotate_ab: bool = True):
    """Scatter the stations on the x-y plane (km): V as blue triangles, H as red squares,
    problem stations with a black ring; A and B as labelled stars. Returns ``ax``."""
    xy = _km(instance.xyz[:, :2])
    for mask, marker, color, label in ((instance.is_v, "^", V_COLOR, "V station (vertical correction)"),
                                       (instance.is_h, "s", H_COLOR, "H station (horizontal correction)")):
        ok = mask & ~instance.problem
        bad = mask & instance.problem
        ax.scatter(xy[ok, 0], xy[ok, 1], s=size, marker=marker, c=color, alpha=0.55, linewidths=0,
                   label=label, zorder=2)
        ax.scatter(xy[bad, 0], xy[bad, 1], s=size * 2.2, marker=marker, c=color, alpha=0.9,
                   edgecolors="black", linewidths=0.8, zorder=2.5)
    a, b = instance.start, instance.dest
    ax.scatter(*xy[a], s=140, marker="*", c=A_COLOR, edgecolors="black", linewidths=0.6, zorder=5)
    ax.scatter(*xy[b], s=140, marker="*", c="white", edgecolors=B_COLOR, linewidths=1.0, zorder=5)
    if annotate_ab:
        for k, name in ((a, "A"), (b, "B")):
            ax.annotate(name, xy[k], xytext=(5, 5), textcoords="offset points", fontsize=11, fontweight="bold",
                        zorder=6)
    ax.set_xlabel("x (km)")
    ax.set_ylabel("y (km)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3, alpha=0.5)
    if legend:
        ax.legend(handles=station_legend_handles(), loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3,
                  fontsize=7.5, frameon=False)
    return ax


def station_legend_handles() -> list:
    """Legend entries for every marker :func:`plot_stations` draws (for a legend of one's own)."""
    return [
        Line2D([], [], ls="", marker="^", color=V_COLOR, label="V station (corrects v)"),
        Line2D([], [], ls="", marker="s", color=H_COLOR, label="H station (corrects h)"),
        Line2D([], [], ls="", marker="o", mfc="0.6", mec="black", mew=0.9, label="problem station (may fail)"),
        Line2D([], [], ls="", marker="*", ms=11, color=A_COLOR, mec="black", label="A (start)"),
        Line2D([], [], ls="", marker="*", ms=11, mfc="white", mec=B_COLOR, label="B (destination)"),
    ]


def _route_indices(instance: Instance, route_ids: Sequence[int]) -> list[int]:
    return instance.indices_of(route_ids)


def plot_route(ax, instance: Instance, route_ids: Sequence[int], annotate: bool | None = None,
               failed: Iterable[int] = (), label: str | None = "route", **style: Any):
    """Draw a route (node ids, A first) on the x-y map (km). ``style`` goes to ``ax.plot``;
    ``annotate`` writes the station ids (default: when the route has at most 25 stations);
    ``failed`` stations get a cross. Returns the line."""
    idx = _route_indices(instance, route_ids)
    xy = _km(instance.xyz[idx, :2])
    kw = dict(color=ROUTE_COLOR, lw=1.4, marker="o", ms=3.5, zorder=4, label=label)
    kw.update(style)
    (line,) = ax.plot(xy[:, 0], xy[:, 1], **kw)
    inner = [k for k, i in enumerate(idx) if i not in (instance.start, instance.dest)]
    if annotate is None:
        annotate = len(inner) <= 25
    if annotate:
        for k in inner:
            ax.annotate(str(int(instance.ids[idx[k]])), xy[k], xytext=(3, -9), textcoords="offset points",
                        fontsize=7, color=kw["color"], zorder=6)
    fail_idx = [instance.index_of(f) for f in failed]
    if fail_idx:
        fxy = _km(instance.xyz[fail_idx, :2])
        ax.scatter(fxy[:, 0], fxy[:, 1], s=80, marker="X", c=FAIL_COLOR, edgecolors="black", linewidths=0.6,
                   zorder=7, label="failed correction")
    return line


def plot_route_3d(ax3d, instance: Instance, route_ids: Sequence[int], stations: bool = True, **style: Any):
    """Draw a route in 3D (km) on an ``Axes3D`` (``fig.add_subplot(projection="3d")``),
    with the stations faint in the background. Returns the line."""
    xyz = _km(instance.xyz)
    if stations:
        for mask, marker, color in ((instance.is_v, "^", V_COLOR), (instance.is_h, "s", H_COLOR)):
            ax3d.scatter(xyz[mask, 0], xyz[mask, 1], xyz[mask, 2], s=4, marker=marker, c=color, alpha=0.25,
                         depthshade=False)
        pb = instance.problem
        ax3d.scatter(xyz[pb, 0], xyz[pb, 1], xyz[pb, 2], s=14, marker="o", facecolors="none",
                     edgecolors="black", linewidths=0.5, alpha=0.6, depthshade=False)
    idx = _route_indices(instance, route_ids)
    kw = dict(color=ROUTE_COLOR, lw=1.6, marker="o", ms=3)
    kw.update(style)
    (line,) = ax3d.plot(xyz[idx, 0], xyz[idx, 1], xyz[idx, 2], **kw)
    for k, name, c in ((instance.start, "A", A_COLOR), (instance.dest, "B", B_COLOR)):
        ax3d.scatter(*xyz[k], s=90, marker="*", c=c, edgecolors="black", depthshade=False)
        ax3d.text(*xyz[k], f" {name}", fontsize=10, fontweight="bold")
    ax3d.set_xlabel("x (km)")
    ax3d.set_ylabel("y (km)")
    ax3d.set_zlabel("z (km)")
    return line


# -- the error profile --------------------------------------------------------------------
def profile_points(trace: RouteTrace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The saw-tooth as polyline vertices ``(distance m, v, h)``: each leg rises linearly,
    each correction is a vertical drop at the arrival distance."""
    d, v, h = [0.0], [0.0], [0.0]
    for r in trace.legs:
        d += [r.distance, r.distance]
        v += [r.v_arrival, r.v_after]
        h += [r.h_arrival, r.h_after]
    return np.array(d), np.array(v), np.array(h)


def plot_error_profile(ax, trace: RouteTrace, annotate: bool | None = None, legend: bool = True):
    """v and h against the distance flown (km), with the arrival limits of each leg's end
    node dotted over that leg, failed corrections and a broken arrival marked. Returns ``ax``."""
    d, v, h = profile_points(trace)
    dk = _km(d)
    ax.plot(dk, v, color=V_COLOR, lw=1.5, label="vertical error v", zorder=3)
    ax.plot(dk, h, color=H_COLOR, lw=1.5, label="horizontal error h", zorder=3)
    prev = 0.0
    for r in trace.legs:
        seg = _km([prev, r.distance])
        if np.isfinite(r.limit_v):
            ax.plot(seg, [r.limit_v] * 2, color=V_COLOR, ls=V_LIMIT_LS, lw=1.4, zorder=2)
        if np.isfinite(r.limit_h):
            ax.plot(seg, [r.limit_h] * 2, color=H_COLOR, ls=H_LIMIT_LS, lw=1.4, zorder=2)
        ax.axvline(r.distance / KM, color="0.85", lw=0.5, zorder=1)
        prev = r.distance
    fails = [r for r in trace.legs if r.failed]
    for r in fails:
        e = r.v_after if r.kind == "V" else r.h_after
        ax.scatter([r.distance / KM], [e], s=70, marker="X", c=FAIL_COLOR, edgecolors="black", linewidths=0.6,
                   zorder=6)
    broken = [r for r in trace.legs if not r.ok]
    for r in broken:
        over_v = r.v_arrival > r.limit_v
        e = r.v_arrival if over_v else r.h_arrival
        ax.scatter([r.distance / KM], [e], s=110, marker="o", facecolors="none", edgecolors="black",
                   linewidths=1.6, zorder=7)
        ax.annotate(f"limit broken at {r.node_id}", (r.distance / KM, e), xytext=(-8, 8),
                    textcoords="offset points", fontsize=8, ha="right", zorder=7)
    if annotate is None:
        annotate = len(trace.legs) <= 25
    if annotate and trace.legs:
        top = ax.secondary_xaxis("top")
        top.set_xticks([r.distance / KM for r in trace.legs])
        top.set_xticklabels([("B" if r.kind == "B" else str(r.node_id)) + ("*" if r.problem else "")
                             for r in trace.legs], fontsize=6.5, rotation=90)
        top.tick_params(length=2, pad=1)
    ax.set_xlabel("distance flown (km)")
    ax.set_ylabel("error (units; +delta per metre)")
    ax.set_xlim(0, dk[-1] * 1.02 if dk[-1] > 0 else 1.0)
    lims = [x for r in trace.legs for x in (r.limit_v, r.limit_h) if np.isfinite(x)]
    ax.set_ylim(0, max([*lims, float(v.max()), float(h.max()), 1.0]) * 1.08)
    ax.grid(True, axis="y", lw=0.3, alpha=0.5)
    if legend:
        handles = [
            Line2D([], [], color=V_COLOR, lw=1.5, label="v (vertical error)"),
            Line2D([], [], color=H_COLOR, lw=1.5, label="h (horizontal error)"),
            Line2D([], [], color=V_COLOR, ls=V_LIMIT_LS, lw=1.4, label="arrival limit on v (next node)"),
            Line2D([], [], color=H_COLOR, ls=H_LIMIT_LS, lw=1.4, label="arrival limit on h (next node)"),
        ]
        if fails:
            handles.append(Line2D([], [], ls="", marker="X", mfc=FAIL_COLOR, mec="black", ms=8,
                                  label="failed correction (residual)"))
        if broken:
            handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="black", mew=1.6, ms=9,
                                  label="arrival limit broken"))
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, fontsize=7.5,
                  frameon=False)
    return ax


def _plot_flown(ax, instance: Instance, trace: RouteTrace) -> list:
    """The part of ``trace.route`` actually flown (solid, failed corrections crossed) and,
    when the route broke, the part never flown (dashed). Returns the artists added."""
    before = set(ax.lines) | set(ax.collections) | set(ax.texts)
    n_flown = len(trace.legs) + 1
    flown = trace.route[:n_flown]
    rest = trace.route[n_flown - 1:] if n_flown < len(trace.route) else []
    plot_route(ax, instance, flown, failed=[r.node_id for r in trace.legs if r.failed], label=None)
    if len(rest) > 1:
        plot_route(ax, instance, rest, label=None, color="0.45", ls="--", lw=1.0, ms=2.5)
    return list((set(ax.lines) | set(ax.collections) | set(ax.texts)) - before)


def _status_line(trace: RouteTrace) -> str:
    if trace.feasible:
        state = "feasible"
    elif trace.broken_at is None and not trace.complete:
        state = "in flight (B not reached)"
    else:
        state = "INFEASIBLE: " + trace.reason
    return f"{trace.count} stations, {trace.length:,.1f} m, {state}"


def route_figure(instance: Instance, route_ids: Sequence[int], failed: Iterable[int] = (),
                 title: str | None = None, trace: RouteTrace | None = None):
    """A new figure (:func:`new_figure`): the map with the route (left) and its error profile (right)."""
    failed = list(failed)
    if trace is None:
        trace = simulate(instance, route_ids, failed=failed)
    fig = new_figure(figsize=(12, 4.8), layout="constrained")
    ax_map, ax_err = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.25]})
    plot_stations(ax_map, instance)
    _plot_flown(ax_map, instance, trace)
    ax_map.set_title(instance.name, fontsize=10)
    plot_error_profile(ax_err, trace)
    status = _status_line(trace)
    if failed:
        status += f"\nfailed corrections: {', '.join(map(str, failed))}"
    ax_err.set_title(status, fontsize=9, pad=22 if len(trace.legs) <= 25 else 6)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def check_figure_path(path, what: str = "--plot"):
    """The file a figure will really be written to (``.png`` appended when the name has no
    extension), checked before any work (:func:`uavgbs_env.paths.check_output_file`); an
    extension matplotlib cannot write is an :class:`~uavgbs_env.errors.OutputPathError`."""
    from pathlib import Path

    from .errors import OutputPathError
    from .paths import check_output_file

    p = check_output_file(path, what, suffix=None if Path(path).suffix else ".png")  # "d/" stays a folder
    fmt = p.suffix[1:].lower()
    supported = new_figure().canvas.get_supported_filetypes()
    if fmt not in supported:
        raise OutputPathError(f"{what} {p}: unknown figure format {fmt!r}; use one of {', '.join(sorted(supported))}")
    return p


def save_route_figure(instance: Instance, route_ids: Sequence[int], path, failed: Iterable[int] = (),
                      title: str | None = None, dpi: int = 200, what: str = "--plot"):
    """Write the map + error profile of ``route_ids`` (ids, A first; ``failed`` = stations whose
    correction fails) to ``path`` (PNG, or any format matplotlib knows by the extension;
    ``.png`` appended when there is none), atomically; returns the path written."""
    from .paths import atomic_savefig

    p = check_figure_path(path, what)
    fig = route_figure(instance, route_ids, failed=failed, title=title)
    atomic_savefig(fig, p, dpi, what)
    return p


# -- the environment's frames ------------------------------------------------------------------
class FrameRenderer:
    """Keeps one figure per environment. The first frame is laid out and drawn in full, and
    the station map (with an empty error panel) is kept as a background; each later frame
    restores it and draws only the route artists and the error panel (Agg blitting).
    ``frame(...)`` returns an RGB ``uint8`` array of shape (height, width, 3)."""

    def __init__(self, instance: Instance, width: int = 1200, height: int = 480, dpi: int = 100):
        self.instance = instance
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        self.fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, layout="constrained")
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax_map, self.ax_err = self.fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.25]})
        plot_stations(self.ax_map, instance)
        self.ax_map.set_title(instance.name, fontsize=9)
        self._artists: list[Any] = []
        self._background = None
        self._window: Any = None  # the pyplot window of render_mode='human'
        self._im: Any = None

    def _draw_error_panel(self, trace: RouteTrace, title: str) -> None:
        ax = self.ax_err
        ax.clear()
        plot_error_profile(ax, trace, annotate=False)
        ax.set_title((title + "\n" if title else "") + _status_line(trace), fontsize=9)

    def frame(self, trace: RouteTrace, title: str = "") -> np.ndarray:
        """The RGB frame of ``trace`` (a route flown so far, failures included)."""
        for a in self._artists:
            a.remove()
        if self._background is None:
            # First frame: lay the figure out once with representative content, then freeze
            # the layout and keep the map without the route as the background.
            self._draw_error_panel(trace, title)
            self.canvas.draw()
            self.fig.set_layout_engine("none")
            # freeze the map's limits: route artists added later must not rescale it
            self.ax_map.set_xlim(self.ax_map.get_xlim())
            self.ax_map.set_ylim(self.ax_map.get_ylim())
            self.ax_err.set_visible(False)
            self.canvas.draw()
            self._background = self.canvas.copy_from_bbox(self.fig.bbox)
            self.ax_err.set_visible(True)
        self.canvas.restore_region(self._background)
        self._artists = _plot_flown(self.ax_map, self.instance, trace)
        renderer = self.canvas.get_renderer()
        for a in sorted(self._artists, key=lambda x: x.get_zorder()):
            self.ax_map.draw_artist(a)
        self._draw_error_panel(trace, title)
        self.ax_err.draw(renderer)
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def show(self, trace: RouteTrace, title: str = "", pause: float = 0.001) -> None:
        """``human`` mode: show the frame in a pyplot window (with a GUI backend), else do nothing visible.
        pyplot is imported here, on the first ``human`` frame, and chooses its backend then."""
        import matplotlib
        import matplotlib.pyplot as plt

        img = self.frame(trace, title)
        if matplotlib.get_backend().lower() == "agg":
            return
        if self._window is None:
            self._window = plt.figure(figsize=(img.shape[1] / 100, img.shape[0] / 100))
            self._im = self._window.add_axes((0, 0, 1, 1)).imshow(img)
            self._window.axes[0].set_axis_off()
        else:
            self._im.set_data(img)
        plt.pause(pause)

    def close(self) -> None:
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window)
            self._window = None
