"""Background traffic: IDM car-following along fixed routes, yielding at conflicts, MOBIL lane changes.

Cars move exactly along their route's centre line (plus a decaying lateral offset during a lane
change), so there is no steering controller to oscillate and no closest-lane search. Car-following
is one vectorized query over all agents: each car's path ahead is sampled every 2 m and any agent
(the ego included) within a car's width of those samples is a candidate leader. At conflicts
(crossings, merges) a car yields to whoever has the right of way: the higher-priority road (ring,
main road), a car already committed to the conflict, or, between equals, whoever reached the
approach zone first (a first-come-first-served ticket: a total order, so equals never deadlock).

:class:`Traffic` holds one env's cars, their tickets and the route table, applies these rules every
substep and detects collisions; the env owns one and tells it where the ego is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kdp_lerobot.env.geometry import DS, Conflict, Route, find_conflicts
from kdp_lerobot.env.lidar import boxes_overlap

CAR_LENGTH = 5.0
CAR_WIDTH = 2.0
LOOKAHEAD_STEP = 2.0  # m between the samples of the path ahead
LOOKAHEAD_SAMPLES = 31  # 60 m
APPROACH_ZONE = 45.0  # m before a conflict where tickets are taken and yielding is considered
CLEAR_MARGIN = 2.0  # m past the conflict point the rear must be to have cleared it
YIELD_GAP_TIME = 1.8  # s of margin a yielding car wants between the other's arrival and its own exit
CRASH_REMOVAL_TIME = 3.0  # s after which crashed background cars are removed
NO_TICKET = 10**9  # an agent that has not yet neared a conflict ranks after every ticket holder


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
    ticket: int = NO_TICKET  # first-come-first-served number, drawn near the first conflict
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


class Traffic:
    """One env's background cars and the right-of-way rules every agent follows, the ego included.

    Built once per env from its routes (the route table and the conflicts between routes are fixed);
    :meth:`reset` empties it for a new episode and hands it the new ego, which the cars yield to,
    follow, and can crash into. ``keep_box_clear`` (the intersection): wait before the first conflict
    ahead instead of the one that blocks, and let anyone inside the junction through.
    """

    def __init__(self, routes: list[Route], keep_box_clear: bool = False):
        self.routes = routes
        self.table = RouteTable(routes)
        self.conflicts = find_conflicts(routes)
        self.views = conflict_views(routes, self.conflicts)
        self.keep_box_clear = keep_box_clear
        self._along: dict[tuple[int, int], np.ndarray] = {}  # :meth:`along` per pair of routes
        # Bumped whenever the scene changes (reset, spawn, substep), so that a SceneView taken
        # earlier can tell that its queries would no longer describe the scene it shows.
        self.version = 0
        self.reset(None)

    def reset(self, ego) -> None:
        self.ego = ego
        self.cars: list[Car] = []
        self.ego_ticket = NO_TICKET
        self.removed_crashed = 0  # crashed cars towed away this episode
        self._uid = 0
        self._ticket_counter = 0
        self.version += 1

    # ----------------------------------------------------------------------------- cars
    def spawn(self, route: int, s: float, rng: np.random.Generator, speed: float | None = None,
              params: DriverParams | None = None, min_clearance: float = 10.0) -> Car | None:
        """Add a car at arc length ``s`` of ``route`` unless another agent is within ``min_clearance``;
        unspecified driver parameters and speed are drawn from ``rng``."""
        pos = self.routes[route].position(s)
        for other in [*(c.pos for c in self.cars), self.ego.pos]:
            if np.hypot(*(other - pos)) < min_clearance:
                return None
        params = params or DriverParams.sample(rng)
        v = float(params.v0 * rng.uniform(0.7, 1.0)) if speed is None else speed
        car = Car(uid=self._uid, route=route, s=s, v=v, params=params)
        car.pos, car.heading = pos, self.routes[route].heading(s)
        self._uid += 1
        self.cars.append(car)
        self.version += 1
        return car

    def update_poses(self) -> None:
        """Positions and headings of all cars from their (route, s, lat), in one lookup."""
        if not self.cars:
            return
        pos, hdg = self.table.poses(np.array([c.route for c in self.cars]), np.array([c.s for c in self.cars]),
                                    np.array([c.lat for c in self.cars]))
        for c, p, h in zip(self.cars, pos, hdg):
            c.pos, c.heading = p, float(h)

    def agent_arrays(self):
        """Positions, headings, speeds of all cars followed by the ego (the last row)."""
        n = len(self.cars)
        pos = np.empty((n + 1, 2))
        hdg = np.empty(n + 1)
        spd = np.empty(n + 1)
        for i, c in enumerate(self.cars):
            pos[i], hdg[i], spd[i] = c.pos, c.heading, c.v
        pos[n], hdg[n], spd[n] = self.ego.pos, self.ego.heading, self.ego.speed
        return pos, hdg, spd

    # ----------------------------------------------------------------------------- right of way
    def take_ticket(self, ticket: int, route: int, s: float) -> int:
        """First come, first served: one number per agent, drawn when it first nears a conflict.
        One number for all conflicts makes the order total, so agents of equal rank never wait for
        each other in a cycle."""
        if ticket != NO_TICKET:
            return ticket
        for cv in self.views[route]:
            if -CAR_LENGTH < cv.s_self - s < APPROACH_ZONE:
                self._ticket_counter += 1
                return self._ticket_counter
        return ticket

    def take_ego_ticket(self) -> None:
        """The ego draws its ticket like any car (called after every ego move)."""
        self.ego_ticket = self.take_ticket(self.ego_ticket, self.ego.route, self.ego.s)

    def in_junction(self, route: int, s: float) -> bool:
        """Past the stop line of the route's first conflict and not yet clear of its last."""
        views = self.views[route]
        if not views:
            return False
        last = max(cv.end_self for cv in views)
        return views[0].s_self - 1.0 < s + CAR_LENGTH / 2 and s - CAR_LENGTH / 2 < last + CLEAR_MARGIN

    def agents_on(self, route: int):
        """(s, speed, ticket, is_ego) of every agent currently following ``route`` (crashed cars
        stand still and are handled by car-following, not by the rules)."""
        out = [(c.s, c.v, c.ticket, False) for c in self.cars if c.route == route and c.crashed_at is None]
        if self.ego.route == route:
            out.append((self.ego.s, self.ego.speed, self.ego_ticket, True))
        return out

    def along(self, route_a: int, route_b: int) -> np.ndarray:
        """For every sample of ``route_a``: its arc length on ``route_b`` where the two run together
        (within 0.5 m and 15 degrees of each other), else nan. Two cars there look alike to anyone
        who cannot see where each is going. Computed once per pair."""
        key = (route_a, route_b)
        if key not in self._along:
            a, b = self.routes[route_a], self.routes[route_b]
            d2 = ((a.points[:, None, :] - b.points[None, :, :]) ** 2).sum(-1)
            j = d2.argmin(axis=1)
            same = (d2[np.arange(len(j)), j] < 0.25) & (np.cos(a.headings - b.headings[j]) > math.cos(math.radians(15)))
            self._along[key] = np.where(same, j * DS, np.nan)
        return self._along[key]

    def agents_like(self, route: int):
        """:meth:`agents_on`, plus every car of another route where that route runs along ``route``,
        placed where it would be on ``route``: the agents that may follow ``route`` for all that a
        driver who sees their positions, not their plans, can tell."""
        out = self.agents_on(route)
        for c in self.cars:
            if c.route != route and c.crashed_at is None:
                s_here = self.along(c.route, route)[self.routes[c.route].index(c.s)]
                if np.isfinite(s_here):
                    out.append((float(s_here), c.v, c.ticket, False))
        return out

    def yield_distance(self, route: int, s: float, v: float, ticket: int, politeness: float = 0.0,
                       is_ego: bool = False, gap_time: float = YIELD_GAP_TIME,
                       triggers: list | None = None, sight: float = np.inf, unseen_plans: bool = False) -> float:
        """Distance from the front bumper to where this agent must stop to give way (inf: go).

        The rules every car follows (the expert uses the same rules with a wider ``gap_time``):
        give way to the higher-priority road, to anyone committed to the conflict (too close to stop
        or already inside), and, between equal roads, to whoever took the earlier ticket. Only when
        the other would arrive before this agent is through the conflict plus ``gap_time``. An agent
        that can no longer stop goes on. ``triggers``, if given, receives ``(route, s)`` of each
        agent given way to (one per conflict; what ``scripts/yield_visibility.py`` inspects).
        A finite ``sight`` (m, the ego only) ignores the agents whose place on their route lies
        farther than that from the ego, as a driver who sees only as far as its LiDAR would.
        ``unseen_plans`` (the ego only) gives way also to the cars that, where they are now, could
        be on the other route (:meth:`agents_like`), as a driver who cannot see which exit a car
        will take.
        """
        box = self.keep_box_clear
        if box and self.in_junction(route, s):
            return np.inf  # inside the junction: committed, the others wait
        best = np.inf
        front = s + CAR_LENGTH / 2
        first = np.inf  # distance to the first conflict this agent can still stop for
        for cv in self.views[route]:
            d = cv.s_self - front
            if d >= stopping_distance(v, 6.0) and d <= APPROACH_ZONE:
                first = min(first, d)
        for cv in self.views[route]:
            d = cv.s_self - front
            if s - CAR_LENGTH / 2 > cv.end_self + CLEAR_MARGIN or d > APPROACH_ZONE:
                continue
            if d < stopping_distance(v, 6.0):
                continue  # committed: stopping is no longer possible (or already inside), so clear it
            t_clear = (cv.end_self - front + CAR_LENGTH + CLEAR_MARGIN) / max(v, 1.0)
            agents = self.agents_like(cv.other) if unseen_plans and is_ego else self.agents_on(cv.other)
            for (s_o, v_o, tk_o, ego_o) in agents:
                if ego_o == is_ego and s_o == s:
                    continue
                d_o = cv.s_other - (s_o + CAR_LENGTH / 2)
                if s_o - CAR_LENGTH / 2 > cv.end_other + CLEAR_MARGIN or d_o > APPROACH_ZONE + 15:
                    continue  # already through, or far away
                if is_ego and np.isfinite(sight) and np.hypot(*(self.routes[cv.other].position(s_o) - self.ego.pos)) > sight:
                    continue  # out of the ego's sight
                committed_o = d_o < 0 or d_o < stopping_distance(v_o, 6.0) or (
                    box and self.in_junction(cv.other, s_o))
                t_o = max(d_o, 0.0) / max(v_o, 0.5)
                if cv.prio_other > cv.prio_self:
                    other_first = True
                elif cv.prio_other < cv.prio_self:
                    # the minor road gives way, unless a polite driver lets a car merge that is
                    # moving in ahead of it (never one that waits: both would wait for ever)
                    other_first = committed_o or (politeness > 0.5 and cv.kind == "merge" and v_o > 2.0
                                                  and t_o < t_clear - 1.0)
                else:
                    other_first = committed_o or tk_o < ticket
                if other_first and (committed_o or t_o < t_clear + gap_time):
                    # keep the junction clear: wait before the first conflict still ahead
                    best = min(best, d - 1.0, first - 1.0) if box else min(best, d - 1.0)
                    if triggers is not None:
                        triggers.append((cv.other, s_o))
                    break
        return best

    # ----------------------------------------------------------------------------- the ego's queries
    def ego_leader(self) -> tuple[float, float]:
        """(gap, along-path speed) of the nearest agent on the ego's path ahead; (inf, 0) if free."""
        pos, hdg, spd = self.agent_arrays()
        e, n = self.ego, len(self.cars)
        gap, v_lead = self.table.leaders(np.array([e.route]), np.array([e.s]), pos, hdg, spd, np.array([n]))
        return float(gap[0]), float(v_lead[0])

    def ego_stop_distance(self, gap_time: float = YIELD_GAP_TIME, triggers: list | None = None,
                          sight: float = np.inf, unseen_plans: bool = False) -> float:
        """:meth:`yield_distance` for the ego, with its ticket and a margin of ``gap_time``."""
        e = self.ego
        return self.yield_distance(e.route, e.s, e.speed, self.ego_ticket, is_ego=True, gap_time=gap_time,
                                   triggers=triggers, sight=sight, unseen_plans=unseen_plans)

    # ----------------------------------------------------------------------------- stepping
    def step(self, dt: float, now: float, lane_change) -> None:
        """Advance every car by ``dt`` at time ``now``: IDM behind its leader, capped by a stop
        wherever it must give way, a MOBIL decision (``lane_change(car)``, the scenario's) once a
        second; then cars at the end of their route leave and crashed ones are towed."""
        self.version += 1
        if not self.cars:
            return
        pos, hdg, spd = self.agent_arrays()
        n = len(self.cars)
        routes = np.array([c.route for c in self.cars])
        ss = np.array([c.s for c in self.cars])
        gaps, v_leads = self.table.leaders(routes, ss, pos, hdg, spd, np.arange(n))
        # Sequential on purpose: a car's rules see the cars before it already moved this substep.
        for i, c in enumerate(self.cars):
            if c.crashed_at is not None:
                c.v = 0.0
                continue
            c.ticket = self.take_ticket(c.ticket, c.route, c.s)
            if now >= c.next_mobil:
                c.next_mobil = now + 1.0
                lane_change(c)
            acc = idm_acceleration(c.v, float(gaps[i]), float(v_leads[i]), c.params)
            stop = self.yield_distance(c.route, c.s, c.v, c.ticket, c.params.politeness)
            if stop < np.inf:
                acc = min(acc, idm_acceleration(c.v, max(stop, 0.0), 0.0, c.params))
            acc = max(acc, -8.0)
            c.v = max(c.v + acc * dt, 0.0)
            c.s += c.v * dt
            if c.lat != 0.0:  # lane change: the offset decays over ~3 s
                c.lat *= np.exp(-dt / 0.8)
                if abs(c.lat) < 0.05:
                    c.lat = 0.0
        keep = []
        for c in self.cars:
            if c.s > self.routes[c.route].length - 1.0:
                continue
            if c.crashed_at is not None and now - c.crashed_at > CRASH_REMOVAL_TIME:
                self.removed_crashed += 1
                continue
            keep.append(c)
        self.cars = keep
        self.update_poses()

    def check_collisions(self, now: float) -> None:
        """Mark overlapping bodies: the ego as crashed, each car hit with its crash time ``now``."""
        e = self.ego
        for c in self.cars:
            # cheap bounding test first; the oriented-box test only for cars this close
            if abs(c.pos[0] - e.pos[0]) < CAR_LENGTH + 1 and abs(c.pos[1] - e.pos[1]) < CAR_LENGTH + 1:
                if boxes_overlap(e.pos, e.heading, c.pos, c.heading, CAR_LENGTH, CAR_WIDTH):
                    e.crashed = True
                    c.crashed_at = c.crashed_at if c.crashed_at is not None else now
        n = len(self.cars)
        for i in range(n):
            a = self.cars[i]
            for j in range(i + 1, n):
                b = self.cars[j]
                if abs(a.pos[0] - b.pos[0]) < CAR_LENGTH + 1 and abs(a.pos[1] - b.pos[1]) < CAR_LENGTH + 1:
                    if boxes_overlap(a.pos, a.heading, b.pos, b.heading, CAR_LENGTH, CAR_WIDTH):
                        for c in (a, b):
                            c.crashed_at = c.crashed_at if c.crashed_at is not None else now
