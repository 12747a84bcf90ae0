"""Env steps per second: our scenarios beside the closest stock highway-env envs, in one run.

    .venv/bin/python scripts/bench_env.py --seconds 5 --rounds 3

Both sides use a 240-cell LiDAR with 50 m range, 10 decisions/s over 20 physics steps/s, continuous
actions and the same fixed action sequence, resetting on termination (resets count in the time).
Rounds alternate between the two sides so that load from other processes hits both alike; the
median of the rounds is reported.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers the stock envs)
import numpy as np

import kdp_lerobot  # noqa: F401

PAIRS = [("InRamp", "merge-v0"), ("Intersection", "intersection-v0"), ("Roundabout", "roundabout-v0")]


def stock_env(env_id: str):
    base = gym.envs.registration.load_env_creator(gym.spec(env_id).entry_point)

    class NoReward(base):
        # merge-v0 and roundabout-v0 compute their reward from discrete actions and fail on
        # arrays; the reward is not what is timed here.
        def _reward(self, action):
            return 0.0

        def _rewards(self, action):
            return {}

    config = {
        "observation": {"type": "LidarObservation", "cells": 240, "maximum_range": 50.0, "normalize": True},
        "action": {"type": "ContinuousAction", "speed_range": [0.0, 80 / 3.6]},
        "policy_frequency": 10,
        "simulation_frequency": 20,
    }
    return gym.wrappers.TimeLimit(NoReward(config), max_episode_steps=400)


def actions(n: int, ours: bool) -> np.ndarray:
    rng = np.random.default_rng(0)
    steer = 0.15 * rng.standard_normal(n)
    accel = 0.3 + 0.2 * rng.standard_normal(n)
    # our order is [steer, accel]; highway-env's ContinuousAction is [acceleration, steering]
    return np.clip(np.stack([steer, accel] if ours else [accel, steer], axis=1), -1, 1)


def steps_per_second(env, acts: np.ndarray, seconds: float) -> float:
    env.reset(seed=0)
    n, seed, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(acts[n % len(acts)])
        n += 1
        if term or trunc:
            seed += 1
            env.reset(seed=seed)
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0, help="per env and round")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    rows = ["| scenario | ours (steps/s) | stock env | stock (steps/s) | speed-up |", "|---|---|---|---|---|"]
    for ours_name, stock_id in PAIRS:
        ours, stock = gym.make(f"kdp_lerobot/{ours_name}-v0"), stock_env(stock_id)
        a_ours, a_stock = actions(5000, True), actions(5000, False)
        r_ours, r_stock = [], []
        for _ in range(args.rounds):
            r_ours.append(steps_per_second(ours, a_ours, args.seconds))
            r_stock.append(steps_per_second(stock, a_stock, args.seconds))
        mo, ms = statistics.median(r_ours), statistics.median(r_stock)
        rows.append(f"| {ours_name} | {mo:.0f} | {stock_id} | {ms:.0f} | {mo / ms:.2f}x |")
        print(rows[-1], flush=True)
    print()
    print("\n".join(rows))
    print(f"\n{args.rounds} rounds x {args.seconds:g} s per env, median; {platform.machine()}, "
          f"{__import__('os').cpu_count()} cores")


if __name__ == "__main__":
    main()
