"""Route: one continuous road, drawn from the seed, that chains road blocks end to end.

Blocks are the three trained scenarios, with the scenario envs' own geometry (``_make_road`` of
``in_ramp.py``, ``intersection.py``, ``roundabout.py``) placed by a rigid transform, and two block
types no dataset contains: an S-curve (two opposite bends, oncoming traffic) and a T-junction (the
ego leaves a minor road into a two-way priority road). Straight connectors join them. The ego
follows one route through every block; each block's background routes, its triggered traffic
(spawned as the ego reaches the point where the scenario env would start its episode, plus the
scenario's waves) and its right-of-way rules are the scenario's; the junction rule of the
intersection (keep the box clear) applies inside the intersection and T-junction blocks only.

Observation, action, reward and termination are ``DrivingEnv``'s. Success is reaching the route's
end; ``info`` adds the block the ego is in (or approaching), the blocks passed and the route's
block sequence. ``goal_distance`` in the observation is, by default, the distance to the next
checkpoint (the scenario's own goal inside a trained block, a block's end otherwise, the route's end
last), so trained policies see the values they were trained on; ``goal_distance="route"`` gives the
distance to the route's end instead. Everything is documented in docs/environment.md.
"""

from __future__ import annotations

import copy
import types
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, LineType, PolyLaneFixedWidth
from highway_env.road.road import RoadNetwork

from kdp_lerobot import spec
from kdp_lerobot.env import in_ramp, intersection, roundabout
from kdp_lerobot.env.base import DrivingEnv
from kdp_lerobot.env.geometry import DS, Conflict, Piece, Route, find_conflicts, straight, wrap_to_pi
from kdp_lerobot.env.traffic import (CAR_LENGTH, CLEAR_MARGIN, NO_TICKET, Car, RouteTable, Traffic, conflict_views,
                                     idm_acceleration)

C, S, N = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
CC = LineType.CONTINUOUS

#: The task string of every route (``task_description``/``task``; the dataset has no route episodes).
ROUTE_TASK = "drive the route through every road block to its end"
SCENARIO = "Route"
TRAINED_BLOCKS = ("InRamp", "Intersection", "Roundabout")
NEW_BLOCKS = ("SCurve", "TJunction")
BLOCK_TYPES = TRAINED_BLOCKS + NEW_BLOCKS
BOX_BLOCKS = ("Intersection", "TJunction")  # junction rule: wait before the junction, not inside
LANE_W = 4.0
T_STEM, T_ARM = 60.0, 70.0  # T-junction: minor-road length before the mouth, main-road length each side
T_MOUTH = 12.0  # half width of its mouth: turn radii 10 m (right) and 14 m (left), as the intersection's
FOOTPRINT_MARGIN = 8.0  # m around a block's lanes that no other block may enter
MAX_HEADING = np.pi / 2 + 0.1  # the route never heads back against its start direction
#: s a background car may stand still inside a junction before it is towed. Two cars that have both
#: entered a junction can block each other's path for good (each inside the other's car-following
#: corridor); a scenario episode is usually over before that matters, a route's ego would wait behind
#: them until the time limit.
GRIDLOCK_TOW_TIME = 10.0


def block_type(text: str) -> str:
    """Canonical block type for any case/separator spelling (``t_junction`` -> ``TJunction``)."""
    key = "".join(ch for ch in str(text).lower() if ch.isalnum())
    for b in BLOCK_TYPES:
        if b.lower() == key:
            return b
    raise ValueError(f"unknown block type {text!r}; choose from {', '.join(BLOCK_TYPES)}")


# ------------------------------------------------------------------------------- placing blocks
@dataclass(frozen=True)
class Frame:
    """A rigid transform: rotate by ``rot`` then translate by ``origin`` (block frame -> world)."""

    rot: float
    origin: tuple[float, float]

    @classmethod
    def placing(cls, local_p, local_h: float, world_p, world_h: float) -> "Frame":
        rot = float(world_h - local_h)
        c, s = np.cos(rot), np.sin(rot)
        lp = np.asarray(local_p, float)
        o = np.asarray(world_p, float) - np.array([c * lp[0] - s * lp[1], s * lp[0] + c * lp[1]])
        return cls(rot, (float(o[0]), float(o[1])))

    def apply(self, p) -> np.ndarray:
        c, s = np.cos(self.rot), np.sin(self.rot)
        p = np.asarray(p, float)
        return np.array([c * p[0] - s * p[1] + self.origin[0], s * p[0] + c * p[1] + self.origin[1]])

    def inverse(self, p) -> np.ndarray:
        c, s = np.cos(self.rot), np.sin(self.rot)
        q = np.asarray(p, float) - np.asarray(self.origin)
        return np.array([c * q[0] + s * q[1], -s * q[0] + c * q[1]])


