"""A read-only, privileged view of the simulated scene: ``env.unwrapped.scene()``.

Privileged: it shows what the simulator knows (every car's pose, speed and route, the ego's route
and the traffic rules), where a policy sees only the observation. It is for the rule expert and for
failure analysis, and it is the only way they read the simulator, so the simulator's internals can
change without them noticing.

Read-only: the dataclasses are frozen and every array is non-writeable (writing raises
``ValueError``). Per-step state (the ego, the cars, the time) is copied when the view is taken; the
route geometry, fixed for the env's lifetime, is shown through non-writeable views of the route's
arrays. Nothing done to a view changes the simulation.

A view describes the moment it was taken. Its fields stay as they were; its queries that consult
the traffic rules (:meth:`SceneView.leader`, :meth:`SceneView.stop_distance`) raise once the env
has moved on (a step, a reset, a spawned car): take a fresh view after every step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kdp_lerobot.env.ego import Ego
from kdp_lerobot.env.geometry import Route
from kdp_lerobot.env.traffic import YIELD_GAP_TIME, Traffic


def _frozen(a: np.ndarray) -> np.ndarray:
    """A non-writeable view of ``a`` (no copy)."""
    v = a.view()
    v.flags.writeable = False
    return v


@dataclass(frozen=True)
class RouteView:
    """The geometry of one route: its centre line sampled every ``geometry.DS`` m (index = s / DS),
    the drivable width on each side and the followed lane's width, all indexed like ``points``."""

    name: str
    length: float  # m
    points: np.ndarray  # (n, 2) centre line
    headings: np.ndarray  # (n,) rad
    left_edge: np.ndarray  # (n,) m from the centre line to the drivable area's left boundary
    right_edge: np.ndarray  # (n,) m to the right boundary
    lane_width: np.ndarray  # (n,) m
    _route: Route = field(repr=False, compare=False)

    @classmethod
    def of(cls, route: Route) -> "RouteView":
        return cls(route.name, route.length, _frozen(route.points), _frozen(route.headings),
                   _frozen(route.left_edge), _frozen(route.right_edge), _frozen(route.lane_width), route)

    # the route's own lookups, which read and never write it
    def index(self, s: float) -> int:
        """Index of the sample at arc length ``s`` (clamped to the route)."""
        return self._route.index(s)

    def position(self, s: float, lateral: float = 0.0) -> np.ndarray:
        """Point at arc length ``s``, ``lateral`` m to the left of the centre line (a new array)."""
        return self._route.position(s, lateral)

    def heading(self, s: float) -> float:
        return self._route.heading(s)


@dataclass(frozen=True)
class EgoState:
    """The ego at the moment the view was taken."""

    pos: np.ndarray  # (2,) m
    heading: float  # rad
    speed: float  # m/s
    route: int  # index of the route it follows (``SceneView.route`` is that route)
    s: float  # arc length along the route, m
    lat: float  # signed offset from the route's centre line, left positive, m
    steering: float  # rad
    acceleration: float  # m/s^2, achieved over the last substep
    yaw_rate: float  # rad/s
    crashed: bool


@dataclass(frozen=True)
class CarsView:
    """The background cars, one row per car (the same order in every array)."""

    uid: np.ndarray  # (n,) int, unique within an episode
    route: np.ndarray  # (n,) int, the route each follows
    s: np.ndarray  # (n,) m along it
    pos: np.ndarray  # (n, 2) m
    heading: np.ndarray  # (n,) rad
    speed: np.ndarray  # (n,) m/s
    crashed_at: np.ndarray  # (n,) s, the time of its crash; NaN if it has not crashed

    def __len__(self) -> int:
        return len(self.uid)

    @property
    def crashed(self) -> np.ndarray:
        return _frozen(~np.isnan(self.crashed_at))


@dataclass(frozen=True)
class SceneView:
    """Everything the expert and the failure analysis read, at one moment of an episode."""

    scenario: str
    time: float  # s since reset
    goal_s: float  # arc length on the ego's route at which the episode is a success
    ego: EgoState
    route: RouteView  # the ego's route
    cars: CarsView
    _traffic: Traffic = field(repr=False, compare=False)
    _version: int = field(repr=False, compare=False)

    @classmethod
    def capture(cls, scenario: str, time: float, goal_s: float, ego: Ego, route: RouteView,
                traffic: Traffic) -> "SceneView":
        e = ego
        pos = np.array(e.pos, dtype=float)
        pos.flags.writeable = False
        ego_state = EgoState(pos, float(e.heading), float(e.speed), int(e.route), float(e.s), float(e.lat),
                             float(e.steering), float(e.acceleration), float(e.yaw_rate), bool(e.crashed))
        cs = traffic.cars
        arrays = (
            np.array([c.uid for c in cs], dtype=int),
            np.array([c.route for c in cs], dtype=int),
            np.array([c.s for c in cs], dtype=float),
            np.array([c.pos for c in cs], dtype=float).reshape(len(cs), 2),
            np.array([c.heading for c in cs], dtype=float),
            np.array([c.v for c in cs], dtype=float),
            np.array([np.nan if c.crashed_at is None else c.crashed_at for c in cs], dtype=float),
        )
        for a in arrays:
            a.flags.writeable = False
        return cls(scenario, float(time), float(goal_s), ego_state, route, CarsView(*arrays), traffic, traffic.version)

    # ----------------------------------------------------------------------------- queries
    def _current(self) -> Traffic:
        if self._traffic.version != self._version:
            raise RuntimeError("this SceneView is stale: the env has moved on since it was taken; "
                               "call env.unwrapped.scene() again")
        return self._traffic

    def leader(self) -> tuple[float, float]:
        """(gap in m, speed in m/s along the ego's path) of the nearest agent whose body reaches the
        ego's path within 60 m ahead; ``(inf, 0.0)`` when the path is free. The gap is centre to
        centre along the path minus one car length, what car-following (IDM) uses."""
        return self._current().ego_leader()

    def stop_distance(self, gap_time: float = YIELD_GAP_TIME, sight: float = np.inf,
                      triggers: list | None = None, unseen_plans: bool = False) -> float:
        """Distance from the ego's front bumper to where it must stop to give way under the traffic
        rules the background cars follow, if it wants ``gap_time`` s of margin between its exit from
        a conflict and the arrival of whoever has the right of way; ``inf``: nothing to yield to.
        ``sight`` (m): give way only to agents within that distance of the ego. ``triggers``, if
        given, receives ``(route, s)`` of each agent given way to (``Traffic.yield_distance``).
        ``unseen_plans``: give way also to the cars that could be on a conflicting route where they
        are now, since their plans do not show (``Traffic.agents_like``)."""
        return self._current().ego_stop_distance(gap_time, triggers, sight, unseen_plans)

    def recent_crash_partners(self, window: float) -> np.ndarray:
        """Indices into :attr:`cars` of the cars that crashed within ``window`` s of now (the cars
        the ego has just hit, when it has crashed)."""
        return np.flatnonzero(np.abs(self.cars.crashed_at - self.time) < window)
