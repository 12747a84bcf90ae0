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
               n_rays: int = spec.LIDAR_RAYS, max_range: float = spec.LIDAR_RANGE, velocities=None):
    """Distances / ``max_range`` to the first box edge along each ray, 1.0 where nothing is hit.

    Ray ``i`` points at ``heading + i * 2 pi / n_rays`` (counter-clockwise from the ego's nose), so
    the scan is in the ego frame whatever the ego's heading. ``boxes`` is a list of (pos, heading).

    With ``velocities`` (one world-frame (vx, vy) in m/s per box) it returns ``(ranges, doppler)``:
    ``doppler[i]`` is the ground-relative radial speed of the box ray ``i`` hits, the hit box's
    velocity along the ray, / ``spec.MAX_SPEED`` and clipped to [-1, 1] (negative: coming closer),
    0 where nothing is hit. Ground-relative, as an ego-motion-compensated FMCW LiDAR or radar
    reports it: a standing car reads 0 however the ego moves.
    """
    origin = np.asarray(origin, dtype=float)
    out = np.ones(n_rays, dtype=np.float32)
    doppler = None if velocities is None else np.zeros(n_rays, dtype=np.float32)
    reach = max_range + np.hypot(length, width) / 2
    keep = [i for i, b in enumerate(boxes) if abs(b[0][0] - origin[0]) < reach and abs(b[0][1] - origin[1]) < reach]
    near = [boxes[i] for i in keep]
    if not near:
        return out if doppler is None else (out, doppler)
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
    r_hit = np.where(hit, r, np.inf)
    dist = r_hit.min(axis=1)
    np.minimum(out, (dist / max_range).astype(np.float32), out=out)
    if doppler is None:
        return out
    seen = dist < max_range
    box = r_hit.argmin(axis=1) // 4  # the box of each ray's nearest edge (4 edges per box)
    vel = np.asarray(velocities, dtype=float).reshape(-1, 2)[keep][box]  # (R, 2)
    radial = (vel * d).sum(axis=1) / spec.MAX_SPEED
    doppler[seen] = np.clip(radial[seen], -1.0, 1.0)
    return out, doppler


def boxes_overlap(p1, h1: float, p2, h2: float, length: float, width: float) -> bool:
    """Separating-axis test for two equal oriented rectangles."""
    c1, c2 = box_corners(p1, h1, length, width), box_corners(p2, h2, length, width)
    for h in (h1, h2):
        for axis in (np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])):
            a, b = c1 @ axis, c2 @ axis
            if a.max() < b.min() or b.max() < a.min():
                return False
    return True