class PlacedLane(AbstractLane):
    """A highway-env lane moved by a :class:`Frame`. Positions come from a table of the original
    lane sampled every 0.25 m (built once per lane), which is exact for straight lanes and follows
    highway-env's piecewise-linear curves to a millimetre, and is what makes a new road per episode
    cheap."""

    STEP = 0.25

    def __init__(self, lane: AbstractLane, frame: Frame):
        self.lane, self.frame = lane, frame
        self.length = lane.length
        self.line_types = lane.line_types
        self.width = lane.width_at(0.0)
        self.forbidden = getattr(lane, "forbidden", False)
        self.speed_limit = getattr(lane, "speed_limit", 20)
        self.priority = getattr(lane, "priority", 0)
        table = getattr(lane, "_kdp_table", None)
        if table is None:
            s = np.append(np.arange(0.0, lane.length, self.STEP), lane.length)
            xy = np.array([lane.position(si, 0.0) for si in s])
            h = np.unwrap([lane.heading_at(si) for si in s])
            table = lane._kdp_table = (s, xy[:, 0], xy[:, 1], h)
        self._table = table

    def position(self, longitudinal: float, lateral: float) -> np.ndarray:
        s, x, y, h = self._table
        yaw = float(np.interp(longitudinal, s, h))
        p = np.array([np.interp(longitudinal, s, x), np.interp(longitudinal, s, y)])
        return self.frame.apply(p + lateral * np.array([-np.sin(yaw), np.cos(yaw)]))

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        return self.lane.local_coordinates(self.frame.inverse(position))

    def heading_at(self, longitudinal: float) -> float:
        s, _, _, h = self._table
        return float(np.interp(longitudinal, s, h) + self.frame.rot)

    def width_at(self, longitudinal: float) -> float:
        return self.lane.width_at(longitudinal)

    def to_config(self) -> dict:
        return {"class_name": type(self).__name__, "config": {"lane": self.lane.to_config(), "frame": self.frame}}


def _placed_route(route: Route, frame: Frame, name: str) -> Route:
    """``route`` moved by ``frame``, without sampling its lanes again."""
    out = copy.copy(route)
    out.name = name
    out.pieces = _placed(route.pieces, frame)
    c, s = np.cos(frame.rot), np.sin(frame.rot)
    p = route.points
    out.points = np.stack([c * p[:, 0] - s * p[:, 1] + frame.origin[0], s * p[:, 0] + c * p[:, 1] + frame.origin[1]], axis=1)
    out.headings = np.asarray(wrap_to_pi(route.headings + frame.rot), dtype=float)
    for attr in ("left_edge", "right_edge", "lane_width", "priority"):
        setattr(out, attr, getattr(route, attr).copy())
    return out


def _placed(pieces: list[Piece], frame: Frame) -> list[Piece]:
    return [Piece(PlacedLane(p.lane, frame), p.left_edge, p.right_edge, p.priority) for p in pieces]


@dataclass
class BlockSpec:
    """A block in its own frame: what the ego drives, the background routes, when traffic starts."""

    kind: str
    variant: object
    lanes: list[tuple[str, str, AbstractLane]]  # drawn by the viewer
    ego: list[Piece]  # the ego's path through the block, entry to exit
    traffic: list[Route]  # background routes
    checkpoint: float  # arc length on the ego's path of the block's goal (the scenario's own goal)
    spawn_s: float  # arc length on the ego's path where the block's traffic starts
    waves: tuple[float, ...] = ()  # arc lengths of the later spawn waves
    #: routes that only shape the rules (the scenario's other routes from the ego's own arm, which
    #: set where the junction starts for everyone): nobody is spawned there
    idle: list[Route] = field(default_factory=list)
    _conflicts: list | None = field(default=None, repr=False)

    def conflicts(self) -> list[Conflict]:
        """The conflicts between the block's background routes (a rigid move keeps them), found once."""
        if self._conflicts is None:
            self._conflicts = find_conflicts(self.traffic + self.idle)
        return self._conflicts

    @property
    def length(self) -> float:
        return float(sum(p.lane.length for p in self.ego))

    def entry(self) -> tuple[np.ndarray, float]:
        lane = self.ego[0].lane
        return lane.position(0.0, 0.0), float(lane.heading_at(0.0))

    def exit(self) -> tuple[np.ndarray, float]:
        lane = self.ego[-1].lane
        return lane.position(lane.length, 0.0), float(lane.heading_at(lane.length))

    def footprint(self) -> np.ndarray:
        """Corners (4, 2) of the axis-aligned box around every lane, plus the margin."""
        pts = np.array([lane.position(f * lane.length, 0.0) for _, _, lane in self.lanes
                        for f in np.linspace(0.0, 1.0, 9)])
        lo, hi = pts.min(axis=0) - FOOTPRINT_MARGIN, pts.max(axis=0) + FOOTPRINT_MARGIN
        return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])


def _network_lanes(net: RoadNetwork) -> list[tuple[str, str, AbstractLane]]:
    return [(a, b, lane) for a, tos in net.graph.items() for b, lanes in tos.items() for lane in lanes]


def _in_ramp_block(rng, variant) -> BlockSpec:
    env = in_ramp.InRampEnv
    net, routes = env._make_road(types.SimpleNamespace())
    # 80 m of ramp before the scenario's, so the main road does not reach behind the block's entry
    lead = straight([in_ramp.MAIN_START, in_ramp.RAMP_Y], [in_ramp.RAMP_START, in_ramp.RAMP_Y], (C, C))
    ego = [Piece(lead, 2.0, 2.0, 0), *routes[env.RAMP].pieces]
    lead_len = lead.length
    ramp = routes[env.RAMP]
    goal = lead_len + float(np.flatnonzero(ramp.points[:, 0] >= in_ramp.GOAL_X)[0] * DS)
    trigger = lead_len + (in_ramp.BEND_START + 10.0 - in_ramp.RAMP_START)  # where the scenario's wave fires
    return BlockSpec("InRamp", variant, [*_network_lanes(net), ("lead", "lead_end", lead)], ego,
                     [routes[env.RIGHT], routes[env.LEFT]],
                     checkpoint=goal, spawn_s=lead_len + 5.0, waves=(trigger,))


