"""Plots of a plan (matplotlib, Agg): cell x/y versus time, the six coordinates with their
bounds, and a top view of the corridor with the vehicle at several instants."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.atomic import write_bytes_atomic
from planner.kinematics import COORD_NAMES
from planner.plan_document import PlanDocument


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
    from planner.occupancy import load_any_map

    try:
        grid = load_any_map(doc.map["file"], unknown=doc.map.get("unknown", "obstacle"))
    except BadInput:
        return None
    return grid if grid.digest == doc.map.get("digest") else None


def plot_plan(plan: PlanDocument | Mapping[str, Any], prefix: str | Path) -> list[Path]:
    """Write ``PREFIX_xy.png``, ``PREFIX_coordinates.png`` and ``PREFIX_top.png``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    doc = PlanDocument.of(plan)
    prefix = Path(prefix)
    t = doc.samples.times()
    q = doc.samples.coordinates()
    cells = {c: doc.samples.position(c) for c in doc.vehicle.ids}
    r = doc.vehicle.cell_radius
    powered = {c.id: c.powered for c in doc.vehicle.cells}
    lim = doc.limits
    title = f"{doc.vehicle.name} — {doc.method} — {doc.status.value} — {doc.duration:.2f} s"
    out = []

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for cid, pts in sorted(cells.items()):
        style = "-" if powered.get(cid, True) else "--"
        axes[0].plot(t, pts[:, 0], style, label=f"cell {cid}")
        axes[1].plot(t, pts[:, 1], style)
    axes[0].set_ylabel("x (m)")
    axes[1].set_ylabel("y (m)")
    axes[1].set_xlabel("t (s)")
    axes[0].legend(ncol=4, fontsize=7)
    axes[0].set_title(title)
    out.append(write_bytes_atomic(prefix.with_name(prefix.name + "_xy.png"), _figure_png(fig)))
    plt.close(fig)

    fig, axes = plt.subplots(3, 2, figsize=(9, 7), sharex=True)
    for k, ax in enumerate(axes.T.ravel()):
        ax.plot(t, q[:, k])
        ax.set_ylabel(COORD_NAMES[k] + (" (rad)" if k in (2, 3) else " (m)" if k >= 4 else ""))
        if k < 2:
            ax.axhline(lim.lambda_min, color="r", lw=0.8, ls=":")
            ax.axhline(lim.lambda_max, color="r", lw=0.8, ls=":")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(title)
    out.append(write_bytes_atomic(prefix.with_name(prefix.name + "_coordinates.png"), _figure_png(fig)))
    plt.close(fig)

    grid = _map_of(doc)
    if grid is not None:
        x0, y0, x1, y1 = grid.extent
        fig, ax = plt.subplots(figsize=(12, max(4.0, 12 * (y1 - y0) / (x1 - x0))))
        ax.imshow(grid.occupied, cmap="Greys", vmin=0, vmax=1.5, extent=(x0, x1, y0, y1), interpolation="nearest",
                  zorder=0)
    else:
        fig, ax = plt.subplots(figsize=(7, 7))
    for reg in doc.corridor:
        ax.add_patch(Polygon(np.asarray(reg.vertices), closed=True, fc=(0.85, 0.92, 1.0), ec="steelblue", alpha=0.6))
    links = doc.vehicle.links
    for pts in (cells[c] for c in sorted(cells)):
        ax.plot(pts[:, 0], pts[:, 1], lw=0.8)
    for k in np.linspace(0, len(t) - 1, 6).round().astype(int):
        shade = 0.25 + 0.6 * k / max(len(t) - 1, 1)
        for i, j in links:
            a, b = cells[i][k], cells[j][k]
            ax.plot([a[0], b[0]], [a[1], b[1]], color=(0.3, 0.3, 0.3), lw=0.6, alpha=shade)
        for cid, pts in cells.items():
            color = "tab:orange" if powered.get(cid, True) else "tab:green"
            ax.add_patch(Circle(pts[k], r, fc="none", ec=color, lw=1.0, alpha=shade))
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    out.append(write_bytes_atomic(prefix.with_name(prefix.name + "_top.png"), _figure_png(fig)))
    plt.close(fig)
    return out


def plot_regions(grid: Any, found: Any, prefix: str | Path) -> Path:
    """``PREFIX_regions.png``: the map's blocked pixels, the route and the regions (numbered)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    x0, y0, x1, y1 = grid.extent
    fig, ax = plt.subplots(figsize=(12, max(4.0, 12 * (y1 - y0) / (x1 - x0))))
    ax.imshow(grid.occupied, cmap="Greys", vmin=0, vmax=1.5, extent=(x0, x1, y0, y1), interpolation="nearest")
    for k, reg in enumerate(found.regions):
        ax.add_patch(Polygon(np.asarray(reg), closed=True, fc=(0.85, 0.92, 1.0), ec="steelblue", alpha=0.5))
        cx, cy = np.asarray(reg).mean(axis=0)
        ax.text(cx, cy, str(k), fontsize=8, color="steelblue", ha="center", va="center")
    ax.plot(found.route[:, 0], found.route[:, 1], color="tab:red", lw=1.0, label="route")
    gap, at = found.bottleneck
    ax.plot(*at, "x", color="tab:red", ms=8, label=f"narrowest gap {gap:.2f} m")
    ax.plot(*found.route[0], "o", color="tab:green", label="start")
    ax.plot(*found.route[-1], "s", color="tab:green", label="goal")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{len(found.regions)} regions, minimum width {found.w_min:.2f} m")
    path = Path(prefix)
    path = path.with_name(path.name + "_regions.png")
    write_bytes_atomic(path, _figure_png(fig))
    plt.close(fig)
    return path
