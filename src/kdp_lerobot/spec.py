"""The one place where every observation and action dimension is defined.

The env builds its observations from these tables, the recorder writes them into the dataset's
feature metadata (``names``) and its card, and the docs render them. Change a row here and all three
follow.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

#: Scenario names in a fixed order. The order is the ``scenario_index`` written to datasets and the
#: knowledge category used by the policy's mutual-information routing loss.
SCENARIOS: tuple[str, ...] = ("InRamp", "Intersection", "Roundabout")

#: One task string per scenario (LeRobot's ``task`` column).
TASKS: dict[str, str] = {
    "InRamp": "merge from the on-ramp into the main road",
    "Intersection": "cross the unsignalized intersection along the route",
    "Roundabout": "drive through the roundabout to the route's exit",
}

# Vehicle and sensor constants (the paper's MetaDrive vehicle, see docs/environment.md).
MAX_STEERING_DEG = 40.0
MAX_STEERING = float(np.deg2rad(MAX_STEERING_DEG))
MAX_SPEED = 80.0 / 3.6  # m/s
MAX_THROTTLE_ACC = 4.0  # m/s^2 at a2 = +1
MAX_BRAKE_DEC = 8.0  # m/s^2 at a2 = -1
LIDAR_RAYS = 240
LIDAR_RANGE = 50.0  # m
ACTION_HISTORY = 3  # number of past actions in the ego state
NAV_WAYPOINT_DISTANCES = (5.0, 10.0, 20.0, 30.0, 40.0)  # m ahead along the route
NAV_SCALE = 50.0  # m, waypoint coordinates are divided by this
EDGE_SCALE = 10.0  # m, road-edge distances are divided by this and clipped to [0, 1]
GOAL_SCALE = 300.0  # m
STATE_BOUND = 3.0  # every state value is clipped to [-3, 3] (only the lateral offset can pass 1)


@dataclass(frozen=True)
class Dim:
    name: str
    unit: str
    normalization: str


def _state_dims() -> list[Dim]:
    dims = [
        Dim("speed", "m/s", f"/ {MAX_SPEED:.2f} (80 km/h), in [0, 1]"),
        Dim("steering", "rad", f"/ {MAX_STEERING:.4f} (40 deg), in [-1, 1]; positive turns left"),
        Dim("heading_deviation", "rad", "ego heading minus lane heading, wrapped, / pi, in [-1, 1]; positive = pointing left"),
        Dim("lateral_offset", "m", "signed offset from the route lane's centre / lane width; positive = left"),
        Dim("left_edge_distance", "m", f"distance to the left road edge / {EDGE_SCALE:g}, clipped to [0, 1]"),
        Dim("right_edge_distance", "m", f"distance to the right road edge / {EDGE_SCALE:g}, clipped to [0, 1]"),
        Dim("yaw_rate", "rad/s", "heading change per second, / 1 rad/s, clipped to [-1, 1]; positive = turning left"),
    ]
    for k in range(1, ACTION_HISTORY + 1):
        dims.append(Dim(f"action_t-{k}.steer", "-", f"a1 applied {k} decision(s) ago, in [-1, 1]"))
        dims.append(Dim(f"action_t-{k}.accel", "-", f"a2 applied {k} decision(s) ago, in [-1, 1]"))
    for d in NAV_WAYPOINT_DISTANCES:
        dims.append(Dim(f"waypoint_{d:g}m.forward", "m", f"route point {d:g} m ahead, ego frame x (forward) / {NAV_SCALE:g}"))
        dims.append(Dim(f"waypoint_{d:g}m.left", "m", f"route point {d:g} m ahead, ego frame y (left) / {NAV_SCALE:g}"))
    dims.append(Dim("goal_distance", "m", f"distance to the goal along the route / {GOAL_SCALE:g}, clipped to [0, 1]"))
    return dims


STATE_DIMS: tuple[Dim, ...] = tuple(_state_dims())
STATE_NAMES: list[str] = [d.name for d in STATE_DIMS]
STATE_DIM = len(STATE_DIMS)


def ego_speed(state):
    """The ego's speed in m/s from ``observation.state`` rows (``[..., STATE_DIM]``, numpy or torch),
    which store it as speed / MAX_SPEED."""
    return state[..., STATE_NAMES.index("speed")] * MAX_SPEED

def _ray_names(prefix: str) -> list[str]:
    """One name per LiDAR ray, by its bearing: ``<prefix>_0deg``, ``<prefix>_1.5deg``, ..."""
    return [f"{prefix}_{i * 360.0 / LIDAR_RAYS:g}deg" for i in range(LIDAR_RAYS)]


LIDAR_NAMES: list[str] = _ray_names("lidar")
LIDAR_DOC = (
    f"{LIDAR_RAYS} rays over 360 deg in the ego frame: ray i points at angle i * 1.5 deg measured "
    "counter-clockwise from the ego's heading (ray 0 straight ahead, ray 60 to the left, ray 120 "
    f"behind, ray 180 to the right). Value = distance to the first vehicle or obstacle / {LIDAR_RANGE:g} m, "
    "in [0, 1], 1 = nothing within range. Road edges are not seen (they are in the state)."
)

#: The env option ``lidar_doppler=True`` appends one more value per ray to ``environment_state``.
LIDAR_DOPPLER_NAMES: list[str] = _ray_names("doppler")
LIDAR_DOPPLER_DOC = (
    f"Only with the env option `lidar_doppler=True`: {LIDAR_RAYS} more values, value {LIDAR_RAYS} + i = the "
    "ground-relative radial speed of the car ray i hits (its velocity along the ray, as an ego-motion-compensated "
    f"FMCW LiDAR or a radar reports it) / {MAX_SPEED:.2f} m/s, in [-1, 1], negative = coming closer, 0 where "
    "nothing is hit or the car stands still (however the ego moves)."
)


def env_state_dim(lidar_doppler: bool = False) -> int:
    """Length of ``environment_state``: the LiDAR's ranges, and with ``lidar_doppler`` its radial speeds."""
    return 2 * LIDAR_RAYS if lidar_doppler else LIDAR_RAYS