def _intersection_block(rng, move) -> BlockSpec:
    holder = types.SimpleNamespace()
    net, routes = intersection.IntersectionEnv._make_road(holder)
    ego = routes[holder.route_of[0, move]]
    others = [routes[holder.route_of[a, m]] for a in (1, 2, 3) for m in intersection.MOVES]
    idle = [routes[holder.route_of[0, m]] for m in intersection.MOVES if m != move]
    arm = intersection.ARM
    return BlockSpec("Intersection", move, _network_lanes(net), list(ego.pieces), others,
                     checkpoint=arm + ego.pieces[1].lane.length + 20.0, spawn_s=arm - 50.0, waves=(arm - 30.0, arm - 10.0),
                     idle=idle)


def _roundabout_block(rng, ex) -> BlockSpec:
    holder = types.SimpleNamespace()
    net, routes = roundabout.RoundaboutEnv._make_road(holder)
    ego = routes[holder.route_of[0, ex]]
    others = [routes[holder.route_of[a, e]] for a in (1, 2, 3) for e in (1, 2, 3)]
    idle = [routes[holder.route_of[0, e]] for e in (1, 2, 3) if e != ex]
    goal = float(sum(p.lane.length for p in ego.pieces[:4]) + 20.0)
    return BlockSpec("Roundabout", ex, _network_lanes(net), list(ego.pieces), others,
                     checkpoint=goal, spawn_s=5.0, waves=(20.0, roundabout.ENTRY_LEN + 5.0), idle=idle)


def _arc_points(start, heading: float, radius: float, angle: float, sign: float, step: float = 1.0):
    """Points of a circular bend from ``start`` (heading ``heading``), turning ``angle`` rad to the
    left (``sign`` +1) or right (-1)."""
    start = np.asarray(start, float)
    centre = start + sign * radius * np.array([-np.sin(heading), np.cos(heading)])
    phi0 = heading - sign * np.pi / 2
    n = max(int(angle * radius / step), 2) + 1
    phi = phi0 + sign * np.linspace(0.0, angle, n)
    return centre + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)


def _s_curve_block(rng, side) -> BlockSpec:
    """Two opposite bends (radius 30-50 m, 40-70 deg each) between 20 m straights; a two-way road
    whose oncoming lane carries traffic the ego only sees."""
    sign = 1.0 if side == "left" else -1.0
    radius, angle = float(rng.uniform(30.0, 50.0)), float(np.deg2rad(rng.uniform(40.0, 70.0)))
    a = straight([0.0, 0.0], [20.0, 0.0], (C, S))
    b1 = _arc_points([20.0, 0.0], 0.0, radius, angle, sign)
    b1_lane = PolyLaneFixedWidth([tuple(p) for p in b1], line_types=(CC, S))
    b2 = _arc_points(b1[-1], sign * angle, radius, angle, -sign)
    b2_lane = PolyLaneFixedWidth([tuple(p) for p in b2], line_types=(CC, S))
    end = b2[-1]
    z = straight(end, end + np.array([20.0, 0.0]), (C, S))
    ego = [Piece(a, 2.0, 2.0, 0), Piece(b1_lane, 2.0, 2.0, 0), Piece(b2_lane, 2.0, 2.0, 0), Piece(z, 2.0, 2.0, 0)]
    path = Route("s_curve", ego).points[::2]
    d = np.gradient(path, axis=0)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1, keepdims=True)
    oncoming = PolyLaneFixedWidth([tuple(p) for p in (path + LANE_W * normal)[::-1]], line_types=(CC, S))
    lanes = [("s0", "s1", a), ("s1", "s2", b1_lane), ("s2", "s3", b2_lane), ("s3", "s4", z), ("o0", "o1", oncoming)]
    return BlockSpec("SCurve", side, lanes, ego, [Route("oncoming", [Piece(oncoming, 2.0, 2.0, 0)])],
                     checkpoint=float(sum(p.lane.length for p in ego)), spawn_s=0.0)


