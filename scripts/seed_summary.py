"""Compare models trained with several seeds: per-scenario success and collision over seeds.

    .venv/bin/python scripts/seed_summary.py --model "KDP-small" outputs/bench/kdp_s0 outputs/bench/kdp_s1 --model "Baseline-T" outputs/bench/bt_s0 outputs/bench/bt_s1

Each ``--model LABEL DIR...`` names one model and the ``kdp-benchmark`` output folders of its
training seeds (``results.json`` in each), or those ``results.json`` files themselves (the copies in
docs/results). Per scenario it prints the mean over seeds with the
sample standard deviation across seeds (the training-seed spread, which single-run comparisons
hide), each seed's own rate, and the pooled rate over all the seeds' episodes with its Wilson 95 %
interval (the evaluation noise of the pooled estimate; it does not include the seed spread), then
the seed means of the collision rate, of the time-limit rate (episodes that ran out of time: a
policy that waits or crawls) and of the average velocity. The scenarios are those the benchmarks
ran: In Ramp, Intersection, Roundabout, then ``Route``.

With exactly two models it also prints, per scenario, the difference of their seed means, how many
seed pairings the first model wins, and the exact two-sided permutation p-value of the difference
with the training seeds as the units (every split of the pooled seeds into two groups of the
original sizes). With three seeds each the smallest possible p is 0.10: three seeds can show a
consistent direction, not establish a difference at the 5 % level.

With ``--paired`` the two models' folders are taken in order as the same checkpoints (or training
seeds) under two settings, e.g. two sampler temperatures: per scenario it prints each seed's own
difference, how many seeds the first setting wins, and, since both ran the same episode seeds, the
episodes that only one of the two settings solved, pooled over seeds, with the exact two-sided
McNemar p-value (a binomial test of those discordant episodes).
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics

from kdp_lerobot.evaluation.metrics import paired_successes, read_results, wilson_interval

SCENARIO_ORDER = ("InRamp", "Intersection", "Roundabout")


def _scenarios(models: list[tuple[str, list[dict]]]) -> list[str]:
    """The scenarios any result holds: the trained three in their order, then the others (``Route``) by name."""
    found = {s for _, results in models for r in results for s in r["summary"]}
    return [s for s in SCENARIO_ORDER if s in found] + sorted(found - set(SCENARIO_ORDER))


def _load(place: str) -> dict:
    """A ``kdp-benchmark --out`` folder, or its ``results.json`` (or a copy of it, as in docs/results)."""
    try:
        return read_results(place)
    except FileNotFoundError as err:
        raise SystemExit(f"seed_summary: {err}") from None


def summarize(models: list[tuple[str, list[dict]]]) -> str:
    """Markdown table: one row per model and scenario."""
    lines = ["| model | scenario | seeds | episodes per seed | success, mean +- sd over seeds | per seed | "
             "pooled success [95 % CI] | collision, mean +- sd | per seed | time limit, mean | per seed | "
             "avg velocity (m/s), mean |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for scenario in _scenarios(models):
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
            # older results files may lack these fields: "-" rather than a mean over fewer seeds
            timeout = [m.get("time_limit_rate") for m in rows]
            speed = [m.get("avg_velocity") for m in rows]
            timeout_cells = ("-", "-") if None in timeout else (
                f"{statistics.mean(timeout):.3f}", " / ".join(f"{t:.2f}" for t in timeout))
            speed_cell = "-" if None in speed else f"{statistics.mean(speed):.2f}"
            lines.append(
                f"| {label} | {scenario} | {len(rows)} | {'/'.join(map(str, sorted(set(n))))} | "
                f"{statistics.mean(succ):.3f} +- {sd(succ):.3f} | {' / '.join(f'{s:.2f}' for s in succ)} | "
                f"{wins / sum(n):.3f} [{lo:.2f}, {hi:.2f}] | {statistics.mean(coll):.3f} +- {sd(coll):.3f} | "
                f"{' / '.join(f'{c:.2f}' for c in coll)} | {timeout_cells[0]} | {timeout_cells[1]} | {speed_cell} |")
    return "\n".join(lines)


def permutation_p(a: list[float], b: list[float]) -> float:
    """Exact two-sided permutation p-value of ``mean(a) - mean(b)``, the seeds as the units."""
    pooled = a + b
    observed = abs(statistics.mean(a) - statistics.mean(b))
    hits = splits = 0
    for chosen in itertools.combinations(range(len(pooled)), len(a)):
        x = [pooled[i] for i in chosen]
        y = [v for i, v in enumerate(pooled) if i not in chosen]
        splits += 1
        hits += abs(statistics.mean(x) - statistics.mean(y)) >= observed - 1e-9
    return hits / splits


def compare(models: list[tuple[str, list[dict]]]) -> str:
    """Markdown table for two models: per scenario, the success difference over training seeds."""
    (label_a, res_a), (label_b, res_b) = models
    lines = [f"| scenario | success, {label_a} minus {label_b} (seed means) | pairings won by {label_a} | "
             "permutation p over seeds (two-sided) |", "|---|---|---|---|"]
    for scenario in _scenarios(models):
        a = [r["summary"][scenario]["success_rate"] for r in res_a if scenario in r["summary"]]
        b = [r["summary"][scenario]["success_rate"] for r in res_b if scenario in r["summary"]]
        if not a or not b:
            continue
        wins = sum(x > y for x in a for y in b)
        lines.append(f"| {scenario} | {statistics.mean(a) - statistics.mean(b):+.3f} | {wins} of {len(a) * len(b)} | "
                     f"{permutation_p(a, b):.2f} |")
    return "\n".join(lines)


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Exact two-sided McNemar p-value: ``only_a`` and ``only_b`` discordant pairs, Binomial(n, 1/2)."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def compare_paired(models: list[tuple[str, list[dict]]]) -> str:
    """Markdown table for one set of checkpoints under two settings (seed k against seed k)."""
    (label_a, res_a), (label_b, res_b) = models
    if len(res_a) != len(res_b):
        raise SystemExit(f"seed_summary: --paired needs as many folders for {label_a!r} ({len(res_a)}) "
                         f"as for {label_b!r} ({len(res_b)}), in the same order")
    lines = [f"| scenario | success, {label_a} minus {label_b}, per seed | mean | seeds won by {label_a} | "
             f"episodes solved by {label_a} only / {label_b} only | McNemar p (two-sided) |",
             "|---|---|---|---|---|---|"]
    for scenario in _scenarios(models):
        pairs = [(a, b) for a, b in zip(res_a, res_b) if scenario in a["summary"] and scenario in b["summary"]]
        if not pairs:
            continue
        diffs = [a["summary"][scenario]["success_rate"] - b["summary"][scenario]["success_rate"] for a, b in pairs]
        only_a = only_b = 0
        for k, (a, b) in enumerate(pairs):
            ea, eb = ([e for e in r.get("episodes", []) if e["scenario"] == scenario] for r in (a, b))
            try:
                if not ea:
                    raise ValueError(f"{label_a!r} stored no episodes")
                outcomes = paired_successes(ea, eb).values()
            except ValueError as err:
                raise SystemExit(f"seed_summary: --paired: seed {k} of {label_a!r} and of {label_b!r} did not run "
                                 f"the same {scenario} episodes ({err}; compare benchmarks of the same --seed and "
                                 f"--episodes)") from None
            only_a += sum(sa and not sb for sa, sb in outcomes)
            only_b += sum(sb and not sa for sa, sb in outcomes)
        lines.append(f"| {scenario} | {' / '.join(f'{d:+.2f}' for d in diffs)} | {statistics.mean(diffs):+.3f} | "
                     f"{sum(d > 0 for d in diffs)} of {len(diffs)} | {only_a} / {only_b} | "
                     f"{mcnemar_p(only_a, only_b):.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="seed_summary.py", description=__doc__.splitlines()[0])
    p.add_argument("--model", nargs="+", action="append", required=True, metavar=("LABEL", "DIR"),
                   help="a model's label, then its kdp-benchmark output folders or results.json files (one per training seed)")
    p.add_argument("--paired", action="store_true",
                   help="two models whose k-th folders are the same checkpoint under two settings: per-seed "
                        "differences and a McNemar test over the shared episode seeds")
    args = p.parse_args(argv)
    if args.paired and len(args.model) != 2:
        p.error(f"--paired compares exactly two --model groups, got {len(args.model)}")
    models = []
    for group in args.model:
        if len(group) < 2:
            p.error(f"--model {group[0]!r} needs at least one kdp-benchmark folder after its label")
        models.append((group[0], [_load(d) for d in group[1:]]))
    print(summarize(models))
    if len(models) == 2:
        print()
        print(compare_paired(models) if args.paired else compare(models))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
