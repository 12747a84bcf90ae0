"""Can the policy see what its teacher yields to? The expert's give-way decisions against the LiDAR.

    .venv/bin/python scripts/yield_visibility.py --scenario Roundabout --episodes 100 --out docs/results/yield_visibility_roundabout.json

The rule expert (smooth style, the labeler of the training data) drives ``--episodes`` episodes
(seeds ``--seed-base`` + i). At every decision where its traffic rules make it give way
(``Traffic.ego_stop_distance`` with the expert's 3 s margin is finite) the script lists the cars it
gives way to and asks of each whether the ego's LiDAR sees it: a car is *seen* when removing it
from the scene changes at least one of the 240 rays (it is hit first by some ray within the
50 m range). A give-way decision counts as *binding* when the stop point, not the car ahead, sets
the expert's accelerator. A binding decision none of whose cars is seen is a label the current
observation cannot explain: the car is either beyond the LiDAR's range or hidden behind another
car (``beyond range`` when every such car is farther than 50 m, else ``occluded``).

Prints one table per ego route (e.g. ``arm0_exit3``, the Roundabout's third exit) and writes the
counts as JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import numpy as np
from tqdm import tqdm

from kdp_lerobot import spec


def seen_by_lidar(env, car_indices: list[int]) -> list[bool]:
    """For each car index: does removing that car change the ego's LiDAR scan?"""
    from kdp_lerobot.env.lidar import lidar_scan
    from kdp_lerobot.env.traffic import CAR_LENGTH, CAR_WIDTH

    e, cars = env.ego, env.cars
    boxes = [(c.pos, c.heading) for c in cars]
    full = lidar_scan(e.pos, e.heading, boxes, CAR_LENGTH, CAR_WIDTH)
    out = []
    for j in car_indices:
        rest = boxes[:j] + boxes[j + 1:]
        out.append(bool(np.any(full < lidar_scan(e.pos, e.heading, rest, CAR_LENGTH, CAR_WIDTH))))
    return out


def episode(env, expert, seed: int) -> list[dict]:
    """Every binding give-way decision of one expert episode."""
    from kdp_lerobot.env.traffic import DriverParams, idm_acceleration

    env.reset(seed=seed)
    base = env.unwrapped
    cfg = expert.config
    rows = []
    done = False
    while not done:
        traffic, e = base.traffic, base.ego
        triggers: list = []
        stop = traffic.ego_stop_distance(cfg.yield_gap_time, triggers)
        if np.isfinite(stop) and triggers:
            scene = base.scene()
            params = DriverParams(expert.target_speed(scene), cfg.time_gap, cfg.max_acc, cfg.comfort_dec, cfg.min_gap, 0.0)
            gap, v_lead = scene.leader()
            binding = idm_acceleration(e.speed, max(stop, 0.0), 0.0, params) < idm_acceleration(e.speed, gap, v_lead, params)
            if binding:
                idx = []
                for route, s_o in triggers:
                    j = next((k for k, c in enumerate(base.cars) if c.route == route and c.s == s_o), None)
                    if j is not None:
                        idx.append(j)
                seen = seen_by_lidar(base, idx)
                dist = [float(np.hypot(*(base.cars[j].pos - e.pos))) for j in idx]
                rows.append({"ego_route": base.routes[e.route].name, "ego_s": round(float(e.s), 1),
                             "ego_speed": round(float(e.speed), 2), "seen": seen,
                             "distance": [round(d, 1) for d in dist]})
        _, _, term, trunc, _ = env.step(expert.act(env))
        done = term or trunc
    return rows


def summarize(rows: list[dict]) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = defaultdict(lambda: {"binding": 0, "seen": 0, "beyond range": 0, "occluded": 0})
    for r in rows:
        for key in (r["ego_route"], "all"):
            t = out[key]
            t["binding"] += 1
            if any(r["seen"]):
                t["seen"] += 1
            elif all(d > spec.LIDAR_RANGE for d in r["distance"]):
                t["beyond range"] += 1
            else:
                t["occluded"] += 1
    return dict(sorted(out.items()))


def main() -> None:
    import gymnasium as gym

    import kdp_lerobot  # noqa: F401  (registers the envs)
    from kdp_lerobot.expert import RuleExpert, expert_config

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", type=spec.scenario_name, default="Roundabout")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed-base", type=int, default=100000, help="episode i runs with seed seed-base + i")
    p.add_argument("--style", default="smooth", help="the expert's driving style (default: smooth, the data's labeler)")
    p.add_argument("--out", help="write the counts and every binding decision as JSON here")
    args = p.parse_args()
    if args.episodes < 1:
        p.error("--episodes must be at least 1")

    expert = RuleExpert(expert_config(args.style))
    env = gym.make(spec.env_id(args.scenario))
    rows: list[dict] = []
    per_episode = []
    for i in tqdm(range(args.episodes), desc=f"{args.scenario} expert episodes"):
        ep = episode(env, expert, args.seed_base + i)
        rows += ep
        per_episode.append(sum(1 for r in ep if not any(r["seen"])))
    table = summarize(rows)
    print(f"\n{args.scenario}, {args.episodes} expert episodes ({args.style}), binding give-way decisions:\n")
    print("| ego route | binding decisions | a car given way to is seen | none seen: beyond range | none seen: occluded |")
    print("|---|---|---|---|---|")
    for route, t in table.items():
        n = max(t["binding"], 1)
        print(f"| {route} | {t['binding']} | {t['seen']} ({t['seen'] / n:.2f}) | {t['beyond range']} ({t['beyond range'] / n:.2f}) "
              f"| {t['occluded']} ({t['occluded'] / n:.2f}) |")
    print(f"\nepisodes with at least one unseen binding decision: {sum(1 for k in per_episode if k)} of {args.episodes}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"scenario": args.scenario, "episodes": args.episodes, "seed_base": args.seed_base,
                       "style": args.style, "table": table, "decisions": rows}, f, indent=1)


if __name__ == "__main__":
    main()
