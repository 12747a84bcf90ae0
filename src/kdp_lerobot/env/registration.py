"""Gymnasium registration of the three scenarios (string entry points: importing is cheap)."""

from __future__ import annotations

import gymnasium as gym

#: env id -> (entry point, max_episode_steps). Limits leave the expert room to wait for gaps (its median is 150-290 steps).
ENV_SPECS: dict[str, tuple[str, int]] = {
    "kdp_lerobot/InRamp-v0": ("kdp_lerobot.env.in_ramp:InRampEnv", 500),
    "kdp_lerobot/Intersection-v0": ("kdp_lerobot.env.intersection:IntersectionEnv", 500),
    "kdp_lerobot/Roundabout-v0": ("kdp_lerobot.env.roundabout:RoundaboutEnv", 600),
}


def register_envs() -> None:
    for env_id, (entry_point, max_steps) in ENV_SPECS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_steps)
