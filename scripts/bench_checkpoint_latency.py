"""Decision latency of a trained checkpoint on real observations (processors included).

    .venv/bin/python scripts/bench_checkpoint_latency.py --policy checkpoints/kdp_small --threads 1

Median wall time of one ``select_action`` (+ pre/post-processors) on one observation, for DDPM-100
and DDIM-10, on observations of an expert drive through each scenario. Random weights route the 8
action tokens of a call to ~6.5 distinct experts; a trained router is what this measures.
``--standing`` keeps only the observations where the ego stands (below the start gate's 0.5 m/s):
the decisions where a gated checkpoint also runs its start gate. Several ``--policy`` paths are timed
call by call in turn on the same observations, so that a load that drifts (another process, the
clock) hits them alike; only checkpoints timed in one run compare.

    .venv/bin/python scripts/bench_checkpoint_latency.py --policy checkpoints/kdp_small checkpoints/kdp_small_bw2 --threads 1 --standing
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from kdp_lerobot import spec
from kdp_lerobot.evaluation.benchmark import PolicyActor, make_env
from kdp_lerobot.expert import RuleExpert


def observations(n_per_scenario: int, actor=None, standing: bool = False) -> list[dict]:
    """Observations along expert drives, from envs with the LiDAR the actor's policy was trained on
    (the plain LiDAR without an actor); with ``standing``, only those of a standing ego (expert drives
    over further seeds until each scenario has ``n_per_scenario`` of them, or 20 episodes were driven;
    a scenario with none is left out, said on stderr)."""
    from kdp_lerobot.training.inmemory import DECISION_STANDING_SPEED

    out, expert = [], RuleExpert()
    for sc in spec.SCENARIOS:
        env = make_env(spec.env_id(sc), actor)
        obs, _ = env.reset(seed=123)
        kept, episodes, i = 0, 1, 0
        while kept < n_per_scenario and (i < n_per_scenario * 5 or standing) and episodes <= 20:
            obs, _, term, trunc, _ = env.step(expert.act(env))
            if (spec.ego_speed(obs["agent_pos"]) < DECISION_STANDING_SPEED) if standing else i % 5 == 0:
                out.append(obs)
                kept += 1
            if term or trunc:
                obs, _ = env.reset()
                episodes += 1
            i += 1
        if kept == 0:
            print(f"{sc}: no observation of a standing ego in {episodes - 1} expert episodes; timed without it",
                  file=sys.stderr)
    if not out:
        raise RuntimeError("no observation of a standing ego in any scenario's expert episodes")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, nargs="+",
                   help="one or more checkpoints, timed in turn, call by call")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--standing", action="store_true",
                   help="only observations of a standing ego (where a start gate runs)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    several = len(args.policy) > 1
    rows = ["| " + ("checkpoint | " if several else "") + "sampler | ms per decision (median) | p90 |",
            "|---|---|---|" + ("---|" if several else "")]
    obs = {}
    for sched, steps in (("DDPM", 100), ("DDIM", 10)):
        actors = [PolicyActor(path, "cpu", {"noise_scheduler_type": sched, "num_inference_steps": steps})
                  for path in args.policy]
        for path, actor in zip(args.policy, actors):  # each with its own LiDAR; the same expert drives
            obs[path] = obs.get(path) or observations(args.repeats // 3 + 1, actor, args.standing)
        times = {path: [] for path in args.policy}
        for i in range(args.repeats + 3):
            for path, actor in zip(args.policy, actors):
                actor.reset()  # n_action_steps = 1: every call denoises
                seen = obs[path]
                t0 = time.perf_counter()
                actor.act([None], [seen[i % len(seen)]])
                if i >= 3:  # warm-up
                    times[path].append(time.perf_counter() - t0)
        for path in args.policy:
            t = sorted(times[path])
            rows.append("| " + (f"{path} | " if several else "")
                        + f"{sched}-{steps} | {statistics.median(t) * 1e3:.1f} | {t[int(0.9 * len(t))] * 1e3:.1f} |")
            print(rows[-1], flush=True)
    print("\n".join(rows))
    n = len(next(iter(obs.values())))
    print(f"{args.threads} torch thread(s), {args.repeats} decisions each"
          + (", in turn" if several else "")
          + (f", on {n} observations of a standing ego" if args.standing else ""))


if __name__ == "__main__":
    main()