def _t_junction_block(rng, turn) -> BlockSpec:
    """The ego leaves a two-way minor road (from the south) for a two-way priority road, turning
    left or right; main-road cars (through, or turning into the minor road) have the right of way."""
    m = T_MOUTH
    x_end = m + T_ARM
    y_in = -m - T_STEM
    stem_in = straight([2.0, y_in], [2.0, -m], (C, S))
    stem_out = straight([-2.0, -m], [-2.0, y_in], (C, S))
    east = [straight([-x_end, -2.0], [-m, -2.0], (C, S)), straight([-m, -2.0], [m, -2.0], (N, S)),
            straight([m, -2.0], [x_end, -2.0], (C, S))]
    west = straight([x_end, 2.0], [-x_end, 2.0], (C, S))

    def arc(center, r, p0, p1):
        phi = np.linspace(p0, p1, max(int(abs(p1 - p0) * r), 2) + 1)
        return PolyLaneFixedWidth([tuple(np.asarray(center) + r * np.array([np.cos(f), np.sin(f)])) for f in phi])

    right_turn = arc([m, -m], m - 2.0, np.pi, np.pi / 2)  # (2, -m) -> (m, -2)
    left_turn = arc([-m, -m], m + 2.0, 0.0, np.pi / 2)  # (2, -m) -> (-m, 2)
    east_into_stem = arc([-m, -m], m - 2.0, np.pi / 2, 0.0)  # (-m, -2) -> (-2, -m)
    west_into_stem = arc([m, -m], m + 2.0, np.pi / 2, np.pi)  # (m, 2) -> (-2, -m)
    lanes = [("si", "mouth", stem_in), ("mouth", "so", stem_out), ("w", "e0", east[0]), ("e0", "e1", east[1]),
             ("e1", "e", east[2]), ("e", "w", west)]
    if turn == "right":
        ego = [Piece(stem_in, 2.0, 2.0, 0), Piece(right_turn, 6.0, 6.0, 0),
               Piece(straight([m, -2.0], [x_end, -2.0]), 2.0, 2.0, 1)]
    else:
        ego = [Piece(stem_in, 2.0, 2.0, 0), Piece(left_turn, 6.0, 6.0, 0),
               Piece(straight([-m, 2.0], [-x_end, 2.0]), 2.0, 2.0, 1)]
    traffic = [Route(*r) for r in [
        ("east", [Piece(straight([-x_end, -2.0], [x_end, -2.0]), 2.0, 2.0, 1)]),
        ("west", [Piece(west, 2.0, 2.0, 1)]),
        ("east_right", [Piece(straight([-x_end, -2.0], [-m, -2.0]), 2.0, 2.0, 1), Piece(east_into_stem, 6.0, 6.0, 1),
                        Piece(stem_out, 2.0, 2.0, 1)]),
        ("west_left", [Piece(straight([x_end, 2.0], [m, 2.0]), 2.0, 2.0, 1), Piece(west_into_stem, 6.0, 6.0, 1),
                       Piece(stem_out, 2.0, 2.0, 1)]),
    ]]
    return BlockSpec("TJunction", turn, lanes, ego, traffic, checkpoint=float(sum(p.lane.length for p in ego[:2]) + 20.0),
                     spawn_s=10.0, waves=(T_STEM - 30.0, T_STEM - 10.0))


BUILDERS = {"InRamp": _in_ramp_block, "Intersection": _intersection_block, "Roundabout": _roundabout_block,
            "SCurve": _s_curve_block, "TJunction": _t_junction_block}
VARIANTS = {"InRamp": (None,), "Intersection": intersection.MOVES, "Roundabout": (1, 2, 3),
            "SCurve": ("left", "right"), "TJunction": ("left", "right")}
_SPECS: dict[tuple[str, object], BlockSpec] = {}


def block_spec(kind: str, variant, rng: np.random.Generator) -> BlockSpec:
    """A block in its own frame; the fixed ones (all but the S-curve, whose bends are drawn) are
    built once per process and shared (nothing changes a spec)."""
    if kind == "SCurve":
        return BUILDERS[kind](rng, variant)
    key = (kind, variant)
    if key not in _SPECS:
        _SPECS[key] = BUILDERS[kind](rng, variant)
    return _SPECS[key]


def route_conflicts(routes: list[Route], blocks: list["Block"], specs: list[BlockSpec]) -> list[Conflict]:
    """``find_conflicts(routes)`` for a route of blocks, computed per block: blocks do not overlap,
    so the ego's route (route 0) meets a block's routes only between the block's entry and exit,
    and routes of different blocks never meet. The list is in ``find_conflicts``' order."""
    ego = routes[0]
    ego_part, within = [], []
    for b, bs in zip(blocks, specs):
        i0 = 2 * int(max(b.s_start - 10.0, 0.0) / (2 * DS))  # even: find_conflicts reads every 2nd sample
        i1 = min(int((b.s_end + 10.0) / DS) + 1, len(ego.points))
        part = types.SimpleNamespace(points=ego.points[i0:i1])
        for r in b.routes + b.idle:
            for c in find_conflicts([part, routes[r]]):
                ego_part.append(Conflict(0, r, c.s_a + i0 * DS, c.s_b, c.kind, c.end_a + i0 * DS, c.end_b))
        ids = b.routes + b.idle
        within += [Conflict(ids[c.a], ids[c.b], c.s_a, c.s_b, c.kind, c.end_a, c.end_b) for c in bs.conflicts()]
    ego_part.sort(key=lambda c: c.b)
    return ego_part + sorted(within, key=lambda c: (c.a, c.b))


@dataclass
class Block:
    """A placed block: its kind, where it lies on the ego's route, its background route indices."""

    index: int
    kind: str
    variant: object
    s_start: float  # ego route arc length at the block's entry
    s_end: float  # ... at its exit
    checkpoint: float  # ... at its goal
    spawn_s: float
    waves: tuple[float, ...]
    routes: list[int] = field(default_factory=list)  # the background routes cars are spawned on
    idle: list[int] = field(default_factory=list)  # routes nobody is spawned on (BlockSpec.idle)
    spawned: bool = False
    n_waves: int = 0


