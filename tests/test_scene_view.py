"""The privileged scene view (``env.unwrapped.scene()``): read-only, faithful to the simulator, and
all the rule expert needs."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import kdp_lerobot  # noqa: F401  (registers the envs)
from kdp_lerobot import spec
from kdp_lerobot.env import ENV_SPECS
from kdp_lerobot.env.geometry import DS
from kdp_lerobot.expert import RuleExpert

ENV_IDS = sorted(ENV_SPECS)

# The rule expert's actions in one seeded episode (seed 3, to its end), recorded before it read the
# scene through the view (it read the simulator's attributes then): (steps, sum of a1, sum of a2,
# sum of |a1|, sum of |a2|).
EXPERT_ACTIONS_SEED_3 = {
    "kdp_lerobot/InRamp-v0": (280, 9.68460756960485, 21.78797397413291, 19.352182596066996, 62.64624538272619),
    "kdp_lerobot/Intersection-v0": (106, -20.3238495378755, 11.396991612855345, 20.323849537875507, 27.53115948336199),
    "kdp_lerobot/Roundabout-v0": (259, 15.577656617009783, 14.557566773655708, 46.88828872368322, 34.25134635918948),
}


def arrays_of(view):
    """Every array a view exposes, by name."""
    out = {"ego.pos": view.ego.pos, "cars.crashed": view.cars.crashed}
    for part in ("route", "cars"):
        obj = getattr(view, part)
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if isinstance(value, np.ndarray):
                out[f"{part}.{f.name}"] = value
    return out


def started(env_id, seed=5, steps=25):
    """An env some way into an expert episode, with cars around."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    expert = RuleExpert()
    for _ in range(steps):
        env.step(expert.act(env))
    return env


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_view_is_read_only(env_id):
    view = started(env_id).unwrapped.scene()
    arrays = arrays_of(view)
    assert len(arrays) == 14
    for name, a in arrays.items():
        assert not a.flags.writeable, name
        with pytest.raises(ValueError, match="read-only"):
            a[...] = 0
    for obj in (view, view.ego, view.route, view.cars):
        with pytest.raises(dataclasses.FrozenInstanceError):
            obj.time = 0.0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_view_matches_the_simulator(env_id):
    u = started(env_id).unwrapped
    view = u.scene()
    assert view.scenario == u.scenario and view.time == u.time and view.goal_s == u.goal_s
    e = u.ego
    for name in ("heading", "speed", "route", "s", "lat", "steering", "acceleration", "yaw_rate", "crashed"):
        assert getattr(view.ego, name) == getattr(e, name), name
    np.testing.assert_array_equal(view.ego.pos, e.pos)
    r = u.routes[e.route]
    assert view.route.name == r.name and view.route.length == r.length
    for name in ("points", "headings", "left_edge", "right_edge", "lane_width"):
        np.testing.assert_array_equal(getattr(view.route, name), getattr(r, name))
    for s in (0.0, 17.3, r.length + 4.0):
        np.testing.assert_array_equal(view.route.position(s, 0.5), r.position(s, 0.5))
        assert view.route.index(s) == r.index(s) and view.route.heading(s) == r.heading(s)
    cars = u.cars
    assert len(view.cars) == len(cars) > 0
    np.testing.assert_array_equal(view.cars.uid, [c.uid for c in cars])
    np.testing.assert_array_equal(view.cars.route, [c.route for c in cars])
    np.testing.assert_array_equal(view.cars.s, [c.s for c in cars])
    np.testing.assert_array_equal(view.cars.pos, [c.pos for c in cars])
    np.testing.assert_array_equal(view.cars.heading, [c.heading for c in cars])
    np.testing.assert_array_equal(view.cars.speed, [c.v for c in cars])
    np.testing.assert_array_equal(view.cars.crashed, [c.crashed_at is not None for c in cars])
    # the queries are the traffic's own rules, asked for the ego
    t = u.traffic
    pos, hdg, spd = t.agent_arrays()
    gap, v_lead = t.table.leaders(np.array([e.route]), np.array([e.s]), pos, hdg, spd, np.array([len(cars)]))
    assert view.leader() == (float(gap[0]), float(v_lead[0]))
    for gap_time in (1.8, 3.0):
        assert view.stop_distance(gap_time) == t.yield_distance(e.route, e.s, e.speed, t.ego_ticket, is_ego=True,
                                                               gap_time=gap_time)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_expert_through_the_view_acts_as_before(env_id):
    env = gym.make(env_id)
    expert = RuleExpert()
    env.reset(seed=3)
    actions = []
    while True:
        actions.append(expert.act(env))
        _, _, term, trunc, _ = env.step(actions[-1])
        if term or trunc:
            break
    a = np.array(actions, dtype=np.float64)
    steps, s1, s2, abs1, abs2 = EXPERT_ACTIONS_SEED_3[env_id]
    assert len(a) == steps
    np.testing.assert_allclose([*a.sum(0), *np.abs(a).sum(0)], [s1, s2, abs1, abs2], rtol=0, atol=1e-6)