def env_state_names(lidar_doppler: bool = False) -> list[str]:
    return LIDAR_NAMES + LIDAR_DOPPLER_NAMES if lidar_doppler else list(LIDAR_NAMES)


ACTION_NAMES: list[str] = ["steer", "accel"]
#: The training batch key of the go-or-wait labels at a standing ego (1 start, 0 hold, -1 none) that
#: ``kdp-train`` adds for ``KDPConfig.decision_loss_weight`` (not a dataset feature).
DECISION_KEY = "decision"
ACTION_DOC = (
    f"a1 in [-1, 1]: steering angle = {MAX_STEERING_DEG:g} deg * a1 (positive turns left). "
    f"a2 in [-1, 1]: throttle = max(0, a2) gives up to +{MAX_THROTTLE_ACC:g} m/s^2, "
    f"brake = max(0, -a2) gives up to -{MAX_BRAKE_DEC:g} m/s^2. Speed stays in [0, 80 km/h]: braking never reverses."
)


def feature_table_markdown() -> str:
    """Markdown tables of every observation and action dimension (used by docs and the dataset card)."""
    lines = ["| index | name | unit | normalization |", "|---|---|---|---|"]
    for i, d in enumerate(STATE_DIMS):
        lines.append(f"| {i} | `{d.name}` | {d.unit} | {d.normalization} |")
    out = ["### `observation.state` (ego state + navigation, "
           f"{STATE_DIM} values)", "", *lines, "",
           f"### `observation.environment_state` (LiDAR, {LIDAR_RAYS} values)", "", LIDAR_DOC, "",
           LIDAR_DOPPLER_DOC, "",
           "### `action` (2 values)", "", ACTION_DOC, ""]
    return "\n".join(out)


# ------------------------------------------------------------------------------- scenario names
ENV_VERSION = "v0"
ENV_NAMESPACE = "kdp_lerobot"


def _name_key(text: str) -> str:
    """The spelling-free key of a scenario name: no namespace, no version, no separators, lower case."""
    key = text.strip()
    if key.lower().startswith(ENV_NAMESPACE + "/"):
        key = key[len(ENV_NAMESPACE) + 1:]
    key = key.lower()
    if key.endswith("-" + ENV_VERSION) or key.endswith("_" + ENV_VERSION):
        key = key[: -len(ENV_VERSION) - 1]
    return "".join(ch for ch in key if ch.isalnum())


_SCENARIO_KEYS = {_name_key(s): s for s in SCENARIOS}


