#!/usr/bin/env python
"""Speed benchmark of the `kdp` policy on the CPU (randomly initialized weights, synthetic inputs).

Measures, and prints as Markdown tables:

1. latency of one ``select_action`` (one observation, one decision) for KDP-small with DDPM-100 and
   DDIM-10, beside LeRobot's diffusion U-Net with down_dims=(128, 256, 512) on the same inputs;
2. decisions per second with 16 observations batched in one ``select_action``;
3. one MoE layer's training step (forward + backward) at a training batch, top-2 vs top-8;
4. training samples per second per preset (batch 64) and the parameter counts (TP / AP).

Usage:
    .venv/bin/python scripts/bench_policy.py                  # everything (~5-10 min on 2 cores)
    .venv/bin/python scripts/bench_policy.py --quick          # fewer repeats, no giant training step
    .venv/bin/python scripts/bench_policy.py --threads 1,2 --out bench.md
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable

import torch
from tqdm import tqdm


from kdp_lerobot.policy import PRESETS, KDPConfig
from kdp_lerobot.policy.configuration_kdp import LEGACY_VALUES, driving_features
from kdp_lerobot.policy.modeling_kdp import KDPPolicy, parameter_counts
from kdp_lerobot.policy.moe import SparseMoE

STATE_DIM, ENV_DIM, ACTION_DIM = 24, 240, 2
PAPER_TP = {"small": 3.39, "medium": 26.26, "large": 39.01, "giant": 155.90}


def features() -> dict:
    return driving_features()


def observation(b: int) -> dict:
    return {
        "observation.state": torch.randn(b, STATE_DIM),
        "observation.environment_state": torch.rand(b, ENV_DIM) * 2 - 1,
    }


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 2, desc: str = "") -> float:
    """Median wall time of ``fn`` in seconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in tqdm(range(repeats), desc=desc, leave=False, disable=repeats < 5):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


#: The design docs/policy.md's tables measured: the config defaults before the designs existed
#: (token routing, the linear observation map, no shared expert), i.e. the values a config.json
#: written then loads with; a call's kwargs override it.
MEASURED_DESIGN = dict(LEGACY_VALUES)


def kdp_policy(**kwargs) -> KDPPolicy:
    torch.manual_seed(0)
    return KDPPolicy(KDPConfig(device="cpu", **features(), **{**MEASURED_DESIGN, **kwargs})).eval()


def unet_policy(**kwargs):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    torch.manual_seed(0)
    cfg = DiffusionConfig(
        device="cpu", **features(), horizon=8, n_action_steps=1, n_obs_steps=2, down_dims=(128, 256, 512), **kwargs
    )
    return DiffusionPolicy(cfg).eval()


def decision_latency(policy, b: int, repeats: int, desc: str) -> float:
    """Median seconds of one select_action that runs a full denoising (n_action_steps = 1)."""
    obs = observation(b)
    policy.reset()
    return median_time(lambda: policy.select_action(dict(obs)), repeats, desc=desc)


# -------------------------------------------------------------------------------------------------
def bench_latency(threads: list[int], quick: bool) -> list[str]:
    rows = ["| model | schedule | threads | ms / decision (B=1) | decisions/s (B=16) |", "|---|---|---|---|---|"]
    cases = [
        ("KDP-small", kdp_policy, {"noise_scheduler_type": "DDPM"}, "DDPM-100", 3 if quick else 30, 1 if quick else 10),
        ("KDP-small", kdp_policy, {"noise_scheduler_type": "DDIM", "num_inference_steps": 10}, "DDIM-10",
         10 if quick else 100, 3 if quick else 30),
        ("KDP-small dense (Baseline-T)", kdp_policy, {"use_moe": False}, "DDPM-100", 3 if quick else 20, 1 if quick else 5),
        ("LeRobot U-Net (128,256,512)", unet_policy, {"noise_scheduler_type": "DDPM"}, "DDPM-100", 1 if quick else 3, 0),
        ("LeRobot U-Net (128,256,512)", unet_policy, {"noise_scheduler_type": "DDIM", "num_inference_steps": 10},
         "DDIM-10", 2 if quick else 10, 1 if quick else 3),
    ]
    for n_threads in threads:
        torch.set_num_threads(n_threads)
        for name, make, kwargs, sched, reps, batched_reps in cases:
            policy = make(**kwargs)
            single = decision_latency(policy, 1, reps, f"{name} {sched} B=1 t={n_threads}")
            batched = (
                16 / decision_latency(policy, 16, batched_reps, f"{name} {sched} B=16 t={n_threads}")
                if batched_reps
                else float("nan")
            )
            rows.append(f"| {name} | {sched} | {n_threads} | {single * 1e3:.1f} | {batched:.0f} |")
            print(rows[-1], flush=True)
    return rows