class RouteTraffic(Traffic):
    """:class:`Traffic` on a route of blocks: the junction rule (``keep_box_clear``) holds only in
    junction blocks, and "inside the junction" means inside the block's own junction."""

    def __init__(self, routes: list[Route], conflicts: list[Conflict], box_of, block_of_conflict):
        # Traffic.__init__ with the conflicts given (found per block, see route_conflicts)
        self.routes = routes
        self.table = RouteTable(routes)
        self.conflicts = conflicts
        self.views = conflict_views(routes, conflicts)
        self.keep_box_clear = False
        self._box_of = box_of  # (route, s) -> bool
        self.version = 0
        self.reset(None)
        self._spans: list[list[tuple[float, float]]] = []
        for r, views in enumerate(self.views):
            groups: dict[int, list] = {}
            for cv in views:
                groups.setdefault(block_of_conflict(r, cv.s_self), []).append(cv)
            self._spans.append([(min(cv.s_self for cv in g), max(cv.end_self for cv in g)) for g in groups.values()])

    def in_junction(self, route: int, s: float) -> bool:
        return any(first - 1.0 < s + CAR_LENGTH / 2 and s - CAR_LENGTH / 2 < last + CLEAR_MARGIN
                   for first, last in self._spans[route])

    def yield_distance(self, route: int, s: float, *args, **kwargs) -> float:
        self.keep_box_clear = self._box_of(route, s)
        return super().yield_distance(route, s, *args, **kwargs)


