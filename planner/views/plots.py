"""Plots of a plan (matplotlib figures, no pyplot state): cell x/y versus time, the six
coordinates with their labelled bounds, and a top view of the walls with the vehicle at
labelled times (the style of ``planner.views.plot_style``, shared with the run's tracks)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.atomic import write_bytes_atomic
from planner.documents.plan_document import PlanDocument
from planner.model.kinematics import COORD_NAMES
from planner.views.figure_names import PLAN_FIGURES, REGIONS_FIGURE, figure_path
from planner.views.plot_style import (
    add_time_colorbar,
    draw_corridor,
    draw_paths_by_time,
    draw_vehicle,
    keep_region_indices_clear,
    label_side,
    legend_outside,
    mark_start_goal,
    snapshot_times,
    time_colors,
    vehicle_handles,
)


def _figure_png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def _map_of(doc: PlanDocument) -> Any:
    """The occupancy grid the plan's corridor was found on, when its file is still there and
    unchanged (same digest); else None (the top view then shows the corridor only)."""
    if not doc.map or not isinstance(doc.map.get("file"), str):
        return None
    from planner.errors import BadInput
    from planner.maps.occupancy import load_any_map

    try:
        grid = load_any_map(doc.map["file"], unknown=doc.map.get("unknown", "obstacle"))
    except BadInput:
        return None
    return grid if grid.digest == doc.map.get("digest") else None


# a coordinate whose range over the plan is below this (1 mm, 1 mrad, a strain of 1e-3) carries no motion
# worth seeing (solver noise, sub-millimetre drift): drawn on a fixed axis of +-FLAT_HALF_SPAN, so it looks flat
FLAT_BELOW = 1e-3
FLAT_HALF_SPAN = 0.05
ISO_BELOW = 1e-3  # sigma_d is undefined where |lambda1 - lambda2| is below this: masked


def _title(doc: PlanDocument) -> str:
    return f"{doc.vehicle.name} — {doc.method} — {doc.status.value} — {doc.duration:.2f} s — plan {doc.id}"


def plot_plan(plan: PlanDocument | Mapping[str, Any], prefix: str | Path) -> list[Path]:
    """Write ``PREFIX_xy.png``, ``PREFIX_coordinates.png`` and ``PREFIX_top.png``
    (``figure_names.figure_path``); returns the paths."""
    doc = PlanDocument.of(plan)
    makers = dict(zip(PLAN_FIGURES, (xy_figure, coordinates_figure, top_figure), strict=True))
    return [write_bytes_atomic(figure_path(prefix, name), _figure_png(make(doc))) for name, make in makers.items()]


def _phase_marks(doc: PlanDocument) -> list[tuple[float, int | None]]:
    """(time s, region entered) of every phase change."""
    return [(p.t0, p.region) for p in doc.phases[1:]]


def xy_figure(doc: PlanDocument) -> Any:
    """x and y of every cell versus time (powered solid, unpowered dashed), legend outside."""
    from matplotlib.figure import Figure

    t = doc.samples.times()
    powered = set(doc.vehicle.powered)
    fig = Figure(figsize=(9, 6))
    axes = fig.subplots(2, 1, sharex=True)
    for cid in doc.vehicle.ids:
        pts = doc.samples.position(cid)
        style = "-" if cid in powered else "--"
        line, = axes[0].plot(t, pts[:, 0], style, lw=1.0, label=f"cell {cid}" + (" (powered)" if cid in powered else ""))
        axes[1].plot(t, pts[:, 1], style, lw=1.0, color=line.get_color())
    for ax in axes:
        for k, (tm, _) in enumerate(_phase_marks(doc)):
            ax.axvline(tm, color="0.6", lw=0.7, ls=":", label="phase change" if k == 0 and ax is axes[0] else None)
    axes[0].set_ylabel("x (m)")
    axes[1].set_ylabel("y (m)")
    axes[1].set_xlabel("t (s)")
    axes[0].set_title(_title(doc), fontsize=9)
    legend_outside(axes[0], ncol=1 if len(doc.vehicle.ids) <= 14 else 2)
    return fig


def coordinates_figure(doc: PlanDocument) -> Any:
    """The six coordinates versus time: strains with their labelled bounds, sigma_d masked where
    undefined (lambda1 = lambda2), a coordinate that only carries solver noise (range below
    ``FLAT_BELOW``) drawn flat and said so, phase changes, the legend outside."""
    from matplotlib.figure import Figure

    t = doc.samples.times()
    q = doc.samples.coordinates()
    lim = doc.limits
    fig = Figure(figsize=(11, 7))
    axes = fig.subplots(3, 2, sharex=True)
    units = ("", "", " (rad)", " (rad)", " (m)", " (m)")
    iso = np.abs(q[:, 0] - q[:, 1]) < ISO_BELOW
    for k, ax in enumerate(axes.T.ravel()):
        y = q[:, k].copy()
        if k == 3:
            y[iso] = np.nan
        span = float(np.nanmax(y) - np.nanmin(y)) if np.isfinite(y).any() else 0.0
        name = COORD_NAMES[k]
        ax.plot(t, y, color="tab:blue", lw=1.2, gid=name)
        if span < FLAT_BELOW and np.isfinite(y).any():
            mean = float(np.nanmean(y))
            ax.set_ylim(mean - FLAT_HALF_SPAN, mean + FLAT_HALF_SPAN)
            ax.text(0.02, 0.92, f"flat: varies by {span:.1e}{units[k].strip(' ()') and ' ' + units[k].strip(' ()')} "
                    f"(< {FLAT_BELOW:g})", transform=ax.transAxes, fontsize=7, va="top", gid=f"{name}-flat")
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.set_ylabel(name + units[k])
        if k < 2:
            ax.axhline(lim.lambda_min, color="tab:red", lw=0.9, ls="--", label=f"lambda_min = {lim.lambda_min:.3f} (cells touch below)")
            ax.axhline(lim.lambda_max, color="tab:purple", lw=0.9, ls="--", label=f"lambda_max = {lim.lambda_max:.3f}")
        if k == 3 and iso.any():
            edges = np.flatnonzero(np.diff(np.r_[0, iso.astype(int), 0]))
            for n, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
                ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", lw=0,
                           label=f"sigma_d undefined (|lambda1 - lambda2| < {ISO_BELOW:g})" if n == 0 else None)
        for n, (tm, _) in enumerate(_phase_marks(doc)):
            ax.axvline(tm, color="0.6", lw=0.7, ls=":", label="phase change" if n == 0 and k == 0 else None)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(_title(doc), fontsize=9)
    handles, labels = [], []
    for ax in axes.ravel():
        h, lab = ax.get_legend_handles_labels()
        for hh, ll in zip(h, lab, strict=True):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    fig.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.0, 0.93), fontsize=8)
    fig.tight_layout()
    return fig


def top_figure(doc: PlanDocument) -> Any:
    """Top view: the walls (the corridor union's boundary) and numbered regions (on the map,
    when there is one), every cell's path coloured by time, the vehicle at labelled times
    (start, phase changes, end), cell ids at the start and the end, start and goal."""
    from matplotlib.figure import Figure

    t = doc.samples.times()
    q = doc.samples.coordinates()
    cells = {c: doc.samples.position(c) for c in doc.vehicle.ids}
    grid = _map_of(doc)
    if grid is not None:
        x0, y0, x1, y1 = grid.extent
        fig = Figure(figsize=(13, max(4.0, 11 * (y1 - y0) / (x1 - x0))))
        ax = fig.add_subplot(1, 1, 1)
        ax.imshow(grid.occupied, cmap="Greys", vmin=0, vmax=1.5, extent=(x0, x1, y0, y1), interpolation="nearest", zorder=0)
    else:
        fig = Figure(figsize=(9, 8))
        ax = fig.add_subplot(1, 1, 1)
    indices = draw_corridor(ax, [r.vertices for r in doc.corridor])
    norm, cmap = time_colors(doc.duration)
    draw_paths_by_time(ax, t, cells, norm, cmap, lw=0.8)
    marks = [tm for tm, _ in _phase_marks(doc)]
    times = snapshot_times(doc.duration, marks)
    side = label_side(q[0, 4:6], q[-1, 4:6])
    for n, ts in enumerate(times):
        k = int(np.clip(np.searchsorted(t, ts), 0, len(t) - 1))
        at = {c: p[k] for c, p in cells.items()}
        draw_vehicle(ax, at, doc.vehicle.links, doc.vehicle.cell_radius, doc.vehicle.powered, cmap(norm(t[k])),
                     label=f"t = {t[k]:.1f} s", ids=n in (0, len(times) - 1), side=side)
    mark_start_goal(ax, q[0, 4:6], q[-1, 4:6])
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(_title(doc), fontsize=9)
    handles, _ = ax.get_legend_handles_labels()
    legend_outside(ax, handles=handles + vehicle_handles())
    add_time_colorbar(fig, ax, norm, cmap)
    keep_region_indices_clear(fig, ax, indices)
    return fig


def plot_regions(grid: Any, found: Any, prefix: str | Path) -> Path:
    """``PREFIX_regions.png`` (``figure_names.figure_path``) of ``regions_figure``; its path."""
    path = figure_path(prefix, REGIONS_FIGURE)
    write_bytes_atomic(path, _figure_png(regions_figure(grid, found)))
    return path


def regions_figure(grid: Any, found: Any) -> Any:
    """The map's blocked pixels, the route and the regions (numbered), axes in metres."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    x0, y0, x1, y1 = grid.extent
    fig = Figure(figsize=(12, max(4.0, 12 * (y1 - y0) / (x1 - x0))))
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(grid.occupied, cmap="Greys", vmin=0, vmax=1.5, extent=(x0, x1, y0, y1), interpolation="nearest")
    for k, reg in enumerate(found.regions):
        ax.add_patch(Polygon(np.asarray(reg), closed=True, fc=(0.85, 0.92, 1.0), ec="steelblue", alpha=0.5))
        cx, cy = np.asarray(reg).mean(axis=0)
        ax.text(cx, cy, str(k), fontsize=8, color="steelblue", ha="center", va="center", gid="region-index")
    ax.plot(found.route[:, 0], found.route[:, 1], color="tab:red", lw=1.0, label="route")
    gap, at = found.bottleneck
    ax.plot(*at, "x", color="tab:red", ms=8, label=f"narrowest gap {gap:.2f} m")
    ax.plot(*found.route[0], "o", color="tab:green", label="start")
    ax.plot(*found.route[-1], "s", color="tab:green", label="goal")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{len(found.regions)} regions, minimum width {found.w_min:.2f} m")
    return fig