def bench_moe_training(threads: list[int], quick: bool) -> list[str]:
    """Forward + backward of one MoE layer on a training batch of 64 x 8 tokens: top-2 vs top-8."""
    rows = ["| width | threads | top-2 ms | top-8 ms | ratio |", "|---|---|---|---|---|"]
    for n_threads in threads:
        torch.set_num_threads(n_threads)
        for d in (128, 256):
            times = {}
            for k in (2, 8):
                torch.manual_seed(0)
                moe = SparseMoE(d, 2 * d, 8, k)
                x = torch.randn(64 * 8, d, requires_grad=True)

                def step(moe=moe, x=x):
                    y, _ = moe(x)
                    y.square().mean().backward()

                times[k] = median_time(step, 10 if quick else 30, warmup=3, desc=f"moe d={d} k={k}")
            rows.append(
                f"| {d} | {n_threads} | {times[2] * 1e3:.2f} | {times[8] * 1e3:.2f} | {times[2] / times[8]:.2f} |"
            )
            print(rows[-1], flush=True)
    return rows


def bench_training(threads: int, quick: bool, giant_steps: int) -> list[str]:
    """Training samples/s (forward, backward, AdamW step) at batch 64, plus TP/AP."""
    torch.set_num_threads(threads)
    rows = [
        "| preset | (n_emb, n_head, n_layer) | TP (M) | paper TP (M) | AP (M) | dense twin TP (M) | train samples/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for preset in PRESETS:
        cfg = KDPConfig(device="cpu", **features(), preset=preset, **MEASURED_DESIGN)
        counts = parameter_counts(cfg)
        dense = parameter_counts(KDPConfig(device="cpu", **features(), preset=preset, use_moe=False, **MEASURED_DESIGN))
        steps = giant_steps if preset == "giant" else (2 if quick else 5)
        speed = "-"
        if steps > 0:
            policy = KDPPolicy(cfg).train()
            opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
            g = torch.Generator().manual_seed(0)
            batch = {
                "observation.state": torch.randn(64, 2, STATE_DIM, generator=g),
                "observation.environment_state": torch.rand(64, 2, ENV_DIM, generator=g),
                "action": torch.rand(64, 8, ACTION_DIM, generator=g) * 2 - 1,
                "task_index": torch.arange(64) % 3,
            }

            def step(policy=policy, opt=opt, batch=batch):
                loss, _ = policy(batch)
                opt.zero_grad()
                loss.backward()
                opt.step()

            sec = median_time(step, steps, warmup=1, desc=f"train {preset}")
            speed = f"{64 / sec:.0f}"
            del policy, opt
        rows.append(
            f"| {preset} | {PRESETS[preset]} | {counts['total'] / 1e6:.2f} | {PAPER_TP[preset]:.2f} | "
            f"{counts['activated'] / 1e6:.2f} | {dense['total'] / 1e6:.2f} | {speed} |"
        )
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", default="1,2", help="comma-separated torch intra-op thread counts")
    parser.add_argument("--quick", action="store_true", help="smoke run: a few repeats, no giant training step")
    parser.add_argument("--giant-steps", type=int, default=None, help="timed giant training steps (0 = count only)")
    parser.add_argument("--out", default=None, help="also write the tables to this Markdown file")
    parser.add_argument(
        "--only", default="latency,moe_training,training", help="comma-separated sections to run"
    )
    args = parser.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    giant_steps = args.giant_steps if args.giant_steps is not None else (0 if args.quick else 1)
    sections = args.only.split(",")

    header = [
        f"Command: `{' '.join([os.path.basename(sys.executable), *sys.argv])}`",
        f"torch {torch.__version__}, {os.cpu_count()} CPU cores, {time.strftime('%Y-%m-%d %H:%M')}",
        "",
    ]
    out = list(header)
    if "latency" in sections:
        out += ["### select_action latency", "", *bench_latency(threads, args.quick), ""]
    if "moe_training" in sections:
        out += ["### MoE layer training step (batch 64 x 8 tokens, forward + backward)", "",
                *bench_moe_training(threads, args.quick), ""]
    if "training" in sections:
        out += [f"### Training throughput (batch 64, {max(threads)} threads) and parameter counts", "",
                *bench_training(max(threads), args.quick, giant_steps), ""]
    text = "\n".join(out)
    print("\n" + text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
