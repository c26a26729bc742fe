"""The one style of the top views (a plan's, a run's tracks): walls drawn as the boundary of
the corridor union, the regions numbered, the vehicle at labelled times coloured by time, cell
ids, start and goal, the legend outside the axes. Units: m, s. Used by ``planner.views.plots`` and
``runtime.observe.track_plot``; matplotlib objects are passed in, nothing is global."""

from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import numpy as np

TIME_CMAP = "viridis"  # colour of time, 0 (dark) to the end (yellow)
WALL_COLOR = "0.1"
FREE_COLOR = (0.95, 0.97, 1.0)
MAX_SNAPSHOTS = 7


def corridor_union(corridor: Iterable[Sequence[Any]]) -> Any:
    """The free space: the union of the corridor's convex regions (a shapely geometry)."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    return unary_union([Polygon(r) for r in corridor])


def wall_lines(corridor: Iterable[Sequence[Any]]) -> list[np.ndarray]:
    """(K, 2) polylines of the union's boundary (exteriors and holes): the walls."""
    union = corridor_union(corridor)
    out = []
    for g in getattr(union, "geoms", [union]):
        out.append(np.asarray(g.exterior.coords))
        out += [np.asarray(h.coords) for h in g.interiors]
    return out


def draw_corridor(ax: Any, corridor: Sequence[Sequence[Any]], numbered: bool = True) -> list[tuple[Any, np.ndarray]]:
    """Free space filled, each region's outline thin and dotted with its index, walls thick;
    returns the (index text, region vertices) pairs, for ``keep_region_indices_clear``."""
    from matplotlib.patches import Polygon

    union = corridor_union(corridor)
    indices: list[tuple[Any, np.ndarray]] = []
    for g in getattr(union, "geoms", [union]):
        ax.add_patch(Polygon(np.asarray(g.exterior.coords), closed=True, fc=FREE_COLOR, ec="none", zorder=0.5))
    for k, reg in enumerate(corridor):
        v = np.asarray(reg, dtype=float)
        ax.add_patch(Polygon(v, closed=True, fill=False, ec="steelblue", lw=0.6, ls=":", zorder=0.6,
                             label="corridor regions" if k == 0 else None))
        if numbered:  # inside its first (lowest) corner, where the vehicle rarely is
            cx, cy = v[0] + 0.1 * (v.mean(axis=0) - v[0])
            indices.append((ax.text(cx, cy, f"[{k}]", color="steelblue", fontsize=7, ha="center", va="center", alpha=0.9,
                                    zorder=0.7, gid="region-index"), v))
    for k, line in enumerate(wall_lines(corridor)):
        ax.plot(line[:, 0], line[:, 1], color=WALL_COLOR, lw=2.2, solid_capstyle="round", zorder=3,
                label="walls (corridor boundary)" if k == 0 else None, gid="wall")
    return indices


LABEL_GIDS = ("snapshot-label", "cell-id")  # texts a region index must not sit under


def keep_region_indices_clear(fig: Any, ax: Any, indices: Sequence[tuple[Any, np.ndarray]], pad_px: float = 3.0) -> int:
    """Move each region index (from ``draw_corridor``) to the first place inside its region
    (its corners, inset, then its centre) where it overlaps no time label, cell id or other
    index, once the figure's layout is final (call it last); returns how many were moved."""
    if not indices:
        return 0
    fig.draw_without_rendering()  # the layout (aspect, colour bar) as it will be saved
    renderer = fig.canvas.get_renderer() if hasattr(fig.canvas, "get_renderer") else fig._get_renderer()
    blocked = [t.get_window_extent(renderer).padded(pad_px) for t in ax.texts if t.get_gid() in LABEL_GIDS]
    moved = 0
    for text, v in indices:
        centre = v.mean(axis=0)
        first = np.asarray(text.get_position(), dtype=float)
        candidates = [first, *(c + f * (p - c) for f in (0.9, 0.75, 0.55) for p in v for c in (centre,)), centre]
        for at in candidates:
            text.set_position((float(at[0]), float(at[1])))
            box = text.get_window_extent(renderer).padded(pad_px)
            if not any(box.overlaps(b) for b in blocked):
                break
        else:
            text.set_position((float(first[0]), float(first[1])))
            box = text.get_window_extent(renderer).padded(pad_px)
        moved += not np.allclose(text.get_position(), first)
        blocked.append(box)
    return moved


def snapshot_times(duration: float, marks: Iterable[float] = (), count: int = 5) -> list[float]:
    """Times (s) to draw the vehicle at: the start, the end, ``marks`` (e.g. phase changes) and
    evenly spaced ones up to ``count``; none closer than 6 % of the duration to another, at most
    ``MAX_SNAPSHOTS``."""
    if duration <= 0:
        return [0.0]
    wanted = [0.0, duration, *[m for m in marks if 0 < m < duration], *np.linspace(0, duration, count)[1:-1]]
    out: list[float] = []
    for t in wanted:  # first come first kept: the ends, then the marks, then the even ones
        if all(abs(t - u) >= 0.06 * duration for u in out) and len(out) < MAX_SNAPSHOTS:
            out.append(float(t))
    return sorted(out)


