"""Why a policy's episodes fail: classify every failed held-out episode by what happened.

    .venv/bin/python scripts/failure_modes.py --policy checkpoints/kdp_small --episodes 100 --scenarios Intersection,Roundabout --out docs/results/failures_kdp_small_junctions.json

Runs the episodes (seed 100000 + i, the benchmark's evaluation seeds; the sampler's noise seeded
with the episode seed) in waves of ``--batch-envs`` envs stepped together, as ``kdp-benchmark``
does, DDIM-10 unless told otherwise. A finished env is not stepped again, so each failure is
classified from its env's state at the end of its own episode. A crash is classified from the pose
of the car that was hit, in the ego's frame at the moment of the crash:

* rear-end: the other car is ahead (forward offset > 0), in line (lateral offset < 1.5 m) and heading
  the same way (within 30 deg);
* hit from behind: the same, with the other car behind;
* side-by-side: heading the same way but beside the ego (lateral offset >= 1.5 m: a lane change, a
  merge into the ring or onto the main road);
* crossing: any other relative heading (a conflict with crossing or oncoming traffic);

and every failure also records the ego's speed, route position and braking at the end, and the
name of its route (``ego_route``, e.g. ``arm0_exit3``: the Roundabout's third exit). Every
episode's sampler generator is seeded with its seed, as in kdp-benchmark, so on the same CPU and
thread count these are the benchmark's own episodes (the same failures; docs/results.md checks it
for the shipped checkpoint) and the table is a breakdown of its failures. The policy runs with its
checkpoint's settings (the shipped one: temporal ensembling) unless ``--temporal-ensemble-coeff``
or ``--ensemble-brake-dim`` say otherwise.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import numpy as np
import torch
from tqdm import tqdm

import kdp_lerobot  # noqa: F401  (registers the envs)
from kdp_lerobot import spec
from kdp_lerobot.evaluation.benchmark import brake_dim_arg, ensemble_coeff_arg, load_policy_actor, make_env, run_wave
from kdp_lerobot.evaluation.metrics import EVAL_SEED_BASE


def classify_crash(scene) -> dict:
    """Classify a crash from the env's privileged view (``env.unwrapped.scene()``) at its end."""
    e, cars = scene.ego, scene.cars
    hit = scene.recent_crash_partners(0.2)  # the cars the ego hit in its last decision
    out = {"ego_speed": round(float(e.speed), 2), "ego_s": round(float(e.s), 1), "ego_acc": round(float(e.acceleration), 2)}
    if len(hit) == 0:
        return {**out, "kind": "unknown"}
    c = min(hit, key=lambda i: float(np.hypot(*(cars.pos[i] - e.pos))))
    rel = cars.pos[c] - e.pos
    cos, sin = np.cos(e.heading), np.sin(e.heading)
    forward, left = rel[0] * cos + rel[1] * sin, -rel[0] * sin + rel[1] * cos
    dheading = float(np.degrees((cars.heading[c] - e.heading + np.pi) % (2 * np.pi) - np.pi))
    if abs(dheading) >= 30:
        kind = "crossing"
    elif abs(left) >= 1.5:
        kind = "side-by-side"
    else:
        kind = "rear-end" if forward > 0 else "hit from behind"
    return {**out, "kind": kind, "other_speed": round(float(cars.speed[c]), 2), "forward": round(float(forward), 1),
            "left": round(float(left), 1), "relative_heading_deg": round(dheading)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="a pretrained_model directory")
    p.add_argument("--episodes", type=int, default=30, help="per scenario")
    p.add_argument("--scenarios", type=spec.scenarios_arg, default="all", help=spec.SCENARIOS_HELP)
    p.add_argument("--noise-scheduler", default="DDIM")
    p.add_argument("--num-inference-steps", type=int, default=10)
    p.add_argument("--temporal-ensemble-coeff", type=ensemble_coeff_arg, default=None, metavar="COEFF|off",
                   help="as in kdp-benchmark (default: the checkpoint's)")
    p.add_argument("--ensemble-brake-dim", type=brake_dim_arg, default=None, metavar="DIM|off",
                   help="as in kdp-benchmark (default: the checkpoint's)")
    p.add_argument("--batch-envs", type=int, default=10,
                   help="envs stepped together, one policy call per step for all of them (the episodes do not "
                        "depend on it: each has its own sampler generator)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="write the per-episode records as JSON")
    args = p.parse_args()
    if args.episodes < 1 or args.batch_envs < 1:
        p.error(f"--episodes and --batch-envs must be >= 1, got {args.episodes} and {args.batch_envs}")
    torch.set_num_threads(args.threads)
    try:
        actor = load_policy_actor(args.policy, "cpu", args.noise_scheduler, args.num_inference_steps,
                                  temporal_ensemble_coeff=args.temporal_ensemble_coeff,
                                  temporal_ensemble_brake_dim=args.ensemble_brake_dim)
    except ValueError as err:
        p.exit(2, f"{p.prog}: error: {err}\n")
    records = []
    width = min(args.batch_envs, args.episodes) if actor.batched else 1
    for scenario in args.scenarios:
        envs = [make_env(spec.env_id(scenario), actor) for _ in range(width)]
        with tqdm(total=args.episodes, desc=scenario, unit="ep") as bar:
            for start in range(0, args.episodes, width):
                seeds = [EVAL_SEED_BASE + i for i in range(start, min(start + width, args.episodes))]
                # run_wave leaves every env at its own episode's final state: the classification reads it
                for env, result in zip(envs, run_wave(envs[: len(seeds)], actor, seeds, [])):
                    if result.success:
                        continue
                    scene = env.unwrapped.scene()
                    if result.crashed:
                        rec = classify_crash(scene)
                    else:
                        rec = {"kind": "off road" if result.out_of_road else "time limit",
                               "ego_speed": round(float(scene.ego.speed), 2), "ego_s": round(float(scene.ego.s), 1)}
                    base = env.unwrapped  # which way the ego was going (e.g. a Roundabout exit), for grouping
                    rec["ego_route"] = base.routes[base.ego.route].name
                    records.append({"scenario": scenario, "seed": result.seed, **rec})
                    tqdm.write(json.dumps(records[-1]))
                bar.update(len(seeds))
        for env in envs:
            env.close()
    counts = Counter((r["scenario"], r["kind"]) for r in records)
    kinds = sorted({k for _, k in counts})
    print(f"\n{args.episodes} episodes per scenario, failures by kind:\n")
    print("| scenario | " + " | ".join(kinds) + " |")
    print("|---|" + "---|" * len(kinds))
    for scenario in args.scenarios:
        print(f"| {scenario} | " + " | ".join(str(counts.get((scenario, k), 0)) for k in kinds) + " |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"policy": args.policy, "episodes_per_scenario": args.episodes,
                       "sampler": f"{args.noise_scheduler}-{args.num_inference_steps}",
                       "temporal_ensemble_coeff": "the checkpoint's" if args.temporal_ensemble_coeff is None
                       else args.temporal_ensemble_coeff,
                       "failures": records}, f, indent=1)


if __name__ == "__main__":
    main()
