"""The vehicle as a Foxglove 3D scene, built from the plan document only (no runtime).

Foxglove's well-known schemas (``foxglove.messages``, protobuf): ``foxglove.SceneUpdate``
entities for the corridor (each region's outline and a translucent floor), its walls (the
boundary of the regions' union, as thin boxes), the planned paths and start/goal labels
(topic ``TOPIC_CORRIDOR``), the vehicle (cells as cylinders, bar linkages as lines, cell ids;
``TOPIC_VEHICLE``) and the desired shape as a translucent ghost (``TOPIC_DESIRED``);
``foxglove.FrameTransforms`` ``world -> cell<i>`` (``TOPIC_TF``); ``foxglove.Log`` for events
(``TOPIC_LOG``). Units: m, rad; times are UNIX (or plan) seconds turned into ``Timestamp``.

Used by ``atugv export`` (a plan as an animation, ``planner.views.scene_mcap``) and by the runtime's
run log and live view (``runtime.observe.scene_tap``), so both draw the same scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np
from foxglove import messages as fm

from planner.documents.plan_document import PlanDocument

FRAME = "world"
TOPIC_CORRIDOR = "/scene/corridor"
TOPIC_VEHICLE = "/scene/vehicle"
TOPIC_DESIRED = "/scene/desired"
TOPIC_TF = "/tf"
TOPIC_LOG = "/log"

Rgba = tuple[float, float, float, float]
XY = tuple[float, float]


@dataclass(frozen=True)
class SceneStyle:
    """Sizes (m) and colours (RGBA 0-1) of the scene."""

    cell_height: float = 0.12
    link_thickness: float = 0.03
    wall_height: float = 0.4
    wall_thickness: float = 0.04
    path_thickness: float = 0.015
    max_path_points: int = 300
    powered: Rgba = (0.16, 0.42, 0.85, 1.0)
    unpowered: Rgba = (0.55, 0.55, 0.6, 1.0)
    link: Rgba = (0.95, 0.6, 0.1, 1.0)
    ghost: Rgba = (0.1, 0.8, 0.3, 0.3)
    setpoint: Rgba = (0.1, 0.8, 0.3, 0.9)
    wall: Rgba = (0.35, 0.3, 0.28, 0.9)
    floor: Rgba = (0.3, 0.6, 1.0, 0.08)
    outline: Rgba = (0.3, 0.5, 0.9, 0.8)
    path: Rgba = (0.2, 0.2, 0.2, 0.6)
    text: Rgba = (1.0, 1.0, 1.0, 1.0)


STYLE = SceneStyle()


def timestamp(t: float) -> fm.Timestamp:
    """A ``Timestamp`` of ``t`` seconds (UNIX, or plan time) rounded to the nanosecond."""
    ns = max(0, int(round(t * 1e9)))
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _color(c: Rgba) -> fm.Color:
    return fm.Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _quat_z(yaw: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(x: float, y: float, z: float, yaw: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_quat_z(yaw))


def _point(x: float, y: float, z: float) -> fm.Point3:
    return fm.Point3(x=x, y=y, z=z)


def walls(doc: PlanDocument) -> list[tuple[XY, XY]]:
    """Segments (m) of the boundary of the corridor regions' union: the walls a cell must keep
    its clearance from (the polylines of ``plot_style.wall_lines``, the top views' walls)."""
    from planner.views.plot_style import wall_lines

    out: list[tuple[XY, XY]] = []
    for line in wall_lines([r.vertices for r in doc.corridor]):
        out += [((float(a[0]), float(a[1])), (float(b[0]), float(b[1]))) for a, b in zip(line[:-1], line[1:], strict=True)]
    return out


def corridor_update(doc: PlanDocument, t: float, style: SceneStyle = STYLE) -> fm.SceneUpdate:
    """The static part of a plan's scene at time ``t`` (s): corridor regions (outline and floor),
    walls, each cell's planned path, start and goal labels."""
    ts = timestamp(t)
    outlines = [
        fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, pose=_pose(0, 0, 0.005), thickness=0.02, scale_invariant=False,
                         points=[_point(x, y, 0.0) for x, y in r.vertices], color=_color(style.outline))
        for r in doc.corridor
    ]
    floor_pts: list[fm.Point3] = []
    for r in doc.corridor:  # convex: a fan of triangles
        v = r.vertices
        for k in range(1, len(v) - 1):
            floor_pts += [_point(v[0][0], v[0][1], 0.0), _point(v[k][0], v[k][1], 0.0), _point(v[k + 1][0], v[k + 1][1], 0.0)]
    corridor = fm.SceneEntity(timestamp=ts, frame_id=FRAME, id="corridor", lines=outlines,
                              triangles=[fm.TriangleListPrimitive(pose=_pose(0, 0, 0.0), points=floor_pts, color=_color(style.floor))],
                              metadata=[fm.KeyValuePair(key="regions", value=str(len(doc.corridor)))])
    cubes = []
    for (ax, ay), (bx, by) in walls(doc):
        length = math.hypot(bx - ax, by - ay)
        if length <= 0:
            continue
        cubes.append(fm.CubePrimitive(pose=_pose((ax + bx) / 2, (ay + by) / 2, style.wall_height / 2, math.atan2(by - ay, bx - ax)),
                                      size=fm.Vector3(x=length, y=style.wall_thickness, z=style.wall_height), color=_color(style.wall)))
    wall_entity = fm.SceneEntity(timestamp=ts, frame_id=FRAME, id="walls", cubes=cubes)
    times = doc.samples.times()
    step = max(1, math.ceil(len(times) / style.max_path_points))
    paths = []
    for c in doc.vehicle.ids:
        p = doc.samples.position(c)[::step]
        paths.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(0, 0, 0.01), thickness=style.path_thickness,
                                      scale_invariant=False, points=[_point(float(x), float(y), 0.0) for x, y in p],
                                      color=_color(style.path)))
    q = doc.samples.coordinates()
    labels = [
        fm.TextPrimitive(pose=_pose(float(q[0, 4]), float(q[0, 5]), 0.6), billboard=True, font_size=16.0, scale_invariant=True,
                         color=_color(style.text), text=f"start ({doc.id})"),
        fm.TextPrimitive(pose=_pose(float(q[-1, 4]), float(q[-1, 5]), 0.6), billboard=True, font_size=16.0, scale_invariant=True,
                         color=_color(style.text), text=f"goal  t = {doc.duration:.2f} s"),
    ]
    path_entity = fm.SceneEntity(timestamp=ts, frame_id=FRAME, id="paths", lines=paths, texts=labels)
    return fm.SceneUpdate(entities=[corridor, wall_entity, path_entity])


