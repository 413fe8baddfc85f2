"""Circle primitives of the exact tangent-visibility-graph bound (:mod:`qnav.planners.bounds`): tangents
from points, bitangents of two circles, and crossings of segments and circles with circles. All return NaN
where the requested point does not exist, so callers can filter with ``np.isfinite``."""

from __future__ import annotations

import numpy as np

#: Points this close to a circle (relative to its radius: 1e-9 of 30 px is 3e-8 px) count as on it, not inside.
ON_CIRCLE_TOL = 1e-9


def point_circle_tangents(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Tangent points (M, 2, 2) on the circle (centre, radius) of the two tangents from each point (M, 2).

    ``[:, 0]`` is the tangent point counter-clockwise (in the x-right, y-down frame: by increasing angle
    ``atan2(y, x)``) of the centre→point direction, ``[:, 1]`` the other. NaN for points inside the circle;
    a point on the circle is its own (double) tangent point — also one that rounding put up to
    :data:`ON_CIRCLE_TOL` (relative) inside it, as a crossing point of two circles computed in floats often is.
    """
    p = np.asarray(points, dtype=np.float64)
    d = p - np.asarray(centre, dtype=np.float64)
    dist = np.hypot(d[..., 0], d[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        on_or_out = dist >= radius * (1.0 - ON_CIRCLE_TOL)
        alpha = np.arccos(np.where(on_or_out, np.minimum(radius / dist, 1.0), np.nan))
    base = np.arctan2(d[..., 1], d[..., 0])
    ang = np.stack([base + alpha, base - alpha], axis=-1)
    return np.asarray(centre, dtype=np.float64) + radius * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def circle_bitangents(c0: np.ndarray, r0: float, c1: np.ndarray, r1: float) -> np.ndarray:
    """The four common tangents of two circles as tangent-point pairs, shape (4, 2, 2).

    Entry ``[k, i]`` is the point where tangent k touches circle i. k = 0, 1 are the outer tangents
    (both circles on the same side), k = 2, 3 the inner ones (NaN when the circles overlap). A tangent line
    ``n·x = h`` touches circle i at ``c_i + σ_i r_i n``; equal h gives ``n·(c1 − c0) = σ0 r0 − σ1 r1``.
    """
    c0 = np.asarray(c0, dtype=np.float64)
    c1 = np.asarray(c1, dtype=np.float64)
    d = c1 - c0
    dist = float(np.hypot(d[0], d[1]))
    theta = float(np.arctan2(d[1], d[0]))
    out = np.full((4, 2, 2), np.nan)
    if dist == 0.0:
        return out
    for pair, (s0, s1) in enumerate(((1.0, 1.0), (1.0, -1.0))):
        k = s0 * r0 - s1 * r1
        if abs(k) > dist:
            continue
        phi = np.arccos(k / dist)
        for j, sign in enumerate((1.0, -1.0)):
            n = np.array([np.cos(theta + sign * phi), np.sin(theta + sign * phi)])
            out[2 * pair + j, 0] = c0 + s0 * r0 * n
            out[2 * pair + j, 1] = c1 + s1 * r1 * n
    return out


def circle_circle_crossings(c0: np.ndarray, r0: float, centres: np.ndarray, r1: float) -> np.ndarray:
    """Crossing points (K, 2, 2) of the circle (c0, r0) with circles (centres (K, 2), r1); NaN if none."""
    c0 = np.asarray(c0, dtype=np.float64)
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    d = c - c0
    dist = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        along = (r0 * r0 - r1 * r1 + dist * dist) / (2 * dist)
        half = np.sqrt(np.where(r0 * r0 - along * along >= 0, r0 * r0 - along * along, np.nan))
        unit = d / dist[:, None]
    mid = c0 + along[:, None] * unit
    perp = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    return np.stack([mid + half[:, None] * perp, mid - half[:, None] * perp], axis=1)
