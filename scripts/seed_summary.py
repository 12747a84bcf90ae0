"""Compare models trained with several seeds: per-scenario success and collision over seeds.

    .venv/bin/python scripts/seed_summary.py --model "KDP-small" outputs/bench/kdp_s0 outputs/bench/kdp_s1 --model "Baseline-T" outputs/bench/bt_s0 outputs/bench/bt_s1

Each ``--model LABEL DIR...`` names one model and the ``kdp-benchmark`` output folders of its
training seeds (``results.json`` in each), or those ``results.json`` files themselves (the copies in
docs/results). Per scenario it prints the mean over seeds with the
sample standard deviation across seeds (the training-seed spread, which single-run comparisons
hide), each seed's own rate, and the pooled rate over all the seeds' episodes with its Wilson 95 %
interval (the evaluation noise of the pooled estimate; it does not include the seed spread).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from kdp_lerobot.evaluation.metrics import wilson_interval

SCENARIO_ORDER = ("InRamp", "Intersection", "Roundabout")


def _load(place: str) -> dict:
    """A ``kdp-benchmark --out`` folder, or its ``results.json`` (or a copy of it, as in docs/results)."""
    path = Path(place) if place.endswith(".json") else Path(place) / "results.json"
    if not path.is_file():
        hint = "" if place.endswith(".json") else f" (run kdp-benchmark --out {place} first)"
        raise SystemExit(f"seed_summary: {path} does not exist{hint}")
    return json.loads(path.read_text())


def summarize(models: list[tuple[str, list[dict]]]) -> str:
    """Markdown table: one row per model and scenario."""
    lines = ["| model | scenario | seeds | episodes per seed | success, mean +- sd over seeds | per seed | "
             "pooled success [95 % CI] | collision, mean +- sd | per seed |",
             "|---|---|---|---|---|---|---|---|---|"]
    scenarios = [s for s in SCENARIO_ORDER if any(s in r["summary"] for _, rs in models for r in rs)]
    for scenario in scenarios:
        for label, results in models:
            rows = [r["summary"][scenario] for r in results if scenario in r["summary"]]
            if not rows:
                continue
            succ = [m["success_rate"] for m in rows]
            coll = [m["collision_rate"] for m in rows]
            n = [m["episodes"] for m in rows]
            wins = sum(round(s * k) for s, k in zip(succ, n))
            lo, hi = wilson_interval(wins, sum(n))
            sd = (lambda v: statistics.stdev(v) if len(v) > 1 else 0.0)
            lines.append(
                f"| {label} | {scenario} | {len(rows)} | {'/'.join(map(str, sorted(set(n))))} | "
                f"{statistics.mean(succ):.3f} +- {sd(succ):.3f} | {' / '.join(f'{s:.2f}' for s in succ)} | "
                f"{wins / sum(n):.3f} [{lo:.2f}, {hi:.2f}] | {statistics.mean(coll):.3f} +- {sd(coll):.3f} | "
                f"{' / '.join(f'{c:.2f}' for c in coll)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="seed_summary.py", description=__doc__.splitlines()[0])
    p.add_argument("--model", nargs="+", action="append", required=True, metavar=("LABEL", "DIR"),
                   help="a model's label, then its kdp-benchmark output folders or results.json files (one per training seed)")
    args = p.parse_args(argv)
    models = []
    for group in args.model:
        if len(group) < 2:
            p.error(f"--model {group[0]!r} needs at least one kdp-benchmark folder after its label")
        models.append((group[0], [_load(d) for d in group[1:]]))
    print(summarize(models))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
