"""Gymnasium registration of the three scenarios and the continuous route (string entry points:
importing is cheap)."""

from __future__ import annotations

import os

import gymnasium as gym

#: env id -> (entry point, max_episode_steps). Limits leave the expert room to wait for gaps (its median is 150-290 steps).
ENV_SPECS: dict[str, tuple[str, int]] = {
    "kdp_lerobot/InRamp-v0": ("kdp_lerobot.env.in_ramp:InRampEnv", 500),
    "kdp_lerobot/Intersection-v0": ("kdp_lerobot.env.intersection:IntersectionEnv", 500),
    "kdp_lerobot/Roundabout-v0": ("kdp_lerobot.env.roundabout:RoundaboutEnv", 600),
}

#: The continuous route of blocks (``env/route.py``), kept apart from the three trained scenarios
#: (``ENV_SPECS``, which the datasets, the tests of the scenarios and the benchmarks iterate over).
#: 3000 decisions (5 min) for the default five blocks: the expert needs about 1200-1700.
ROUTE_ENV_SPECS: dict[str, tuple[str, int]] = {
    "kdp_lerobot/Route-v0": ("kdp_lerobot.env.route:RouteEnv", 3000),
}



def route_env_id(text: str) -> str | None:
    """``kdp_lerobot/Route-v0`` when ``text`` names the route (``Route``, ``route``, ``Route-v0``,
    ``kdp_lerobot/Route-v0``), else None."""
    key = str(text).strip().lower().removeprefix("kdp_lerobot/")
    key = key.removesuffix("-v0").removesuffix("_v0")
    return "kdp_lerobot/Route-v0" if key == "route" else None


#: Environment variable that caps every scenario's time limit (read when the envs are registered).
#: The tests use it to shrink the documented evaluation commands; results are never made with it.
MAX_STEPS_VAR = "KDP_MAX_EPISODE_STEPS"


def time_limit(default: int) -> int:
    """A scenario's time limit: ``default``, or less when :data:`MAX_STEPS_VAR` says so."""
    cap = os.environ.get(MAX_STEPS_VAR, "").strip()
    if not cap:
        return default
    if not cap.isdigit() or int(cap) < 1:
        raise ValueError(f"{MAX_STEPS_VAR} must be a positive integer (a number of decisions), got {cap!r}")
    return min(default, int(cap))


def register_envs() -> None:
    for env_id, (entry_point, max_steps) in {**ENV_SPECS, **ROUTE_ENV_SPECS}.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=time_limit(max_steps))
