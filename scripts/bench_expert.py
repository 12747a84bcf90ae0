"""Closed-loop metrics of the rule expert on held-out seeds (never used by tests or recording).

    .venv/bin/python scripts/bench_expert.py --episodes 150 --out docs/expert_results.json

Prints a markdown table (paste it into docs/expert.md) and writes the per-episode results as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

from kdp_lerobot import spec
from kdp_lerobot.evaluation import markdown_table
from kdp_lerobot.evaluation.benchmark import ExpertActor, benchmark
from kdp_lerobot.evaluation.metrics import EVAL_SEED_BASE
from kdp_lerobot.expert import EXPERT_STYLES


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=150)
    p.add_argument("--seed", type=int, default=EVAL_SEED_BASE)
    p.add_argument("--scenarios", type=spec.scenarios_arg, default="all", help=spec.SCENARIOS_HELP)
    p.add_argument("--style", choices=list(EXPERT_STYLES), default="default",
                   help="the expert's driving style (kdp_lerobot.expert.EXPERT_STYLES)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    t0 = time.perf_counter()
    result = benchmark(ExpertActor(args.style), args.scenarios, args.episodes, args.seed)
    summary = result["summary"]
    print(markdown_table(summary))
    fails = [(r["scenario"], r["seed"], "crash" if r["crashed"] else "off road" if r["out_of_road"] else "time limit")
             for r in result["episodes"] if not r["success"]]
    print("failures:", fails)
    print(f"seeds {args.seed}..{args.seed + args.episodes - 1} per scenario, {time.perf_counter() - t0:.0f} s "
          f"on {platform.processor() or platform.machine()}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"style": args.style, "summary": summary, "failures": fails, "episodes": result["episodes"]}, f,
                      indent=1)


if __name__ == "__main__":
    main()
