"""Where the cells of a vehicle are at a pose, and the elbow angles of that shape: pure kinematics.

A pose is the six generalized coordinates (anything with ``channels()``: the channels
``(Q11, Q12, Q21, Q22, d1, d2)`` of ``planner.model.kinematics``). Units: m, rad.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import numpy as np

from planner.model.kinematics import Mat2, cell_positions, elbow_angles
from planner.model.vehicle import Vehicle


class HasChannels(Protocol):
    def channels(self) -> np.ndarray: ...


def pose_positions(vehicle: Vehicle, pose: HasChannels) -> dict[int, tuple[float, float]]:
    """Cell positions (m) of ``vehicle`` at the generalized coordinates ``pose``."""
    ch = pose.channels()
    pts = cell_positions(Mat2(*(np.array([x]) for x in ch[:4])), np.array([ch[4]]), np.array([ch[5]]), vehicle.reference)[0]
    return {c.id: (float(pts[k, 0]), float(pts[k, 1])) for k, c in enumerate(vehicle.cells)}


def shape_elbow_angles(vehicle: Vehicle, positions: Mapping[int, tuple[float, float]]) -> dict[str, float]:
    """Elbow angle (rad) of every motorized link when the cells are at ``positions`` (m)."""
    out = {}
    for link in vehicle.links:
        if link.motorized:
            i, j = link.cell, link.neighbor
            d = float(np.hypot(positions[i][0] - positions[j][0], positions[i][1] - positions[j][1]))
            out[link.name] = float(elbow_angles(d, link.reach(vehicle.cell_radius)))
    return out


def pose_elbow_angles(vehicle: Vehicle, pose: HasChannels) -> dict[str, float]:
    """Elbow angle (rad) of every motorized link at ``pose``."""
    return shape_elbow_angles(vehicle, pose_positions(vehicle, pose))


__all__ = ["HasChannels", "pose_elbow_angles", "pose_positions", "shape_elbow_angles"]