def scenario_name(text: str) -> str:
    """The canonical scenario name for what a user typed.

    Accepts any case, ``_``/``-``/space separators, the gym version suffix and the env namespace:
    ``InRamp``, ``in_ramp``, ``inramp``, ``InRamp-v0`` and ``kdp_lerobot/InRamp-v0`` all give
    ``"InRamp"``. Anything else raises ``ValueError`` naming the valid scenarios.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"empty scenario name; choose from {', '.join(SCENARIOS)}")
    try:
        return _SCENARIO_KEYS[_name_key(text)]
    except KeyError:
        raise ValueError(
            f"unknown scenario {text.strip()!r}; choose from {', '.join(SCENARIOS)} "
            f"(any case, with or without '-{ENV_VERSION}', e.g. 'in_ramp' or 'InRamp-{ENV_VERSION}')"
        ) from None


def parse_scenarios(text: str) -> list[str]:
    """``'all'`` or a comma list of scenario names (see :func:`scenario_name`), in the given order,
    without repeats."""
    if text.strip().lower() == "all":
        return list(SCENARIOS)
    names = [t for t in text.split(",") if t.strip()]
    if not names:
        raise ValueError(f"no scenario given; choose from {', '.join(SCENARIOS)} or 'all'")
    out: list[str] = []
    for n in names:
        sc = scenario_name(n)
        if sc not in out:
            out.append(sc)
    return out


def env_id(scenario: str) -> str:
    """The gymnasium id of a scenario, e.g. ``kdp_lerobot/InRamp-v0`` (any accepted spelling)."""
    return f"{ENV_NAMESPACE}/{scenario_name(scenario)}-{ENV_VERSION}"


def task_of(scenario: str) -> str:
    """The scenario's task string: the dataset's ``task`` column and the env's ``task_description``."""
    return TASKS[scenario_name(scenario)]


def scenarios_arg(text: str) -> list[str]:
    """``argparse`` type for ``--scenarios``: the same spellings and the same error in every CLI."""
    try:
        return parse_scenarios(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def threads_arg(text: str) -> int:
    """``argparse`` type for ``--threads`` (torch's thread count), the same in every CLI: a whole number
    >= 1. Zero is refused rather than read as "torch's default", which leaving the flag out already means."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's defaults formatter for every CLI, without the noise: no "(default: None)" or
    "(default: False)", and no second default where the help text already names one."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is None or action.default is False or action.required:
            return text
        return super()._get_help_string(action)


SCENARIOS_HELP = f"'all' or a comma list of {', '.join(SCENARIOS)} (any case, e.g. in_ramp or InRamp-v0)"


# ------------------------------------------------------------------------------- feature contract
#: What the env gives a policy (LeRobot's feature keys and shapes) and what it takes.
POLICY_INPUTS: dict[str, tuple[int, ...]] = {
    "observation.state": (STATE_DIM,),
    "observation.environment_state": (LIDAR_RAYS,),
}
#: Other shapes the env gives under an option: ``lidar_doppler=True`` doubles the LiDAR.
POLICY_INPUT_OPTIONS: dict[str, dict[tuple[int, ...], dict]] = {
    "observation.environment_state": {(env_state_dim(True),): {"lidar_doppler": True}},
}
POLICY_ACTION: tuple[int, ...] = (len(ACTION_NAMES),)


def env_options(inputs: dict[str, tuple[int, ...]]) -> dict:
    """The env config (``gym.make(..., config=...)``) whose observations have these shapes: a
    checkpoint or dataset with the Doppler LiDAR needs ``{"lidar_doppler": True}``; ``{}`` otherwise."""
    options: dict = {}
    for key, shape in inputs.items():
        options.update(POLICY_INPUT_OPTIONS.get(key, {}).get(tuple(shape), {}))
    return options


def feature_mismatches(inputs: dict[str, tuple[int, ...]], action: tuple[int, ...] | None) -> list[str]:
    """What keeps features (a dataset's observations or a checkpoint's inputs, and its action shape)
    from fitting the driving env; empty when they fit."""
    problems = []
    for key, shape in inputs.items():
        if key not in POLICY_INPUTS:
            problems.append(f"{key!r} {tuple(shape)} is not an observation of the driving env "
                            f"(it gives {', '.join(f'{k} {v}' for k, v in POLICY_INPUTS.items())})")
        elif tuple(shape) != POLICY_INPUTS[key] and tuple(shape) not in POLICY_INPUT_OPTIONS.get(key, {}):
            others = "".join(f" or {s} with {', '.join(f'{k}={v}' for k, v in o.items())}"
                             for s, o in POLICY_INPUT_OPTIONS.get(key, {}).items())
            problems.append(f"{key!r} has shape {tuple(shape)}, the driving env gives {POLICY_INPUTS[key]}{others}")
    if not set(inputs) & set(POLICY_INPUTS):
        problems.append(f"none of the env's observations {sorted(POLICY_INPUTS)}")
    if action is None:
        problems.append("no 'action'")
    elif tuple(action) != POLICY_ACTION:
        problems.append(f"'action' has shape {tuple(action)}, the driving env takes {POLICY_ACTION}")
    return problems
