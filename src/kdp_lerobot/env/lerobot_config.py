"""``--env.type=kdp_driving`` for lerobot-eval / lerobot-train (imported by the plugin module).

    lerobot-eval --policy.path=... --env.type=kdp_driving --env.task=Roundabout-v0
    lerobot-eval --policy.path=... --env.type=kdp_driving --env.task=Route-v0   # continuous routes
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from kdp_lerobot import spec
from kdp_lerobot.env.registration import ENV_SPECS, ROUTE_ENV_SPECS, route_env_id

TASKS = tuple(env_id.split("/", 1)[1] for env_id in {**ENV_SPECS, **ROUTE_ENV_SPECS})


def _task_id(text: str) -> str:
    """``Route-v0`` for the continuous route (any case, with or without namespace and version),
    else the scenario's ``<Name>-v0`` (``spec.scenario_name``'s spellings and errors)."""
    route = route_env_id(text)
    if route:
        return route.split("/", 1)[1]
    try:
        return f"{spec.scenario_name(text)}-{spec.ENV_VERSION}"
    except ValueError as err:
        raise ValueError(f"{err}; or Route-{spec.ENV_VERSION} (the continuous route of blocks)") from None


@EnvConfig.register_subclass("kdp_driving")
@dataclass
class KDPDrivingEnv(EnvConfig):
    """The kdp_lerobot driving scenarios. ``task`` is one of InRamp-v0, Intersection-v0, Roundabout-v0
    (any spelling :func:`kdp_lerobot.spec.scenario_name` accepts, e.g. ``in_ramp`` or ``roundabout``),
    or Route-v0, the continuous route of blocks (``env/route.py``). ``lidar_doppler=true`` gives
    each LiDAR ray's radial speed after its range (480 values), for a policy trained on a recording
    made with ``kdp-record --lidar-doppler``."""

    task: str | None = "InRamp-v0"
    fps: int = 10
    episode_length: int | None = None  # None: the scenario's own max_episode_steps
    render_mode: str = "rgb_array"
    lidar_doppler: bool = False  # the env option of that name (docs/environment.md)
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(spec.STATE_DIM,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(spec.LIDAR_RAYS,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
    )

    def __post_init__(self):
        try:
            self.task = _task_id(self.task or "")
        except ValueError as err:
            raise ValueError(f"env.task: {err}") from None
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"env.episode_length must be >= 1, got {self.episode_length}")
        if not isinstance(self.lidar_doppler, bool):
            raise ValueError(f"env.lidar_doppler must be true or false, got {self.lidar_doppler!r}")
        self.features["environment_state"] = PolicyFeature(
            type=FeatureType.ENV, shape=(spec.env_state_dim(self.lidar_doppler),))

    @property
    def package_name(self) -> str:
        return "kdp_lerobot"

    @property
    def gym_kwargs(self) -> dict:
        kwargs = {"render_mode": self.render_mode}
        if self.episode_length is not None:
            kwargs["max_episode_steps"] = self.episode_length
        if self.lidar_doppler:
            kwargs["config"] = {"lidar_doppler": True}
        return kwargs
