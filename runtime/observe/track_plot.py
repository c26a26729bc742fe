"""Tracks of a run: desired versus actual cell paths, their errors and safety margins, and the
figure ("actual and desired path", as in the paper).

Desired position of cell ``i`` at UNIX time ``t``: the plan's samples interpolated at
``t - t_start``. Actual: the motion-capture poses (payload time). Errors are evaluated at every
mocap sample inside ``[t_start, t_start + duration]``; the pairwise distance and the wall
clearance (cell disk to the boundary of the corridor union; negative = contact) over every
mocap time stamp of the window ``[t_start, t_end]``. Units: m, s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.atomic import write_bytes_atomic
from planner.documents.plan_document import PlanDocument
from planner.views.plot_style import corridor_union


@dataclass(frozen=True)
class Tracks:
    """Mocap tracks (cell id -> (T_i,) times and (T_i, 2) positions) and the plan's desired ones."""

    t_start: float
    duration: float
    actual_t: Mapping[int, np.ndarray]
    actual_p: Mapping[int, np.ndarray]
    plan_t: np.ndarray  # (S,) plan time from 0
    plan_p: Mapping[int, np.ndarray]  # (S, 2)
    powered: tuple[int, ...]
    cell_radius: float
    corridor: tuple[tuple[tuple[float, float], ...], ...]
    links: tuple[tuple[int, int], ...] = ()  # the bar linkages (i, j), for the vehicle's snapshots
    plan_d: np.ndarray | None = None  # (S, 2) the plan's translation d (m): start and goal markers

    def desired(self, cell: int, t: np.ndarray) -> np.ndarray:
        """(T, 2) desired positions at UNIX times ``t`` (held at the ends of the plan)."""
        tau = np.asarray(t, float) - self.t_start
        p = self.plan_p[cell]
        return np.stack([np.interp(tau, self.plan_t, p[:, 0]), np.interp(tau, self.plan_t, p[:, 1])], axis=1)


def tracks_from_log(messages: Mapping[str, list[tuple[int, dict[str, Any]]]], plan: PlanDocument | Mapping[str, Any],
                    t_start: float) -> Tracks:
    """Tracks from a run log (``runtime.observe.runlog.read_runlog``) and the plan that was streamed."""
    from runtime import keys

    doc = PlanDocument.of(plan)
    ids = doc.vehicle.ids
    at, ap = {}, {}
    for c in ids:
        rows = messages.get(keys.mocap_pose_key(c), [])
        at[c] = np.array([m["t"] for _, m in rows], dtype=float)
        ap[c] = np.array([m["p"] for _, m in rows], dtype=float).reshape(-1, 2)
    return Tracks(
        t_start=float(t_start),
        duration=doc.duration,
        actual_t=at,
        actual_p=ap,
        plan_t=doc.samples.times(),
        plan_p={c: doc.samples.position(c) for c in ids},
        powered=doc.vehicle.powered,
        cell_radius=doc.vehicle.cell_radius,
        corridor=tuple(r.vertices for r in doc.corridor),
        links=doc.vehicle.links,
        plan_d=doc.samples.coordinates()[:, 4:6],
    )


@dataclass(frozen=True)
class CellError:
    cell: int
    powered: bool
    samples: int
    max: float  # m
    rms: float  # m


@dataclass(frozen=True)
class TrackReport:
    errors: tuple[CellError, ...]
    min_pair_distance: float  # m, between cell centres
    min_pair: tuple[int, int]
    min_wall_clearance: float  # m, cell disk to corridor boundary; < 0 is contact
    min_wall_cell: int
    mocap_frames: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "tracking_errors": {
                str(e.cell): {"powered": e.powered, "samples": e.samples, "max_m": e.max, "rms_m": e.rms} for e in self.errors
            },
            "min_pair_distance_m": self.min_pair_distance,
            "min_pair": list(self.min_pair),
            "min_wall_clearance_m": self.min_wall_clearance,
            "min_wall_cell": self.min_wall_cell,
            "mocap_frames": self.mocap_frames,
        }

    def table(self) -> str:
        lines = ["cell  powered  samples  max error (m)  RMS error (m)"]
        for e in self.errors:
            lines.append(f"{e.cell:>4}  {'yes' if e.powered else 'no':>7}  {e.samples:>7}  {e.max:>13.4f}  {e.rms:>13.4f}")
        lines.append(f"min pairwise distance {self.min_pair_distance:.4f} m (cells {self.min_pair[0]}-{self.min_pair[1]})")
        lines.append(f"min wall clearance    {self.min_wall_clearance:.4f} m (cell {self.min_wall_cell})")
        return "\n".join(lines)


