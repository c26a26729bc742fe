"""A screenshot-like 3D picture of a Foxglove scene MCAP (``atugv export`` or a run log).

Reads the scene topics back from the file (``mcap`` reader, protobuf decoded with the
schema stored in the file) and draws, with matplotlib's 3D axes, what Foxglove's 3D panel
shows at time ``at``: the corridor floor and outlines, the walls, the planned paths, the
vehicle (cylinders, links) and the desired shape as a ghost. Used for the README's picture
(``python scripts/render_scene.py RUN.mcap --at S -o PNG``).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from planner.atomic import write_bytes_atomic
from planner.errors import BadInput
from planner.views.scene import TOPIC_CORRIDOR, TOPIC_DESIRED, TOPIC_VEHICLE


@dataclass(frozen=True)
class SceneFrame:
    """The latest message of each scene topic at or before ``t_ns`` (log time, ns), ``t0_ns``
    the file's first log time."""

    t_ns: int
    t0_ns: int
    corridor: Any
    vehicle: Any
    desired: Any


def scene_frame(path: str | Path, at_s: float | None = None) -> SceneFrame:
    """The scene in the MCAP file ``path`` at ``at_s`` seconds after its first message (None:
    the middle of the recording)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise BadInput(f"{path}: file not found") from None
    with f:
        try:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            stats = summary.statistics if summary is not None else None
            if stats is None or stats.message_count == 0:
                raise BadInput(f"{path}: no messages (or no summary: not a finished MCAP file)")
            t0, t1 = stats.message_start_time, stats.message_end_time
            t_ns = (t0 + t1) // 2 if at_s is None else t0 + int(at_s * 1e9)
            latest: dict[str, Any] = {}
            for _s, ch, msg, dec in reader.iter_decoded_messages(topics=[TOPIC_CORRIDOR, TOPIC_VEHICLE, TOPIC_DESIRED]):
                if msg.log_time > t_ns:  # in log-time order
                    break
                latest[ch.topic] = dec
        except (McapError, AttributeError, ValueError) as exc:
            raise BadInput(f"{path}: not a scene MCAP: {exc}") from None
    if TOPIC_CORRIDOR not in latest or TOPIC_VEHICLE not in latest:
        raise BadInput(f"{path}: no {TOPIC_CORRIDOR} and {TOPIC_VEHICLE} messages before {(t_ns - t0) / 1e9:.2f} s")
    return SceneFrame(t_ns, t0, latest[TOPIC_CORRIDOR], latest[TOPIC_VEHICLE], latest.get(TOPIC_DESIRED))


Box = tuple[float, float, float, float]  # x0, y0, x1, y1 (m): what the picture shows


def _clip_polyline(pts: np.ndarray, box: Box) -> list[np.ndarray]:
    """The parts of the 3D polyline ``pts`` whose x, y lie in ``box`` (z kept per vertex)."""
    import shapely

    area = shapely.box(*box)
    out = []
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        seg = shapely.LineString([a[:2], b[:2]]).intersection(area)
        if seg.is_empty or seg.length == 0:
            continue
        for part in getattr(seg, "geoms", [seg]):
            xy = np.asarray(part.coords)
            out.append(np.column_stack([xy, np.full(len(xy), (a[2] + b[2]) / 2)]))
    return out


def _rgba(c: Any) -> tuple[float, float, float, float]:
    return (c.r, c.g, c.b, c.a)


def _yaw(q: Any) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def _cylinder(ax: Any, cyl: Any) -> None:
    x, y, z = cyl.pose.position.x, cyl.pose.position.y, cyl.pose.position.z
    r, h = cyl.size.x / 2, cyl.size.z
    th = np.linspace(0, 2 * np.pi, 32)
    zz = np.array([z - h / 2, z + h / 2])
    T, Z = np.meshgrid(th, zz)
    color = _rgba(cyl.color)
    ax.plot_surface(x + r * np.cos(T), y + r * np.sin(T), Z, color=color, linewidth=0, shade=True)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    top = [list(zip(x + r * np.cos(th), y + r * np.sin(th), np.full_like(th, z + h / 2), strict=True))]
    ax.add_collection3d(Poly3DCollection(top, facecolor=color, edgecolor="none"))


def _cube(ax: Any, cube: Any, box: Box) -> None:
    """A wall: a box along its x axis, cut to the part inside ``box``."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    p, s = cube.pose.position, cube.size
    yaw = _yaw(cube.pose.orientation)
    c, sn = math.cos(yaw), math.sin(yaw)
    axis = np.array([[p.x - c * s.x / 2, p.y - sn * s.x / 2, 0.0], [p.x + c * s.x / 2, p.y + sn * s.x / 2, 0.0]])
    parts = _clip_polyline(axis, box)
    if not parts:
        return
    (a, b), = [(q[0], q[-1]) for q in parts[:1]]
    mx, my, length = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2, float(np.hypot(*(b[:2] - a[:2])))
    corners = []
    for dz in (-s.z / 2, s.z / 2):
        for dx, dy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            lx, ly = dx * length / 2, dy * s.y / 2
            corners.append((mx + c * lx - sn * ly, my + sn * lx + c * ly, p.z + dz))
    faces = [[corners[i] for i in f] for f in ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))]
    ax.add_collection3d(Poly3DCollection(faces, facecolor=_rgba(cube.color), edgecolor=(0.2, 0.2, 0.2, 0.4), linewidth=0.3))


