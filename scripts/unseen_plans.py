"""Do the expert's labels depend on where the other cars are going? Its decisions against a driver who
cannot see that.

    .venv/bin/python scripts/unseen_plans.py --scenario Roundabout --episodes 100 --bands 40,66 --out docs/results/unseen_plans_roundabout.json

The expert of ``--style`` (default ``sighted``) drives ``--episodes`` episodes (seeds ``--seed-base``
+ i). At every decision the script also asks what the same expert would do if it could not see the
other cars' routes (``ExpertConfig.unseen_plans``: give way to every car that could, where it is now,
be on a conflicting route, e.g. a ring car that may take the exit before the ego's entry or pass it).
A decision *differs* when that driver's accelerator is at least ``--margin`` m/s^2 lower. A differing
start (the ego stands, below 0.5 m/s, and the expert accelerates at more than 0.2 m/s^2 while the
plan-blind driver would not) is a label no observation can explain: a policy that sees the same
scene sometimes with a car that exits and sometimes with one that does not learns to go in both.

Prints, per route-position band (``--bands``, e.g. 40,66 around the Roundabout's entry line at
about 60 m), the decisions, the share that differs, the standing decisions, the expert's starts among
them and how many of those the plan-blind driver would not take; ``--out`` writes the counts as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
from tqdm import tqdm

from kdp_lerobot import spec

STANDING = 0.5  # m/s
START = 0.2  # m/s^2: an accelerator command that moves a standing ego


def main() -> None:
    import gymnasium as gym

    import kdp_lerobot  # noqa: F401  (registers the envs)
    from kdp_lerobot.expert import EXPERT_STYLES, RuleExpert, expert_config

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", type=spec.scenario_name, default="Roundabout")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed-base", type=int, default=100000, help="episode i runs with seed seed-base + i")
    p.add_argument("--style", choices=list(EXPERT_STYLES), default="sighted", help="the expert that drives and labels")
    p.add_argument("--margin", type=float, default=0.5, help="m/s^2 lower for a decision to count as different")
    p.add_argument("--bands", type=lambda x: sorted(float(v) for v in x.split(",")), default=None, metavar="S1,S2,...",
                   help="route positions (m) that split the table")
    p.add_argument("--out", help="write the counts as JSON here")
    args = p.parse_args()
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    config = expert_config(args.style)
    if config.unseen_plans:
        p.error(f"--style {args.style} already gives way without seeing plans; choose a style that sees them")
    expert = RuleExpert(config)
    blind = RuleExpert(dataclasses.replace(config, unseen_plans=True))
    env = gym.make(spec.env_id(args.scenario))
    rows = []  # (route position, speed, expert acc, plan-blind acc)
    episodes_differing = 0
    for i in tqdm(range(args.episodes), desc=f"unseen plans, {args.scenario}"):
        env.reset(seed=args.seed_base + i)
        done, differs = False, False
        while not done:
            scene = env.unwrapped.scene()
            a_seen, a_blind = min(expert.accelerations(scene)), min(blind.accelerations(scene))
            rows.append((scene.ego.s, scene.ego.speed, a_seen, a_blind))
            differs |= bool(a_blind < a_seen - args.margin)
            done = any(env.step(expert.act(env))[2:4])
        episodes_differing += int(differs)
    env.close()
    r = np.array(rows)
    edges = [0.0, *(args.bands or []), np.inf]
    print(f"{args.scenario}, {args.style} expert, {args.episodes} episodes (seeds {args.seed_base}..): "
          f"{len(r)} decisions; in {episodes_differing} episodes at least one where the plan-blind driver's "
          f"accelerator is >= {args.margin:g} m/s^2 lower\n")
    print("| route position (m) | decisions | differ | standing | expert starts | of them plan-blind would not |")
    print("|---|---|---|---|---|---|")
    bands = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (r[:, 0] >= lo) & (r[:, 0] < hi)
        standing = m & (r[:, 1] < STANDING)
        starts = standing & (r[:, 2] > START)
        band = {"from": lo, "to": None if np.isinf(hi) else hi, "decisions": int(m.sum()),
                "differ": int((m & (r[:, 3] < r[:, 2] - args.margin)).sum()), "standing": int(standing.sum()),
                "starts": int(starts.sum()), "starts_blind_would_not_take": int((starts & (r[:, 3] <= START)).sum())}
        bands.append(band)
        share = band["differ"] / max(band["decisions"], 1)
        print(f"| {lo:g}-{'' if np.isinf(hi) else f'{hi:g}'} | {band['decisions']} | {share:.3f} | {band['standing']} | "
              f"{band['starts']} | {band['starts_blind_would_not_take']} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"scenario": args.scenario, "style": args.style, "seed_base": args.seed_base,
                       "episodes": args.episodes, "margin": args.margin, "episodes_differing": episodes_differing,
                       "bands": bands}, f, indent=1)
        print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