def track_report(tracks: Tracks, t_end: float) -> TrackReport:
    """Errors over the plan, separation and clearance over ``[t_start, t_end]``."""
    import shapely

    t0, t1 = tracks.t_start, tracks.t_start + tracks.duration
    errors = []
    for c in sorted(tracks.actual_t):
        t = tracks.actual_t[c]
        m = (t >= t0) & (t <= t1)
        if not m.any():
            errors.append(CellError(c, c in tracks.powered, 0, float("nan"), float("nan")))
            continue
        e = np.linalg.norm(tracks.actual_p[c][m] - tracks.desired(c, t[m]), axis=1)
        errors.append(CellError(c, c in tracks.powered, int(m.sum()), float(e.max()), float(np.sqrt(np.mean(e**2)))))
    # frames: mocap stamps shared by every cell (the simulator stamps one frame with one time)
    ids = sorted(tracks.actual_t)
    frames: dict[float, dict[int, np.ndarray]] = {}
    for c in ids:
        for t, p in zip(tracks.actual_t[c], tracks.actual_p[c], strict=True):
            if t0 <= t <= t_end:
                frames.setdefault(float(t), {})[c] = p
    full = [f for f in frames.values() if len(f) == len(ids)]
    best, pair = float("inf"), (0, 0)
    if full:
        pts = np.array([[f[c] for c in ids] for f in full])  # (F, N, 2)
        d = np.linalg.norm(pts[:, :, None, :] - pts[:, None, :, :], axis=-1)
        d[:, np.arange(len(ids)), np.arange(len(ids))] = np.inf
        k = int(np.argmin(d))
        _, i, j = np.unravel_index(k, d.shape)
        best, pair = float(d.reshape(-1)[k]), (ids[i], ids[j])
    union = corridor_union(tracks.corridor)
    boundary = union.boundary
    clear, clear_cell = float("inf"), 0
    for c in ids:
        t = tracks.actual_t[c]
        m = (t >= t0) & (t <= t_end)
        if not m.any():
            continue
        xy = tracks.actual_p[c][m]
        pts = shapely.points(xy)
        dist = shapely.distance(boundary, pts)
        inside = shapely.contains_xy(union, xy[:, 0], xy[:, 1])
        signed = np.where(inside, dist, -dist) - tracks.cell_radius
        if signed.min() < clear:
            clear, clear_cell = float(signed.min()), c
    return TrackReport(tuple(errors), best, pair, clear, clear_cell, len(full))


def _nearest(t: np.ndarray, p: np.ndarray, at: float) -> np.ndarray | None:
    """The sample of ``p`` nearest to time ``at`` (None without samples)."""
    if len(t) == 0:
        return None
    return p[int(np.argmin(np.abs(t - at)))]


def tracks_figure(tracks: Tracks, title: str = "") -> Any:
    """The run in the top-view style of the plans (``planner.views.plot_style``): walls, numbered
    regions, every cell's desired path (dashed) and actual path (coloured by plan time), the
    measured vehicle at labelled plan times with the desired one as a dashed ghost, cell ids at
    the start and the end, the plan's start and goal, legend outside."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    from planner.views.plot_style import (
        add_time_colorbar,
        draw_corridor,
        draw_paths_by_time,
        draw_vehicle,
        label_side,
        legend_outside,
        mark_start_goal,
        snapshot_times,
        time_colors,
        vehicle_handles,
    )

    fig = Figure(figsize=(9, 8), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    draw_corridor(ax, tracks.corridor)
    norm, cmap = time_colors(tracks.duration)
    t0, t1 = tracks.t_start, tracks.t_start + tracks.duration
    for k, c in enumerate(sorted(tracks.plan_p)):
        p = tracks.plan_p[c]
        ax.plot(p[:, 0], p[:, 1], "--", color="0.35", lw=0.8, zorder=1.5, label="desired path" if k == 0 else None)
    inside = {c: (tracks.actual_t[c] >= t0) & (tracks.actual_t[c] <= t1) for c in tracks.actual_t}
    for c, m in inside.items():
        draw_paths_by_time(ax, tracks.actual_t[c][m] - t0, {c: tracks.actual_p[c][m]}, norm, cmap, lw=1.2)
    times = snapshot_times(tracks.duration)
    ends = tracks.plan_d if tracks.plan_d is not None and len(tracks.plan_d) else np.array([[0.0, 0.0], [1.0, 0.0]])
    side = label_side(ends[0], ends[-1])
    for n, tau in enumerate(times):
        actual = {c: q for c in tracks.actual_t if (q := _nearest(tracks.actual_t[c], tracks.actual_p[c], t0 + tau)) is not None}
        for c in tracks.plan_p:
            ax.add_patch(Circle(tracks.desired(c, np.array([t0 + tau]))[0], tracks.cell_radius, fill=False, ec="0.35", lw=0.6,
                                ls="--", zorder=4.5))
        if actual:
            draw_vehicle(ax, actual, tracks.links, tracks.cell_radius, tracks.powered, cmap(norm(tau)),
                         label=f"t = {tau:.1f} s", ids=n in (0, len(times) - 1), side=side)
    if tracks.plan_d is not None and len(tracks.plan_d):
        mark_start_goal(ax, tracks.plan_d[0], tracks.plan_d[-1])
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "actual (coloured by time) and desired (dashed) paths", fontsize=9)
    handles, _ = ax.get_legend_handles_labels()
    extra = [Line2D([], [], color=cmap(0.6), lw=1.2, label="actual path (motion capture)"),
             Line2D([], [], marker="o", ms=8, ls="none", mfc="none", mec="0.35", label="desired cells at the same time")]
    legend_outside(ax, handles=handles + extra + vehicle_handles())
    add_time_colorbar(fig, ax, norm, cmap)
    return fig


def plot_tracks(tracks: Tracks, path: str | Path, title: str = "") -> Path:
    """PNG of ``tracks_figure``, written atomically."""
    import io

    fig = tracks_figure(tracks, title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return write_bytes_atomic(path, buf.getvalue())


__all__ = ["CellError", "TrackReport", "Tracks", "corridor_union", "plot_tracks", "track_report", "tracks_figure", "tracks_from_log"]
