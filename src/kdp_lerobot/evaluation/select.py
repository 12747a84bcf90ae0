"""``kdp-select``: pick a training run's checkpoint by closed-loop success on validation episodes.

    kdp-select --run outputs/train/kdp --episodes 20 --noise-scheduler DDIM --num-inference-steps 10

The denoising loss says little about driving: along one run, closed-loop success swings between
checkpoints, and more steps can drive worse while the loss still falls. So a checkpoint is chosen
the way it is used. Every ``checkpoints/<step>/pretrained_model`` of the run (``kdp-train`` or
``lerobot-train`` layout) drives ``--episodes`` episodes per scenario on validation seeds (from
``VAL_SEED_BASE``, apart from the recording seeds and from the test seeds that ``kdp-benchmark``
reports by default), and the best one is linked as ``checkpoints/best`` beside LeRobot's ``last``.

The best checkpoint has the highest mean success over the scenarios; ties go to the higher worst
scenario, then the lower mean collision rate, then the earlier step. Writes ``selection.json`` (every
checkpoint's per-scenario metrics and episodes) and ``selection.md`` into ``--out``. Report the chosen
checkpoint's success from a separate ``kdp-benchmark`` on the test seeds: the validation score of
the winner is biased upwards by the choice itself.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from kdp_lerobot import spec
from kdp_lerobot.evaluation.metrics import EVAL_SEED_BASE, VAL_SEED_BASE


def run_checkpoints(run: str | Path) -> list[tuple[int, Path]]:
    """``(step, pretrained_model)`` of every numbered checkpoint of a training run, by step."""
    root = Path(run) / "checkpoints"
    if not Path(run).is_dir():
        raise ValueError(f"--run: {run} is not a folder")
    if not root.is_dir():
        hint = (" (this is a checkpoint's pretrained_model: pass the run folder, the one holding checkpoints/)"
                if (Path(run) / "config.json").exists() else "")
        raise ValueError(f"--run: {run} has no checkpoints/ folder{hint}")
    found = sorted((int(d.name), d / "pretrained_model") for d in root.iterdir()
                   if d.name.isdigit() and not d.is_symlink() and (d / "pretrained_model").is_dir())
    if not found:
        raise ValueError(f"--run: {root} holds no numbered checkpoint with a pretrained_model folder")
    return found


def selection_key(summary: dict[str, dict]) -> tuple[float, float, float]:
    """Larger is better: mean success, worst scenario's success, minus the mean collision rate."""
    success = [m["success_rate"] for m in summary.values()]
    collision = [m["collision_rate"] for m in summary.values()]
    return float(np.mean(success)), float(np.min(success)), -float(np.mean(collision))


def choose(rows: list[dict]) -> dict:
    """The best row (each has ``step`` and ``summary``); ties on every key go to the earlier step."""
    return max(rows, key=lambda r: (*selection_key(r["summary"]), -r["step"]))


def link_best(run: str | Path, step: int) -> Path:
    """Point ``checkpoints/best`` at ``<step>`` (relative, replaced atomically like ``last``)."""
    from kdp_lerobot.evaluation.checkpoint import point_link

    return point_link(Path(run) / "checkpoints", "best", f"{step:06d}")