def vehicle_entity(doc: PlanDocument, positions: Mapping[int, XY], t: float, *, entity_id: str = "vehicle", ghost: bool = False,
                   style: SceneStyle = STYLE) -> fm.SceneEntity:
    """The vehicle with its cells at ``positions`` (cell id -> m; cells missing are left out,
    with their links): a cylinder per cell, a line per bar linkage, cell ids; a translucent
    ghost when ``ghost``."""
    r, h = doc.vehicle.cell_radius, style.cell_height
    cylinders, texts = [], []
    for cell in doc.vehicle.cells:
        if cell.id not in positions:
            continue
        x, y = positions[cell.id]
        color = style.ghost if ghost else (style.powered if cell.powered else style.unpowered)
        cylinders.append(fm.CylinderPrimitive(pose=_pose(x, y, h / 2), size=fm.Vector3(x=2 * r, y=2 * r, z=h), bottom_scale=1.0,
                                              top_scale=1.0, color=_color(color)))
        if not ghost:
            texts.append(fm.TextPrimitive(pose=_pose(x, y, h + 0.08), billboard=True, font_size=14.0, scale_invariant=True,
                                          color=_color(style.text), text=str(cell.id)))
    pts: list[fm.Point3] = []
    for i, j in doc.vehicle.links:
        if i in positions and j in positions:
            pts += [_point(positions[i][0], positions[i][1], h), _point(positions[j][0], positions[j][1], h)]
    lines = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, pose=_pose(0, 0, 0), thickness=style.link_thickness,
                              scale_invariant=False, points=pts, color=_color(style.ghost if ghost else style.link))] if pts else []
    return fm.SceneEntity(timestamp=timestamp(t), frame_id=FRAME, id=entity_id, cylinders=cylinders, lines=lines, texts=texts)


def markers_entity(points: Mapping[int, XY], t: float, entity_id: str = "setpoints", radius: float = 0.05,
                   style: SceneStyle = STYLE) -> fm.SceneEntity:
    """Small spheres at ``points`` (m), e.g. the powered cells' latest setpoints."""
    spheres = [fm.SpherePrimitive(pose=_pose(x, y, STYLE.cell_height + radius), size=fm.Vector3(x=2 * radius, y=2 * radius, z=2 * radius),
                                  color=_color(style.setpoint)) for x, y in points.values()]
    return fm.SceneEntity(timestamp=timestamp(t), frame_id=FRAME, id=entity_id, spheres=spheres)


def cell_transforms(poses: Mapping[int, tuple[float, float, float]], t: float) -> fm.FrameTransforms:
    """``world -> cell<i>`` transforms of cell poses (x, y m; yaw rad)."""
    ts = timestamp(t)
    return fm.FrameTransforms(transforms=[
        fm.FrameTransform(timestamp=ts, parent_frame_id=FRAME, child_frame_id=f"cell{c}", translation=fm.Vector3(x=x, y=y, z=0.0),
                          rotation=_quat_z(yaw))
        for c, (x, y, yaw) in sorted(poses.items())
    ])


_LEVELS = {"debug": fm.LogLevel.Debug, "info": fm.LogLevel.Info, "warning": fm.LogLevel.Warning, "error": fm.LogLevel.Error}


def log_message(t: float, level: str, message: str, name: str = "atugv") -> fm.Log:
    """A ``foxglove.Log`` at ``t`` (s); ``level`` one of debug, info, warning, error."""
    return fm.Log(timestamp=timestamp(t), level=_LEVELS[level], message=message, name=name, file="", line=0)


