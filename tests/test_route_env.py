"""kdp_lerobot/Route-v0: the continuous route of blocks (env/route.py) gets the scenario envs' checks
(env checker, seeding, termination, LiDAR, spaces), plus block composition and road continuity."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import kdp_lerobot  # noqa: F401  (registers the envs)
from kdp_lerobot import spec
from kdp_lerobot.env.geometry import DS, find_conflicts, wrap_to_pi
from kdp_lerobot.env.registration import ROUTE_ENV_SPECS
from kdp_lerobot.env.route import BLOCK_TYPES, NEW_BLOCKS, ROUTE_TASK, TRAINED_BLOCKS
from kdp_lerobot.env.traffic import CAR_LENGTH
from kdp_lerobot.expert import RuleExpert

ROUTE = "kdp_lerobot/Route-v0"
SHORT = {"blocks": ["SCurve", "TJunction"]}  # a short route for the cheap checks


def make(config=None, **kwargs):
    return gym.make(ROUTE, config=dict(SHORT if config is None else config), **kwargs)


def empty(config=None, seed=0):
    """A route without traffic, for exact dynamics checks."""
    env = make(config)
    env.reset(seed=seed)
    u = env.unwrapped
    u.cars.clear()
    u._on_ego_progress = lambda: None
    return env


def drive(env, seed, max_steps=None):
    expert = RuleExpert()
    obs, info = env.reset(seed=seed)
    trace, steps = [obs["agent_pos"].copy(), obs["environment_state"].copy()], 0
    while True:
        obs, r, term, trunc, info = env.step(expert.act(env))
        trace += [obs["agent_pos"].copy(), obs["environment_state"].copy(), np.array([r])]
        steps += 1
        if term or trunc or (max_steps and steps >= max_steps):
            return np.concatenate(trace), info, steps


def test_spaces_equal_the_scenarios_and_registration():
    env, ref = make(), gym.make("kdp_lerobot/InRamp-v0")
    assert env.observation_space == ref.observation_space and env.action_space == ref.action_space
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert env.spec.max_episode_steps == ROUTE_ENV_SPECS[ROUTE][1]
    for key in ("is_success", "crashed", "out_of_road", "speed", "acceleration", "route_completion", "termination",
                "block_index", "block_type", "blocks_passed", "n_blocks", "route_blocks", "route_length"):
        assert key in info
    assert info["route_blocks"] == "SCurve,TJunction" and info["block_index"] == 0 and info["blocks_passed"] == 0


def test_passes_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    check_env(make().unwrapped, skip_render_check=True)


def test_same_seed_same_route_and_rollout():
    a_env, b_env = make({}), make({})  # the default five-block route
    ta, _, _ = drive(a_env, 11, max_steps=60)
    tb, _, _ = drive(b_env, 11, max_steps=60)
    np.testing.assert_array_equal(ta, tb)
    np.testing.assert_array_equal(a_env.unwrapped.routes[0].points, b_env.unwrapped.routes[0].points)
    a_env.reset(seed=12)
    assert not np.array_equal(a_env.unwrapped.routes[0].points.shape, b_env.unwrapped.routes[0].points.shape) or \
        not np.array_equal(a_env.unwrapped.routes[0].points, b_env.unwrapped.routes[0].points)


def test_default_route_has_every_block_type_once():
    env = make({})
    for seed in (0, 1):
        _, info = env.reset(seed=seed)
        assert sorted(info["route_blocks"].split(",")) == sorted(BLOCK_TYPES)
    assert set(TRAINED_BLOCKS) == {"InRamp", "Intersection", "Roundabout"} and len(NEW_BLOCKS) >= 2


def test_config_picks_block_count_and_mix():
    env = make({"n_blocks": 4, "block_types": ["s_curve", "TJunction"]})
    _, info = env.reset(seed=3)
    kinds = info["route_blocks"].split(",")
    assert len(kinds) == 4 == info["n_blocks"] and sorted(set(kinds)) == ["SCurve", "TJunction"]
    _, info = make({"blocks": ["Roundabout", "SCurve", "Roundabout"]}).reset(seed=0)
    assert info["route_blocks"] == "Roundabout,SCurve,Roundabout"
    with pytest.raises(ValueError, match="block type"):
        make({"blocks": ["Highway"]}).reset(seed=0)
    with pytest.raises(ValueError, match="goal_distance"):
        make({"goal_distance": "nowhere"}).reset(seed=0)


@pytest.mark.parametrize("seed", [0, 5])
def test_road_is_continuous_and_blocks_do_not_overlap(seed):
    env = make({})
    env.reset(seed=seed)
    u = env.unwrapped
    r = u.routes[0]
    step = np.linalg.norm(np.diff(r.points, axis=0), axis=1)
    assert step.max() < DS + 1e-6  # no jump anywhere along the ego's route
    assert np.abs(wrap_to_pi(np.diff(r.headings))).max() < 0.2  # no kink (0.2 rad per 0.5 m)
    assert u.blocks[0].s_start > 0 and all(a.s_end < b.s_start for a, b in zip(u.blocks, u.blocks[1:]))
    assert u.goal_s > u.blocks[-1].s_end and u.goal_s <= r.length
    # the conflicts found block by block are exactly the geometric conflicts of all routes together:
    # in particular no route of one block meets a route of another
    assert u.traffic.conflicts == find_conflicts(u.routes)


@pytest.mark.parametrize("kind", BLOCK_TYPES)
def test_expert_drives_every_block_type(kind):
    env = make({"blocks": [kind]})
    _, info, _ = drive(env, 2)
    assert info["termination"] == "success" and info["blocks_passed"] == 1 and info["route_completion"] == 1.0


def test_expert_completes_a_full_route_and_info_tracks_blocks():
    env = make({})
    expert = RuleExpert()
    _, info = env.reset(seed=0)
    seen, total = [], 0.0
    while True:
        _, r, term, trunc, info = env.step(expert.act(env))
        total += r
        if not seen or seen[-1] != (info["block_index"], info["block_type"]):
            seen.append((info["block_index"], info["block_type"]))
        if term or trunc:
            break
    assert info["is_success"] and info["termination"] == "success" and info["blocks_passed"] == info["n_blocks"] == 5
    assert [k for _, k in seen] == info["route_blocks"].split(",") and [i for i, _ in seen] == list(range(5))
    assert total > 0.9 * (env.unwrapped.goal_s - 8.0)  # about one point per metre of route


def test_lidar_is_ego_frame_on_the_route():
    env = empty()
    u = env.unwrapped
    for _ in range(30):  # into the first bend, heading no longer along x
        env.step([RuleExpert().steering(u.scene()), 0.3])
    e = u.ego
    car = u.spawn(e.route, e.s + 30.0, speed=0.0, min_clearance=0.0)
    car.pos = e.pos + (20.0 + CAR_LENGTH / 2) * np.array([np.cos(e.heading), np.sin(e.heading)])
    car.heading = e.heading
    assert u._observe()["environment_state"][0] == pytest.approx(0.4, abs=1e-4)


def test_crash_and_leaving_the_road_terminate_and_time_limit_truncates():
    env = empty()
    u = env.unwrapped
    u.spawn(u.ego.route, u.ego.s + 8.0, speed=0.0, min_clearance=0.0).params.v0 = 0.1
    for _ in range(30):
        _, r, term, trunc, info = env.step([0.0, 1.0])
        if term:
            break
    assert term and info["termination"] == "crash" and r == -5.0
    env = empty()
    for _ in range(60):
        _, r, term, trunc, info = env.step([-1.0, 0.5])
        if term:
            break
    assert term and info["termination"] == "out_of_road" and r == -5.0
    env = make(max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, _, term, trunc, _ = env.step([0.0, -1.0])
    assert trunc and not term


def test_goal_distance_is_the_next_checkpoint_or_the_route_end():
    k = spec.STATE_NAMES.index("goal_distance")
    for mode in ("checkpoint", "route"):
        env = make({"blocks": ["Intersection", "SCurve"], "goal_distance": mode})
        obs, _ = env.reset(seed=0)
        u = env.unwrapped
        target = u.blocks[0].checkpoint if mode == "checkpoint" else u.goal_s
        assert obs["agent_pos"][k] == pytest.approx(min((target - u.ego.s) / spec.GOAL_SCALE, 1.0), abs=1e-6)


@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_task_string_through_the_lerobot_env_config():
    import lerobot_policy_kdp  # noqa: F401
    from lerobot.envs.configs import EnvConfig

    env = make()
    assert env.unwrapped.task_description == ROUTE_TASK == env.unwrapped.task
    assert env.get_wrapper_attr("task_description") == ROUTE_TASK
    assert ROUTE_TASK not in spec.TASKS.values()  # no dataset episode carries it
    cfg = EnvConfig.get_choice_class("kdp_driving")(task="route")
    assert cfg.task == "Route-v0" and cfg.gym_id == ROUTE
    vec = cfg.create_envs(n_envs=1)["kdp_driving"][0]
    try:
        obs, _ = vec.reset(seed=0)
        assert obs["agent_pos"].shape == (1, spec.STATE_DIM) and obs["environment_state"].shape == (1, spec.LIDAR_RAYS)
        assert list(vec.call("task_description")) == [ROUTE_TASK]
        vec.step(np.zeros((1, 2), dtype=np.float32))
    finally:
        vec.close()


def test_benchmark_takes_the_route_and_reports_blocks():
    from kdp_lerobot.env.route import route_metrics_markdown
    from kdp_lerobot.evaluation.benchmark import ExpertActor, benchmark, scenarios_arg

    assert scenarios_arg("Route") == ["Route"] and scenarios_arg("in_ramp,route-v0") == ["InRamp", "Route"]
    assert scenarios_arg("all") == list(spec.SCENARIOS)  # "all" stays the trained scenarios
    result = benchmark(ExpertActor(), ["Route"], 1, seed=0, progress=False, max_episode_steps=30)
    m = result["summary"]["Route"]["route"]
    assert m["episodes"] == 1 and sorted(m["block_types"]) == sorted(BLOCK_TYPES)
    first = result["episodes"][0]["route"]
    assert first["outcome"] == "time_limit" and first["end_block"] == 0 and first["blocks_passed"] == 0
    assert m["block_types"][first["blocks"][0]]["time_limit"] == 1
    assert "| block type | in dataset |" in route_metrics_markdown(m)
