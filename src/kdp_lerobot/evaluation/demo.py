"""``kdp-demo``: watch the shipped KDP-small checkpoint drive.

Evaluates a few held-out episodes per scenario, prints the metric table, and writes the
expert-activation plots and one rollout GIF per scenario into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from kdp_lerobot import spec
from kdp_lerobot.evaluation.metrics import EVAL_SEED_BASE, markdown_table

DEFAULT_POLICY = "checkpoints/kdp_small"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kdp-demo", description=__doc__.splitlines()[0],
                                formatter_class=spec.HelpFormatter)
    p.add_argument("--policy", default=DEFAULT_POLICY, help="a kdp pretrained_model directory")
    p.add_argument("--episodes", type=int, default=3, help="evaluation episodes per scenario")
    p.add_argument("--noise-scheduler", choices=["DDPM", "DDIM"], default="DDIM",
                   help="DDIM-10 keeps the demo to a few minutes on a CPU; DDPM-100 is the paper's sampler")
    p.add_argument("--num-inference-steps", type=int, default=10)
    p.add_argument("--threads", type=spec.threads_arg, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--out", default="outputs/demo")
    args = p.parse_args(argv)
    if not (Path(args.policy) / "config.json").exists():
        print(f"kdp-demo: error: no checkpoint at {args.policy} (run from the repository root, or pass --policy)",
              file=sys.stderr)
        return 2
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    from kdp_lerobot.evaluation.analysis import analyze
    from kdp_lerobot.evaluation.benchmark import benchmark, load_policy_actor

    try:
        actor = load_policy_actor(args.policy, "cpu", args.noise_scheduler, args.num_inference_steps,
                                  require_type="kdp")
    except ValueError as err:
        print(f"kdp-demo: error: {err}", file=sys.stderr)
        return 2
    scenarios = list(spec.SCENARIOS)
    result = benchmark(actor, scenarios, args.episodes, EVAL_SEED_BASE, batch_envs=args.episodes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=1))
    print(markdown_table(result["summary"], f"KDP ({args.noise_scheduler}-{args.num_inference_steps})"))
    analyze(actor, scenarios, 1, out, EVAL_SEED_BASE)
    print(f"wrote {out}/results.json, temporal_activation.png, scenario_activation.png and rollout_*.gif")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
