"""Poses: the six generalized coordinates, where the cells are at a pose, the elbow angles there.

A ``Pose`` is ``(lambda1, lambda2, sigma_r, sigma_d, d)``; its ``channels()`` are ``(Q11, Q12,
Q21, Q22, d1, d2)`` of ``planner.model.kinematics``. Units: m, rad.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from planner.formats.tables import PoseTable
from planner.model.kinematics import Mat2, cell_positions, elbow_angles, q_matrix
from planner.model.vehicle import Vehicle

POSE_KEYS: tuple[str, ...] = PoseTable.__struct_fields__


@dataclass(frozen=True)
class Pose:
    """Generalized coordinates; ``None`` marks a coordinate left free (goal only)."""

    lambda1: float | None = 1.0
    lambda2: float | None = 1.0
    sigma_r: float | None = 0.0
    sigma_d: float | None = 0.0
    d: tuple[float, float] | None = (0.0, 0.0)

    @property
    def is_complete(self) -> bool:
        return None not in (self.lambda1, self.lambda2, self.sigma_r, self.sigma_d, self.d)

    def vector(self) -> np.ndarray:
        """(6,) coordinates in COORD_NAMES order (requires a complete pose)."""
        assert self.is_complete
        return np.array([self.lambda1, self.lambda2, self.sigma_r, self.sigma_d, *self.translation()], dtype=float)

    def translation(self) -> tuple[float, float]:
        """d (m) of a pose whose translation is fixed."""
        if self.d is None:
            raise ValueError("this pose leaves its translation d free")
        return self.d

    def channels(self) -> np.ndarray:
        """(6,) (Q11, Q12, Q21, Q22, d1, d2) of a complete pose."""
        m = q_matrix(self.lambda1, self.lambda2, self.sigma_r, self.sigma_d)
        return np.array([*m, *self.translation()], dtype=float)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key in POSE_KEYS:
            val = getattr(self, key)
            if val is not None:
                out[key] = list(val) if key == "d" else val
        return out


class HasChannels(Protocol):
    def channels(self) -> np.ndarray: ...


def pose_positions(vehicle: Vehicle, pose: HasChannels) -> dict[int, tuple[float, float]]:
    """Cell positions (m) of ``vehicle`` at the generalized coordinates ``pose``."""
    ch = pose.channels()
    pts = cell_positions(Mat2(*(np.array([x]) for x in ch[:4])), np.array([ch[4]]), np.array([ch[5]]), vehicle.reference)[0]
    return {c.id: (float(pts[k, 0]), float(pts[k, 1])) for k, c in enumerate(vehicle.cells)}


def disks_outside(vehicle: Vehicle, pose: HasChannels, halfplanes: tuple[np.ndarray, np.ndarray],
                  inset: float = 0.0) -> tuple[int, float] | None:
    """(cell id, overshoot m) of the cell whose disk, its radius grown by ``inset`` (m), leaves
    the convex region ``halfplanes`` (normals (E, 2), offsets (E,): n . p <= b inside) most with
    the vehicle at ``pose``; None when every disk is inside."""
    pts = np.array(list(pose_positions(vehicle, pose).values()))
    normals, offsets = halfplanes
    worst = (pts @ normals.T - offsets + vehicle.cell_radius + inset).max(axis=1)
    k = int(np.argmax(worst))
    return (vehicle.cells[k].id, float(worst[k])) if worst[k] > 1e-9 else None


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


__all__ = ["POSE_KEYS", "Pose", "HasChannels", "pose_elbow_angles", "pose_positions", "shape_elbow_angles"]
