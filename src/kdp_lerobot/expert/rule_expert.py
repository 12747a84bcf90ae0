"""A rule-based driver: pure-pursuit steering on the route, IDM speed control, gap acceptance.

It reads the simulator's state (privileged: positions and routes of all cars) but acts only through
the env's normalized ``[a1, a2]`` action, so a recorded episode is exactly what drove the car.
Longitudinal control is IDM towards a curve-limited desired speed, behind the nearest agent on the
ego's path, and behind a stop point wherever the traffic rules (see ``DrivingEnv.yield_distance``)
say the ego must give way, with a wider safety gap than the background drivers use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kdp_lerobot import spec
from kdp_lerobot.env.base import WHEELBASE, DrivingEnv
from kdp_lerobot.env.geometry import DS, wrap_to_pi
from kdp_lerobot.env.traffic import DriverParams, idm_acceleration


@dataclass
class ExpertConfig:
    desired_speed: float = 11.0  # m/s on straight road
    max_lateral_acc: float = 2.0  # m/s^2, sets the speed in curves
    time_gap: float = 1.5  # s, IDM
    min_gap: float = 3.0  # m, IDM s0
    max_acc: float = 2.5  # m/s^2, IDM
    comfort_dec: float = 3.0  # m/s^2, IDM
    yield_gap_time: float = 3.0  # s of margin at conflicts (background drivers use 1.8 s)
    lookahead_min: float = 5.0  # m, pure pursuit
    lookahead_gain: float = 0.6  # s, pure-pursuit look-ahead grows with speed


class RuleExpert:
    """``action = expert.act(env)`` for any kdp_lerobot env (wrapped or not)."""

    def __init__(self, config: ExpertConfig | None = None):
        self.config = config or ExpertConfig()

    def reset(self) -> None:
        """The expert keeps no state between steps; here for the usual policy interface."""

    def steering(self, env: DrivingEnv) -> float:
        e, r = env.ego, env.routes[env.ego.route]
        ld = self.config.lookahead_min + self.config.lookahead_gain * e.speed
        target = r.position(e.s + ld)
        rel = target - e.pos
        c, s = np.cos(e.heading), np.sin(e.heading)
        fwd, left = rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c
        curvature = 2.0 * left / max(fwd * fwd + left * left, 1e-6)
        delta = np.arctan(curvature * WHEELBASE)
        return float(np.clip(delta / spec.MAX_STEERING, -1.0, 1.0))

    def target_speed(self, env: DrivingEnv) -> float:
        e, r = env.ego, env.routes[env.ego.route]
        cfg = self.config
        i0 = r.index(e.s)
        v = cfg.desired_speed
        # slow down for the sharpest curvature within the next 25 m
        for dist in (0.0, 5.0, 10.0, 15.0, 20.0, 25.0):
            i = min(i0 + int(dist / DS), len(r.points) - 3)
            k = abs(wrap_to_pi(r.headings[i + 2] - r.headings[i])) / (2 * DS)
            if k > 1e-4:
                v_curve = np.sqrt(cfg.max_lateral_acc / k)
                # allow braking from here to there at comfort deceleration
                v = min(v, np.sqrt(v_curve**2 + 2 * cfg.comfort_dec * dist))
        return float(v)

    def act(self, env) -> np.ndarray:
        env = env.unwrapped
        e, cfg = env.ego, self.config
        params = DriverParams(self.target_speed(env), cfg.time_gap, cfg.max_acc, cfg.comfort_dec, cfg.min_gap, 0.0)
        pos, hdg, spd = env.agent_arrays()
        n = len(env.cars)
        gap, v_lead = env.table.leaders(np.array([e.route]), np.array([e.s]), pos, hdg, spd, np.array([n]))
        acc = idm_acceleration(e.speed, float(gap[0]), float(v_lead[0]), params)
        stop = env.yield_distance(e.route, e.s, e.speed, env.ego_ticket, is_ego=True, gap_time=cfg.yield_gap_time)
        if np.isfinite(stop):
            acc = min(acc, idm_acceleration(e.speed, max(stop, 0.0), 0.0, params))
        a2 = acc / spec.MAX_THROTTLE_ACC if acc >= 0 else acc / spec.MAX_BRAKE_DEC
        return np.array([self.steering(env), np.clip(a2, -1.0, 1.0)], dtype=np.float32)
