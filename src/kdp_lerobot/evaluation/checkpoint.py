"""Checks that a folder is a LeRobot ``pretrained_model`` that can drive the driving env.

Every CLI that loads a checkpoint (``kdp-benchmark``, ``kdp-analyze``, ``kdp-demo``, the scripts)
runs these first, so a wrong folder gets one error that names the problem instead of a traceback
from deep inside LeRobot or ``load_state_dict``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from kdp_lerobot import spec

REQUIRED_FILES = ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json")


class CheckpointError(ValueError):
    """A folder that is not a usable pretrained_model; the message names the problem."""


def _shape(feature: dict) -> tuple[int, ...]:
    return tuple(int(d) for d in feature.get("shape", ()))


def check_pretrained_model(path: str | Path, require_type: str | None = None) -> dict:
    """The checkpoint's parsed ``config.json``, or :class:`CheckpointError` naming what is wrong:
    a missing folder or file, an unreadable config, an unknown or unexpected policy type, or
    features whose names or shapes the driving env does not have."""
    folder = Path(path)
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: no such folder (pass a pretrained_model directory, e.g. "
                              "outputs/train/<run>/checkpoints/last/pretrained_model)")
    missing = [name for name in REQUIRED_FILES if not (folder / name).is_file()]
    if missing:
        hint = ""
        if (folder / "pretrained_model").is_dir():
            hint = f" (did you mean {folder / 'pretrained_model'}?)"
        elif (folder / "checkpoints").is_dir():
            hint = f" (did you mean {folder / 'checkpoints' / 'last' / 'pretrained_model'}?)"
        raise CheckpointError(f"{folder} is not a LeRobot pretrained_model: missing {', '.join(missing)}{hint}")
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{folder / 'config.json'} is not valid JSON: {exc}") from None
    if not isinstance(config, dict) or not isinstance(config.get("type"), str):
        raise CheckpointError(f"{folder / 'config.json'} has no policy 'type'")
    policy_type = config["type"]
    if require_type is not None and policy_type != require_type:
        raise CheckpointError(f"{folder} holds a {policy_type!r} policy; this needs a {require_type!r} one")
    import lerobot.policies  # noqa: F401  (registers LeRobot's own policy configs)
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_policy_kdp  # noqa: F401  (registers kdp)

    known = PreTrainedConfig.get_known_choices()
    if policy_type not in known:
        raise CheckpointError(f"{folder}: policy type {policy_type!r} is not known to LeRobot here "
                              f"(known: {', '.join(sorted(known))}); is its plugin installed?")
    inputs = {k: _shape(f) for k, f in (config.get("input_features") or {}).items()}
    action = (config.get("output_features") or {}).get("action")
    problems = spec.feature_mismatches(inputs, None if action is None else _shape(action))
    if problems:
        raise CheckpointError(f"{folder} does not fit the driving env: inputs/outputs " + "; ".join(problems))
    return config


def point_link(checkpoints: Path, link: str, target: str) -> Path:
    """Point ``checkpoints/<link>`` (``last``, ``best``) at the sibling folder ``target``: a relative
    symlink written under a temporary name and renamed over the old one, so a reader never finds the
    link missing or half-written."""
    tmp = checkpoints / f".{link}-tmp"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(target)
    os.replace(tmp, checkpoints / link)
    return checkpoints / link
