"""RPID: a rule-based driver that sees only the policy's observation.

Rotation-Projection IDM, after the rule-based baseline of the KDP paper (its reference
``hu2019trajectory``). Unlike the privileged :class:`~kdp_lerobot.expert.RuleExpert`, it reads
nothing but the observation dict the env hands a policy (``agent_pos``: ego state + navigation,
``environment_state``: the 240-ray LiDAR) and its own memory of the previous decision. The exact
rule, its parameters and its results are in ``docs/baselines.md``. In short:

- **path**: the polyline from the ego through the five navigation waypoints (5..40 m ahead along
  the route, ego frame), extended straight past the last one;
- **lateral**: pure pursuit on that path (look-ahead ``5 m + 0.6 s x speed``), through the
  kinematic bicycle's 5 m wheelbase;
- **target speed**: ``desired_speed``, capped by ``max_lateral_acc`` in the curves the waypoints
  show (circle through three consecutive waypoints), with room to brake to them;
- **rotation projection**: every LiDAR hit point is rotated into the frame of the path segment
  nearest to it, giving its arc length along the path and its lateral offset; hits within the
  corridor ``|offset| < corridor_half_width`` are obstacles on the path, the nearest is the IDM
  leader (gap = its arc length minus the ego's half length), and the leader's speed along the
  path comes from the change of that gap between decisions; hits just outside the corridor
  (``side_band``) beside the ego's front count as a leader at least 1 m away;
- **gap acceptance**: LiDAR hits are grouped into objects, tracked from one scan to the next
  (ego motion compensated from speed and yaw rate), and their velocity estimated; an object whose
  constant-velocity prediction enters the corridor while the ego would occupy that stretch of
  path (plus ``accept_margin`` seconds) puts a virtual stationary obstacle before that point,
  unless the ego can no longer stop before it (``commit_dec``); a conflict must be seen on
  ``confirm_decisions`` decisions in a row, the stop point is then held in place, and releasing it
  takes ``release_margin`` more seconds of gap (hysteresis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kdp_lerobot import spec

DT = 0.1  # s between decisions (10 Hz)
WHEELBASE = 5.0  # m, the kinematic bicycle's (docs/environment.md: "5 m wheelbase")
EGO_HALF_LENGTH = 2.5  # m, the LiDAR is at the car's centre
CAR_HALF_WIDTH = 1.0  # m

_I = {name: i for i, name in enumerate(spec.STATE_NAMES)}
_WP_IDX = [(_I[f"waypoint_{d:g}m.forward"], _I[f"waypoint_{d:g}m.left"]) for d in spec.NAV_WAYPOINT_DISTANCES]
_RAY_ANGLES = np.arange(spec.LIDAR_RAYS) * (2.0 * np.pi / spec.LIDAR_RAYS)
_RAY_DIRS = np.stack([np.cos(_RAY_ANGLES), np.sin(_RAY_ANGLES)], axis=1)


@dataclass
class RPIDConfig:
    desired_speed: float = 11.0  # m/s on straight road
    max_lateral_acc: float = 2.0  # m/s^2, sets the speed in curves
    lookahead_min: float = 5.0  # m, pure pursuit
    lookahead_gain: float = 0.6  # s
    # IDM
    time_gap: float = 1.5  # s
    min_gap: float = 3.0  # m (s0)
    max_acc: float = 2.5  # m/s^2
    comfort_dec: float = 3.0  # m/s^2
    # rotation projection
    corridor_half_width: float = 1.6  # m: half the car width (1.0) + 0.6 m margin
    max_range_along: float = 60.0  # m of path searched for a leader
    side_band: float = 0.5  # m beyond the corridor: hits there beside the ego's front are leaders too
    max_closing_speed: float = 15.0  # m/s, clip of |d gap / dt|
    speed_smoothing: float = 0.5  # weight of the new leader-speed estimate (EMA)
    # gap acceptance from LiDAR tracks
    gap_acceptance: bool = True
    horizon: float = 4.0  # s of constant-velocity prediction
    min_object_speed: float = 2.0  # m/s: slower objects are not predicted
    conflict_half_width: float = 3.5  # m: corridor + the other car's half length + margin
    accept_margin: float = 1.5  # s of margin either side of the ego's occupancy of the conflict
    release_margin: float = 1.0  # s added to accept_margin while the ego is yielding (hysteresis)
    go_acc: float = 1.5  # m/s^2 the ego is assumed to accelerate with when it goes
    stop_before: float = 2.0  # m between the ego's front and the conflict zone when yielding
    stop_min_gap: float = 1.0  # m, IDM s0 towards the stop point (stop_before is the margin)
    confirm_decisions: int = 2  # a conflict must be seen this many decisions in a row to yield
    commit_dec: float = 6.0  # m/s^2: if stopping before the zone needs more, the ego goes on
    track_gate: float = 3.0  # m: max distance to associate an object between scans
    cluster_jump: float = 2.0  # m: consecutive rays further apart than this are separate objects


@dataclass
class _Track:
    centroid: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    age: int = 0


def _idm(v: float, gap: float, v_lead: float, cfg: RPIDConfig, v0: float, s0: float | None = None) -> float:
    s0 = cfg.min_gap if s0 is None else s0
    free = 1.0 - (max(v, 0.0) / max(v0, 0.1)) ** 4
    if not math.isfinite(gap):
        return cfg.max_acc * free
    s_star = s0 + max(0.0, v * cfg.time_gap + v * (v - v_lead) / (2.0 * math.sqrt(cfg.max_acc * cfg.comfort_dec)))
    return cfg.max_acc * (free - (s_star / max(gap, 0.1)) ** 2)


class Path:
    """The polyline from the ego (origin of the ego frame) through the waypoints, extended."""

    def __init__(self, waypoints: np.ndarray, extend: float = 40.0):
        pts = np.vstack([[0.0, 0.0], waypoints])
        # drop repeated points (route end: the waypoints are clamped there)
        keep = [0]
        for i in range(1, len(pts)):
            if np.linalg.norm(pts[i] - pts[keep[-1]]) > 0.5:
                keep.append(i)
        pts = pts[keep]
        if len(pts) < 2:
            pts = np.array([[0.0, 0.0], [1.0, 0.0]])
        d = pts[-1] - pts[-2]
        pts = np.vstack([pts, pts[-1] + extend * d / np.linalg.norm(d)])
        self.points = pts
        seg = np.diff(pts, axis=0)
        self.lengths = np.linalg.norm(seg, axis=1)
        self.dirs = seg / self.lengths[:, None]
        self.cum = np.concatenate([[0.0], np.cumsum(self.lengths)])

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation projection of points ``p`` (N, 2, ego frame): (arc length along the path,
        signed lateral offset, left positive), each point rotated into the frame of its nearest
        segment. The first segment extends backwards and the last forwards without limit."""
        rel = p[:, None, :] - self.points[None, :-1, :]  # (N, S, 2)
        t = np.einsum("nsk,sk->ns", rel, self.dirs)
        lat = rel[..., 1] * self.dirs[None, :, 0] - rel[..., 0] * self.dirs[None, :, 1]
        lo = np.zeros_like(self.lengths)
        hi = self.lengths.copy()
        lo[0], hi[-1] = -np.inf, np.inf
        tc = np.clip(t, lo, hi)
        dist = np.hypot(t - tc, lat)
        j = np.argmin(dist, axis=1)
        n = np.arange(len(p))
        return self.cum[j] + tc[n, j], lat[n, j]

    def point_at(self, s: float) -> np.ndarray:
        j = int(np.clip(np.searchsorted(self.cum, s) - 1, 0, len(self.lengths) - 1))
        return self.points[j] + (s - self.cum[j]) * self.dirs[j]


