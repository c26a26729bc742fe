"""Lower bounds of the clearance to the corridor's walls, for pruning the exact (GEOS) check.

For a convex region given by its edges, ``min_e (c_e - n_e . p)`` (n_e the outward unit
normals) is the distance from an inside point p to the region's boundary, and negative
outside. Its maximum over the regions, g(p), is at most the clearance of p in the union
wherever g(p) > 0 (a disk inside one region is inside the union). Both are 1-Lipschitz, so over
a block of a path that stays within rho of its first point, the clearance is at least
g(first point) - rho. Only regions that are convex polygons take this path.
"""

from __future__ import annotations

import numpy as np


def half_planes(corridor: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(normals (E, 2), offsets (E,), region of each edge (E,)) of the regions' edges, or None
    when a region is not a convex polygon (turns of both signs, or no area)."""
    normals, offsets, owner = [], [], []
    for k, v in enumerate(corridor):
        v = np.asarray(v, dtype=float)
        if len(v) > 3 and np.array_equal(v[0], v[-1]):
            v = v[:-1]
        e = np.roll(v, -1, axis=0) - v
        keep = np.hypot(e[:, 0], e[:, 1]) > 0
        v, e = v[keep], e[keep]
        if len(v) < 3:
            return None
        turn = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
        if (turn >= 0).all() and (turn > 0).any():
            sign = 1.0  # counter-clockwise: inside on the left, outward normal (e_y, -e_x)
        elif (turn <= 0).all() and (turn < 0).any():
            sign = -1.0
        else:
            return None
        n = sign * np.stack([e[:, 1], -e[:, 0]], axis=1) / np.hypot(e[:, 0], e[:, 1])[:, None]
        normals.append(n)
        offsets.append((n * v).sum(axis=1))
        owner.append(np.full(len(v), k))
    return np.concatenate(normals), np.concatenate(offsets), np.concatenate(owner)


def depth_bound(planes: tuple[np.ndarray, np.ndarray, np.ndarray], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """g at the points (x, y) (any equal shapes): max over regions of min over its edges of
    c_e - n_e . p (m)."""
    normals, offsets, owner = planes
    out = np.full(x.shape, -np.inf)
    flat_x, flat_y, flat_out = x.reshape(-1), y.reshape(-1), out.reshape(-1)
    step = 1 << 15
    depth, tmp = np.empty(min(step, flat_out.size)), np.empty(min(step, flat_out.size))
    for p0 in range(0, len(flat_out), step):  # blocks of points: temporaries that stay in cache
        px, py, o = flat_x[p0:p0 + step], flat_y[p0:p0 + step], flat_out[p0:p0 + step]
        d, t = depth[:len(px)], tmp[:len(px)]
        for k in np.unique(owner):
            d.fill(np.inf)
            for e in np.flatnonzero(owner == k):  # over the region's edges, not over points
                np.multiply(px, -normals[e, 0], out=t)
                t -= normals[e, 1] * py
                t += offsets[e]
                np.minimum(d, t, out=d)
            np.maximum(o, d, out=o)
    return out


def block_radii(x: np.ndarray, y: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blocks of ``block`` intervals along each row of (N, M) paths, each with the point after
    it (so every chord is in a block): (first points' x, y (N, A), radius (N, A) m, the largest
    distance of a block's points from its first)."""
    n, m = x.shape
    a = max(1, -(-(m - 1) // block))
    pad = a * block + 1 - m

    def padded(v: np.ndarray) -> np.ndarray:
        return np.concatenate([v, np.repeat(v[:, -1:], pad, axis=1)], axis=1) if pad > 0 else v

    xp, yp = padded(x), padded(y)
    x0, y0 = xp[:, 0:a * block:block], yp[:, 0:a * block:block]
    r2 = np.empty((n, a))
    step = max(1, (1 << 17) // (a * block))
    for r0 in range(0, n, step):  # a few rows at a time: temporaries that stay in cache
        xb = xp[r0:r0 + step, :a * block].reshape(-1, a, block)
        yb = yp[r0:r0 + step, :a * block].reshape(-1, a, block)
        dx, dy = xb - xb[..., :1], yb - yb[..., :1]
        np.max(dx * dx + dy * dy, axis=-1, out=r2[r0:r0 + step])
        dx, dy = xp[r0:r0 + step, block::block] - x0[r0:r0 + step], yp[r0:r0 + step, block::block] - y0[r0:r0 + step]
        np.maximum(r2[r0:r0 + step], dx * dx + dy * dy, out=r2[r0:r0 + step])
    return x0, y0, np.sqrt(r2)
