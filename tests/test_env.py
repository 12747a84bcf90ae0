"""Behaviour of the driving envs: action mapping, LiDAR geometry, seeding, termination, errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import kdp_lerobot  # noqa: F401  (registers the envs)
from kdp_lerobot import spec
from kdp_lerobot.env import ENV_SPECS
from kdp_lerobot.env.lidar import lidar_scan
from kdp_lerobot.env.traffic import CAR_LENGTH, CAR_WIDTH
from kdp_lerobot.expert import RuleExpert

ENV_IDS = sorted(ENV_SPECS)


def empty_env(env_id="kdp_lerobot/InRamp-v0", seed=0):
    """An env with its traffic removed, for exact dynamics checks."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    env.unwrapped.cars.clear()
    env.unwrapped._on_ego_progress = lambda: None  # no triggered traffic either
    return env


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_spaces_and_observation(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert obs["agent_pos"].shape == (spec.STATE_DIM,) and obs["agent_pos"].dtype == np.float32
    assert obs["environment_state"].shape == (240,)
    assert np.all((obs["environment_state"] >= 0) & (obs["environment_state"] <= 1))
    assert env.action_space.shape == (2,)
    for key in ("is_success", "crashed", "out_of_road", "speed", "acceleration", "route_completion"):
        assert key in info
    assert env.spec.max_episode_steps == ENV_SPECS[env_id][1]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_passes_gymnasium_env_checker(env_id):
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make(env_id).unwrapped, skip_render_check=True)


def test_steering_mapping_full_left_is_40_degrees():
    env = empty_env()
    h0 = env.unwrapped.ego.heading
    _, _, _, _, info = env.step([1.0, 0.0])
    assert info["steering"] == pytest.approx(np.deg2rad(40.0))
    assert env.unwrapped.ego.heading > h0  # positive steering turns left (counter-clockwise)
    _, _, _, _, info = env.step([-0.5, 0.0])
    assert info["steering"] == pytest.approx(-np.deg2rad(20.0))


def test_throttle_and_brake_accelerations():
    env = empty_env()
    v0 = env.unwrapped.ego.speed
    _, _, _, _, info = env.step([0.0, 1.0])
    assert info["acceleration"] == pytest.approx(spec.MAX_THROTTLE_ACC)
    assert info["speed"] == pytest.approx(v0 + 0.1 * spec.MAX_THROTTLE_ACC)
    _, _, _, _, info = env.step([0.0, -0.5])
    assert info["acceleration"] == pytest.approx(-0.5 * spec.MAX_BRAKE_DEC)


def test_braking_never_reverses():
    env = empty_env()
    x_prev = env.unwrapped.ego.pos[0]
    for _ in range(30):
        _, _, term, trunc, info = env.step([0.0, -1.0])
        x = env.unwrapped.ego.pos[0]
        assert info["speed"] >= 0.0
        assert x >= x_prev - 1e-9  # never rolls backwards
        x_prev = x
    assert info["speed"] == 0.0


def test_speed_capped_at_80_kmh():
    env = empty_env("kdp_lerobot/InRamp-v0")
    top = 0.0
    for _ in range(80):
        obs, _, term, trunc, info = env.step([RuleExpert().steering(env.unwrapped.scene()), 1.0])
        top = max(top, info["speed"])
        if term or trunc:
            break
    assert top == pytest.approx(80 / 3.6)


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [0.0, 0.0, 0.0], [[0.0, 0.0]], 0.5])
def test_invalid_actions_raise_clear_errors(bad):
    env = empty_env()
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_out_of_range_actions_are_clipped():
    a, b = empty_env(seed=3), empty_env(seed=3)
    oa = a.step([5.0, 3.0])[0]
    ob = b.step([1.0, 1.0])[0]
    np.testing.assert_array_equal(oa["agent_pos"], ob["agent_pos"])


def test_step_before_reset_is_an_error():
    from kdp_lerobot.env.in_ramp import InRampEnv

    env = InRampEnv.__new__(InRampEnv)
    env.ego = None
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0, 0.0])


@pytest.mark.parametrize("heading", [0.0, 0.7, np.pi / 2, -2.0, np.pi])
def test_lidar_car_20m_ahead_reads_04_on_forward_ray(heading):
    ahead = np.array([np.cos(heading), np.sin(heading)])
    origin = np.array([12.0, -7.0])
    # the other car points along the ray, so its nearest face is 20 m from the sensor
    other = (origin + (20.0 + CAR_LENGTH / 2) * ahead, heading)
    scan = lidar_scan(origin, heading, [other], CAR_LENGTH, CAR_WIDTH)
    assert scan[0] == pytest.approx(0.4, abs=1e-6)
    assert scan[120] == 1.0  # nothing behind
    # to the left of the ego (ray 60 = +90 deg): the same car seen at 90 deg
    left = (origin + 10.0 * np.array([-ahead[1], ahead[0]]), heading)
    scan = lidar_scan(origin, heading, [left], CAR_LENGTH, CAR_WIDTH)
    assert scan[60] == pytest.approx((10.0 - CAR_WIDTH / 2) / 50.0, abs=1e-6)
    assert scan[180] == 1.0