class RouteEnv(DrivingEnv):
    """``kdp_lerobot/Route-v0``: a continuous route of blocks drawn from the seed (see the module)."""

    scenario = SCENARIO
    EGO = 0  # the ego's route is always route 0

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({
            "n_blocks": 5,  # blocks per route (ignored when "blocks" is given)
            "block_types": list(BLOCK_TYPES),  # the mix drawn from: each type once per round, shuffled
            "blocks": None,  # an explicit block sequence, e.g. ["SCurve", "InRamp"]; None: drawn
            "connector_length": 40.0,  # m of straight road before, between and after the blocks
            "goal_distance": "checkpoint",  # observation's goal_distance: "checkpoint" or "route"
            "screen_width": 600, "screen_height": 600, "scaling": 3.0,
        })
        return cfg

    @property
    def task_description(self) -> str:
        return ROUTE_TASK

    # ----------------------------------------------------------------------------- the road
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if hasattr(self, "network"):
            del self.network  # a new road for every episode, drawn from the episode's generator
        return super().reset(seed=seed, options=options)

    def _sequence(self) -> list[str]:
        cfg = self.config
        if cfg["blocks"]:
            return [block_type(b) for b in cfg["blocks"]]
        kinds = list(dict.fromkeys(block_type(b) for b in cfg["block_types"]))
        n = int(cfg["n_blocks"])
        if not kinds or n < 1:
            raise ValueError(f"a route needs n_blocks >= 1 and at least one block type, got {n} and {kinds}")
        seq: list[str] = []
        while len(seq) < n:
            seq += [kinds[i] for i in self._rng.permutation(len(kinds))]
        return seq[:n]

    def _make_road(self):
        lc = float(self.config["connector_length"])
        if self.config["goal_distance"] not in ("checkpoint", "route"):
            raise ValueError(f"goal_distance must be 'checkpoint' or 'route', got {self.config['goal_distance']!r}")
        if lc < 25.0:
            raise ValueError(f"connector_length must be >= 25 m (the goal lies 20 m into the last one), got {lc}")
        seq = self._sequence()
        for _ in range(50):  # a new draw of the variants until the blocks fit without overlapping
            placed = self._place(seq, lc)
            if placed is not None:
                break
        else:
            raise RuntimeError(f"could not lay out the route {seq} without overlapping blocks")
        return self._assemble(*placed, lc)

    def _place(self, seq, lc):
        pos, heading = np.zeros(2), 0.0
        boxes: list[np.ndarray] = []
        out = []
        for kind in seq:
            start = pos + lc * np.array([np.cos(heading), np.sin(heading)])
            options = list(VARIANTS[kind])
            for i in self._rng.permutation(len(options)):
                spec_ = block_spec(kind, options[i], self._rng)
                p_in, h_in = spec_.entry()
                frame = Frame.placing(p_in, h_in, start, heading)
                p_out, h_out = spec_.exit()
                new_heading = float(wrap_to_pi(heading + h_out - h_in))
                if abs(new_heading) > MAX_HEADING:
                    continue
                corners = np.array([frame.apply(c) for c in spec_.footprint()])
                lo, hi = corners.min(axis=0), corners.max(axis=0)
                if any(np.all(lo < b_hi) and np.all(b_lo < hi) for b_lo, b_hi in boxes):
                    continue
                boxes.append((lo, hi))
                out.append((spec_, frame))
                pos, heading = frame.apply(p_out), new_heading
                break
            else:
                return None
        return out, pos, heading

    def _assemble(self, placed, end_pos, end_heading, lc):
        net = RoadNetwork()
        ego_pieces: list[Piece] = []
        traffic: list[Route] = []
        self.blocks: list[Block] = []
        s = 0.0
        pos = np.zeros(2)
        heading = 0.0

        def connector(p, h, name):
            lane = straight(p, p + lc * np.array([np.cos(h), np.sin(h)]), (C, C))
            net.add_lane(name, name + "_end", lane)
            ego_pieces.append(Piece(lane, 2.0, 2.0, 0))
            return lane.length

        for k, (bs, frame) in enumerate(placed):
            s += connector(pos, heading, f"c{k}")
            for a, b, lane in bs.lanes:
                net.add_lane(f"b{k}:{a}", f"b{k}:{b}", PlacedLane(lane, frame))
            ego_pieces += _placed(bs.ego, frame)
            blk = Block(k, bs.kind, bs.variant, s, s + bs.length, s + bs.checkpoint, s + bs.spawn_s,
                        tuple(s + w for w in bs.waves))
            for group, rs in ((blk.routes, bs.traffic), (blk.idle, bs.idle)):
                for r in rs:
                    group.append(1 + len(traffic))
                    traffic.append(_placed_route(r, frame, f"b{k}:{r.name}"))
            self.blocks.append(blk)
            s += bs.length
            p_out, h_out = bs.exit()
            pos, heading = frame.apply(p_out), frame.rot + h_out
        connector(pos, heading, f"c{len(placed)}")
        self._route_goal = s + 20.0
        ego_route = Route("route", ego_pieces)
        routes = [ego_route, *traffic]
        self._specs = [bs for bs, _ in placed]
        self._block_of_route = {r: b.index for b in self.blocks for r in b.routes + b.idle}
        self._checkpoints = np.array([*(b.checkpoint for b in self.blocks), self._route_goal])
        return net, routes

    def _block_at(self, route: int, s: float) -> int:
        """The block a point of a route belongs to (on the ego's route: the block it is in or
        approaching, the last one past its exit)."""
        if route != self.EGO:
            return self._block_of_route[route]
        for b in self.blocks:
            if s < b.s_end:
                return b.index
        return len(self.blocks) - 1

    def _make_traffic(self, routes):
        def box_of(route, s):
            return self.blocks[self._block_at(route, s)].kind in BOX_BLOCKS

        return RouteTraffic(routes, route_conflicts(routes, self.blocks, self._specs), box_of, self._block_at)

    # ----------------------------------------------------------------------------- episode
    def _ego_start(self):
        return self.EGO, float(self._rng.uniform(2.0, 8.0)), float(self._rng.uniform(6.0, 9.0))

    def _goal_s(self) -> float:
        return self._route_goal

    def _spawn_initial_traffic(self) -> None:
        for b in self.blocks:
            b.spawned, b.n_waves = False, 0
        self._ticket_block: dict[int, int] = {}  # agent (car uid, -1 for the ego) -> block of its ticket
        self._standing: dict[int, float] = {}  # car uid -> s it has stood still inside a junction
        self.towed_gridlocked = 0
        self._on_ego_progress()

    def _on_ego_progress(self) -> None:
        e = self.ego
        # spawn each block's traffic where the scenario env would start, then its waves
        for b in self.blocks:
            if not b.spawned and e.s >= b.spawn_s:
                b.spawned = True
                getattr(self, f"_spawn_{b.kind}")(b)
            while b.spawned and b.n_waves < len(b.waves) and e.s > b.waves[b.n_waves]:
                b.n_waves += 1
                getattr(self, f"_wave_{b.kind}")(b)
        # first come, first served is per block: an agent on the route draws a new ticket in every block
        t = self.traffic
        for uid, s, holder in [(-1, e.s, None), *((c.uid, c.s, c) for c in self.cars if c.route == self.EGO)]:
            k = self._block_at(self.EGO, s)
            if self._ticket_block.get(uid, k) != k:
                if holder is None:
                    t.ego_ticket = NO_TICKET
                else:
                    holder.ticket = NO_TICKET
            self._ticket_block[uid] = k
        # cars left behind in blocks the ego has passed are taken off the road, and so are cars
        # that have stood still inside a junction for GRIDLOCK_TOW_TIME
        dt = 1.0 / self.config["policy_frequency"]
        standing = {}
        for c in self.cars:
            if c.v < 0.1 and c.crashed_at is None and t.in_junction(c.route, c.s):
                standing[c.uid] = self._standing.get(c.uid, 0.0) + dt
        self._standing = standing
        current = self._block_at(self.EGO, e.s)
        keep = [c for c in self.cars
                if not (c.route == self.EGO and c.s < e.s - 100.0)
                and not (c.route != self.EGO and self._block_of_route[c.route] < current
                         and np.hypot(*(c.pos - e.pos)) > 80.0)
                and standing.get(c.uid, 0.0) < GRIDLOCK_TOW_TIME]
        self.towed_gridlocked += sum(standing.get(c.uid, 0.0) >= GRIDLOCK_TOW_TIME for c in self.cars)
        if len(keep) != len(self.cars):
            t.cars[:] = keep
            t.version += 1

    # Spawning per block type: the scenario envs' rules, on the block's routes -----------------
    def _ahead_on_route(self, p: float, lo: float, hi: float) -> None:
        if self._rng.random() < p:
            self.spawn(self.EGO, self.ego.s + float(self._rng.uniform(lo, hi)))

    def _spawn_InRamp(self, b: Block) -> None:
        d = self.config["traffic_density"]
        right, left = b.routes
        for route in (right, left):
            x = in_ramp.MAIN_START + float(self._rng.uniform(0, 20))
            while x < 110.0:
                if self._rng.random() < 0.75 * d:
                    self.spawn(route, x - in_ramp.MAIN_START)
                x += float(self._rng.uniform(22.0, 45.0))
        self.spawn_interacting([right], n=int(round(2 * d)), jitter=2.5)
        self._ahead_on_route(0.3 * d, 20.0, 35.0)

    def _wave_InRamp(self, b: Block) -> None:
        self.spawn_interacting([b.routes[0]], n=1 + int(self._rng.random() < 0.5), jitter=1.5)

    def _spawn_Intersection(self, b: Block) -> None:
        d = self.config["traffic_density"]
        self.spawn_interacting(b.routes, n=int(round(3 * d)), jitter=3.0, v0_range=(7.0, 11.0))
        for _ in range(int(round(4 * d))):
            self.spawn(b.routes[int(self._rng.integers(len(b.routes)))], float(self._rng.uniform(0.0, intersection.ARM - 10.0)))
        self._ahead_on_route(0.4 * d, 15.0, 30.0)

    def _wave_Intersection(self, b: Block) -> None:
        self.spawn_interacting(b.routes, n=1 + int(self._rng.random() < 0.5), jitter=2.0, v0_range=(7.0, 11.0))

    def _spawn_Roundabout(self, b: Block) -> None:
        d = self.config["traffic_density"]
        rs = b.routes
        for _ in range(int(round(4 * d))):
            r = rs[int(self._rng.integers(len(rs)))]
            p = self.routes[r].pieces
            self.spawn(r, p[0].lane.length + p[1].lane.length + float(self._rng.uniform(0.0, 0.9)) * p[2].lane.length)
        for _ in range(int(round(2 * d))):
            self.spawn(rs[int(self._rng.integers(len(rs)))], float(self._rng.uniform(0.0, roundabout.ENTRY_LEN - 5.0)))
        self.spawn_interacting(rs, n=int(round(2 * d)), jitter=2.5)
        self._ahead_on_route(0.3 * d, 15.0, 30.0)

    def _wave_Roundabout(self, b: Block) -> None:
        self.spawn_interacting(b.routes, n=1 + int(self._rng.random() < 0.5), jitter=2.0)

    def _spawn_SCurve(self, b: Block) -> None:
        d = self.config["traffic_density"]
        (oncoming,) = b.routes
        length = self.routes[oncoming].length
        for _ in range(int(round(3 * d))):
            self.spawn(oncoming, float(self._rng.uniform(0.0, length - 10.0)))
        self._ahead_on_route(0.5 * d, 20.0, 40.0)

    def _spawn_TJunction(self, b: Block) -> None:
        d = self.config["traffic_density"]
        self.spawn_interacting(b.routes, n=int(round(2 * d)), jitter=2.5)
        for _ in range(int(round(2 * d))):
            self.spawn(b.routes[int(self._rng.integers(len(b.routes)))], float(self._rng.uniform(0.0, T_ARM - 10.0)))
        self._ahead_on_route(0.3 * d, 15.0, 30.0)

    def _wave_TJunction(self, b: Block) -> None:
        self.spawn_interacting(b.routes, n=1 + int(self._rng.random() < 0.5), jitter=2.0)

    def _mobil(self, car: Car) -> None:
        """MOBIL between the two main-road lanes of an In Ramp block (the scenario's rule, in arc
        lengths along the lanes, which run side by side with the same arc length)."""
        if car.route == self.EGO or car.lat != 0.0:
            return
        b = self.blocks[self._block_of_route[car.route]]
        if b.kind != "InRamp":
            return
        right, left = b.routes
        main_len = in_ramp.MAIN_END - in_ramp.MAIN_START
        if not (20.0 < car.s < main_len - 40.0):
            return
        target = left if car.route == right else right
        tr = self.routes[target]
        tp, th = tr.position(car.s), tr.heading(car.s)
        fwd, nrm = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
        for pos in [*(c.pos for c in self.cars if c is not car), self.ego.pos]:
            rel = pos - tp
            if abs(rel @ nrm) < 3.5 and abs(rel @ fwd) < CAR_LENGTH + 6.0:
                return
        p = car.params
        e = self.ego

        def lane_acc(route, s, v):
            ahead = [(c.s - s, c.v) for c in self.cars if c.route == route and c is not car and c.s > s]
            if route == right and e.route == self.EGO:
                s_e, lat_e = self.routes[route].project(e.pos, s, back=0.0, ahead=60.0)
                if abs(lat_e) < 2.0 and s_e > s:
                    ahead.append((s_e - s, e.speed))
            if not ahead:
                return float(idm_acceleration(v, np.inf, 0.0, p))
            gap, vl = min(ahead)
            return float(idm_acceleration(v, gap - CAR_LENGTH, vl, p))

        a_now, a_new = lane_acc(car.route, car.s, car.v), lane_acc(target, car.s, car.v)
        behind = [c for c in self.cars if c.route == target and c is not car and c.s < car.s]
        follower_loss = 0.0
        if behind:
            f = max(behind, key=lambda c: c.s)
            a_f_new = float(idm_acceleration(f.v, car.s - f.s - CAR_LENGTH, car.v, f.params))
            if a_f_new < -3.0:
                return
            follower_loss = min(0.0, a_f_new)
        incentive = a_new - a_now + p.politeness * follower_loss
        if car.route == left:
            incentive += 0.1  # keep right when it costs nothing
        else:  # courtesy: room for a car on the merging segment just ahead
            lo = in_ramp.MERGE_START - 20.0 - in_ramp.MAIN_START
            hi = in_ramp.TAPER_END - in_ramp.MAIN_START
            rr = self.routes[right]
            merging = [c.pos for c in self.cars if c.route == self.EGO] + [e.pos]
            for pos in merging:
                s_m, lat_m = rr.project(pos, car.s, back=5.0, ahead=35.0)
                if -12.0 < lat_m < -1.0 and lo < s_m < hi and -5.0 < s_m - car.s < 35.0:
                    incentive += 1.5 * p.politeness
                    break
        if incentive > 0.3:
            old = car.pos
            car.route = target
            car.lat = float((old - tp) @ nrm)

    # ----------------------------------------------------------------------------- observation, info
    def _next_checkpoint(self) -> float:
        ahead = self._checkpoints[self._checkpoints > self.ego.s]
        return float(ahead[0]) if ahead.size else self._route_goal

    def _observe(self):
        obs = super()._observe()
        if self.config["goal_distance"] == "checkpoint":
            k = spec.STATE_NAMES.index("goal_distance")
            obs["agent_pos"][k] = np.clip((self._next_checkpoint() - self.ego.s) / spec.GOAL_SCALE, 0.0, 1.0)
        return obs

    def blocks_passed(self) -> int:
        return int(sum(self.ego.s >= b.s_end for b in self.blocks))

    def _info(self, obs, action=None) -> dict:
        info = super()._info(obs, action)
        k = self._block_at(self.EGO, self.ego.s)
        info.update({
            "block_index": k,
            "block_type": self.blocks[k].kind,
            "blocks_passed": self.blocks_passed(),
            "n_blocks": len(self.blocks),
            "route_blocks": ",".join(b.kind for b in self.blocks),
            "route_length": float(self._route_goal),
        })
        return info

    def route_summary(self, truncated: bool = False) -> dict:
        """The episode on this route so far, for metrics: the block sequence, how far the ego got and
        where it ended (``end_block``: the block it was in or approaching when the episode ended
        without success; ``outcome``: the termination, or ``time_limit`` when ``truncated``)."""
        info_outcome = self._outcome() or ("time_limit" if truncated else None)
        k = self._block_at(self.EGO, self.ego.s)
        return {
            "blocks": [b.kind for b in self.blocks],
            "variants": [b.variant for b in self.blocks],
            "reached": int(sum(self.ego.s >= b.s_start for b in self.blocks)),
            "blocks_passed": self.blocks_passed(),
            "route_completion": float(np.clip(self.ego.s / self.goal_s, 0.0, 1.0)),
            "route_length": float(self._route_goal),
            "outcome": info_outcome,
            "end_block": None if info_outcome in (None, "success") else k,
            "towed_gridlocked": self.towed_gridlocked,  # background cars towed out of a gridlock
        }


