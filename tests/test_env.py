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
        obs, _, term, trunc, info = env.step([RuleExpert().steering(env.unwrapped), 1.0])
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
