"""Means of training-log metrics over the last steps of ``kdp-train`` runs (one row per run).

    .venv/bin/python scripts/train_log_summary.py --last 1000 outputs/train/r1_bt_s? outputs/train/r1_kdp_scene_s?

Reads each run's ``train_log.jsonl`` (a row every 100 steps, each the metrics of that step's batch)
and averages ``denoise_loss``, ``mi`` (the batch's I(K, E) estimate) and ``selection_entropy`` over
the rows of the last ``--last`` steps (step > final step - last), which smooths single-batch noise.
A metric a run does not log (a dense model has no routing) is shown as "-".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

METRICS = ("denoise_loss", "mi", "selection_entropy")


def summarize(run: Path, last: int) -> tuple[int, int, dict[str, float | None]]:
    log = run / "train_log.jsonl"
    if not log.is_file():
        raise FileNotFoundError(f"{log} not found: is {run} a kdp-train output folder?")
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "step" in r]
    if not rows:
        raise ValueError(f"{log} has no step rows")
    final = rows[-1]["step"]
    window = [r for r in rows if r["step"] > final - last]
    means = {}
    for m in METRICS:
        vals = [r[m] for r in window if m in r]
        means[m] = sum(vals) / len(vals) if vals else None
    return final, len(window), means


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--last", type=int, default=1000, help="average over the rows of the last N steps")
    p.add_argument("runs", nargs="+", help="kdp-train output folders")
    args = p.parse_args(argv)
    if args.last < 1:
        p.error(f"--last must be >= 1, got {args.last}")
    try:
        rows = [(Path(run).name, *summarize(Path(run), args.last)) for run in args.runs]
    except (FileNotFoundError, ValueError) as err:
        print(f"train_log_summary: error: {err}", file=sys.stderr)
        return 2
    print(f"| run | final step | log rows averaged | {' | '.join(METRICS)} |")
    print("|---|---|---|" + "---|" * len(METRICS))
    for name, final, n, means in rows:
        cells = " | ".join("-" if v is None else f"{v:.3f}" for v in means.values())
        print(f"| {name} | {final} | {n} | {cells} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