def route_metrics(summaries: list[dict]) -> dict:
    """Per route (mean route completion, mean blocks passed) and per block type (blocks reached,
    passed, and the episodes that ended there by a crash, off the road or at the time limit) over
    episodes' :meth:`RouteEnv.route_summary`."""
    per_type: dict[str, dict[str, int]] = {}
    for r in summaries:
        for i, kind in enumerate(r["blocks"]):
            m = per_type.setdefault(kind, {"blocks": 0, "reached": 0, "passed": 0, "crash": 0, "out_of_road": 0,
                                           "time_limit": 0})
            m["blocks"] += 1
            m["reached"] += int(i < r["reached"] or r["end_block"] == i)
            m["passed"] += int(i < r["blocks_passed"])
            if r["end_block"] == i:
                m[r["outcome"]] += 1
    for m in per_type.values():
        m["pass_rate"] = m["passed"] / m["reached"] if m["reached"] else None
    return {
        "episodes": len(summaries),
        "route_completion": float(np.mean([r["route_completion"] for r in summaries])),
        "blocks_passed": float(np.mean([r["blocks_passed"] for r in summaries])),
        "blocks_per_route": float(np.mean([len(r["blocks"]) for r in summaries])),
        "towed_gridlocked": int(sum(r.get("towed_gridlocked", 0) for r in summaries)),
        "block_types": {k: per_type[k] for k in BLOCK_TYPES if k in per_type},
    }


def route_metrics_markdown(metrics: dict, label: str | None = None) -> str:
    """The per-block-type table of :func:`route_metrics`, with the route's means above it."""
    lines = [f"{label + ': ' if label else ''}{metrics['episodes']} routes of {metrics['blocks_per_route']:.1f} blocks, "
             f"mean route completion {metrics['route_completion']:.3f}, mean blocks passed {metrics['blocks_passed']:.2f}, "
             f"background cars towed out of a gridlock {metrics.get('towed_gridlocked', 0)}",
             "", "| block type | in dataset | blocks | reached | passed | pass rate | crash | off road | time limit |",
             "|---|---|---|---|---|---|---|---|---|"]
    for kind, m in metrics["block_types"].items():
        rate = f"{m['pass_rate']:.3f}" if m["pass_rate"] is not None else "n/a"
        lines.append(f"| {kind} | {'yes' if kind in TRAINED_BLOCKS else 'no'} | {m['blocks']} | {m['reached']} | "
                     f"{m['passed']} | {rate} | {m['crash']} | {m['out_of_road']} | {m['time_limit']} |")
    return "\n".join(lines)