def _lines(ax: Any, line: Any, box: Box) -> None:
    pts = np.array([(p.x, p.y, p.z) for p in line.points]) + np.array([line.pose.position.x, line.pose.position.y, line.pose.position.z])
    if len(pts) == 0:
        return
    kind = int(line.type)  # 0 strip, 1 loop, 2 list (foxglove.LinePrimitive.Type)
    color = _rgba(line.color)
    width = max(0.8, 60 * line.thickness)
    if kind == 2:
        strips = [np.stack([a, b]) for a, b in zip(pts[0::2], pts[1::2], strict=True)]
    else:
        strips = [np.vstack([pts, pts[:1]]) if kind == 1 else pts]
    for strip in strips:
        for part in _clip_polyline(strip, box):
            ax.plot(part[:, 0], part[:, 1], part[:, 2], color=color, linewidth=width)


def _entity(ax: Any, ent: Any, box: Box) -> None:
    import shapely
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    area = shapely.box(*box)
    for tri in ent.triangles:
        pts = [(p.x, p.y) for p in tri.points]
        polys = []
        for k in range(0, len(pts) - 2, 3):
            cut = shapely.Polygon(pts[k:k + 3]).intersection(area)
            if not cut.is_empty and cut.area > 0:
                polys.append([(x, y, 0.0) for x, y in np.asarray(cut.exterior.coords)])
        ax.add_collection3d(Poly3DCollection(polys, facecolor=_rgba(tri.color), edgecolor="none"))
    for cube in ent.cubes:
        _cube(ax, cube, box)
    for line in ent.lines:
        _lines(ax, line, box)
    for cyl in ent.cylinders:
        _cylinder(ax, cyl)


def render_scene(path: str | Path, out: str | Path, at_s: float | None = None, *, elev: float = 50.0, azim: float = -65.0,
                 margin: float = 1.0, zoom: float = 1.1, title: str | None = None) -> Path:
    """Draw the scene of MCAP ``path`` at ``at_s`` (s from its start) into the PNG ``out``
    (atomic), framed on the planned paths with ``margin`` (m), seen from ``elev``/``azim`` (deg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = scene_frame(path, at_s)
    fig = plt.figure(figsize=(9, 9), facecolor=(0.13, 0.14, 0.17))
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    ax.set_facecolor((0.13, 0.14, 0.17))
    # the view: the planned paths (or the corridor) with a margin, as a square
    paths = [e for e in frame.corridor.entities if e.id == "paths"] or list(frame.corridor.entities)
    xs = [p.x for e in paths for line in e.lines for p in line.points]
    ys = [p.y for e in paths for line in e.lines for p in line.points]
    if not xs:
        raise BadInput(f"{path}: the scene has no corridor or paths to frame")
    span = max(max(xs) - min(xs), max(ys) - min(ys)) + 2 * margin
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    box = (cx - span / 2, cy - span / 2, cx + span / 2, cy + span / 2)
    for ent in frame.corridor.entities:
        _entity(ax, ent, box)
    if frame.desired is not None:
        for ent in frame.desired.entities:
            _entity(ax, ent, box)
    for ent in frame.vehicle.entities:
        _entity(ax, ent, box)
    ax.set_xlim(box[0], box[2])
    ax.set_ylim(box[1], box[3])
    ax.set_zlim(0, span / 2)
    ax.set_box_aspect((1, 1, 0.5), zoom=zoom)
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
    stamp = f"{(frame.t_ns - frame.t0_ns) / 1e9:.2f} s"
    bg = fig.get_facecolor()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, facecolor=bg)
    plt.close(fig)
    # crop to what was drawn (3D axes leave wide empty borders), then add the captions
    buf.seek(0)
    img = plt.imread(buf, format="png")
    drawn = np.abs(img[:, :, :3] - np.asarray(bg[:3])).sum(axis=2) > 0.03
    rows, cols = np.flatnonzero(drawn.any(axis=1)), np.flatnonzero(drawn.any(axis=0))
    pad = 12
    img = img[max(0, rows[0] - pad - 50):rows[-1] + pad, max(0, cols[0] - pad):cols[-1] + pad]
    h, w = img.shape[:2]
    fig = plt.figure(figsize=(w / 120, h / 120), dpi=120, facecolor=bg)
    fig.figimage(img, 0, 0)
    fig.text(0.01, 1 - 22 / h, title or str(Path(path).name), color="white", fontsize=10)
    fig.text(0.01, 1 - 40 / h, f"/scene/corridor, /scene/vehicle, /scene/desired {stamp} after the first message",
             color=(0.7, 0.7, 0.75), fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, facecolor=bg)
    plt.close(fig)
    return write_bytes_atomic(out, buf.getvalue())


__all__ = ["SceneFrame", "render_scene", "scene_frame"]
