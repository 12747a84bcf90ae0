"""Driving scenarios on highway-env: In Ramp, Intersection, Roundabout."""

from kdp_lerobot.env.registration import ENV_SPECS, register_envs

__all__ = ["ENV_SPECS", "register_envs"]
