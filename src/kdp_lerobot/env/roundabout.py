"""Roundabout: three circulating lanes (70 m outer diameter) and four 50 m entries.

Traffic circulates counter-clockwise. A car takes the outer, middle or inner lane for the first,
second or third exit (the usual lane discipline of multi-lane roundabouts) and crosses the outer
lanes to leave from the inner ones. Entering cars give way to the ring. The ego enters from the
south towards an exit drawn at random; ring traffic is timed to pass its entry as it arrives.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType
from highway_env.road.road import RoadNetwork

from kdp_lerobot.env.base import DrivingEnv
from kdp_lerobot.env.geometry import Piece, Route, arc, hermite, rotate, straight

C, S, N = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
CC = LineType.CONTINUOUS  # drawn along the curve (CONTINUOUS_LINE is a straight segment)
RADII = (33.0, 29.0, 25.0)  # lane centres for exits 1, 2, 3 (outer, middle, inner)
OUTER, INNER = 35.0, 23.0  # ring edges: 70 m outer diameter
ENTRY_LEN = 50.0
ENTRY_END = 40.0  # distance from the centre where entries meet the ring connector
ENTRY_X = 4.0  # lateral offset of the entry (right) and exit (left) lanes from the arm's axis
OFFSET = np.deg2rad((20.0, 25.0, 30.0))  # where each lane's connectors meet the ring


class RoundaboutEnv(DrivingEnv):
    scenario = "Roundabout"

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({"screen_width": 600, "screen_height": 600, "scaling": 3.6, "render_center": [0.0, -10.0],
                    "ego_exit": None})  # 1, 2, 3 or None (random)
        return cfg

    def _make_road(self):
        net = RoadNetwork()
        # ring drawn as full circles (markings only)
        for i, (r, lt) in enumerate(zip((33.0, 29.0, 25.0), ((CC, S), (N, S), (N, CC)))):
            net.add_lane(f"ring{i}", f"ring{i}_", arc([0, 0], r, 0.0, 2 * np.pi, lt))
        entries, exits = {}, {}
        for a in range(4):
            rot = a * np.pi / 2
            entries[a] = straight(rotate([ENTRY_X, -ENTRY_END - ENTRY_LEN], rot), rotate([ENTRY_X, -ENTRY_END], rot), (C, C))
            exits[a] = straight(rotate([-ENTRY_X, -ENTRY_END], rot), rotate([-ENTRY_X, -ENTRY_END - ENTRY_LEN], rot), (C, C))
            net.add_lane(f"e{a}", f"e{a}_", entries[a])
            net.add_lane(f"x{a}_", f"x{a}", exits[a])
        routes = []
        self.route_of: dict[tuple[int, int], int] = {}
        for a in range(4):
            alpha = -np.pi / 2 + a * np.pi / 2  # the arm's direction from the centre
            rot = a * np.pi / 2
            for ex in (1, 2, 3):
                k = ex - 1
                r, off = RADII[k], OFFSET[k]
                th_in, th_out = alpha + off, alpha + ex * np.pi / 2 - off
                p_in = r * np.array([np.cos(th_in), np.sin(th_in)])
                p_out = r * np.array([np.cos(th_out), np.sin(th_out)])
                b = (a + ex) % 4
                conn_in = hermite(rotate([ENTRY_X, -ENTRY_END], rot), rot + np.pi / 2, p_in, th_in + np.pi / 2)
                ring = arc([0, 0], r, th_in, th_out)
                rot_b = b * np.pi / 2
                conn_out = hermite(p_out, th_out + np.pi / 2, rotate([-ENTRY_X, -ENTRY_END], rot_b), rot_b - np.pi / 2)
                for lane in (conn_in, conn_out):
                    net.add_lane(f"c{len(net.lanes_list())}", "c", lane)  # drawn without markings
                pieces = [
                    Piece(entries[a], 2.0, 2.0, 0),
                    Piece(conn_in, 6.0, 6.0, 0),
                    Piece(ring, r - INNER, OUTER - r, 1),
                    Piece(conn_out, 6.0, 6.0, 1),
                    Piece(exits[b], 2.0, 2.0, 1),
                ]
                self.route_of[a, ex] = len(routes)
                routes.append(Route(f"arm{a}_exit{ex}", pieces))
        return net, routes

    def _ego_start(self):
        ex = self.config["ego_exit"] or int(self._rng.integers(1, 4))
        if ex not in (1, 2, 3):
            raise ValueError(f"ego_exit must be 1, 2, 3 or None, got {ex!r}")
        self.ego_exit = ex
        return self.route_of[0, ex], float(self._rng.uniform(2.0, 8.0)), float(self._rng.uniform(6.0, 9.0))

    def _goal_s(self) -> float:
        r = self.routes[self.ego.route]
        return float(sum(p.lane.length for p in r.pieces[:4]) + 20.0)

    def _other_routes(self) -> list[int]:
        return [self.route_of[a, e] for a in (1, 2, 3) for e in (1, 2, 3)]

    def _ring_s(self, route: int, frac: float) -> float:
        p = self.routes[route].pieces
        return p[0].lane.length + p[1].lane.length + frac * p[2].lane.length

    def _spawn_initial_traffic(self) -> None:
        d = self.config["traffic_density"]
        others = self._other_routes()
        # cars already circulating
        for _ in range(int(round(4 * d))):
            r = others[int(self._rng.integers(len(others)))]
            self.spawn(r, self._ring_s(r, float(self._rng.uniform(0.0, 0.9))))
        # cars on the other entries
        for _ in range(int(round(2 * d))):
            r = others[int(self._rng.integers(len(others)))]
            self.spawn(r, float(self._rng.uniform(0.0, ENTRY_LEN - 5.0)))
        self.spawn_interacting(others, n=int(round(2 * d)), jitter=2.5)
        if self._rng.random() < 0.3 * d:  # a car ahead on the ego's entry
            self.spawn(self.ego.route, self.ego.s + float(self._rng.uniform(15.0, 30.0)))
        self._waves = 0

    def _on_ego_progress(self) -> None:
        trigger = (20.0, ENTRY_LEN + 5.0)
        if self._waves < len(trigger) and self.ego.s > trigger[self._waves]:
            self._waves += 1
            self.spawn_interacting(self._other_routes(), n=1 + int(self._rng.random() < 0.5), jitter=2.0)
