"""Pre- and post-processing pipelines of the IBC policy (found by LeRobot's factory by name)."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_ibc import IBCConfig


def make_ibc_pre_post_processors(
    config: IBCConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's canonical steps, as for KDP.

    Pre-processing: rename observations (identity by default) -> add a batch dimension -> move to
    ``config.device`` -> normalize inputs and the action with ``config.normalization_mapping``
    (STATE, ENV and ACTION min-max to [-1, 1]; the action box of the energy model is [-1, 1]).

    Post-processing: unnormalize the action -> move to the CPU.

    Args:
        config: the policy config (features, normalization mapping, device).
        dataset_stats: per-feature statistics (``min``/``max``, ``mean``/``std``) for normalization.
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