def test_lidar_in_env_is_ego_frame():
    env = empty_env()
    u = env.unwrapped
    e = u.ego
    car = u.spawn(e.route, e.s + 20.0 + CAR_LENGTH, speed=0.0, min_clearance=0.0)
    car.pos = e.pos + (20.0 + CAR_LENGTH / 2) * np.array([np.cos(e.heading), np.sin(e.heading)])
    car.heading = e.heading
    obs = u._observe()
    assert obs["environment_state"][0] == pytest.approx(0.4, abs=1e-4)


@pytest.mark.parametrize("heading", [0.0, 2.5])
def test_lidar_doppler_reads_the_hit_cars_ground_relative_radial_speed(heading):
    fwd = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-fwd[1], fwd[0]])
    origin = np.array([3.0, 4.0])
    ahead = (origin + (20.0 + CAR_LENGTH / 2) * fwd, heading)  # on ray 0, coming closer at 10 m/s
    beside = (origin + 10.0 * left, heading)  # on ray 60, driving parallel: no radial speed
    behind = (origin - 15.0 * fwd, heading)  # on ray 120, standing still
    boxes, vel = [ahead, beside, behind], [-10.0 * fwd, 6.0 * fwd, (0.0, 0.0)]
    ranges, doppler = lidar_scan(origin, heading, boxes, CAR_LENGTH, CAR_WIDTH, velocities=vel)
    np.testing.assert_array_equal(ranges, lidar_scan(origin, heading, boxes, CAR_LENGTH, CAR_WIDTH))
    assert doppler.shape == (spec.LIDAR_RAYS,) and doppler.dtype == np.float32
    assert doppler[0] == pytest.approx(-10.0 / spec.MAX_SPEED, abs=1e-5)
    assert doppler[60] == pytest.approx(0.0, abs=1e-6)
    assert doppler[120] == 0.0
    assert np.all(doppler[ranges == 1.0] == 0.0)  # nothing hit, nothing moving
    far = lidar_scan(origin, heading, boxes, CAR_LENGTH, CAR_WIDTH, velocities=[(40.0, 0.0)] * 3)[1]
    assert np.abs(far).max() == pytest.approx(1.0)  # clipped to [-1, 1] (40 m/s > 80 km/h)
    assert lidar_scan(origin, heading, [], CAR_LENGTH, CAR_WIDTH, velocities=[])[1].tolist() == [0.0] * spec.LIDAR_RAYS


def test_lidar_doppler_env_option_appends_radial_speeds_and_keeps_the_episode():
    def run(config):
        env = gym.make("kdp_lerobot/Roundabout-v0", **({"config": config} if config else {}))
        obs, _ = env.reset(seed=7)
        expert, seen = RuleExpert(), [obs]
        for _ in range(40):
            obs, *_ = env.step(expert.act(env))
            seen.append(obs)
        return env, seen

    env, doppler = run({"lidar_doppler": True})
    _, plain = run(None)
    space = env.observation_space["environment_state"]
    assert space.shape == (spec.env_state_dim(True),) == (2 * spec.LIDAR_RAYS,)
    assert all(env.observation_space.contains(o) for o in doppler)
    for d, p in zip(doppler, plain):  # the option adds an input; it changes nothing else
        np.testing.assert_array_equal(d["environment_state"][: spec.LIDAR_RAYS], p["environment_state"])
        np.testing.assert_array_equal(d["agent_pos"], p["agent_pos"])
    assert any(np.any(o["environment_state"][spec.LIDAR_RAYS:] != 0.0) for o in doppler)  # ring traffic moves
    with pytest.raises(ValueError, match="lidar_doppler"):
        gym.make("kdp_lerobot/InRamp-v0", config={"lidar_doppler": "yes"})