class RPIDDriver:
    """``action = driver.act(obs)`` from an observation dict only; ``reset()`` between episodes."""

    def __init__(self, config: RPIDConfig | None = None):
        self.config = config or RPIDConfig()
        self.reset()

    def reset(self) -> None:
        self._prev_gap: float | None = None
        self._lead_speed: float | None = None
        self._tracks: list[_Track] = []
        self._prev_speed: float | None = None
        self._yielding = False
        self._conflicts = 0
        self._stop: float | None = None  # the stop point being held (m from the ego's front)
        self.debug: dict = {}

    # ------------------------------------------------------------------ parts
    @staticmethod
    def waypoints(state: np.ndarray) -> np.ndarray:
        return np.array([[state[i], state[j]] for i, j in _WP_IDX], dtype=np.float64) * spec.NAV_SCALE

    def steering(self, path: Path, v: float) -> float:
        cfg = self.config
        ld = cfg.lookahead_min + cfg.lookahead_gain * v
        x, y = path.point_at(ld)
        curvature = 2.0 * y / max(x * x + y * y, 1e-6)
        delta = math.atan(curvature * WHEELBASE)
        return float(np.clip(delta / spec.MAX_STEERING, -1.0, 1.0))

    def target_speed(self, wp: np.ndarray) -> float:
        """``desired_speed`` capped by the curvature of the circles through consecutive waypoints."""
        cfg = self.config
        v = cfg.desired_speed
        dists = spec.NAV_WAYPOINT_DISTANCES
        for k in range(len(wp) - 2):
            a, b, c = wp[k], wp[k + 1], wp[k + 2]
            ab, bc, ca = np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c)
            if min(ab, bc, ca) < 0.5:
                continue
            cross = abs((b - a)[0] * (c - a)[1] - (b - a)[1] * (c - a)[0])
            kappa = 2.0 * cross / (ab * bc * ca)
            if kappa > 1e-4:
                v_curve = math.sqrt(cfg.max_lateral_acc / kappa)
                v = min(v, math.sqrt(v_curve**2 + 2.0 * cfg.comfort_dec * max(dists[k] - 5.0, 0.0)))
        return float(v)

    @staticmethod
    def hit_points(lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ray indices, ego-frame points) of the rays that hit something."""
        idx = np.flatnonzero(lidar < 0.999)
        return idx, _RAY_DIRS[idx] * (lidar[idx, None].astype(np.float64) * spec.LIDAR_RANGE)

    def objects(self, idx: np.ndarray, pts: np.ndarray) -> list[np.ndarray]:
        """Hit points grouped into objects: runs of adjacent rays (wrapping at 360 deg) whose hit
        points are within ``cluster_jump`` of each other."""
        if len(idx) == 0:
            return []
        groups: list[list[int]] = [[0]]
        for k in range(1, len(idx)):
            if idx[k] == idx[k - 1] + 1 and np.linalg.norm(pts[k] - pts[k - 1]) < self.config.cluster_jump:
                groups[-1].append(k)
            else:
                groups.append([k])
        if len(groups) > 1 and idx[0] == 0 and idx[-1] == spec.LIDAR_RAYS - 1 \
                and np.linalg.norm(pts[0] - pts[-1]) < self.config.cluster_jump:
            groups[0] = groups.pop() + groups[0]
        return [pts[g] for g in groups]

    def track(self, objects: list[np.ndarray], v: float, yaw_rate: float) -> list[_Track]:
        """Associate this scan's objects with the previous scan's tracks (moved into the current
        ego frame by the ego's own motion) and update their velocities (ground-relative, axes of
        the current ego frame)."""
        cfg = self.config
        v_prev = v if self._prev_speed is None else self._prev_speed
        dpsi = yaw_rate * DT
        step = 0.5 * (v + v_prev) * DT
        t = step * np.array([math.cos(dpsi / 2), math.sin(dpsi / 2)])
        c, s = math.cos(-dpsi), math.sin(-dpsi)
        rot = np.array([[c, -s], [s, c]])
        prev = [(_Track(rot @ (tr.centroid - t), rot @ tr.velocity, tr.age)) for tr in self._tracks]
        used = set()
        out = []
        for o in objects:
            cen = o.mean(axis=0)
            best, bd = None, cfg.track_gate
            for k, tr in enumerate(prev):
                if k in used:
                    continue
                d = np.linalg.norm(cen - (tr.centroid + tr.velocity * DT))
                if d < bd:
                    best, bd = k, d
            if best is None:
                out.append(_Track(cen))
                continue
            used.add(best)
            tr = prev[best]
            raw = (cen - tr.centroid) / DT
            sp = np.linalg.norm(raw)
            if sp > 20.0:
                raw *= 20.0 / sp
            vel = raw if tr.age == 0 else 0.6 * tr.velocity + 0.4 * raw
            out.append(_Track(cen, vel, tr.age + 1))
        return out

    def yield_distance(self, path: Path, tracks: list[_Track], v: float, v0: float) -> float:
        """Distance from the ego's front to where it must stop for a predicted conflict (inf: go)."""
        cfg = self.config
        ts = np.arange(0.0, cfg.horizon + 1e-9, 0.2)
        margin = cfg.accept_margin + (cfg.release_margin if self._yielding else 0.0)
        stop = math.inf
        for tr in tracks:
            if tr.age < 2 or np.linalg.norm(tr.velocity) < cfg.min_object_speed:
                continue
            pred = tr.centroid[None, :] + ts[:, None] * tr.velocity[None, :]
            s_p, lat_p = path.project(pred)
            inside = (np.abs(lat_p) < cfg.conflict_half_width) & (s_p > 0.0) & (s_p < cfg.max_range_along)
            if not inside.any():
                continue
            k_in = int(np.argmax(inside))
            if k_in == 0:
                continue  # already on the path: the leader rule handles it
            t_in = ts[k_in]
            k_out = k_in + int(np.argmin(inside[k_in:])) if not inside[k_in:].all() else len(ts) - 1
            t_out = ts[k_out] if not inside[k_in:].all() else math.inf
            s_c = float(s_p[k_in:k_out + 1][inside[k_in:k_out + 1]].min())
            # ego front reaches the zone at s_c - half width, its rear leaves it at s_c + half width
            d_in = max(s_c - cfg.conflict_half_width - EGO_HALF_LENGTH, 0.0)
            d_out = s_c + cfg.conflict_half_width + EGO_HALF_LENGTH
            te_in = _time_to_cover(d_in, v, cfg.go_acc, v0)
            te_out = _time_to_cover(d_out, v, cfg.go_acc, v0)
            if t_in < te_out + margin and t_out > te_in - margin:
                d_stop = s_c - cfg.conflict_half_width - EGO_HALF_LENGTH - cfg.stop_before
                # committed: it cannot stop before the zone at full braking, so it goes on
                if d_stop < v * v / (2.0 * cfg.commit_dec) - 0.5:
                    continue
                stop = min(stop, max(d_stop, 0.0))
        return stop

    # ------------------------------------------------------------------ decision
    def act(self, obs: dict) -> np.ndarray:
        cfg = self.config
        state = np.asarray(obs["agent_pos"], dtype=np.float64).reshape(-1)
        lidar = np.asarray(obs["environment_state"], dtype=np.float64).reshape(-1)
        if state.shape != (spec.STATE_DIM,) or lidar.shape != (spec.LIDAR_RAYS,):
            raise ValueError(f"RPID expects agent_pos ({spec.STATE_DIM},) and environment_state "
                             f"({spec.LIDAR_RAYS},), got {state.shape} and {lidar.shape}")
        v = float(spec.ego_speed(state))
        yaw_rate = float(state[_I["yaw_rate"]])
        wp = self.waypoints(state)
        path = Path(wp)
        a1 = self.steering(path, v)
        v0 = self.target_speed(wp)

        # rotation projection of every LiDAR hit onto the path: the leader
        idx, pts = self.hit_points(lidar)
        gap = math.inf
        if len(pts):
            s_h, lat_h = path.project(pts)
            on = (np.abs(lat_h) < cfg.corridor_half_width) & (s_h > 0.0) & (s_h < cfg.max_range_along)
            if on.any():
                gap = float(s_h[on].min()) - EGO_HALF_LENGTH
            # a car alongside the ego's front, just outside the corridor, is about to be in it
            side = ((np.abs(lat_h) < cfg.corridor_half_width + cfg.side_band)
                    & (s_h > 0.0) & (s_h <= 2 * EGO_HALF_LENGTH))
            if side.any():
                gap = min(gap, max(float(s_h[side].min()) - EGO_HALF_LENGTH, 1.0))
        v_lead = v
        if math.isfinite(gap):
            if self._prev_gap is not None and abs(gap - self._prev_gap) < cfg.max_closing_speed * DT * 2:
                rate = float(np.clip((gap - self._prev_gap) / DT, -cfg.max_closing_speed, cfg.max_closing_speed))
                est = max(v + rate, 0.0)
                prev = est if self._lead_speed is None else self._lead_speed
                self._lead_speed = cfg.speed_smoothing * est + (1 - cfg.speed_smoothing) * prev
            else:
                self._lead_speed = None  # a new leader: no speed yet
            v_lead = self._lead_speed if self._lead_speed is not None else 0.0
        else:
            self._lead_speed = None
        self._prev_gap = gap if math.isfinite(gap) else None
        acc = _idm(v, gap, v_lead, cfg, v0)

        # gap acceptance at conflicts from tracked LiDAR objects
        tracks = self.track(self.objects(idx, pts), v, yaw_rate)
        stop = math.inf
        if cfg.gap_acceptance:
            stop = self.yield_distance(path, tracks, v, v0)
            self._conflicts = self._conflicts + 1 if math.isfinite(stop) else 0
            self._yielding = math.isfinite(stop) and (self._yielding or self._conflicts >= cfg.confirm_decisions)
            if self._yielding:
                # hold the stop point where it was (it moves towards the ego as the ego drives on)
                if self._stop is not None:
                    stop = min(stop, max(self._stop - v * DT, 0.0))
                self._stop = stop
                # IDM towards a standing obstacle at the stop point, but never braking harder than
                # 1.2 x what stopping there takes (IDM alone brakes needlessly hard when it is close)
                need = v * v / (2.0 * max(stop, 0.1))
                acc = min(acc, max(_idm(v, stop, 0.0, cfg, v0, cfg.stop_min_gap), -1.2 * need))
            else:
                self._stop = None
        self._tracks = tracks
        self._prev_speed = v
        self.debug = {"gap": gap, "v_lead": v_lead, "stop": stop, "yielding": self._yielding, "v0": v0, "acc": acc}
        a2 = acc / spec.MAX_THROTTLE_ACC if acc >= 0 else acc / spec.MAX_BRAKE_DEC
        return np.array([a1, np.clip(a2, -1.0, 1.0)], dtype=np.float32)


def _time_to_cover(d: float, v: float, a: float, v_max: float) -> float:
    """Time to drive ``d`` metres from speed ``v`` accelerating at ``a`` up to ``v_max``."""
    if d <= 0:
        return 0.0
    v_max = max(v_max, v, 0.5)
    t_acc = (v_max - v) / a
    d_acc = v * t_acc + 0.5 * a * t_acc * t_acc
    if d <= d_acc:
        return (-v + math.sqrt(v * v + 2 * a * d)) / a
    return t_acc + (d - d_acc) / v_max
