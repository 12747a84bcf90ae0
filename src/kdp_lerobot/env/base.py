"""The driving env shared by the three scenarios.

A scenario subclass (one file each, as in highway-env's ``envs/``) provides the road (``_make_road``),
where the ego starts, and the traffic it spawns (``_spawn_initial_traffic`` and ``_on_ego_progress``,
called every decision so traffic can be triggered as the ego approaches). The env puts the pieces
together as highway-env does: ``step`` applies the action, simulates the substeps (the ego in
``ego.py``, the cars and the right-of-way rules in ``traffic.py``), then asks the hooks ``_observe``,
``_reward``, ``_is_terminated``, ``_is_truncated`` and ``_info``, which a scenario may override.
Rendering goes through highway-env's viewer. ``scene()`` gives the expert and failure analysis a
read-only, privileged view of the simulator (``scene.py``).
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from kdp_lerobot import spec
from kdp_lerobot.env.ego import WHEELBASE, Ego  # noqa: F401  (WHEELBASE: kept importable from here)
from kdp_lerobot.env.geometry import Route, wrap_to_pi
from kdp_lerobot.env.lidar import lidar_scan
from kdp_lerobot.env.scene import RouteView, SceneView
from kdp_lerobot.env.traffic import CAR_LENGTH, CAR_WIDTH, Car, DriverParams, Traffic

EGO_COLOR = (50, 200, 0)
CAR_COLOR = (100, 150, 255)
CRASH_COLOR = (255, 100, 100)

# Reward (MetaDrive's defaults, the scale of the paper's "average episodic reward").
PROGRESS_WEIGHT = 1.0  # per metre of progress along the route
SPEED_WEIGHT = 0.1  # times speed / max speed, per step
SUCCESS_REWARD = 10.0
CRASH_PENALTY = -5.0
OUT_OF_ROAD_PENALTY = -5.0
TERMINAL_REWARD = {"success": SUCCESS_REWARD, "crash": CRASH_PENALTY, "out_of_road": OUT_OF_ROAD_PENALTY}


class _Center:
    """A fixed point for the viewer to centre on (highway-env follows ``.position``)."""

    def __init__(self, position):
        self.position = np.asarray(position, dtype=float)


class DrivingEnv(AbstractEnv):
    """Base class of the kdp_lerobot scenarios. Not registered itself."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    scenario: str = ""
    KEEP_BOX_CLEAR = False  # junction rule (``Traffic``): wait before the first conflict ahead, not the one that blocks

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update(
            {
                "simulation_frequency": 20,  # Hz, physics substeps
                "policy_frequency": 10,  # Hz, decisions (MetaDrive's 10 Hz)
                "traffic_density": 1.0,  # scales how many cars are spawned
                "screen_width": 600,
                "screen_height": 600,
                "scaling": 5.0,
                "centering_position": [0.5, 0.5],
                "render_center": None,  # world point to centre the view on; None follows the ego
                "offscreen_rendering": True,
                # environment_state adds each ray's ground-relative radial speed (spec.LIDAR_DOPPLER_DOC)
                "lidar_doppler": False,
            }
        )
        return cfg

    # ----------------------------------------------------------------------------- set-up
    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self._rng = np.random.default_rng()
        self.traffic: Traffic | None = None  # built with the road at the first reset
        self.ego: Ego | None = None
        super().__init__(config, render_mode)

    def define_spaces(self) -> None:
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "agent_pos": spaces.Box(-spec.STATE_BOUND, spec.STATE_BOUND, shape=(spec.STATE_DIM,), dtype=np.float32),
                "environment_state": self._env_state_space(),
            }
        )
        self.observation_type = None
        self.action_type = None

    def _env_state_space(self) -> spaces.Box:
        """The LiDAR's ranges in [0, 1]; with ``lidar_doppler`` followed by radial speeds in [-1, 1]."""
        doppler = self.config.get("lidar_doppler", False)
        if not isinstance(doppler, bool):
            raise ValueError(f"config['lidar_doppler'] must be True or False, got {doppler!r}")
        if not doppler:
            return spaces.Box(0.0, 1.0, shape=(spec.LIDAR_RAYS,), dtype=np.float32)
        low = np.concatenate([np.zeros(spec.LIDAR_RAYS), -np.ones(spec.LIDAR_RAYS)]).astype(np.float32)
        return spaces.Box(low, np.ones(2 * spec.LIDAR_RAYS, dtype=np.float32), dtype=np.float32)

    # Hooks for the scenarios -------------------------------------------------------------
    def _make_road(self) -> tuple[RoadNetwork, list[Route]]:
        """The highway-env road network (drawn by the viewer) and the routes agents follow; called
        once, at the first reset."""
        raise NotImplementedError

    def _make_traffic(self, routes: list[Route]) -> Traffic:
        """The traffic (cars and right-of-way rules) on these routes; called with the road."""
        return Traffic(routes, keep_box_clear=self.KEEP_BOX_CLEAR)

    def _ego_start(self) -> tuple[int, float, float]:
        """(route index, arc length, speed) of the ego at reset."""
        raise NotImplementedError

    def _goal_s(self) -> float:
        """Arc length on the ego's route at which the episode is a success."""
        raise NotImplementedError

    def _spawn_initial_traffic(self) -> None:
        """Place the cars of a new episode (``spawn``, ``spawn_interacting``); the ego is placed."""
        raise NotImplementedError

    def _on_ego_progress(self) -> None:
        """Called after every decision: spawn triggered traffic here."""

    def _mobil(self, car: Car) -> None:
        """Lane-change decision of a car, asked once a second (scenarios with parallel lanes override)."""

    def _view_center(self) -> np.ndarray:
        return np.zeros(2)

    # What LeRobot reads from an env ------------------------------------------------------
    @property
    def task_description(self) -> str:
        """The scenario's task string, exactly as the recorder writes it into the dataset's ``task``
        column; ``lerobot-eval`` passes it to the policy as ``observation["task"]``."""
        return spec.task_of(self.scenario)

    @property
    def task(self) -> str:
        """Same as :attr:`task_description` (LeRobot falls back to ``task`` when an env has no
        description; both give the policy the string it was trained with)."""
        return self.task_description

    # ----------------------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        gym.Env.reset(self, seed=seed)
        if seed is not None or not hasattr(self, "_seeded"):
            # One generator for everything random in an episode: same seed, same episode.
            self._rng = np.random.default_rng(seed if seed is not None else self.np_random.integers(2**63))
            self._seeded = True
        if options and "config" in options:
            self.configure(options["config"])
        if not hasattr(self, "network"):
            self.network, self.routes = self._make_road()
            self.traffic = self._make_traffic(self.routes)
            self._route_views = [RouteView.of(r) for r in self.routes]
        self.time = 0.0
        self.steps = 0
        self.done = False
        route, s0, v0 = self._ego_start()
        r = self.routes[route]
        self.ego = Ego(pos=r.position(s0), heading=r.heading(s0), speed=v0, route=route, s=s0)
        self.traffic.reset(self.ego)
        self._s_at_decision = s0
        self.goal_s = self._goal_s()
        if not s0 < self.goal_s <= r.length:
            raise ValueError(f"{self.scenario}: the goal (s = {self.goal_s:.1f} m) must lie on the ego's route "
                             f"ahead of its start (s = {s0:.1f} m, route length {r.length:.1f} m)")
        self.history = np.zeros((spec.ACTION_HISTORY, 2), dtype=np.float32)
        self._spawn_initial_traffic()
        self.traffic.update_poses()
        self.road = None  # built lazily for rendering
        obs = self._observe()
        return obs, self._info(obs)

    # ----------------------------------------------------------------------------- traffic
    @property
    def cars(self) -> list[Car]:
        """The background cars (the traffic's own list: scenarios spawn into it and read it)."""
        return self.traffic.cars if self.traffic is not None else []

    def spawn(self, route: int, s: float, speed: float | None = None, params: DriverParams | None = None,
              min_clearance: float = 10.0) -> Car | None:
        """Add a car at arc length ``s`` of ``route`` unless another agent is within ``min_clearance``."""
        return self.traffic.spawn(route, s, self._rng, speed, params, min_clearance)

    def spawn_interacting(self, candidates: list[int], n: int, jitter: float = 2.0,
                          v0_range: tuple[float, float] = (8.0, 13.0)) -> int:
        """Spawn up to ``n`` cars on ``candidates`` routes, each timed to reach a conflict with the
        ego's route about when the ego does (within +-``jitter`` s): this is what makes every
        episode interactive. Returns how many were placed."""
        e = self.ego
        placed = 0
        options = [cv for cv in self.traffic.views[e.route] if cv.other in candidates and cv.s_self > e.s + 5.0]
        for _ in range(n * 3):
            if placed >= n or not options:
                break
            cv = options[int(self._rng.integers(len(options)))]
            t_ego = (cv.s_self - e.s) / max(e.speed, 6.0)
            params = DriverParams.sample(self._rng, v0_range)
            v = params.v0 * float(self._rng.uniform(0.8, 1.0))
            s = cv.s_other - v * max(t_ego + float(self._rng.uniform(-jitter, jitter)), 0.5)
            if s < 0.0:
                s = float(self._rng.uniform(0.0, 10.0))
            if self.spawn(cv.other, s, v, params) is not None:
                placed += 1
        return placed

    # ----------------------------------------------------------------------------- privileged view
    def scene(self) -> SceneView:
        """A read-only, privileged view of the scene now (see ``env/scene.py``): the ego, its
        route, the other cars, the time and the traffic-rule queries the rule expert and failure
        analysis need. A policy sees only the observation."""
        if self.ego is None:
            raise RuntimeError("call reset() before scene()")
        return SceneView.capture(self.scenario, self.time, self.goal_s, self.ego,
                                 self._route_views[self.ego.route], self.traffic)

    # ----------------------------------------------------------------------------- step
    @staticmethod
    def check_action(action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,) = [steer, accel], got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def step(self, action):
        if self.ego is None:
            raise RuntimeError("call reset() before step()")
        a = self.check_action(action)
        self._s_at_decision = self.ego.s  # progress is measured per decision
        self._simulate(a)
        self.history = np.roll(self.history, 1, axis=0)
        self.history[0] = a
        self._on_ego_progress()
        obs = self._observe()
        reward = self._reward(a)
        terminated = self._is_terminated()
        truncated = self._is_truncated()
        return obs, reward, terminated, truncated, self._info(obs, a)

    def _simulate(self, action: np.ndarray) -> None:
        """The physics substeps of one decision (the ego, then the cars, then collisions); stops
        early once the ego has crashed."""
        frames = int(self.config["simulation_frequency"] // self.config["policy_frequency"])
        dt = 1.0 / self.config["simulation_frequency"]
        for _ in range(frames):
            self.ego.step(action, self.routes[self.ego.route], dt)
            self.traffic.take_ego_ticket()
            self.traffic.step(dt, self.time, self._mobil)
            self.traffic.check_collisions(self.time)
            self.time += dt
            self.steps += 1
            if self.ego.crashed:
                break

    # ----------------------------------------------------------------------------- reward, termination
    def _outcome(self) -> str | None:
        """How the episode ends in the current state: "crash", "out_of_road" or "success" (in that
        order of precedence: a goal reached while crashing or off the road is no success), or None."""
        if self.ego.crashed:
            return "crash"
        if self.out_of_road():
            return "out_of_road"
        if self.reached_goal():
            return "success"
        return None

    def _reward(self, action: np.ndarray) -> float:
        """MetaDrive's reward: per decision, ``PROGRESS_WEIGHT`` x metres of progress along the route
        (clipped to +-5) + ``SPEED_WEIGHT`` x speed / max speed; the decision that ends the episode
        gets ``SUCCESS_REWARD``, ``CRASH_PENALTY`` or ``OUT_OF_ROAD_PENALTY`` instead."""
        outcome = self._outcome()
        if outcome is not None:
            return float(TERMINAL_REWARD[outcome])
        progress = np.clip(self.ego.s - self._s_at_decision, -5.0, 5.0)
        return float(PROGRESS_WEIGHT * progress + SPEED_WEIGHT * self.ego.speed / spec.MAX_SPEED)

    def _is_terminated(self) -> bool:
        """Success, a crash, or the ego off the road ends the episode."""
        return self._outcome() is not None

    def _is_truncated(self) -> bool:
        """Never here: gymnasium's ``TimeLimit`` (``max_episode_steps`` of the registration) truncates."""
        return False

    def reached_goal(self) -> bool:
        return self.ego.s >= self.goal_s

    def out_of_road(self) -> bool:
        """Whether the ego's centre is beyond the drivable area's edge on either side of its route,
        i.e. more than half of the car is off the road.

        Judged from the centre on purpose: the edges are the road's boundaries (a lane line only
        where no lane lies beyond it), and a body-contact rule (MetaDrive ends an episode when the
        body touches a solid line) would end episodes in which a car merely clips a ring or entry
        line in a turn; measured with the rule expert, a body rule failed 30 % of its Intersection
        and all of its Roundabout episodes (docs/environment.md).
        """
        r = self.routes[self.ego.route]
        i = r.index(self.ego.s)
        lat = self.ego.lat
        return bool(lat > r.left_edge[i] or lat < -r.right_edge[i])

    # ----------------------------------------------------------------------------- observation
    def _observe(self) -> dict[str, np.ndarray]:
        """The policy's observation: ego state and navigation (``agent_pos``, spec.STATE_NAMES) and
        the ego-frame LiDAR (``environment_state``)."""
        e = self.ego
        r = self.routes[e.route]
        i = r.index(e.s)
        lane_heading = r.headings[i]
        state = np.empty(spec.STATE_DIM, dtype=np.float32)
        state[0] = e.speed / spec.MAX_SPEED
        state[1] = e.steering / spec.MAX_STEERING
        state[2] = wrap_to_pi(e.heading - lane_heading) / np.pi
        state[3] = e.lat / r.lane_width[i]
        state[4] = np.clip((r.left_edge[i] - e.lat) / spec.EDGE_SCALE, 0.0, 1.0)
        state[5] = np.clip((r.right_edge[i] + e.lat) / spec.EDGE_SCALE, 0.0, 1.0)
        state[6] = np.clip(e.yaw_rate, -1.0, 1.0)
        k = 7
        state[k : k + 2 * spec.ACTION_HISTORY] = self.history.reshape(-1)
        k += 2 * spec.ACTION_HISTORY
        wp = r.ahead_points(e.s, np.asarray(spec.NAV_WAYPOINT_DISTANCES)) - e.pos
        c, sn = np.cos(e.heading), np.sin(e.heading)
        fwd = wp[:, 0] * c + wp[:, 1] * sn
        left = -wp[:, 0] * sn + wp[:, 1] * c
        state[k : k + 2 * len(fwd)] = np.stack([fwd, left], axis=1).reshape(-1) / spec.NAV_SCALE
        k += 2 * len(fwd)
        state[k] = np.clip((self.goal_s - e.s) / spec.GOAL_SCALE, 0.0, 1.0)
        np.clip(state, -spec.STATE_BOUND, spec.STATE_BOUND, out=state)
        others = [(c_.pos, c_.heading) for c_ in self.cars]
        if self.config["lidar_doppler"]:
            vel = [(c_.v * np.cos(c_.heading), c_.v * np.sin(c_.heading)) for c_ in self.cars]
            ranges, doppler = lidar_scan(e.pos, e.heading, others, CAR_LENGTH, CAR_WIDTH, velocities=vel)
            return {"agent_pos": state, "environment_state": np.concatenate([ranges, doppler])}
        lidar = lidar_scan(e.pos, e.heading, others, CAR_LENGTH, CAR_WIDTH)
        return {"agent_pos": state, "environment_state": lidar}

    def _info(self, obs: dict, action: np.ndarray | None = None) -> dict:
        """What every step reports besides the observation (documented in docs/environment.md);
        ``termination`` is the outcome that ended the episode, None while it goes on."""
        e = self.ego
        outcome = self._outcome()
        return {
            "scenario": self.scenario,
            "is_success": outcome == "success",
            "crashed": bool(e.crashed),
            "out_of_road": self.out_of_road(),
            "speed": float(e.speed),
            "acceleration": float(e.acceleration),
            "steering": float(e.steering),
            "route_completion": float(np.clip(e.s / self.goal_s, 0.0, 1.0)),
            "termination": outcome,
            "n_vehicles": len(self.cars),
        }

    # ----------------------------------------------------------------------------- render
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self.config["offscreen_rendering"]:
            # SDL's default video driver probes for a display (printing "XDG_RUNTIME_DIR is
            # invalid" on a headless machine); its offscreen driver draws the same frames silently.
            # Not "dummy": highway-env's viewer then skips drawing and every frame is black.
            os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
        from highway_env.envs.common.graphics import EnvViewer  # pygame only when rendering

        if self.road is None:
            self.road = Road(network=self.network, np_random=None, record_history=False)
        vehicles = []
        ego_v = Vehicle(self.road, self.ego.pos, self.ego.heading, self.ego.speed)
        ego_v.color = CRASH_COLOR if self.ego.crashed else EGO_COLOR
        for c in self.cars:
            v = Vehicle(self.road, c.pos, c.heading, c.v)
            v.color = CRASH_COLOR if c.crashed_at is not None else CAR_COLOR
            vehicles.append(v)
        self.road.vehicles = [*vehicles, ego_v]
        self.controlled_vehicles = [ego_v]
        if self.viewer is None:
            self.viewer = EnvViewer(self)
        center = self.config["render_center"]
        self.viewer.observer_vehicle = _Center(center) if center is not None else ego_v
        self.viewer.display()
        # highway-env draws y downwards; flip so the picture is the usual x-right, y-up frame
        # in which positive steering turns left.
        return np.ascontiguousarray(self.viewer.get_image()[::-1])

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
            self.viewer = None