def label_side(start: Any, goal: Any) -> str:
    """Where snapshot labels go: beside a mostly vertical motion ("right"), above a mostly
    horizontal one ("top"), so that they do not sit on the next snapshot."""
    move = np.abs(np.asarray(goal, dtype=float) - np.asarray(start, dtype=float))
    return "right" if move[1] > move[0] else "top"


def time_colors(duration: float) -> tuple[Any, Any]:
    """(norm, colormap) of time over ``[0, duration]`` s."""
    import matplotlib
    from matplotlib.colors import Normalize

    return Normalize(0.0, max(duration, 1e-9)), matplotlib.colormaps[TIME_CMAP]


def draw_paths_by_time(ax: Any, t: np.ndarray, paths: Mapping[int, np.ndarray], norm: Any, cmap: Any, lw: float = 1.0) -> Any:
    """Every cell's path as a line coloured by time; returns the last collection (for a colour bar)."""
    from matplotlib.collections import LineCollection

    coll = None
    for p in paths.values():
        if len(p) < 2:
            continue
        seg = np.stack([p[:-1], p[1:]], axis=1)
        coll = LineCollection(list(seg), cmap=cmap, norm=norm, lw=lw, zorder=2)
        coll.set_array(0.5 * (t[:-1] + t[1:]))
        ax.add_collection(coll)
    return coll


def draw_vehicle(ax: Any, positions: Mapping[int, np.ndarray], links: Iterable[tuple[int, int]], radius: float,
                 powered: Iterable[int], color: Any, label: str | None = None, ids: bool = False, side: str = "top") -> None:
    """The vehicle at one instant: links as lines, powered cells filled, unpowered hollow;
    ``label`` (a time) written beside it (``side`` "top" or "right"), ``ids`` the cell ids
    inside the disks."""
    from matplotlib.patches import Circle

    on = set(powered)
    for i, j in links:
        if i in positions and j in positions:
            a, b = positions[i], positions[j]
            ax.plot([a[0], b[0]], [a[1], b[1]], color=color, lw=0.7, zorder=4)
    for c, p in positions.items():
        ax.add_patch(Circle((float(p[0]), float(p[1])), radius, fc=color if c in on else "white", alpha=0.9 if c in on else 1.0, ec=color, lw=1.0, zorder=5))
        if ids:
            ax.text(p[0], p[1], str(c), fontsize=6, ha="center", va="center", zorder=6,
                    color="white" if c in on else "black", gid="cell-id")
    if label:
        pts = np.array(list(positions.values()))
        if side == "right":
            at, offset, ha, va = (pts[:, 0].max() + radius, pts[:, 1].mean()), (4, 0), "left", "center"
        else:
            at, offset, ha, va = (pts[:, 0].mean(), pts[:, 1].max() + radius), (0, 3), "center", "bottom"
        ax.annotate(label, at, xytext=offset, textcoords="offset points", ha=ha, va=va,
                    fontsize=7, color="black", zorder=7, gid="snapshot-label",
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": color, "lw": 0.8, "alpha": 0.85})


def mark_start_goal(ax: Any, start: Any, goal: Any) -> None:
    """Markers at the start and goal translations d (m)."""
    ax.plot(*start, marker="o", ms=9, mfc="none", mec="tab:green", mew=2.0, ls="none", zorder=8, label="start (d)")
    ax.plot(*goal, marker="*", ms=13, mfc="none", mec="tab:red", mew=1.5, ls="none", zorder=8, label="goal (d)")


def legend_outside(ax: Any, **kwargs: Any) -> Any:
    """The axes' legend to the right of the axes, never over the curves."""
    return ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8, **kwargs)


def vehicle_handles(color: Any = "0.4") -> list[Any]:
    """Legend entries for the powered and unpowered cell disks."""
    from matplotlib.lines import Line2D

    return [Line2D([], [], marker="o", ms=8, ls="none", mfc=color, mec=color, label="powered cell"),
            Line2D([], [], marker="o", ms=8, ls="none", mfc="white", mec=color, label="unpowered cell")]


def add_time_colorbar(fig: Any, ax: Any, norm: Any, cmap: Any) -> Any:
    from matplotlib.cm import ScalarMappable

    bar = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, location="bottom", fraction=0.04, pad=0.12, shrink=0.8)
    bar.set_label("t (s)")
    return bar


__all__ = ["add_time_colorbar", "corridor_union", "draw_corridor", "draw_paths_by_time", "draw_vehicle", "keep_region_indices_clear", "label_side", "legend_outside",
           "mark_start_goal", "snapshot_times", "time_colors", "vehicle_handles", "wall_lines"]