def markdown(rows: list[dict], best_step: int, scenarios: list[str], seeds: str) -> str:
    head = "| step | " + " | ".join(scenarios) + " | mean success | worst | mean collisions |"
    lines = [f"Validation episodes, seeds {seeds}. Success per scenario (collision rate).", "", head,
             "|" + "---|" * (len(scenarios) + 4)]
    for r in rows:
        s = r["summary"]
        mean, worst, neg_coll = selection_key(s)
        cells = [f"{s[sc]['success_rate']:.2f} ({s[sc]['collision_rate']:.2f})" for sc in scenarios]
        mark = " **best**" if r["step"] == best_step else ""
        lines.append(f"| {r['step']}{mark} | " + " | ".join(cells) + f" | {mean:.3f} | {worst:.2f} | {-neg_coll:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kdp-select", description=__doc__.splitlines()[0],
                                formatter_class=spec.HelpFormatter)
    p.add_argument("--run", required=True, help="a training run's output folder (the one holding checkpoints/)")
    p.add_argument("--scenarios", type=spec.scenarios_arg, default="all", help=spec.SCENARIOS_HELP)
    p.add_argument("--episodes", type=int, default=20, help="validation episodes per scenario and checkpoint")
    p.add_argument("--seed", type=int, default=VAL_SEED_BASE,
                   help=f"episode i uses seed + i; at least {VAL_SEED_BASE} (below are recording and test seeds)")
    p.add_argument("--batch-envs", type=int, default=10, help="envs stepped together, one batched policy call")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=spec.threads_arg, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--max-episode-steps", type=int, default=None, help="override the scenarios' time limits")
    p.add_argument("--noise-scheduler", choices=["DDPM", "DDIM"], default=None, help="kdp/diffusion: sampler")
    p.add_argument("--num-inference-steps", type=int, default=None, help="kdp/diffusion: denoising steps")
    p.add_argument("--out", default=None, help="folder for selection.json and selection.md (default: RUN/selection)")
    p.add_argument("--no-link", action="store_true", help="do not point checkpoints/best at the choice")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    from kdp_lerobot.evaluation.benchmark import benchmark, load_policy_actor

    try:
        if args.seed < VAL_SEED_BASE:
            raise ValueError(f"--seed {args.seed}: validation seeds start at {VAL_SEED_BASE}; seeds below are "
                             f"recording seeds (< {EVAL_SEED_BASE}) or test seeds ({EVAL_SEED_BASE}..{VAL_SEED_BASE - 1}), "
                             "and choosing on them would bias the reported result")
        checkpoints = run_checkpoints(args.run)
        rows = []
        for i, (step, path) in enumerate(checkpoints):
            print(f"[{i + 1}/{len(checkpoints)}] checkpoint {step}", flush=True)
            actor = load_policy_actor(str(path), args.device, args.noise_scheduler, args.num_inference_steps)
            result = benchmark(actor, args.scenarios, args.episodes, args.seed, args.batch_envs,
                               not args.no_progress, args.max_episode_steps)
            rows.append({"step": step, "pretrained_model": os.fspath(path), "summary": result["summary"],
                         "episodes": result["episodes"], "wall_time_s": result["wall_time_s"]})
    except ValueError as err:
        print(f"kdp-select: error: {err}", file=sys.stderr)
        return 2
    best = choose(rows)
    seeds = f"{args.seed}..{args.seed + args.episodes - 1} per scenario"
    table = markdown(rows, best["step"], args.scenarios, seeds)
    print(table)
    out = Path(args.out) if args.out else Path(args.run) / "selection"
    out.mkdir(parents=True, exist_ok=True)
    mean, worst, neg_coll = selection_key(best["summary"])
    record = {"run": os.fspath(args.run), "best_step": best["step"], "best_pretrained_model": best["pretrained_model"],
              "criterion": "mean success over scenarios, then worst scenario, then lower mean collision rate, "
                           "then earlier step",
              "best_mean_success": mean, "best_worst_success": worst, "best_mean_collision": -neg_coll,
              "seeds": seeds, "scenarios": args.scenarios, "noise_scheduler": args.noise_scheduler,
              "num_inference_steps": args.num_inference_steps, "checkpoints": rows}
    (out / "selection.json").write_text(json.dumps(record, indent=1))
    (out / "selection.md").write_text(table)
    print(f"best: checkpoint {best['step']} (mean validation success {mean:.3f}); wrote {out / 'selection.json'}")
    if not args.no_link:
        print(f"linked {link_best(args.run, best['step'])} -> {best['step']:06d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
