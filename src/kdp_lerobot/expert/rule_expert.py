"""A rule-based driver: pure-pursuit steering on the route, IDM speed control, gap acceptance.

It reads the scene through the env's privileged, read-only view (``env.unwrapped.scene()``, see
``env/scene.py``: positions and routes of all cars, the traffic rules) but acts only through the
env's normalized ``[a1, a2]`` action, so a recorded episode is exactly what drove the car.
Longitudinal control is IDM towards a curve-limited desired speed, behind the nearest agent on the
ego's path (``SceneView.leader``), and behind a stop point wherever the traffic rules say the ego
must give way (``SceneView.stop_distance``), with a wider safety gap than the background drivers use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kdp_lerobot import spec
from kdp_lerobot.env.ego import WHEELBASE
from kdp_lerobot.env.geometry import DS, wrap_to_pi
from kdp_lerobot.env.scene import SceneView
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
    sight_range: float = float("inf")  # m: give way only to cars this close (the LiDAR's 50 m: what the policy sees)
    unseen_plans: bool = False  # give way to every car that could be on a conflicting route where it is now


#: Named driving styles (``kdp-record --expert-style``, ``scripts/bench_expert.py --style``): the
#: ExpertConfig fields that differ from the defaults. ``smooth`` accelerates at up to 1.0 m/s^2 and
#: plans its braking at 1.5 m/s^2 (IDM's a and b), which lowers the acceleration variance the
#: paper reports as comfort; docs/expert.md has its closed-loop results. ``sighted`` is ``smooth``
#: giving way only to cars within the LiDAR's range of the ego, so that its yielding depends on
#: nothing the policy's observation cannot show from afar (docs/results_journal.md, "Can the
#: policy see what its teacher yields to?"). ``planless`` is ``sighted`` that also gives way to
#: every car that could, where it is now, be on a conflicting route (a ring car that may take the
#: next exit or pass the ego's entry), since no observation shows which exit a car will take.
_SMOOTH = {"max_acc": 1.0, "comfort_dec": 1.5}
_SIGHTED = {**_SMOOTH, "sight_range": spec.LIDAR_RANGE}
EXPERT_STYLES: dict[str, dict[str, float | bool]] = {
    "default": {},
    "smooth": _SMOOTH,
    "sighted": _SIGHTED,
    "planless": {**_SIGHTED, "unseen_plans": True},
}


def expert_config(style: str = "default") -> ExpertConfig:
    """The ExpertConfig of a named style; a ValueError names the styles for an unknown one."""
    if style not in EXPERT_STYLES:
        raise ValueError(f"unknown expert style {style!r}; choose one of {', '.join(EXPERT_STYLES)}")
    return ExpertConfig(**EXPERT_STYLES[style])


class RuleExpert:
    """``action = expert.act(env)`` for any kdp_lerobot env (wrapped or not)."""

    def __init__(self, config: ExpertConfig | None = None):
        self.config = config or ExpertConfig()

    def reset(self) -> None:
        """The expert keeps no state between steps; here for the usual policy interface."""

    def steering(self, scene: SceneView) -> float:
        """Normalized steering ``a1`` of pure pursuit towards the route point one look-ahead ahead."""
        e, r = scene.ego, scene.route
        ld = self.config.lookahead_min + self.config.lookahead_gain * e.speed
        target = r.position(e.s + ld)
        rel = target - e.pos
        c, s = np.cos(e.heading), np.sin(e.heading)
        fwd, left = rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c
        curvature = 2.0 * left / max(fwd * fwd + left * left, 1e-6)
        delta = np.arctan(curvature * WHEELBASE)
        return float(np.clip(delta / spec.MAX_STEERING, -1.0, 1.0))

    def target_speed(self, scene: SceneView) -> float:
        """Desired speed: ``desired_speed``, capped so that the curves ahead stay within
        ``max_lateral_acc``."""
        e, r = scene.ego, scene.route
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

    def accelerations(self, scene: SceneView, triggers: list | None = None) -> tuple[float, float]:
        """(IDM acceleration behind the car ahead, IDM acceleration towards the stop point where the
        traffic rules make the ego give way; ``inf`` when there is none), in m/s^2. The expert
        drives the smaller; ``triggers`` receives the agents it gives way to
        (``SceneView.stop_distance``)."""
        e, cfg = scene.ego, self.config
        params = DriverParams(self.target_speed(scene), cfg.time_gap, cfg.max_acc, cfg.comfort_dec, cfg.min_gap, 0.0)
        gap, v_lead = scene.leader()
        stop = scene.stop_distance(cfg.yield_gap_time, cfg.sight_range, triggers, cfg.unseen_plans)
        acc_stop = idm_acceleration(e.speed, max(stop, 0.0), 0.0, params) if np.isfinite(stop) else np.inf
        return idm_acceleration(e.speed, gap, v_lead, params), acc_stop

    def act(self, env) -> np.ndarray:
        scene = env.unwrapped.scene()
        acc = min(self.accelerations(scene))
        a2 = acc / spec.MAX_THROTTLE_ACC if acc >= 0 else acc / spec.MAX_BRAKE_DEC
        return np.array([self.steering(scene), np.clip(a2, -1.0, 1.0)], dtype=np.float32)
