"""Configuration of the Implicit Behaviour Cloning (IBC) baseline policy.

After Florence et al., "Implicit Behavioral Cloning" (CoRL 2021): an energy model E(o, a) trained
with an InfoNCE loss against counter-examples drawn uniformly from the action box, and a
derivative-free optimizer that picks the action of lowest energy at inference. Our own code; the
algorithm and its parameters are in docs/baselines.md ("IBC").

LeRobot finds the policy class and the processor factory by rewriting this module's path
(``configuration_ibc`` -> ``modeling_ibc`` / ``processor_ibc``), so the three modules must stay
side by side with these exact names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig

from kdp_lerobot.policy.configuration_kdp import validate_low_dim_features

_ACTIVATIONS = ("relu", "silu", "gelu")


@PreTrainedConfig.register_subclass("ibc")
@dataclass
class IBCConfig(PreTrainedConfig):
    """Configuration of :class:`~kdp_lerobot.baselines.ibc.modeling_ibc.IBCPolicy`.

    Energy model: ``E(o, a) = head([f(o), a])``, where ``f`` (the observation encoder) is an MLP on
    the ``n_obs_steps`` stacked observation vectors (``observation.state`` then
    ``observation.environment_state`` at each step, normalized), and ``head`` an MLP on the
    encoding concatenated with the flattened, normalized action chunk (``horizon`` x action dim),
    ending in one scalar. Low energy = the expert's action.

    Training: InfoNCE. For each sample, ``num_counter_examples`` actions are drawn uniformly in the
    normalized action box ``[-action_bound, action_bound]^D``; the loss is the cross-entropy of
    picking the expert action among them with logits ``-E / temperature``.

    Inference: derivative-free optimization. ``inference_samples`` candidates drawn uniformly in
    the box; ``inference_iterations`` times: resample them in proportion to
    ``softmax(-E / inference_temperature)``, add Gaussian noise of std sigma (starting at
    ``inference_noise_init``, times ``inference_noise_shrink`` per iteration) and clip to the box;
    then return the candidate of lowest energy.
    """

    # ----------------------------------------------------------------------------------------------
    # Inputs / output structure.
    # ----------------------------------------------------------------------------------------------
    #: Observation steps the energy model conditions on (the current one and ``n_obs_steps - 1``
    #: before it), as KDP (2: one step of history shows the traffic's motion in the LiDAR).
    n_obs_steps: int = 2
    #: Length of the action chunk the energy model scores, starting at the current observation
    #: (1: the current action only).
    horizon: int = 1
    #: Actions of the optimized chunk executed before optimizing again (<= ``horizon``).
    n_action_steps: int = 1
    #: Per feature type normalization. STATE and ENV (the LiDAR) min-max to [-1, 1]; ACTION min-max
    #: to [-1, 1], so the action box ``[-1, 1]^D`` is the range of the dataset's actions.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    #: Frames dropped from the end of each episode by the training sampler (0 keeps them all; action
    #: chunks past an episode's end repeat its last action).
    drop_n_last_frames: int = 0

    # ----------------------------------------------------------------------------------------------
    # Energy model.
    # ----------------------------------------------------------------------------------------------
    #: Width of the observation encoder's hidden layers (evaluated once per sample).
    encoder_dim: int = 256
    #: Linear + activation layers of the observation encoder ``f`` (its output has ``encoder_dim``).
    encoder_layers: int = 2
    #: Width of the energy head's hidden layers. The head runs once per candidate action (257 per
    #: training sample, ``inference_samples`` x 4 per decision), so it dominates the cost.
    head_dim: int = 128
    #: Linear + activation layers of the energy head before its final linear layer to one scalar.
    #: The first one reads ``[f(o), a]``.
    head_layers: int = 2
    #: "relu" (the IBC paper's), "silu" or "gelu".
    activation: str = "relu"
    #: Dropout after every hidden activation (training only).
    dropout: float = 0.0

    # ----------------------------------------------------------------------------------------------
    # InfoNCE training.
    # ----------------------------------------------------------------------------------------------
    #: Counter-examples per training sample, drawn uniformly in the action box.
    num_counter_examples: int = 256
    #: InfoNCE logits are ``-E / temperature``.
    temperature: float = 1.0
    #: Half-width of the normalized action box: counter-examples and inference candidates lie in
    #: ``[-action_bound, action_bound]^D`` (1.0: the dataset's action range under MIN_MAX).
    action_bound: float = 1.0

    # ----------------------------------------------------------------------------------------------
    # Derivative-free optimizer (inference).
    # ----------------------------------------------------------------------------------------------
    #: Candidate actions per decision and per sample (the paper draws 16384 on a GPU; 512 covers a
    #: 2-D action box at about 0.09 spacing and keeps a decision of 10 envs near 0.1 s on one core).
    inference_samples: int = 512
    #: Resample-and-perturb iterations (the paper: 3).
    inference_iterations: int = 3
    #: Std of the Gaussian perturbation at the first iteration, in normalized action units.
    inference_noise_init: float = 0.33
    #: Factor applied to the perturbation std after each iteration (in (0, 1]).
    inference_noise_shrink: float = 0.5
    #: Resampling probabilities are ``softmax(-E / inference_temperature)``.
    inference_temperature: float = 1.0

    # ----------------------------------------------------------------------------------------------
    # Training presets (used by lerobot-train / kdp-train). The batch size is the trainer's.
    # ----------------------------------------------------------------------------------------------
    optimizer_lr: float = 5e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 10.0
    #: A diffusers LR schedule name ("cosine", "constant", ...).
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 200

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("n_obs_steps", "horizon", "n_action_steps", "encoder_dim", "encoder_layers",
                     "head_dim", "head_layers", "num_counter_examples", "inference_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1. Got {getattr(self, name)}.")
        if self.n_action_steps > self.horizon:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) must be <= horizon ({self.horizon}).")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {list(_ACTIVATIONS)}. Got {self.activation!r}.")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1). Got {self.dropout}.")
        for name in ("temperature", "inference_temperature", "action_bound"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0. Got {getattr(self, name)}.")
        if self.inference_iterations < 0:
            raise ValueError(f"inference_iterations must be >= 0. Got {self.inference_iterations}.")
        if self.inference_noise_init < 0:
            raise ValueError(f"inference_noise_init must be >= 0. Got {self.inference_noise_init}.")
        if not 0.0 < self.inference_noise_shrink <= 1.0:
            raise ValueError(f"inference_noise_shrink must be in (0, 1]. Got {self.inference_noise_shrink}.")
        if self.drop_n_last_frames < 0:
            raise ValueError(f"drop_n_last_frames must be >= 0. Got {self.drop_n_last_frames}.")
        if self.scheduler_warmup_steps < 0:
            raise ValueError(f"scheduler_warmup_steps must be >= 0. Got {self.scheduler_warmup_steps}.")

    # ----------------------------------------------------------------------------------------------
    # LeRobot interface.
    # ----------------------------------------------------------------------------------------------
    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        validate_low_dim_features(self, "IBC")

    @property
    def observation_features(self) -> dict:
        """The observation features the encoder reads, in concatenation order (state, then env)."""
        features = {}
        if self.input_features:
            for key, ft in self.input_features.items():
                if ft is self.robot_state_feature:
                    features[key] = ft
            for key, ft in self.input_features.items():
                if ft is self.env_state_feature:
                    features[key] = ft
        return features

    @property
    def observation_dim(self) -> int:
        """Width of one observation step (all observation features concatenated)."""
        return sum(ft.shape[0] for ft in self.observation_features.values())

    @property
    def observation_delta_indices(self) -> list:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list:
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