def test_env_options_follow_the_feature_shapes():
    plain = {"observation.state": (spec.STATE_DIM,), "observation.environment_state": (spec.LIDAR_RAYS,)}
    doppler = {**plain, "observation.environment_state": (2 * spec.LIDAR_RAYS,)}
    assert spec.env_options(plain) == {} and spec.env_options(doppler) == {"lidar_doppler": True}
    assert spec.feature_mismatches(doppler, (2,)) == []
    (problem,) = spec.feature_mismatches({**plain, "observation.environment_state": (100,)}, (2,))
    assert "(100,)" in problem and "lidar_doppler=True" in problem
    assert spec.env_state_names(True)[spec.LIDAR_RAYS] == "doppler_0deg"


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_episode_bit_for_bit(env_id):
    def run(seed):
        env = gym.make(env_id)
        expert = RuleExpert()
        obs, _ = env.reset(seed=seed)
        trace = [obs["agent_pos"].copy(), obs["environment_state"].copy()]
        for _ in range(40):
            obs, r, term, trunc, _ = env.step(expert.act(env))
            trace += [obs["agent_pos"].copy(), obs["environment_state"].copy(), np.array([r])]
            if term or trunc:
                break
        return np.concatenate(trace)

    a, b, c = run(11), run(11), run(12)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_crash_terminates_with_penalty():
    env = empty_env()
    u = env.unwrapped
    e = u.ego
    u.spawn(e.route, e.s + 8.0, speed=0.0, min_clearance=0.0).params.v0 = 0.1
    for _ in range(30):
        _, r, term, trunc, info = env.step([0.0, 1.0])
        if term:
            break
    assert term and info["crashed"] and info["termination"] == "crash" and not info["is_success"]
    assert r == -5.0


def test_leaving_the_road_terminates():
    env = empty_env()
    for _ in range(60):
        _, r, term, trunc, info = env.step([-1.0, 0.5])
        if term:
            break
    assert term and info["out_of_road"] and info["termination"] == "out_of_road" and r == -5.0


