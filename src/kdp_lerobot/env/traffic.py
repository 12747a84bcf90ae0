"""Background traffic: IDM car-following along fixed routes, yielding at conflicts, MOBIL lane changes.

Cars move exactly along their route's centre line (plus a decaying lateral offset during a lane
change), so there is no steering controller to oscillate and no closest-lane search. Car-following
is one vectorized query over all agents: each car's path ahead is sampled every 2 m and any agent
(the ego included) within a car's width of those samples is a candidate leader. At conflicts
(crossings, merges) a car yields to whoever has the right of way: the higher-priority road (ring,
main road), a car already committed to the conflict, or, between equals, whoever reached the
approach zone first (a first-come-first-served ticket: a total order, so equals never deadlock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kdp_lerobot.env.geometry import DS, Conflict, Route

CAR_LENGTH = 5.0
CAR_WIDTH = 2.0
LOOKAHEAD_STEP = 2.0  # m between the samples of the path ahead
LOOKAHEAD_SAMPLES = 31  # 60 m
APPROACH_ZONE = 45.0  # m before a conflict where tickets are taken and yielding is considered
CLEAR_MARGIN = 2.0  # m past the conflict point the rear must be to have cleared it
YIELD_GAP_TIME = 1.8  # s of margin a yielding car wants between the other's arrival and its own exit
CRASH_REMOVAL_TIME = 3.0  # s after which crashed background cars are removed


@dataclass
class DriverParams:
    """IDM + MOBIL parameters, randomized per car."""

    v0: float  # desired speed, m/s
    time_gap: float  # s
    a_max: float  # m/s^2
    b_comf: float  # m/s^2
    s0: float  # m
    politeness: float  # MOBIL politeness in [0, 1]; > 0.5 also lets merging cars in

    @classmethod
    def sample(cls, rng: np.random.Generator, v0_range=(8.0, 13.0)) -> "DriverParams":
        return cls(
            v0=float(rng.uniform(*v0_range)),
            time_gap=float(rng.uniform(1.0, 1.8)),
            a_max=float(rng.uniform(1.5, 3.0)),
            b_comf=float(rng.uniform(2.0, 3.5)),
            s0=float(rng.uniform(2.0, 3.5)),
            politeness=float(rng.uniform(0.0, 1.0)),
        )


@dataclass
class Car:
    uid: int
    route: int
    s: float
    v: float
    params: DriverParams
    lat: float = 0.0  # lateral offset from the route centre, decays during a lane change
    ticket: int = 10**9  # first-come-first-served number, drawn near the first conflict
    crashed_at: float | None = None
    next_mobil: float = 0.0
    pos: np.ndarray = field(default_factory=lambda: np.zeros(2))
    heading: float = 0.0


def idm_acceleration(v: float, gap: float, v_lead: float, p: DriverParams) -> float:
    """IDM acceleration; ``gap = inf`` means free road. Scalar math: this runs per car per substep."""
    free = 1.0 - (max(v, 0.0) / p.v0) ** 4
    if not math.isfinite(gap):
        return p.a_max * free
    s_star = p.s0 + max(0.0, v * p.time_gap + v * (v - v_lead) / (2.0 * math.sqrt(p.a_max * p.b_comf)))
    return p.a_max * (free - (s_star / max(gap, 0.1)) ** 2)


class RouteTable:
    """All routes of a scenario packed in one padded array for vectorized lookups."""

    def __init__(self, routes: list[Route]):
        self.routes = routes
        n = max(len(r.points) for r in routes)
        self.n = np.array([len(r.points) for r in routes])
        self.points = np.zeros((len(routes), n, 2))
        self.headings = np.zeros((len(routes), n))
        for i, r in enumerate(routes):
            self.points[i, : len(r.points)] = r.points
            self.points[i, len(r.points):] = r.points[-1]
            self.headings[i, : len(r.points)] = r.headings
            self.headings[i, len(r.points):] = r.headings[-1]
        self._k = np.arange(LOOKAHEAD_SAMPLES) * LOOKAHEAD_STEP
        self.cos, self.sin = np.cos(self.headings), np.sin(self.headings)

    def poses(self, route_ids: np.ndarray, s: np.ndarray, lat: np.ndarray):
        """Positions (Q,2) and headings (Q,) at arc lengths ``s`` with lateral offsets ``lat``."""
        f = s / DS
        i = np.clip(f.astype(int), 0, self.n[route_ids] - 2)
        frac = np.clip(f - i, 0.0, 1.0)[:, None]
        p = self.points[route_ids, i] * (1 - frac) + self.points[route_ids, i + 1] * frac
        c, sn = self.cos[route_ids, i], self.sin[route_ids, i]
        p += lat[:, None] * np.stack([-sn, c], axis=1)
        return p, self.headings[route_ids, i]

    def leaders(self, route_ids, s, pos_all, heading_all, speed_all, self_index):
        """Gap to and along-path speed of the nearest agent on each query's path ahead.

        route_ids, s: (Q,) queries; pos_all (M,2), heading_all, speed_all (M,): every agent;
        self_index (Q,): which agent each query is (excluded), or -1.
        Returns gap (Q,) centre-to-centre along the path minus one car length (inf if free),
        and the leader's speed projected on the path.
        """
        route_ids = np.asarray(route_ids)
        q = len(route_ids)
        if q == 0 or len(pos_all) == 0:
            return np.full(q, np.inf), np.zeros(q)
        idx = np.asarray(s)[:, None] / DS + self._k[None, :] / DS
        idx = np.clip(idx.astype(int), 0, self.n[route_ids][:, None] - 1)
        pts = self.points[route_ids[:, None], idx]  # (Q,K,2)
        hdg = self.headings[route_ids[:, None], idx]  # (Q,K)
        c, sn = self.cos[route_ids[:, None], idx][..., None], self.sin[route_ids[:, None], idx][..., None]
        dx = pos_all[None, None, :, 0] - pts[:, :, None, 0]  # (Q,K,M)
        dy = pos_all[None, None, :, 1] - pts[:, :, None, 1]
        lon = dx * c + dy * sn
        lat = -dx * sn + dy * c
        # an agent blocks the path if its body reaches within a half width of the centre line;
        # sin/cos of the relative heading from products, not trig on the (Q,K,M) grid
        ca, sa = np.cos(heading_all)[None, None, :], np.sin(heading_all)[None, None, :]
        sin_rel, cos_rel = sa * c - ca * sn, ca * c + sa * sn
        half_extent = 0.5 * CAR_LENGTH * np.abs(sin_rel) + 0.5 * CAR_WIDTH * np.abs(cos_rel)
        inside = (np.abs(lat) < 0.5 * CAR_WIDTH + half_extent + 0.3) & (np.abs(lon) <= LOOKAHEAD_STEP / 2 + 0.01)
        self_index = np.asarray(self_index)
        own = self_index >= 0
        inside[np.arange(q)[own], :, self_index[own]] = False
        along = self._k[None, :, None] + lon  # distance along the path from the query
        along = np.where(inside & (along > 0.5), along, np.inf)
        best = along.min(axis=1)  # (Q,M)
        j = best.argmin(axis=1)
        dist = best[np.arange(q), j]
        # the leader's heading relative to the path where it was found
        k_at = np.argmin(np.where(inside[np.arange(q), :, j], np.abs(lon[np.arange(q), :, j]), np.inf), axis=1)
        rel_h = heading_all[j] - hdg[np.arange(q), k_at]
        v_lead = speed_all[j] * np.cos(rel_h)
        gap = dist - CAR_LENGTH
        gap = np.where(np.isfinite(dist), gap, np.inf)
        return gap, np.where(np.isfinite(dist), v_lead, 0.0)


@dataclass
class ConflictView:
    """One conflict seen from one route: where it is on this route and on the other."""

    index: int
    s_self: float
    other: int
    s_other: float
    prio_self: int
    prio_other: int
    kind: str
    end_self: float
    end_other: float


def conflict_views(routes: list[Route], conflicts: list[Conflict]) -> list[list[ConflictView]]:
    views: list[list[ConflictView]] = [[] for _ in routes]
    for ci, c in enumerate(conflicts):
        ra, rb = routes[c.a], routes[c.b]
        pa, pb = int(ra.priority[ra.index(c.s_a)]), int(rb.priority[rb.index(c.s_b)])
        views[c.a].append(ConflictView(ci, c.s_a, c.b, c.s_b, pa, pb, c.kind, c.end_a, c.end_b))
        views[c.b].append(ConflictView(ci, c.s_b, c.a, c.s_a, pb, pa, c.kind, c.end_b, c.end_a))
    for v in views:
        v.sort(key=lambda cv: cv.s_self)
    return views


def stopping_distance(v: float, decel: float = 3.5) -> float:
    return v * v / (2.0 * decel)
