"""Pre- and post-processing pipelines of the KDP policy (found by LeRobot's factory by name)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .. import spec
from .configuration_kdp import KDPConfig


def size_mismatch_message(key: str, got: int, want: int) -> str:
    """Why an observation of ``got`` values does not fit a checkpoint trained on ``want``, and, where
    an env option makes the difference, the flag that does."""
    text = f"{key} has {got} values per step, but this checkpoint was trained on {want}"
    wanted = spec.env_options({key: (want,)})
    given = spec.env_options({key: (got,)})
    options = {name: bool(wanted.get(name)) for name in sorted(set(wanted) | set(given))
               if bool(wanted.get(name)) != bool(given.get(name))}
    if options:
        flags = " ".join(f"--env.{name}={str(value).lower()}" for name, value in options.items())
        text += f": run lerobot-eval with {flags} (in Python: gym.make(..., config={options}))"
    return text


@dataclass
class ObservationSizeCheckStep(ObservationProcessorStep):
    """Stops with an error that names the observation and the env flag when an observation's size
    differs from the checkpoint's (a Doppler-LiDAR checkpoint in an env without the Doppler LiDAR),
    where LeRobot's normalizer would fail later with a bare tensor size mismatch.

    Saved by its import path rather than a registry name, so a checkpoint's pipeline loads
    without this module having been imported first; checkpoints saved without it load unchanged.
    """

    sizes: dict[str, int] = field(default_factory=dict)
    """Each checked observation key and its last dimension in training."""

    def observation(self, observation):
        for key, want in self.sizes.items():
            value = observation.get(key)
            if value is not None and value.shape[-1] != want:
                raise ValueError(size_mismatch_message(key, int(value.shape[-1]), want))
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"sizes": dict(self.sizes)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_kdp_pre_post_processors(
    config: KDPConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's canonical steps, in the diffusion policy's order.

    Pre-processing: rename observations (identity by default) -> add a batch dimension -> check the
    observations' sizes against the training data (:class:`ObservationSizeCheckStep`) -> move to
    ``config.device`` -> normalize inputs and the action with ``config.normalization_mapping`` (STATE
    and ENV min-max to [-1, 1], ACTION min-max to [-1, 1]). Complementary keys such as ``task_index``
    and ``action_is_pad`` pass through untouched, which is how the knowledge category reaches
    :meth:`KDPPolicy.forward`.

    Post-processing: unnormalize the action -> move to the CPU.

    Args:
        config: the policy config (features, normalization mapping, device).
        dataset_stats: per-feature statistics (``min``/``max``, ``mean``/``std``) for normalization.
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    check = _size_check(config)
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, check, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )


def _size_check(config: KDPConfig) -> ObservationSizeCheckStep:
    return ObservationSizeCheckStep(sizes={key: int(ft.shape[-1]) for key, ft in config.input_features.items()})


def add_size_check(pretrained_model: str | Path) -> bool:
    """Give a checkpoint saved before :class:`ObservationSizeCheckStep` existed that step, in place:
    its ``policy_preprocessor.json`` and the normalizer's statistics are written again (the same
    statistics, under the step's new index) with the check after the batch dimension. Returns False,
    changing nothing, where the pipeline already has it; :class:`CheckpointError` for a folder that
    is not a kdp pretrained_model. The new statistics file is put in place
    first, then the JSON that names it replaces the old one in one rename, and only then is the old
    statistics file removed, so the checkpoint loads at every moment."""
    import os
    import tempfile

    from lerobot.processor import AddBatchDimensionProcessorStep

    from ..evaluation.checkpoint import check_pretrained_model

    folder = Path(pretrained_model)
    name = "policy_preprocessor"
    check_pretrained_model(folder, require_type="kdp")  # CheckpointError naming what is wrong
    config = KDPConfig.from_pretrained(str(folder))
    pre = PolicyProcessorPipeline.from_pretrained(folder, config_filename=f"{name}.json")
    if any(isinstance(step, ObservationSizeCheckStep) for step in pre.steps):
        return False
    [at] = [i for i, step in enumerate(pre.steps) if isinstance(step, AddBatchDimensionProcessorStep)]
    pre.steps.insert(at + 1, _size_check(config))
    old = set(folder.glob(f"{name}_step_*.safetensors"))
    with tempfile.TemporaryDirectory(dir=folder, prefix=".tmp-") as tmp:
        pre.save_pretrained(tmp)
        written = sorted(Path(tmp).glob(f"{name}_step_*.safetensors"))
        for path in written:
            os.replace(path, folder / path.name)
        os.replace(Path(tmp) / f"{name}.json", folder / f"{name}.json")
    for path in old - {folder / p.name for p in written}:
        path.unlink()
    return True
