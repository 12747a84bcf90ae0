"""Does a stalled policy copy its own last commands? Probe the accelerator history in its input.

    .venv/bin/python scripts/history_probe.py --policy checkpoints/kdp_small --scenario Roundabout --episodes 10

``observation.state`` holds the ego's last three commands (indices 7-12: steer and accel of the
decisions t-1, t-2, t-3). A policy trained by imitation can learn "keep braking if I was braking"
from them (the copycat problem of behaviour cloning with action history): at a standstill the
expert mostly holds the brake and starts only when a gap opens, so the last command predicts the
next one better than the LiDAR does. This script drives held-out episodes with the policy
(DDIM-10, each episode's sampler seeded with its seed, as ``kdp-benchmark``); when the ego has been
stopped (below 0.5 m/s) for ``--stalled`` decisions it takes that state and asks the policy, with
16 sampler seeds, for its accelerator command three times: with the real history, with the three
past accel commands set to +0.5 (as if it had been starting) and to -0.5 (braking). Everything else
(LiDAR, navigation, speed) is the real observation. If the mean command follows the history, the
history, not the scene, holds the policy still. Prints one row per stalled episode and the means.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from kdp_lerobot import spec
from kdp_lerobot.evaluation.benchmark import load_policy_actor, make_env

ACCEL_HISTORY = (8, 10, 12)  # observation.state: action_t-1/2/3.accel (docs/environment.md)
SPEED_SCALE = 22.22  # observation.state[0] = speed / 22.22 m/s
PROBE_SEEDS = 16


def probe(actor, prev: dict, cur: dict, accel: float | None) -> float:
    """Mean accelerator command over PROBE_SEEDS sampler seeds for the state (prev, cur), with the
    past accel commands replaced by ``accel`` (None: as observed)."""
    obs = []
    for o in (prev, cur):
        o = {k: v.copy() for k, v in o.items()}
        if accel is not None:
            o["agent_pos"][list(ACCEL_HISTORY)] = accel
        obs.append(o)
    actor.reset(list(range(PROBE_SEEDS)))
    actor.act(None, [obs[0]] * PROBE_SEEDS)  # fills the policy's observation queue with step t-1
    return float(np.mean(actor.act(None, [obs[1]] * PROBE_SEEDS)[:, 1]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="history_probe.py", description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="a kdp pretrained_model folder")
    p.add_argument("--scenario", type=spec.scenario_name, default="Roundabout")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=100000, help="episode i uses seed + i (held-out seeds)")
    p.add_argument("--stalled", type=int, default=20, help="decisions below 0.5 m/s before the probe")
    args = p.parse_args(argv)
    actor = load_policy_actor(args.policy, noise_scheduler="DDIM", num_inference_steps=10, require_type="kdp")
    env = make_env(spec.env_id(args.scenario), actor)
    rows = []
    print("| seed | decision | mean accel command: real history | history +0.5 | history -0.5 |")
    print("|---|---|---|---|---|")
    for i in range(args.episodes):
        seed = args.seed + i
        obs, _ = env.reset(seed=seed)
        actor.reset([seed])
        prev, still, done, step = obs, 0, False, 0
        while not done:
            action = actor.act([env], [obs])[0]
            still = still + 1 if obs["agent_pos"][0] * SPEED_SCALE < 0.5 else 0
            if still >= args.stalled:
                row = [probe(actor, prev, obs, a) for a in (None, 0.5, -0.5)]
                rows.append(row)
                print(f"| {seed} | {step} | {row[0]:+.3f} | {row[1]:+.3f} | {row[2]:+.3f} |")
                break
            prev = obs
            obs, _, terminated, truncated, _ = env.step(action)
            done, step = terminated or truncated, step + 1
    env.close()
    if rows:
        means = [statistics.mean(r[j] for r in rows) for j in range(3)]
        print(f"| mean over {len(rows)} stalled episodes | | {means[0]:+.3f} | {means[1]:+.3f} | {means[2]:+.3f} |")
    else:
        print(f"no episode stalled for {args.stalled} decisions")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
