"""Held-out episodes that most checkpoints fail: per scenario, how many of the given benchmarks fail each one.

    .venv/bin/python scripts/hard_episodes.py --min-share 0.75 docs/results/smooth_r[12]x_*_s[012]_last_te0.01.json

Every argument is a ``kdp-benchmark --out`` folder or its ``results.json`` (the copies in
docs/results), all on the same episodes (refused otherwise). An episode is listed when at least ``--min-share`` of
the benchmarks fail it. A learned policy's failures that repeat across training seeds, data and
models are a property of the episode's traffic, not noise of one run: they bound what another seed
of the same recipe can gain.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

from kdp_lerobot.evaluation.metrics import paired_successes, read_results


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="+", help="kdp-benchmark output folders or results.json files")
    p.add_argument("--min-share", type=float, default=0.75, help="list episodes failed by at least this share")
    args = p.parse_args()
    runs = []
    for place in args.results:
        try:
            runs.append(read_results(place))
        except FileNotFoundError as err:
            raise SystemExit(f"hard_episodes: {err}") from None
    first = runs[0]["episodes"]
    seeds = defaultdict(set)
    for ep in first:
        seeds[ep["scenario"]].add(ep["seed"])
    failed = defaultdict(int)
    for place, run in zip(args.results, runs):
        try:
            pairs = paired_successes(first, run["episodes"])
        except ValueError as err:
            raise SystemExit(f"hard_episodes: {place} and {args.results[0]} hold different episodes: {err}") from None
        for key, (_, success) in pairs.items():
            if not success:
                failed[key] += 1
    n = len(runs)
    print(f"{n} benchmarks; episodes failed by at least {args.min_share:g} of them\n")
    print("| scenario | episodes | failed by any | listed | listed episodes (seed: benchmarks failing it) |")
    print("|---|---|---|---|---|")
    for scenario in sorted(seeds):
        counts = {s: c for (sc, s), c in failed.items() if sc == scenario}
        listed = sorted((s for s, c in counts.items() if c >= args.min_share * n), key=lambda s: (-counts[s], s))
        text = ", ".join(f"{s}: {counts[s]}" for s in listed) or "-"
        print(f"| {scenario} | {len(seeds[scenario])} | {len(counts)} | {len(listed)} | {text} |")


if __name__ == "__main__":
    main()
