"""Can the policy see what its teacher yields to? The expert's give-way decisions against the LiDAR.

    .venv/bin/python scripts/yield_visibility.py --scenario Roundabout --episodes 100 --bands 40,66 --out docs/results/yield_visibility_roundabout.json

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
counts as JSON with ``--out``; ``--bands 40,66`` also splits each route by route position (before
40 m, 40-66 m around the Roundabout's entry line at about 60 m, and the ring after it).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict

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


def episode(env, expert, seed: int, actor=None) -> tuple[list[dict], str]:
    """Every binding give-way decision of one episode, and how it ended. The expert drives, or with
    ``actor`` (a policy from ``load_policy_actor``) the policy drives and the expert only judges
    the states it reaches (as DAgger would label them). Each row gets ``to_end``: decisions left."""
    if actor is not None:
        actor.reset([seed])
    obs, _ = env.reset(seed=seed)
    base = env.unwrapped
    rows = []
    step, done = 0, False
    while not done:
        e = base.ego
        triggers: list = []
        acc_follow, acc_stop = expert.accelerations(base.scene(), triggers)
        if triggers and acc_stop < acc_follow:  # binding: the stop point, not the car ahead, sets the accelerator
            idx = []
            for route, s_o in triggers:
                j = next((k for k, c in enumerate(base.cars) if c.route == route and c.s == s_o), None)
                if j is not None:
                    idx.append(j)
            seen = seen_by_lidar(base, idx)
            dist = [float(np.hypot(*(base.cars[j].pos - e.pos))) for j in idx]
            rows.append({"ego_route": base.routes[e.route].name, "ego_s": round(float(e.s), 1),
                         "ego_speed": round(float(e.speed), 2), "seen": seen,
                         "distance": [round(d, 1) for d in dist], "step": step})
        action = expert.act(env) if actor is None else actor.act([env], [obs])[0]
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc
        step += 1
    for r in rows:
        r["to_end"] = step - r.pop("step")
    end = "success" if info["is_success"] else "crash" if info["crashed"] else info.get("termination") or "time limit"
    return rows, end


def band_of(s: float, bands: list[float]) -> str:
    """The route-position band ``lo-hi m`` that ``s`` falls in (``bands``: sorted inner edges)."""
    edges = [0.0, *bands, float("inf")]
    for lo, hi in zip(edges, edges[1:]):
        if s < hi:
            return f"{lo:g}-{hi:g} m" if np.isfinite(hi) else f">= {lo:g} m"
    raise AssertionError("unreachable")


def summarize(rows: list[dict], bands: list[float] | None = None) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = defaultdict(lambda: {"binding": 0, "seen": 0, "beyond range": 0, "occluded": 0})
    for r in rows:
        keys = [r["ego_route"], "all"]
        if bands:
            keys.append(f"{r['ego_route']}, s {band_of(r['ego_s'], bands)}")
        for key in keys:
            t = out[key]
            t["binding"] += 1
            if any(r["seen"]):
                t["seen"] += 1
            elif all(d > spec.LIDAR_RANGE for d in r["distance"]):
                t["beyond range"] += 1
            else:
                t["occluded"] += 1
    return dict(sorted(out.items()))


def print_table(title: str, table: dict[str, dict[str, int]]) -> None:
    print(f"\n{title}\n")
    print("| ego route | binding decisions | a car given way to is seen | none seen: beyond range | none seen: occluded |")
    print("|---|---|---|---|---|")
    for route, t in table.items():
        n = max(t["binding"], 1)
        print(f"| {route} | {t['binding']} | {t['seen']} ({t['seen'] / n:.2f}) | {t['beyond range']} ({t['beyond range'] / n:.2f}) "
              f"| {t['occluded']} ({t['occluded'] / n:.2f}) |")


def main() -> None:
    import torch

    import kdp_lerobot  # noqa: F401  (registers the envs)
    from kdp_lerobot.evaluation.benchmark import ensemble_coeff_arg, load_policy_actor, make_env
    from kdp_lerobot.expert import RuleExpert, expert_config

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", type=spec.scenario_name, default="Roundabout")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed-base", type=int, default=100000, help="episode i runs with seed seed-base + i")
    p.add_argument("--seeds", type=lambda x: [int(v) for v in x.split(",")], default=None, metavar="S1,S2,...",
                   help="run these episode seeds instead (e.g. the failures failure_modes.py lists)")
    p.add_argument("--style", default="smooth", help="the expert's driving style (default: smooth, the data's labeler)")
    p.add_argument("--bands", type=lambda x: sorted(float(v) for v in x.split(",")), default=None, metavar="S1,S2,...",
                   help="also count per ego route and band of route position cut at these metres (e.g. 40,66: "
                        "the approach, the Roundabout's entry, the ring)")
    p.add_argument("--policy", help="a pretrained_model directory: it drives, as in kdp-benchmark, and the expert "
                                    "only judges the states it reaches")
    p.add_argument("--noise-scheduler", default="DDIM")
    p.add_argument("--num-inference-steps", type=int, default=10)
    p.add_argument("--temporal-ensemble-coeff", type=ensemble_coeff_arg, default=None, metavar="COEFF|off",
                   help="the policy's ensembling (default: its checkpoint's setting)")
    p.add_argument("--threads", type=spec.threads_arg, default=1)
    p.add_argument("--last", type=int, default=30,
                   help="also count the decisions of this many last steps of the episodes that crash (default 30: 3 s)")
    p.add_argument("--out", help="write the counts and every binding decision as JSON here")
    args = p.parse_args()
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    seeds = args.seeds or [args.seed_base + i for i in range(args.episodes)]

    torch.set_num_threads(args.threads)
    actor = None
    if args.policy:
        actor = load_policy_actor(args.policy, "cpu", args.noise_scheduler, args.num_inference_steps,
                                  temporal_ensemble_coeff=args.temporal_ensemble_coeff)
    expert = RuleExpert(expert_config(args.style))
    env = make_env(spec.env_id(args.scenario), actor)
    driver = "expert" if actor is None else "policy"
    rows: list[dict] = []
    ends: dict[int, str] = {}
    for seed in tqdm(seeds, desc=f"{args.scenario} {driver} episodes"):
        ep, ends[seed] = episode(env, expert, seed, actor)
        rows += [{**r, "seed": seed, "end": ends[seed]} for r in ep]
    env.close()
    who = f"{args.style} expert" if actor is None else f"{args.policy}, judged by the {args.style} expert"
    table = summarize(rows, args.bands)
    print_table(f"{args.scenario}, {len(seeds)} episodes ({who}), binding give-way decisions:", table)
    crashes = [s for s, end in ends.items() if end == "crash"]
    late = summarize([r for r in rows if r["end"] == "crash" and r["to_end"] <= args.last])
    if crashes:
        print_table(f"the last {args.last} decisions of the {len(crashes)} episodes that crash:", late)
    unseen = {r["seed"] for r in rows if not any(r["seen"])}
    print(f"\nepisodes with at least one unseen binding decision: {len(unseen)} of {len(seeds)}; outcomes: "
          + ", ".join(f"{k} {v}" for k, v in sorted(Counter(ends.values()).items())))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"scenario": args.scenario, "seeds": seeds, "style": args.style, "policy": args.policy,
                       "outcomes": ends, "table": table, "crash_last_decisions": late, "last": args.last,
                       "decisions": rows}, f, indent=1)


if __name__ == "__main__":
    main()