def test_time_limit_truncates():
    env = gym.make("kdp_lerobot/InRamp-v0", max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, _, term, trunc, _ = env.step([0.0, -1.0])
    assert trunc and not term


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_expert_reaches_the_goal(env_id):
    env = gym.make(env_id)
    expert = RuleExpert()
    env.reset(seed=7)
    start = env.unwrapped.ego.s
    total = 0.0
    while True:
        _, r, term, trunc, info = env.step(expert.act(env))
        total += r
        if term or trunc:
            break
    assert info["is_success"] and info["termination"] == "success" and info["route_completion"] == 1.0
    # the return is dominated by the progress term: about one point per metre of route
    assert total > 0.9 * (env.unwrapped.goal_s - start)


# One seeded expert episode per scenario (seed 3, to its end), fixed from the code before the env was
# split into ego / traffic / scene modules: a refactor that changes any dynamics, rule, spawn or
# reward shows here. (steps, return, final ego position)
EXPERT_SEED_3 = {
    "kdp_lerobot/InRamp-v0": (280, 187.34624609188623, (150.49537359056546, -0.04884027602697877)),
    "kdp_lerobot/Intersection-v0": (106, 100.44561477944173, (40.337244085993596, -9.928066448782982)),
    "kdp_lerobot/Roundabout-v0": (259, 218.7230877839211, (-60.560011200768976, 3.9609335994773103)),
}


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_seeded_expert_episode_is_unchanged(env_id):
    env = gym.make(env_id)
    expert = RuleExpert()
    env.reset(seed=3)
    steps, total = 0, 0.0
    while True:
        _, r, term, trunc, info = env.step(expert.act(env))
        steps, total = steps + 1, total + r
        if term or trunc:
            break
    want_steps, want_return, want_pos = EXPERT_SEED_3[env_id]
    assert info["termination"] == "success"
    assert steps == want_steps
    assert total == pytest.approx(want_return, abs=1e-6)
    np.testing.assert_allclose(env.unwrapped.ego.pos, want_pos, rtol=0, atol=1e-6)


def test_render_returns_rgb_frames():
    env = gym.make("kdp_lerobot/Roundabout-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 5  # not a blank frame
    assert env.metadata["render_fps"] == 10


def test_bad_scenario_options_raise():
    with pytest.raises(ValueError, match="ego_exit"):
        gym.make("kdp_lerobot/Roundabout-v0", config={"ego_exit": 5})
    with pytest.raises(ValueError, match="ego_move"):
        gym.make("kdp_lerobot/Intersection-v0", config={"ego_move": "u-turn"})
    from kdp_lerobot.env.in_ramp import InRampEnv

    with pytest.raises(ValueError, match="render_mode"):
        InRampEnv(render_mode="human")  # gym.make would wrap rgb_array in HumanRendering instead


def test_docs_tables_match_the_code():
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "environment.md").read_text()
    assert spec.feature_table_markdown() in doc
    for env_id, (_, limit) in ENV_SPECS.items():
        assert f"| `{env_id}` | {limit} |" in doc


# -- what LeRobot reads, and correctness points of the env -------------------------------------
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_task_is_the_datasets_task_string(env_id):
    """lerobot-eval asks every env for `task_description` (and falls back to `task`); both must be
    the string the recorder writes into the dataset's task column."""
    from gymnasium.vector import AsyncVectorEnv

    env = gym.make(env_id)
    expected = spec.TASKS[env.unwrapped.scenario]
    assert env.unwrapped.task_description == expected and env.unwrapped.task == expected
    assert env.get_wrapper_attr("task_description") == expected  # through gym.make's wrappers
    vec = AsyncVectorEnv([lambda: gym.make(env_id)] * 2)  # what lerobot-eval builds for batch_size > 1
    try:
        assert list(vec.call("task_description")) == [expected] * 2
        assert list(vec.call("task")) == [expected] * 2
    finally:
        vec.close()


def test_in_ramp_goal_beyond_the_route_is_an_error(monkeypatch):
    """argmax over 'route point past the goal' is 0 when no point is: an episode won at reset."""
    from kdp_lerobot.env import in_ramp

    monkeypatch.setattr(in_ramp, "GOAL_X", 10_000.0)
    with pytest.raises(ValueError, match="before the goal"):
        gym.make("kdp_lerobot/InRamp-v0").reset(seed=0)


def test_goal_must_lie_ahead_on_the_route(monkeypatch):
    from kdp_lerobot.env.roundabout import RoundaboutEnv

    monkeypatch.setattr(RoundaboutEnv, "_goal_s", lambda self: 0.0)
    with pytest.raises(ValueError, match="goal"):
        gym.make("kdp_lerobot/Roundabout-v0").reset(seed=0)


def test_lateral_offset_is_divided_by_the_lanes_own_width():
    from highway_env.road.lane import StraightLane

    from kdp_lerobot.env.geometry import Piece, Route

    narrow = Route("narrow", [Piece(StraightLane([0, 0], [100, 0], width=3.0), 4.0, 4.0)])
    assert np.allclose(narrow.lane_width, 3.0)
    env = empty_env()
    u = env.unwrapped
    r = u.routes[u.ego.route]
    r.lane_width[:] = 3.0  # pretend the ego's lane is 3 m wide
    h = r.heading(u.ego.s)
    u.ego.pos = r.position(u.ego.s) + 0.75 * np.array([-np.sin(h), np.cos(h)])  # 0.75 m to the left
    u.ego.s, u.ego.lat = r.project(u.ego.pos, u.ego.s)
    assert u._observe()["agent_pos"][spec.STATE_NAMES.index("lateral_offset")] == pytest.approx(0.25, abs=1e-3)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_off_road_is_judged_from_the_cars_centre(side):
    """Documented rule: off the road once the centre is past the drivable edge (half the car out)."""
    env = empty_env()
    u = env.unwrapped
    r = u.routes[u.ego.route]
    i = r.index(u.ego.s)
    edge = r.left_edge[i] if side > 0 else r.right_edge[i]
    h = r.headings[i]
    normal = np.array([-np.sin(h), np.cos(h)])
    base = r.points[i]
    for offset, expected in ((edge - 0.2, False), (edge + 0.2, True)):
        u.ego.pos = base + side * offset * normal
        u.ego.s, u.ego.lat = r.project(u.ego.pos, u.ego.s)
        assert u.out_of_road() is expected, (side, offset)


def test_time_limit_cap_from_the_environment(monkeypatch):
    from kdp_lerobot.env.registration import MAX_STEPS_VAR, time_limit

    monkeypatch.setenv(MAX_STEPS_VAR, "25")
    assert time_limit(500) == 25 and time_limit(10) == 10
    monkeypatch.setenv(MAX_STEPS_VAR, "zero")
    with pytest.raises(ValueError, match=MAX_STEPS_VAR):
        time_limit(500)


def test_headless_render_is_silent_and_not_blank():
    """No SDL display probing (it prints 'XDG_RUNTIME_DIR is invalid'), and real pixels (SDL's
    'dummy' driver would make highway-env skip drawing)."""
    import os
    import subprocess
    import sys

    code = ("import gymnasium as gym, kdp_lerobot; e = gym.make('kdp_lerobot/Roundabout-v0', render_mode='rgb_array');"
            "e.reset(seed=0); f = e.render(); print('std', float(f.std()))")
    env = {k: v for k, v in os.environ.items() if k not in ("SDL_VIDEODRIVER", "XDG_RUNTIME_DIR")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "XDG_RUNTIME_DIR" not in proc.stdout + proc.stderr and "error" not in proc.stderr.lower()
    assert float(proc.stdout.split("std")[-1]) > 5
