"""Held-out episodes that most checkpoints fail: per scenario, how many of the given benchmarks fail each one.

    .venv/bin/python scripts/hard_episodes.py --min-share 0.75 docs/results/smooth_r[12]x_*_s[012]_last_te0.01.json

Every argument is a ``kdp-benchmark --out`` folder or its ``results.json`` (the copies in
docs/results), all on the same episodes (refused otherwise). An episode is listed when at least ``--min-share`` of
the benchmarks fail it. A learned policy's failures that repeat across training seeds, data and
models are a property of the episode's traffic, not noise of one run: they bound what another seed
of the same recipe can gain.

With ``--policy`` (repeatable) each checkpoint then drives exactly the listed episodes, as
``kdp-benchmark`` does (DDIM-10 unless told otherwise; an episode's result depends only on its
seed, so it is the episode the benchmarks failed), and the script prints what each one solves;
``--temporal-ensemble-coeff`` takes a comma-separated sweep (every checkpoint drives once per value):

    .venv/bin/python scripts/hard_episodes.py --min-share 0.75 docs/results/smooth_r[12]x_*_s[012]_last_te0.01.json --policy checkpoints/kdp_small --temporal-ensemble-coeff off,0.01,1.0
"""

from __future__ import annotations

import argparse
from collections import defaultdict

from kdp_lerobot import spec
from kdp_lerobot.evaluation.benchmark import ensemble_coeff_arg
from kdp_lerobot.evaluation.metrics import paired_successes, read_results


def outcome(ep) -> str:
    """One letter for an episode: S(uccess), C(rash), O(ff road), T(ime limit)."""
    if ep.success:
        return "S"
    return "C" if ep.crashed else "O" if ep.out_of_road else "T"


def coeff_sweep(text: str) -> list:
    """``--temporal-ensemble-coeff``: comma-separated values, each a number or ``off``."""
    return [ensemble_coeff_arg(part) for part in text.split(",")]


def drive(policies: list[str], listed: dict[str, list[int]], args) -> None:
    """Each checkpoint (once per ensembling value) drives the listed episodes of every scenario in one wave."""
    import torch

    import kdp_lerobot  # noqa: F401  (registers the envs)
    from kdp_lerobot.evaluation.benchmark import load_policy_actor, make_env, run_wave

    torch.set_num_threads(args.threads)
    print("\n| checkpoint | ensembling | scenario | solved | episode: outcome (S success, C crash, O off road, T time limit) |")
    print("|---|---|---|---|---|")
    for path, coeff in ((p, c) for p in policies for c in args.temporal_ensemble_coeff):
        actor = load_policy_actor(path, "cpu", args.noise_scheduler, args.num_inference_steps,
                                  temporal_ensemble_coeff=coeff)
        label = "checkpoint's" if coeff is None else coeff
        for scenario, seeds in listed.items():
            if not seeds:
                continue
            envs = [make_env(spec.env_id(scenario), actor) for _ in seeds]
            wave = run_wave(envs, actor, seeds, [])
            for env in envs:
                env.close()
            text = ", ".join(f"{ep.seed}: {outcome(ep)}" for ep in wave)
            print(f"| {path} | {label} | {scenario} | {sum(ep.success for ep in wave)} of {len(wave)} | {text} |", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=spec.HelpFormatter)
    p.add_argument("results", nargs="+", help="kdp-benchmark output folders or results.json files")
    p.add_argument("--min-share", type=float, default=0.75, help="list episodes failed by at least this share")
    p.add_argument("--policy", action="append", default=[], metavar="PRETRAINED_MODEL",
                   help="drive this checkpoint on the listed episodes (repeatable)")
    p.add_argument("--noise-scheduler", choices=["DDPM", "DDIM"], default="DDIM")
    p.add_argument("--num-inference-steps", type=int, default=10)
    p.add_argument("--temporal-ensemble-coeff", type=coeff_sweep, default=[None],
                   help="override the checkpoints' temporal ensembling: a number, 'off', or a comma-separated sweep")
    p.add_argument("--threads", type=spec.threads_arg, default=1, help="torch threads")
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
    listed_by_scenario = {}
    for scenario in sorted(seeds):
        counts = {s: c for (sc, s), c in failed.items() if sc == scenario}
        listed = sorted((s for s, c in counts.items() if c >= args.min_share * n), key=lambda s: (-counts[s], s))
        text = ", ".join(f"{s}: {counts[s]}" for s in listed) or "-"
        print(f"| {scenario} | {len(seeds[scenario])} | {len(counts)} | {len(listed)} | {text} |")
        listed_by_scenario[scenario] = listed
    if args.policy:
        drive(args.policy, listed_by_scenario, args)


if __name__ == "__main__":
    main()