def test_touching_the_view_does_not_change_the_simulation():
    """Two envs on the same seed and actions, one of them viewed and poked at every step."""
    env_id = "kdp_lerobot/Roundabout-v0"
    plain, viewed = gym.make(env_id), gym.make(env_id)
    plain.reset(seed=2)
    viewed.reset(seed=2)
    expert = RuleExpert()
    u = viewed.unwrapped
    for _ in range(60):
        action = expert.act(plain)
        view = u.scene()
        assert not np.shares_memory(view.ego.pos, u.ego.pos)  # per-step state is copied
        for a in arrays_of(view).values():
            with pytest.raises(ValueError):
                a += 1.0
            a.copy()[...] = 0.0  # a copy is the caller's to change
        view.route.position(view.ego.s)[:] = 0.0  # lookups return new arrays
        view.leader(), view.stop_distance(0.0), view.recent_crash_partners(10.0)
        out_p, out_v = plain.step(action), viewed.step(action)
        np.testing.assert_array_equal(out_p[0]["agent_pos"], out_v[0]["agent_pos"])
        np.testing.assert_array_equal(out_p[0]["environment_state"], out_v[0]["environment_state"])
        assert out_p[1:] == out_v[1:]
        if out_p[2] or out_p[3]:
            break


def test_a_stale_view_keeps_its_fields_but_refuses_queries():
    env = started("kdp_lerobot/InRamp-v0", steps=5)
    view = env.unwrapped.scene()
    s, pos = view.ego.s, view.ego.pos.copy()
    env.step([0.0, 1.0])
    assert view.ego.s == s and np.array_equal(view.ego.pos, pos)
    assert env.unwrapped.scene().ego.s > s
    with pytest.raises(RuntimeError, match="stale"):
        view.leader()
    with pytest.raises(RuntimeError, match="stale"):
        view.stop_distance()


def test_recent_crash_partners_are_the_cars_the_ego_hit():
    env = gym.make("kdp_lerobot/InRamp-v0")
    env.reset(seed=0)
    u = env.unwrapped
    u.cars.clear()
    u._on_ego_progress = lambda: None
    e = u.ego
    u.spawn(e.route, e.s + 40.0, speed=0.0, min_clearance=0.0)  # far: never hit
    target = u.spawn(e.route, e.s + 8.0, speed=0.0, min_clearance=0.0)
    target.params.v0 = 0.1
    assert len(u.scene().recent_crash_partners(0.2)) == 0
    for _ in range(30):
        _, _, term, _, info = env.step([0.0, 1.0])
        if term:
            break
    assert info["crashed"]
    view = u.scene()
    hit = view.recent_crash_partners(0.2)
    assert view.cars.uid[hit].tolist() == [target.uid]
    assert view.cars.crashed.tolist() == [False, True] and abs(view.cars.crashed_at[hit[0]] - view.time) < 0.2


