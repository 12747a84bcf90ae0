"""Intersection: an unsignalized crossing of two six-lane roads (three lanes each way).

Four arms, each 80 m long up to the junction box (|x|, |y| < 20 m). Lane k of an arm (k = 0 next to
the centre line) turns left, goes straight or turns right for k = 0, 1, 2, into lane k of the exit
arm. The ego approaches from the south, 50 m before the box (the interaction zone), on a route drawn
at random; cars on the other arms are timed to meet it in the box. Nobody has priority: the first to
enter the approach zone goes first, and anyone already committed is let through.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType
from highway_env.road.road import RoadNetwork

from kdp_lerobot.env.base import DrivingEnv
from kdp_lerobot.env.geometry import Piece, Route, arc, rotate, straight

C, S, N = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
LANE_W = 4.0
N_LANES = 3
BOX = 20.0  # half size of the junction box, m
ARM = 80.0  # arm length, m
MOVES = ("left", "straight", "right")


class IntersectionEnv(DrivingEnv):
    scenario = "Intersection"
    KEEP_BOX_CLEAR = True

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({"screen_width": 600, "screen_height": 600, "scaling": 4.0, "render_center": [0.0, 0.0],
                    "ego_move": None})  # "left" | "straight" | "right" | None (random)
        return cfg

    def _make_road(self):
        net = RoadNetwork()
        inbound: dict[tuple[int, int], object] = {}
        outbound: dict[tuple[int, int], object] = {}
        for a in range(4):
            rot = a * np.pi / 2
            for k in range(N_LANES):
                x = 2.0 + LANE_W * k
                lt_in = (C if k == N_LANES - 1 else N, C if k == 0 else S)
                lane_in = straight(rotate([x, -BOX - ARM], rot), rotate([x, -BOX], rot), lt_in)
                lane_out = straight(rotate([-x, -BOX], rot), rotate([-x, -BOX - ARM], rot),
                                    (C if k == N_LANES - 1 else N, N if k == 0 else S))
                net.add_lane(f"in{a}", f"box{a}_{k}", lane_in)
                net.add_lane(f"box{a}_{k}o", f"out{a}", lane_out)
                inbound[a, k], outbound[a, k] = lane_in, lane_out
        routes = []
        self.route_of: dict[tuple[int, str], int] = {}
        for a in range(4):
            rot = a * np.pi / 2
            for k, move in enumerate(MOVES):
                x = 2.0 + LANE_W * k
                if move == "left":  # to the arm on the left, lane 0
                    conn = arc(rotate([-BOX, -BOX], rot) * 1.0, BOX + x, rot + 0.0, rot + np.pi / 2)
                    out = outbound[(a + 3) % 4, k]
                elif move == "straight":
                    conn = straight(rotate([x, -BOX], rot), rotate([x, BOX], rot))
                    out = outbound[(a + 2) % 4, k]
                else:  # right
                    conn = arc(rotate([BOX, -BOX], rot), BOX - x, rot + np.pi, rot + np.pi / 2)
                    out = outbound[(a + 1) % 4, k]
                left_in, right_in = x, LANE_W * N_LANES - x
                pieces = [Piece(inbound[a, k], left_in, right_in), Piece(conn, 6.0, 6.0), Piece(out, left_in, right_in)]
                self.route_of[a, move] = len(routes)
                routes.append(Route(f"arm{a}_{move}", pieces))
        return net, routes

    def _ego_start(self):
        move = self.config["ego_move"] or MOVES[int(self._rng.integers(3))]
        if move not in MOVES:
            raise ValueError(f"ego_move must be one of {MOVES} or None, got {move!r}")
        self.ego_move = move
        return self.route_of[0, move], ARM - 50.0 + float(self._rng.uniform(-3.0, 3.0)), float(self._rng.uniform(6.0, 9.0))

    def _goal_s(self) -> float:
        r = self.routes[self.ego.route] if self.ego else self.routes[self.route_of[0, self.ego_move]]
        return float(ARM + r.pieces[1].lane.length + 20.0)

    def _other_routes(self) -> list[int]:
        return [self.route_of[a, m] for a in (1, 2, 3) for m in MOVES]

    def _spawn_initial_traffic(self) -> None:
        d = self.config["traffic_density"]
        self.spawn_interacting(self._other_routes(), n=int(round(3 * d)), jitter=3.0, v0_range=(7.0, 11.0))
        # background flow on the other arms, not timed
        for _ in range(int(round(4 * d))):
            r = self._other_routes()[int(self._rng.integers(9))]
            self.spawn(r, float(self._rng.uniform(0.0, ARM - 10.0)))
        # sometimes a car ahead of the ego in its own lane, or beside it
        if self._rng.random() < 0.4 * d:
            self.spawn(self.ego.route, self.ego.s + float(self._rng.uniform(15.0, 30.0)))
        self._waves = 0

    def _on_ego_progress(self) -> None:
        # two more waves as the ego closes in on the box
        trigger = (ARM - 30.0, ARM - 10.0)
        if self._waves < len(trigger) and self.ego.s > trigger[self._waves]:
            self._waves += 1
            self.spawn_interacting(self._other_routes(), n=1 + int(self._rng.random() < 0.5), jitter=2.0,
                                   v0_range=(7.0, 11.0))
