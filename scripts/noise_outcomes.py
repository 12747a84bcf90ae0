"""How a fixed sampler draw steers an episode: outcome against the initial noise it replayed.

    .venv/bin/python scripts/noise_outcomes.py outputs/bench/run_last_epnoise outputs/bench/run_last

The first argument is a ``kdp-benchmark --sampler-noise episode`` output (``results.json`` in the
folder, or the file), the optional second one the same checkpoint's benchmark with fresh noise on
the same seeds. ``kdp-benchmark`` gives episode ``seed`` its own generator seeded with ``seed``; with
``sampler_noise="episode"`` the first draw from it, x_T of shape ``[horizon, action_dim]``, starts
every decision of the episode. For DDIM (eta = 0) that draw is the episode's only randomness, so its
mean over the horizon in the accelerator dimension (``a2``, the last action dimension) says whether
the replayed noise pulls every decision towards the faster or the slower end of the learned action
distribution. Per outcome (success, collision, time limit, off road) the script prints that mean
and its spread, and with the second file the episodes that succeed with one noise and not the other.
"""

from __future__ import annotations

import argparse
import statistics

import torch

from kdp_lerobot.evaluation.metrics import paired_successes, read_results

#: The benchmark's action layout: [a1 steering, a2 accelerator] (kdp_lerobot.spec).
ACCEL = -1


def _load(place: str) -> dict:
    try:
        return read_results(place)
    except FileNotFoundError as err:
        raise SystemExit(f"noise_outcomes: {err}") from None


def outcome(ep: dict) -> str:
    if ep["success"]:
        return "success"
    if ep["crashed"]:
        return "collision"
    return "time limit" if ep["time_limit"] else "off road"


def initial_noise(seed: int, horizon: int, action_dim: int) -> torch.Tensor:
    """The x_T the benchmark's per-episode generator gives the episode's first decision."""
    return torch.randn((1, horizon, action_dim), generator=torch.Generator().manual_seed(int(seed)))[0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("episode", help="kdp-benchmark --sampler-noise episode output (folder or results.json)")
    p.add_argument("fresh", nargs="?", default=None, help="the same checkpoint with fresh noise, same seeds")
    p.add_argument("--horizon", type=int, default=8, help="the policy's horizon (KDP: 8)")
    p.add_argument("--action-dim", type=int, default=2)
    args = p.parse_args(argv)

    episodes = _load(args.episode)["episodes"]
    by_outcome: dict[str, list[float]] = {}
    for ep in episodes:
        x = initial_noise(ep["seed"], args.horizon, args.action_dim)
        by_outcome.setdefault(outcome(ep), []).append(float(x[:, ACCEL].mean()))
    print(f"{len(episodes)} episodes of {args.episode}")
    print("| outcome | episodes | mean accelerator noise of x_T | sd |")
    print("|---|---|---|---|")
    for name in ("success", "collision", "time limit", "off road"):
        values = by_outcome.get(name, [])
        if values:
            sd = statistics.stdev(values) if len(values) > 1 else 0.0
            print(f"| {name} | {len(values)} | {statistics.fmean(values):+.3f} | {sd:.3f} |")
    if args.fresh:
        try:
            # (fresh, replayed) per episode; the fresh run may hold more episodes than the replayed one
            pairs = [(f, s) for s, f in paired_successes(episodes, _load(args.fresh)["episodes"], subset=True).values()]
        except ValueError as err:
            raise SystemExit(f"noise_outcomes: {args.fresh}: {err}: use the same seeds") from None
        counts = {k: sum(1 for f, s in pairs if (f, s) == k) for k in
                  ((True, True), (True, False), (False, True), (False, False))}
        print(f"success with both noises {counts[True, True]}, fresh only {counts[True, False]}, "
              f"episode only {counts[False, True]}, neither {counts[False, False]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
