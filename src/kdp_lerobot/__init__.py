"""kdp-lerobot: the Knowledge-Driven Diffusion Policy for end-to-end driving, as a LeRobot plugin."""

from kdp_lerobot.env.registration import register_envs

__version__ = "0.1.0"

register_envs()
