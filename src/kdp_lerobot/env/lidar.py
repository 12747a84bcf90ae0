"""Ego-frame LiDAR and box collision tests, vectorized with numpy."""

from __future__ import annotations

import numpy as np

from kdp_lerobot import spec

_RAY_ANGLES = np.arange(spec.LIDAR_RAYS) * (2 * np.pi / spec.LIDAR_RAYS)
_CORNERS = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]])


def box_corners(pos: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    local = _CORNERS * np.array([length, width])
    return pos + local @ np.array([[c, s], [-s, c]])


def lidar_scan(origin, heading: float, boxes, length: float, width: float,
               n_rays: int = spec.LIDAR_RAYS, max_range: float = spec.LIDAR_RANGE) -> np.ndarray:
    """Distances / ``max_range`` to the first box edge along each ray, 1.0 where nothing is hit.

    Ray ``i`` points at ``heading + i * 2 pi / n_rays`` (counter-clockwise from the ego's nose), so
    the scan is in the ego frame whatever the ego's heading. ``boxes`` is a list of (pos, heading).
    """
    origin = np.asarray(origin, dtype=float)
    out = np.ones(n_rays, dtype=np.float32)
    reach = max_range + np.hypot(length, width) / 2
    near = [b for b in boxes if abs(b[0][0] - origin[0]) < reach and abs(b[0][1] - origin[1]) < reach]
    if not near:
        return out
    corners = np.stack([box_corners(p, h, length, width) for p, h in near])  # (B,4,2)
    p = corners.reshape(-1, 2)  # edge starts
    e = (np.roll(corners, -1, axis=1) - corners).reshape(-1, 2)  # edge vectors
    ang = heading + (_RAY_ANGLES if n_rays == spec.LIDAR_RAYS else np.arange(n_rays) * 2 * np.pi / n_rays)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (R,2)
    w = p - origin  # (E,2)
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # cross(d, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / denom  # cross(w, e)/cross(d, e)
        t = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / denom  # cross(w, d)/cross(d, e)
    hit = (np.abs(denom) > 1e-12) & (t >= 0.0) & (t <= 1.0) & (r >= 0.0)
    dist = np.where(hit, r, np.inf).min(axis=1)
    np.minimum(out, (dist / max_range).astype(np.float32), out=out)
    return out


def boxes_overlap(p1, h1: float, p2, h2: float, length: float, width: float) -> bool:
    """Separating-axis test for two equal oriented rectangles."""
    c1, c2 = box_corners(p1, h1, length, width), box_corners(p2, h2, length, width)
    for h in (h1, h2):
        for axis in (np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])):
            a, b = c1 @ axis, c2 @ axis
            if a.max() < b.min() or b.max() < a.min():
                return False
    return True
