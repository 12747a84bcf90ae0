"""Give KDP checkpoints saved before the observation size check its preprocessor step, in place.

    .venv/bin/python scripts/add_size_check.py checkpoints/kdp_small_r1x

The check (``ObservationSizeCheckStep``, docs/policy.md) makes ``lerobot-eval`` of a checkpoint in
an env whose observations differ from its training data (the Doppler LiDAR or not) stop with the
flag to pass, instead of LeRobot's normalizer's tensor size mismatch. Model weights, config and
statistics are unchanged; a checkpoint that has the step already is left as it is.
"""

from __future__ import annotations

import argparse
import sys

from kdp_lerobot.evaluation.checkpoint import CheckpointError
from kdp_lerobot.policy.processor_kdp import add_size_check


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pretrained_model", nargs="+", help="pretrained_model folders (config.json, policy_preprocessor.json)")
    args = parser.parse_args(argv)
    for folder in args.pretrained_model:
        try:
            added = add_size_check(folder)
        except CheckpointError as err:
            print(f"add_size_check.py: error: {err}", file=sys.stderr)
            return 2
        print(f"{folder}: {'size check added' if added else 'has the size check already'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