def test_give_way_lists_its_cars_and_a_sight_range_ignores_the_farther_ones():
    """``triggers`` names the cars the ego gives way to; with a ``sight`` shorter than the
    distance to all of them it no longer gives way to them, and a sight beyond all of them changes
    nothing. The ``sighted`` expert style passes the LiDAR's range."""
    from kdp_lerobot.expert import RuleExpert, expert_config

    env = gym.make(spec.env_id("Roundabout"))
    expert = RuleExpert(expert_config("smooth"))
    found = None
    for seed in range(100000, 100010):
        env.reset(seed=seed)
        u = env.unwrapped
        for _ in range(400):
            t = u.traffic
            triggers: list = []
            stop = t.ego_stop_distance(3.0, triggers)
            if np.isfinite(stop) and len(triggers) == 1:
                found = (u, t, stop, triggers[0])
                break
            if any(env.step(expert.act(env))[2:4]):
                break
        if found:
            break
    assert found, "the expert gives way to one car in some Roundabout episode"
    u, t, stop, (route, s_o) = found
    assert any(c.route == route and c.s == s_o for c in u.cars)
    far = float(np.hypot(*(t.routes[route].position(s_o) - u.ego.pos)))
    assert t.ego_stop_distance(3.0, sight=far + 1.0) == stop == u.scene().stop_distance(3.0)
    assert t.ego_stop_distance(3.0, sight=far - 1.0) > stop
    assert expert_config("sighted").sight_range == spec.LIDAR_RANGE
    env.close()


def test_cars_whose_plans_do_not_show_are_given_way_to_as_if_on_the_conflicting_route():
    """``Traffic.along`` maps where two routes run together; ``agents_like`` places the cars of other
    routes there; with ``unseen_plans`` the ego gives way to a ring car that could pass its entry
    although its route takes the exit before (the ``planless`` expert style)."""
    from kdp_lerobot.expert import RuleExpert, expert_config

    env = gym.make(spec.env_id("Roundabout"))
    expert = RuleExpert(expert_config("sighted"))
    env.reset(seed=0)
    u = env.unwrapped
    t = u.traffic
    route_of = u.route_of
    # on the ring, arm 3 -> exit 2 and arm 2 -> exit 2 share the middle lane from arm 3 to arm 0
    a, b = route_of[3, 2], route_of[2, 2]
    along = t.along(a, b)
    shared = np.isfinite(along)
    assert 0 < shared.sum() < len(along) and not shared[0] and not shared[-1]
    i = int(np.flatnonzero(shared)[len(np.flatnonzero(shared)) // 2])
    assert np.hypot(*(t.routes[b].position(along[i]) - t.routes[a].points[i])) < 0.5
    same = t.along(a, a)
    np.testing.assert_allclose(same, np.arange(len(same)) * DS, atol=DS)
    # a planless ego gives way where the sighted one goes, to a car that only could be on the route
    found = None
    for seed in range(20):
        env.reset(seed=seed)
        for _ in range(500):
            triggers: list = []
            plain = t.ego_stop_distance(3.0, sight=spec.LIDAR_RANGE)
            blind = t.ego_stop_distance(3.0, triggers, sight=spec.LIDAR_RANGE, unseen_plans=True)
            assert blind <= plain  # it gives way to a superset of the agents
            if blind < plain and triggers:
                found = (plain, blind, triggers)
                break
            if any(env.step(expert.act(env))[2:4]):
                break
        if found:
            break
    assert found, "a planless ego gives way where the sighted one goes in some Roundabout episode"
    plain, blind, triggers = found
    assert u.scene().stop_distance(3.0, spec.LIDAR_RANGE, unseen_plans=True) == blind
    like = {(r, round(s_o, 6)) for r in {r for r, _ in triggers}
            for s_o, *_ in t.agents_like(r)}
    assert all((r, round(s_o, 6)) in like for r, s_o in triggers)
    # at least one trigger is a car of another route, placed where it would be on the trigger's route
    assert any(not any(c.route == r and c.s == s_o for c in u.cars) for r, s_o in triggers)
    cfg = expert_config("planless")
    assert cfg.unseen_plans and cfg.sight_range == spec.LIDAR_RANGE and not expert_config("sighted").unseen_plans
    env.close()
