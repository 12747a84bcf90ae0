"""Model-size table: TP, AP and decision latency (DDPM-100, DDIM-10) of every KDP preset.

    .venv/bin/python scripts/bench_presets.py --threads 1

Random weights (latency does not depend on training except through routing, see docs/policy.md),
one observation per decision, median of a few decisions after a warm-up.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from kdp_lerobot import spec
from kdp_lerobot.policy.configuration_kdp import LEGACY_VALUES, PRESETS, KDPConfig, driving_features
from kdp_lerobot.policy.modeling_kdp import KDPPolicy, parameter_counts


def latency(policy: KDPPolicy, repeats: int) -> float:
    obs = {"observation.state": torch.randn(1, spec.STATE_DIM),
           "observation.environment_state": torch.rand(1, spec.LIDAR_RAYS)}
    times = []
    for i in range(repeats + 1):
        policy.reset()
        t0 = time.perf_counter()
        policy.select_action(dict(obs))
        if i:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--presets", default=",".join(PRESETS))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    feats = driving_features()
    rows = ["| preset | (n_emb, n_head, n_layer) | TP (M) | AP (M) | DDPM-100 ms | DDIM-10 ms |", "|---|---|---|---|---|---|"]
    # The design of docs/results.md's table: the defaults then (token routing, linear observation
    # map, no shared expert), which are the values a config.json of that time loads with.
    feats = {**feats, **LEGACY_VALUES}
    for name in args.presets.split(","):
        cfg = KDPConfig(device="cpu", preset=name, **feats)
        counts = parameter_counts(cfg)
        torch.manual_seed(0)
        ms = []
        for sched, steps, reps in (("DDPM", 100, 3 if name != "small" else 10), ("DDIM", 10, 10)):
            policy = KDPPolicy(KDPConfig(device="cpu", preset=name, noise_scheduler_type=sched,
                                         num_inference_steps=steps, **feats)).eval()
            ms.append(latency(policy, reps) * 1e3)
        rows.append(f"| {name} | {PRESETS[name]} | {counts['total'] / 1e6:.2f} | {counts['activated'] / 1e6:.2f} | "
                    f"{ms[0]:.0f} | {ms[1]:.1f} |")
        print(rows[-1], flush=True)
    print("\n".join(rows))
    print(f"{args.threads} torch thread(s), one observation per decision, random weights")


if __name__ == "__main__":
    main()
