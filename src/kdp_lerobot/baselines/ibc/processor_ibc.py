"""Pre- and post-processing pipelines of the IBC policy (found by LeRobot's factory by name)."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from kdp_lerobot.policy.processor_kdp import make_kdp_pre_post_processors

from .configuration_ibc import IBCConfig


def make_ibc_pre_post_processors(
    config: IBCConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """KDP's pipelines (:func:`~kdp_lerobot.policy.processor_kdp.make_kdp_pre_post_processors`):
    they read only the features, ``normalization_mapping`` (STATE, ENV and ACTION min-max to
    [-1, 1]; the energy model's action box is [-1, 1]) and ``device`` of the config."""
    return make_kdp_pre_post_processors(config, dataset_stats)