class PlanSampler:
    """Positions (m) of every cell and coordinates at any plan time (s), linearly interpolated
    between the samples and held outside ``[0, duration]``."""

    def __init__(self, doc: PlanDocument) -> None:
        self.doc = doc
        times = doc.samples.times()
        self.t = np.ascontiguousarray(times - times[0])
        # contiguous columns: np.interp copies a strided one on every call (O(samples) per frame:
        # an export of a 200 000-sample plan ran over 300 s)
        self._xy = {c: (np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]))
                    for c, p in ((c, doc.samples.position(c)) for c in doc.vehicle.ids)}
        self._sigma_r = np.ascontiguousarray(doc.samples.coordinates()[:, 2])

    def at(self, t: float) -> dict[int, XY]:
        return {c: (float(np.interp(t, self.t, x)), float(np.interp(t, self.t, y))) for c, (x, y) in self._xy.items()}

    def sigma_r(self, t: float) -> float:
        return float(np.interp(t, self.t, self._sigma_r))


MAX_FRAMES = 20_000  # vehicle frames of an animation (16 min at 20 Hz): a longer plan is shown at a lower rate
MAX_CELL_FRAMES = 2_000_000  # frames x cells (the work and size of an animation grow with both)


def frame_rate(doc: PlanDocument, rate_hz: float) -> float:
    """The animation's frame rate (Hz): ``rate_hz``, lowered so that a plan has at most
    ``MAX_FRAMES`` frames and ``MAX_CELL_FRAMES`` cell frames (what a viewer can show)."""
    frames = min(MAX_FRAMES, MAX_CELL_FRAMES // max(1, len(doc.vehicle.ids)))
    return min(rate_hz, frames / doc.duration) if doc.duration > 0 else rate_hz


def plan_animation(doc: PlanDocument, rate_hz: float = 20.0, t0: float = 0.0,
                   style: SceneStyle = STYLE) -> Iterable[tuple[str, float, object]]:
    """The plan as a scene animation: (topic, time s, message) in time order from ``t0``: the
    corridor once, then the vehicle at ``rate_hz`` over the plan's duration (with its cell
    frames; at most ``frame_rate``), the final shape as a ghost, and one log line per phase."""
    rate_hz = frame_rate(doc, rate_hz)
    sampler = PlanSampler(doc)
    yield TOPIC_CORRIDOR, t0, corridor_update(doc, t0, style)
    yield TOPIC_LOG, t0, log_message(t0, "info", f"plan {doc.id}: {doc.vehicle.name}, {doc.method}, {doc.status.value}, "
                                                  f"{doc.duration:.2f} s, {len(doc.corridor)} regions")
    end = sampler.at(doc.duration)
    yield TOPIC_DESIRED, t0, fm.SceneUpdate(entities=[vehicle_entity(doc, end, t0, entity_id="goal", ghost=True, style=style)])
    phases = sorted(doc.phases, key=lambda p: p.t0)
    n = max(1, math.ceil(doc.duration * rate_hz))
    k_phase = 0
    for k in range(n + 1):
        tau = min(doc.duration, k / rate_hz)
        while k_phase < len(phases) and phases[k_phase].t0 <= tau + 1e-9:
            ph = phases[k_phase]
            where = "the whole corridor" if ph.region is None else f"region {ph.region}"
            yield TOPIC_LOG, t0 + tau, log_message(t0 + tau, "info", f"phase {k_phase}: {where}, {ph.t0:.2f}-{ph.t1:.2f} s")
            k_phase += 1
        pos = sampler.at(tau)
        yaw = sampler.sigma_r(tau)
        yield TOPIC_VEHICLE, t0 + tau, fm.SceneUpdate(entities=[vehicle_entity(doc, pos, t0 + tau, style=style)])
        yield TOPIC_TF, t0 + tau, cell_transforms({c: (x, y, yaw) for c, (x, y) in pos.items()}, t0 + tau)
    yield TOPIC_LOG, t0 + doc.duration, log_message(t0 + doc.duration, "info", f"goal reached at {doc.duration:.2f} s")


# Foxglove schema of each topic this module writes (name, message class).
TOPIC_SCHEMAS: dict[str, Any] = {
    TOPIC_CORRIDOR: fm.SceneUpdate,
    TOPIC_VEHICLE: fm.SceneUpdate,
    TOPIC_DESIRED: fm.SceneUpdate,
    TOPIC_TF: fm.FrameTransforms,
    TOPIC_LOG: fm.Log,
}


__all__ = ["FRAME", "MAX_CELL_FRAMES", "MAX_FRAMES", "PlanSampler", "frame_rate", "STYLE", "SceneStyle", "TOPIC_CORRIDOR", "TOPIC_DESIRED", "TOPIC_LOG", "TOPIC_SCHEMAS", "TOPIC_TF",
           "TOPIC_VEHICLE", "cell_transforms", "corridor_update", "log_message", "markers_entity", "plan_animation", "timestamp",
           "vehicle_entity", "walls"]
