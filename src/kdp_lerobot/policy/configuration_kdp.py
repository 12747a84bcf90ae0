"""Configuration of the Knowledge-Driven Diffusion Policy (KDP).

LeRobot finds the policy class and the processor factory by rewriting this module's path
(``configuration_kdp`` -> ``modeling_kdp`` / ``processor_kdp``), so the three modules must stay
side by side with these exact names.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig

#: Model sizes of the paper's scaling study (Table "Key configurations of different model size"):
#: preset -> (n_emb, n_head, n_layer).
PRESETS: dict[str, tuple[int, int, int]] = {
    "small": (128, 2, 4),
    "medium": (256, 4, 8),
    "large": (256, 4, 12),
    "giant": (512, 4, 12),
}
#: ``preset="custom"`` means: no preset, ``n_emb``, ``n_head`` and ``n_layer`` are all given explicitly.
CUSTOM_PRESET = "custom"

_ACTIVATIONS = ("silu", "gelu", "relu")
#: What the MoE routers read (see :attr:`KDPConfig.router_input` and docs/policy.md "Routing designs").
ROUTER_INPUTS = ("token", "scene", "token+scene", "task")
#: How an observation step's LiDAR enters its memory token (see :attr:`KDPConfig.lidar_encoder`).
LIDAR_ENCODERS = ("linear", "ring")
#: Where the sampler's noise comes from at each decision (see :attr:`KDPConfig.sampler_noise`).
SAMPLER_NOISE = ("fresh", "episode")


#: Fields added after the first release whose default is not what a ``config.json`` without them
#: meant. Every saved config holds all fields of its version, so a file without one of these was
#: written before the field existed and trained with this value (:func:`upgrade_saved_config`).
LEGACY_VALUES: dict[str, object] = {"router_input": "token", "lidar_encoder": "linear", "shared_expert_hidden_dim": 0}


def upgrade_saved_config(config: KDPConfig, saved: dict) -> list[str]:
    """Give ``config``, parsed from a saved ``config.json`` whose dict is ``saved``, the meaning the
    file had when it was written: every field of :data:`LEGACY_VALUES` that ``saved`` lacks gets its
    legacy value (a missing field would otherwise take today's default and load a different model,
    silently where the tensors have the same shapes). Returns the names of the fields set."""
    upgraded = [name for name, value in LEGACY_VALUES.items()
                if name not in saved and getattr(config, name) != value]
    for name in upgraded:
        setattr(config, name, LEGACY_VALUES[name])
    if upgraded:
        config.__post_init__()  # re-validate the upgraded fields
    return upgraded


def saved_config_dict(pretrained_name_or_path, hub_kwargs: dict) -> dict | None:
    """The raw ``config.json`` of a checkpoint folder or hub repo; None when it cannot be read (the
    loading that follows then reports why)."""
    from huggingface_hub.constants import CONFIG_NAME

    path = str(pretrained_name_or_path)
    if os.path.isdir(path):
        file = os.path.join(path, CONFIG_NAME)
        if not os.path.isfile(file):
            return None
    else:
        from huggingface_hub import hf_hub_download

        keys = ("revision", "cache_dir", "force_download", "proxies", "token", "local_files_only")
        try:
            file = hf_hub_download(repo_id=path, filename=CONFIG_NAME,
                                   **{k: hub_kwargs[k] for k in keys if hub_kwargs.get(k) is not None})
        except Exception:  # noqa: BLE001 (no hub, no file: LeRobot's own loading says which)
            return None
    with open(file) as f:
        return json.load(f)


@PreTrainedConfig.register_subclass("kdp")
@dataclass
class KDPConfig(PreTrainedConfig):
    """Configuration of :class:`~kdp_lerobot.policy.modeling_kdp.KDPPolicy`.

    The denoiser is a Transformer in the style of diffusion_policy's ``TransformerForDiffusion``
    (observations and the diffusion time as memory tokens, causal self-attention over the action
    tokens) whose feed-forward blocks are sparse Mixture-of-Experts layers with top-k routing
    (``use_moe=True``) or dense feed-forward blocks (``use_moe=False``, the paper's Baseline-T).

    Inputs: ``observation.state`` (robot state, FeatureType.STATE) and/or
    ``observation.environment_state`` (FeatureType.ENV, here the LiDAR). At each observation step
    they are concatenated into one vector, so any dimensions work. Output: ``action``.
    Images are not supported.

    Model size: ``preset`` picks (n_emb, n_head, n_layer) from :data:`PRESETS` (default ``"small"``).
    Leave ``n_emb``/``n_head``/``n_layer`` unset to take the preset's values (they are then filled in
    and saved in ``config.json``); setting one to a different value than the preset's is an error, so a
    config never silently means two things. Use ``preset="custom"`` with all three set for other sizes.
    """

    # ----------------------------------------------------------------------------------------------
    # Inputs / output structure.
    # ----------------------------------------------------------------------------------------------
    #: Observation steps the policy conditions on (the current one and ``n_obs_steps - 1`` before it).
    #: 2 (diffusion_policy's default) gives the denoiser one step of history, from which it can read
    #: velocities and yaw rates of the surrounding traffic in the LiDAR that one frame cannot show.
    n_obs_steps: int = 2
    #: Frames between consecutive observation steps (the env decides at 10 Hz, so 1 is 0.1 s). 1 (the
    #: default) is diffusion_policy's consecutive history; 5 shows the policy the scene 0.5 s ago, in
    #: which a crossing car at 10 m/s has moved 5 m rather than the 1 m that is about one LiDAR ray's
    #: width at 30 m. The memory tokens and the cost of a decision do not change; the policy keeps
    #: ``(n_obs_steps - 1) * obs_stride + 1`` frames and reads every ``obs_stride``-th. The action
    #: sequence is unchanged (it starts ``n_obs_steps - 1`` frames back).
    obs_stride: int = 1
    #: Length of the predicted action sequence (paper: H = 8). It starts at the oldest observation
    #: step, as in LeRobot's diffusion policy; the executed actions start at index ``n_obs_steps - 1``.
    horizon: int = 8
    #: Actions executed before re-planning (paper: N_act = 1, i.e. one denoising run per decision).
    n_action_steps: int = 1
    #: Indices of ``observation.state`` the policy does not see: set to 0 after normalization (the
    #: middle of the feature's range), in training and at inference alike. Empty (the default): it
    #: sees every feature. ``[8, 10, 12]`` hides the ego's last three accelerator commands
    #: (docs/environment.md): a policy that sees them can learn to keep braking because it was
    #: braking (the copycat problem of imitation with action history; docs/results.md).
    masked_state_indices: list[int] = field(default_factory=list)
    #: How each observation step is embedded into its memory token. ``"linear"``
    #: (diffusion_policy's): one linear map of state and LiDAR concatenated. ``"ring"`` (the shipped
    #: checkpoint's): the LiDAR (``observation.environment_state``, rays in bearing order around the
    #: car) goes through two circular 1-D convolutions first, so a car's outline gives the same
    #: features at every bearing and the ring has no seam behind the car; a linear map of their
    #: feature map (which keeps the bearing) plus one of the state make the token. Applies to KDP and
    #: Baseline-T alike. None (the default): ``"ring"`` when the observation has a LiDAR whose ray
    #: count is divisible by 4, else ``"linear"``; resolved once the features are known and saved so.
    lidar_encoder: str | None = None
    #: Channels of the two circular convolutions of ``lidar_encoder="ring"`` (each halves the rays).
    ring_channels: tuple[int, int] = (16, 32)
    #: With ``lidar_encoder="ring"``: the convolutions read a second channel beside each scan, every
    #: ray's change since the previous observation step (x10; zero at the oldest step). Gap acceptance
    #: needs the speeds of crossing cars, and a car moving 1 m in 0.1 s changes a normalized range
    #: by about 0.04, which the per-scan encoding can compress away before the tokens meet. Needs
    #: ``n_obs_steps >= 2``. Off by default.
    lidar_motion: bool = False

    #: Per feature type normalization. STATE and ENV (the LiDAR) are both min-max scaled to [-1, 1]
    #: (LeRobot's diffusion config leaves ENV unnormalized; here it is normalized on purpose, so the
    #: two inputs share one scale); ACTION is min-max scaled to [-1, 1], which ``clip_sample`` assumes.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    #: Frames dropped from the end of each episode by lerobot-train's sampler. 0 keeps the final
    #: frames (arrivals, late braking), whose action chunks are padded by repeating the last action.
    drop_n_last_frames: int = 0

    # ----------------------------------------------------------------------------------------------
    # Transformer size.
    # ----------------------------------------------------------------------------------------------
    #: One of "small", "medium", "large", "giant" (see :data:`PRESETS`) or "custom".
    preset: str = "small"
    #: Token width. None: taken from ``preset``.
    n_emb: int | None = None
    #: Attention heads (must divide ``n_emb``). None: taken from ``preset``.
    n_head: int | None = None
    #: Decoder layers. None: taken from ``preset``.
    n_layer: int | None = None
    #: Dropout on attention weights and on every residual branch of the decoder layers (paper: 0.3).
    p_drop_attn: float = 0.3
    #: Dropout on the input and memory token embeddings.
    p_drop_emb: float = 0.0
    #: Causal self-attention over the action tokens (token i attends to tokens <= i).
    causal_attn: bool = True

    # ----------------------------------------------------------------------------------------------
    # Mixture of Experts.
    # ----------------------------------------------------------------------------------------------
    #: True: each decoder layer's feed-forward block is a sparse MoE. False: a dense feed-forward
    #: block of width ``top_k * expert_hidden_dim`` (= 4 * n_emb by default, diffusion_policy's width),
    #: i.e. the paper's Baseline-T with the same backbone and the same activated parameter count.
    use_moe: bool = True
    #: Experts per MoE layer (paper: 8).
    n_experts: int = 8
    #: Experts each token is routed to (paper: K = 2).
    top_k: int = 2
    #: Hidden width of one expert. None: ``n_emb`` beside a shared expert, else 2 * n_emb (the
    #: authors' choice); either way a token activates Baseline-T's 4 * n_emb FFN units.
    expert_hidden_dim: int | None = None
    #: Hidden width of a shared expert that every token runs beside its k routed ones (DeepSeekMoE's
    #: shared expert: knowledge common to all scenarios lives there once, the routed experts keep
    #: what differs). None (the default): 2 * n_emb with experts (the shipped design,
    #: docs/results.md "The shipped checkpoint"), 0 without; 0: none, the paper's MoE.
    shared_expert_hidden_dim: int | None = None
    #: Activation inside experts / the dense FFN: "silu" (default; Mixtral's choice and 3-4x cheaper
    #: than erf-GELU on a CPU at a handful of tokens), "gelu" (diffusion_policy's) or "relu".
    ffn_activation: str = "silu"
    #: Weight of the load-balancing loss (Switch form N * sum_i f_i * P_i, minimum 1 when balanced).
    lambda_balance: float = 0.01
    #: Weight of the mutual information I(K, E) between knowledge category and expert (maximized).
    #: 0.1 is the shipped checkpoint's (docs/results.md: 0.01-0.05 leave the router uniform).
    gamma_mi: float = 0.1
    #: Batch key holding the knowledge category K of each sample (one task per scenario). Used only by
    #: the training loss, never at inference; when absent, the mutual-information term is zero.
    knowledge_key: str = "task_index"
    #: What each MoE layer's router reads (docs/policy.md, "Routing designs"):
    #:
    #: * ``"token"``: each action token after attention (noisy action, time and observation
    #:   mixed), per token and per denoising step;
    #: * ``"scene"`` (the shipped checkpoint's): the scene encoding, the mean of the observation memory tokens
    #:   (``KDPDenoiser.encode_obs``, computed once per decision, shared by all layers; each layer has
    #:   its own router), so a sample is routed once per decision and its k experts serve all its
    #:   action tokens and denoising steps;
    #: * ``"token+scene"``: router logits = token logits + scene logits (a second bias-free router on
    #:   the scene encoding), per token and step;
    #: * ``"task"``: one token router per knowledge category (as Sparse Diffusion Policy's per-task
    #:   routers), chosen by the sample's task. Needs the task at inference (``batch["task"]``, the
    #:   strings of :attr:`task_names`), runs on the module path only (not in the C kernel).
    #:
    #: None (the default): ``"scene"`` with ``use_moe``, ``"token"`` (no router) without; saved so.
    router_input: str | None = None
    #: True: the routers read a stop-gradient copy of their input (token, scene encoding or both), so
    #: the routing terms (MI, balance) and the routing choice train the routers alone and do not
    #: reshape the token and scene features the denoiser shares with them. Training only: inference
    #: is unchanged, and checkpoints without the key load as False.
    router_detach: bool = False
    #: ``router_input="task"`` only: the ordered task strings; category j is ``task_names[j]``. A task
    #: string in the batch (``batch["task"]``, what LeRobot passes at inference and in training) maps
    #: to its position here; without task strings, ``batch[knowledge_key]`` (the dataset's
    #: ``task_index``) is taken as the position itself, so list the tasks in the dataset's
    #: ``task_index`` order. None: the driving scenarios' tasks, ``kdp_lerobot.spec.TASKS`` in
    #: ``spec.SCENARIOS`` order (saved in ``config.json``).
    task_names: list[str] | None = None

    # ----------------------------------------------------------------------------------------------
    # Noise scheduler (paper: DDPM, 100 steps, squared-cosine schedule, beta in [1e-4, 0.02]).
    # ----------------------------------------------------------------------------------------------
    #: "DDPM" or "DDIM" (DDIM with eta = ``ddim_eta``, by default 0: deterministic, as in LeRobot's
    #: diffusion policy).
    noise_scheduler_type: str = "DDPM"
    num_train_timesteps: int = 100
    #: diffusers beta schedule name. With "squaredcos_cap_v2" diffusers ignores beta_start/beta_end.
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    #: "epsilon" (predict the noise) or "sample" (predict the clean action sequence).
    prediction_type: str = "epsilon"
    #: Clip the predicted clean sample to +-clip_sample_range at every denoising step.
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    #: Denoising steps at inference. None: ``num_train_timesteps``.
    num_inference_steps: int | None = None
    #: The sampler's noise at inference: "fresh" draws new noise at every decision (LeRobot's
    #: diffusion policy); "episode" replays the first decision's draws for the whole episode (until
    #: ``reset()``), so with DDIM the policy is a fixed function of what it observed and cannot switch
    #: between go and wait only because the noise changed (docs/policy.md). Training is unaffected.
    sampler_noise: str = "fresh"
    #: Scale of the initial noise x_T that a DDIM decision starts from (its only randomness): 1.0
    #: samples the learned action distribution, 0.0 is one deterministic action per observation
    #: history, near the distribution's median. Needs DDIM when not 1.0 (DDPM draws at every step).
    sampler_temperature: float = 1.0
    #: DDIM's eta: the share of each step's noise that is drawn afresh, between the deterministic
    #: ODE path (0.0, LeRobot's DDIM) and an ancestral sampler (1.0, DDPM's variance on the same
    #: strided steps). Needs DDIM when not 0.
    ddim_eta: float = 0.0
    #: Temporal ensembling (ACT's, through LeRobot's ``ACTTemporalEnsembler``): every decision still
    #: samples a whole plan, and the executed action is the weighted mean of what the plans still
    #: running say for this step, weight exp(-coeff * i) with i = 0 the oldest plan (0: equal weights,
    #: ACT's default 0.01 leans on the older ones). A go-or-wait choice then needs several decisions
    #: in a row to flip. None: execute the newest plan's first action (the paper's). Needs
    #: n_action_steps=1.
    temporal_ensemble_coeff: float | None = None
    #: With temporal ensembling: the action dimension whose newest command replaces the ensemble's
    #: whenever it is lower. For the driving env, 1 (the accelerator a2, a brake below 0): the
    #: ensemble averages a new plan's brake with older plans made before the hazard was in view, so
    #: it would brake at full strength only several decisions later. None: the ensemble for every
    #: dimension (ACT's). Needs ``temporal_ensemble_coeff``.
    temporal_ensemble_brake_dim: int | None = None

    # ----------------------------------------------------------------------------------------------
    # Loss.
    # ----------------------------------------------------------------------------------------------
    #: Mask the denoising loss on copy-padded actions at episode ends (needs ``action_is_pad``).
    do_mask_loss_for_padding: bool = False
    #: Weight of an auxiliary go-or-wait loss (0: off, and no head). A linear head on the scene
    #: encoding (the mean of the observation tokens) predicts, where the recorded ego stands, whether
    #: its label starts it or holds it (binary cross-entropy on the batch key ``decision`` that
    #: ``kdp-train`` adds: 1 start, 0 hold, -1 no decision; lerobot-train's batches lack it). The
    #: denoising loss barely tells the two labels apart (about 0.3 apart in a2, two numbers of a
    #: 16-number plan); a classifier's loss does. The head shapes the observation tokens that every
    #: layer and a scene router read, and is unused at inference.
    decision_loss_weight: float = 0.0
    #: With ``decision_loss_weight``: the denoiser is told the decision. Training adds a learned
    #: "start" embedding to the observation tokens of the samples whose label starts a standing ego;
    #: inference adds it where the go-or-wait head's logit is >= 0. The head then learns "start"
    #: against every other frame (moving ones included), not only against the holds. Whether to go,
    #: which the sampler otherwise draws anew at each decision from a distribution that holds both,
    #: becomes the classifier's choice; the plan itself stays the diffusion model's.
    decision_conditioning: bool = False
    #: A start gate (:mod:`.gate`): a go-or-wait classifier with its own observation encoder, trained
    #: by ``kdp-gate`` on standing frames after the policy, which caps the accelerator of a standing
    #: ego at "no throttle" until the classifier has said "start" for ``start_gate_frames`` decisions
    #: in a row. The policy's samples barely tell a start from a hold at a yield line; a dedicated
    #: classifier on the same observation does (docs/results_journal.md, "A start gate"). Default off: no
    #: gate, and checkpoints without one load unchanged.
    start_gate: bool = False
    #: The gate's p(start) at or above which a decision counts as "start".
    start_gate_threshold: float = 0.5
    #: Consecutive "start" decisions of a standing ego before it may start (1: every one alone).
    start_gate_frames: int = 3
    #: With the gate: the accelerator (raw, in [0, 1]) executed at least once a start is permitted;
    #: None: the policy's own (the gate only vetoes).
    start_gate_start: float | None = None
    #: With the gate: cap the accelerator until a start is permitted. False (needs
    #: ``start_gate_start``): never cap, only start a standing ego the gate has said "start" for.
    start_gate_veto: bool = True
    #: Indices of ``observation.state`` the gate does not read, beyond ``masked_state_indices``
    #: (set to 0 after normalization, in kdp-gate's training and at inference). ``[8, 10, 12]`` hides
    #: the ego's last three accelerator commands: on expert frames a braking history predicts a hold
    #: almost perfectly, so a gate that reads it says "hold" to a policy that froze itself.
    start_gate_masked_state_indices: list[int] = field(default_factory=list)
    #: A brake gate (:mod:`.gate`), the start gate's counterpart for a moving ego: a classifier of
    #: "would the teacher brake hard here?" with its own observation encoder, trained by
    #: ``kdp-gate --gate brake`` on the moving frames of a dataset. Where the ego moves and
    #: p(brake) >= ``brake_gate_threshold`` has held for ``brake_gate_frames`` decisions in a row, the
    #: executed accelerator is capped at ``brake_gate_brake``. The shipped policy never brakes hard on
    #: the move where its teacher would, while its encoding separates those frames (docs/results.md,
    #: "Would the teacher brake?"). Default off: no gate, and older checkpoints load unchanged.
    brake_gate: bool = False
    #: The brake gate's p(brake) at or above which a decision counts as "brake".
    brake_gate_threshold: float = 0.5
    #: Consecutive "brake" decisions of a moving ego before the cap applies.
    brake_gate_frames: int = 2
    #: The accelerator (raw, in [-1, 0)) the brake gate caps a moving ego's at.
    brake_gate_brake: float = -0.5
    #: Indices of ``observation.state`` the brake gate does not read, beyond ``masked_state_indices``
    #: (as ``start_gate_masked_state_indices``). ``[8, 10, 12]`` hides the ego's last three
    #: accelerator commands: in the teacher's data a hard brake follows hard brakes, so a gate that
    #: reads them keeps braking once its own cap has braked.
    brake_gate_masked_state_indices: list[int] = field(default_factory=list)

    # ----------------------------------------------------------------------------------------------
    # Training presets (used by lerobot-train unless --use_policy_training_preset=false). The batch
    # size (paper: 64) is lerobot-train's --batch_size.
    # ----------------------------------------------------------------------------------------------
    #: 3e-4, the shipped checkpoint's (LeRobot's diffusion policy uses 1e-4; docs/results.md).
    optimizer_lr: float = 3e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    #: Weight decay of weight matrices; biases, norms and positional embeddings get none.
    optimizer_weight_decay: float = 1e-3
    optimizer_grad_clip_norm: float = 10.0
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 500

    def __post_init__(self) -> None:
        super().__post_init__()
        self._resolve_preset()

        if self.n_emb <= 0 or self.n_head <= 0 or self.n_layer <= 0:
            raise ValueError(
                f"n_emb, n_head and n_layer must be positive. Got n_emb={self.n_emb}, "
                f"n_head={self.n_head}, n_layer={self.n_layer}."
            )
        if self.n_emb % self.n_head != 0:
            raise ValueError(f"n_emb ({self.n_emb}) must be divisible by n_head ({self.n_head}).")
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1. Got {self.n_obs_steps}.")
        if isinstance(self.obs_stride, bool) or not isinstance(self.obs_stride, int) or self.obs_stride < 1:
            raise ValueError(f"obs_stride must be an integer >= 1. Got {self.obs_stride!r}.")
        for name in ("masked_state_indices", "start_gate_masked_state_indices", "brake_gate_masked_state_indices"):
            masked = list(getattr(self, name))
            if any(not isinstance(i, int) or isinstance(i, bool) or i < 0 for i in masked) or len(set(masked)) != len(masked):
                raise ValueError(f"{name} must be distinct integers >= 0. Got {getattr(self, name)!r}.")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1. Got {self.horizon}.")
        if self.n_action_steps < 1:
            raise ValueError(f"n_action_steps must be >= 1. Got {self.n_action_steps}.")
        if self.horizon < self.n_action_steps:
            raise ValueError(
                f"horizon ({self.horizon}) must be >= n_action_steps ({self.n_action_steps})."
            )
        # The executed actions start at index n_obs_steps - 1 of the predicted sequence.
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be <= horizon - n_obs_steps + 1 "
                f"({self.horizon - self.n_obs_steps + 1}): executed actions start at the current "
                f"observation, index n_obs_steps - 1 of the predicted sequence."
            )
        if self.n_experts < 1:
            raise ValueError(f"n_experts must be >= 1. Got {self.n_experts}.")
        if not 1 <= self.top_k <= self.n_experts:
            raise ValueError(
                f"top_k ({self.top_k}) must be between 1 and n_experts ({self.n_experts})."
            )
        if self.shared_expert_hidden_dim is None:
            self.shared_expert_hidden_dim = 2 * self.n_emb if self.use_moe else 0
        if isinstance(self.shared_expert_hidden_dim, bool) or not isinstance(self.shared_expert_hidden_dim, int) \
                or self.shared_expert_hidden_dim < 0:
            raise ValueError(f"shared_expert_hidden_dim must be an integer >= 0. Got {self.shared_expert_hidden_dim!r}.")
        if self.shared_expert_hidden_dim and not self.use_moe:
            raise ValueError("shared_expert_hidden_dim > 0 needs use_moe=True (the dense FFN is shared already).")
        if self.expert_hidden_dim is None:
            self.expert_hidden_dim = self.n_emb if self.shared_expert_hidden_dim else 2 * self.n_emb
        if self.expert_hidden_dim <= 0:
            raise ValueError(f"expert_hidden_dim must be positive. Got {self.expert_hidden_dim}.")
        if self.ffn_activation not in _ACTIVATIONS:
            raise ValueError(
                f"ffn_activation must be one of {list(_ACTIVATIONS)}. Got {self.ffn_activation!r}."
            )
        if self.lidar_encoder is not None and self.lidar_encoder not in LIDAR_ENCODERS:
            raise ValueError(f"lidar_encoder must be one of {list(LIDAR_ENCODERS)} or None. Got {self.lidar_encoder!r}.")
        if not isinstance(self.lidar_motion, bool):
            raise ValueError(f"lidar_motion must be True or False. Got {self.lidar_motion!r}.")
        self._resolve_lidar_encoder()
        self.ring_channels = tuple(self.ring_channels)
        if len(self.ring_channels) != 2 or any(not isinstance(c, int) or c < 1 for c in self.ring_channels):
            raise ValueError(f"ring_channels must be two positive integers. Got {self.ring_channels!r}.")
        if self.lidar_motion and self.n_obs_steps < 2:
            raise ValueError(f"lidar_motion=True needs n_obs_steps >= 2 (a change between two scans). "
                             f"Got {self.n_obs_steps}.")
        if self.router_input is None:
            self.router_input = "scene" if self.use_moe else "token"
        if self.router_input not in ROUTER_INPUTS:
            raise ValueError(
                f"router_input must be one of {list(ROUTER_INPUTS)}. Got {self.router_input!r}."
            )
        if self.router_detach and not self.use_moe:
            raise ValueError("router_detach=True needs use_moe=True (a dense FFN has no router).")
        if self.router_input != "token" and not self.use_moe:
            raise ValueError(
                f"router_input={self.router_input!r} needs use_moe=True (a dense FFN has no router)."
            )
        if self.router_input == "task":
            if self.task_names is None:
                from kdp_lerobot import spec

                self.task_names = [spec.TASKS[s] for s in spec.SCENARIOS]
            self.task_names = list(self.task_names)
            if not self.task_names or len(set(self.task_names)) != len(self.task_names):
                raise ValueError(
                    f"router_input='task' needs task_names: a non-empty list of distinct task strings. "
                    f"Got {self.task_names!r}."
                )
        elif self.task_names is not None:
            raise ValueError(
                f"task_names is only used with router_input='task' (got router_input={self.router_input!r})."
            )
        for name in ("p_drop_attn", "p_drop_emb"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} must be in [0, 1). Got {value}.")
        for name in ("lambda_balance", "gamma_mi"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0. Got {getattr(self, name)}.")
        if self.noise_scheduler_type not in ("DDPM", "DDIM"):
            raise ValueError(
                f"noise_scheduler_type must be one of ['DDPM', 'DDIM']. Got {self.noise_scheduler_type!r}."
            )
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(
                f"prediction_type must be one of ['epsilon', 'sample']. Got {self.prediction_type!r}."
            )
        if self.num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be >= 1. Got {self.num_train_timesteps}.")
        if self.num_inference_steps is not None and not (
            1 <= self.num_inference_steps <= self.num_train_timesteps
        ):
            raise ValueError(
                f"num_inference_steps must be None or between 1 and num_train_timesteps "
                f"({self.num_train_timesteps}). Got {self.num_inference_steps}."
            )
        if self.sampler_noise not in SAMPLER_NOISE:
            raise ValueError(f"sampler_noise must be one of {list(SAMPLER_NOISE)}. Got {self.sampler_noise!r}.")
        if not self.sampler_temperature >= 0:
            raise ValueError(f"sampler_temperature must be >= 0. Got {self.sampler_temperature}.")
        if self.sampler_temperature != 1.0 and self.noise_scheduler_type != "DDIM":
            raise ValueError(
                f"sampler_temperature={self.sampler_temperature} scales DDIM's initial noise; "
                f"{self.noise_scheduler_type} draws noise at every step: use noise_scheduler_type=DDIM"
            )
        if not 0.0 <= self.ddim_eta <= 1.0:
            raise ValueError(f"ddim_eta must be between 0 and 1. Got {self.ddim_eta}.")
        if self.ddim_eta != 0.0 and self.noise_scheduler_type != "DDIM":
            raise ValueError(
                f"ddim_eta={self.ddim_eta} is DDIM's noise share; {self.noise_scheduler_type} has none: "
                "use noise_scheduler_type=DDIM"
            )
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                f"temporal_ensemble_coeff={self.temporal_ensemble_coeff} averages plans made at every step; "
                f"it needs n_action_steps=1. Got {self.n_action_steps}."
            )
        if self.temporal_ensemble_brake_dim is not None:
            if self.temporal_ensemble_coeff is None:
                raise ValueError(
                    f"temporal_ensemble_brake_dim={self.temporal_ensemble_brake_dim} acts on the ensemble of "
                    "temporal ensembling; set temporal_ensemble_coeff too"
                )
            if self.temporal_ensemble_brake_dim < 0:
                raise ValueError(f"temporal_ensemble_brake_dim must be >= 0. Got {self.temporal_ensemble_brake_dim}.")
        if not (self.decision_loss_weight >= 0 and math.isfinite(self.decision_loss_weight)):
            raise ValueError(f"decision_loss_weight must be a finite weight >= 0 (0 = off). Got {self.decision_loss_weight}.")
        if self.decision_conditioning and self.decision_loss_weight == 0:
            raise ValueError("decision_conditioning needs decision_loss_weight > 0 (the head whose decision it reads)")
        if not 0.0 < self.start_gate_threshold < 1.0:
            raise ValueError(f"start_gate_threshold must be a probability in (0, 1). Got {self.start_gate_threshold}.")
        if self.start_gate_frames < 1:
            raise ValueError(f"start_gate_frames must be >= 1. Got {self.start_gate_frames}.")
        if self.start_gate_start is not None and not 0.0 < self.start_gate_start <= 1.0:
            raise ValueError(f"start_gate_start must be an accelerator in (0, 1] or None. Got {self.start_gate_start}.")
        if not self.start_gate_veto and self.start_gate_start is None:
            raise ValueError("start_gate_veto=False needs start_gate_start (a gate that neither caps nor starts does nothing)")
        if not 0.0 < self.brake_gate_threshold < 1.0:
            raise ValueError(f"brake_gate_threshold must be a probability in (0, 1). Got {self.brake_gate_threshold}.")
        if self.brake_gate_frames < 1:
            raise ValueError(f"brake_gate_frames must be >= 1. Got {self.brake_gate_frames}.")
        if not -1.0 <= self.brake_gate_brake < 0.0:
            raise ValueError(f"brake_gate_brake must be a brake in [-1, 0). Got {self.brake_gate_brake}.")
        if self.clip_sample and self.clip_sample_range <= 0:
            raise ValueError(f"clip_sample_range must be > 0. Got {self.clip_sample_range}.")
        if self.drop_n_last_frames < 0:
            raise ValueError(f"drop_n_last_frames must be >= 0. Got {self.drop_n_last_frames}.")

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs) -> KDPConfig:
        """LeRobot's loading, read as the file meant when written (:func:`upgrade_saved_config`).
        ``PreTrainedConfig.from_pretrained`` (what ``lerobot-eval`` calls) parses without it;
        :meth:`KDPPolicy.from_pretrained` then upgrades that config in place."""
        config = super().from_pretrained(pretrained_name_or_path, **kwargs)
        saved = saved_config_dict(pretrained_name_or_path, kwargs)
        if saved is not None and isinstance(config, KDPConfig):
            upgrade_saved_config(config, saved)
        return config

    def _resolve_preset(self) -> None:
        """Fill n_emb/n_head/n_layer from ``preset``; refuse values that contradict it."""
        sizes = {"n_emb": self.n_emb, "n_head": self.n_head, "n_layer": self.n_layer}
        if self.preset == CUSTOM_PRESET:
            missing = [name for name, value in sizes.items() if value is None]
            if missing:
                raise ValueError(
                    f"preset='custom' needs n_emb, n_head and n_layer; missing: {', '.join(missing)}."
                )
            return
        if self.preset not in PRESETS:
            raise ValueError(
                f"preset must be one of {[*PRESETS, CUSTOM_PRESET]}. Got {self.preset!r}."
            )
        for (name, value), preset_value in zip(sizes.items(), PRESETS[self.preset], strict=True):
            if value is None:
                setattr(self, name, preset_value)
            elif value != preset_value:
                raise ValueError(
                    f"{name}={value} conflicts with preset {self.preset!r} ({name}={preset_value}). "
                    f"Leave {name} unset, or use preset='custom' to choose the sizes yourself."
                )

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

    def _resolve_lidar_encoder(self) -> None:
        """``lidar_encoder=None``: "ring" for a LiDAR of 4k rays, else "linear" (once features are known).
        ``lidar_motion`` is refused as soon as the encoder is known not to be the ring."""
        if self.lidar_encoder is None and self.input_features:
            lidar = self.env_state_feature
            ring = lidar is not None and len(lidar.shape) == 1 and lidar.shape[0] % 4 == 0
            self.lidar_encoder = "ring" if ring else "linear"
        if self.lidar_motion and self.lidar_encoder not in (None, "ring"):
            raise ValueError(f"lidar_motion=True needs lidar_encoder='ring' (the motion is a second channel of its "
                             f"convolutions); got {self.lidar_encoder!r}, set or resolved from the features ('ring' "
                             f"needs a LiDAR whose ray count is divisible by 4).")

    def validate_features(self) -> None:
        validate_low_dim_features(self, "KDP")
        self._resolve_lidar_encoder()
        brake_dim = self.temporal_ensemble_brake_dim
        if brake_dim is not None and self.action_feature is not None and brake_dim >= self.action_feature.shape[0]:
            raise ValueError(f"temporal_ensemble_brake_dim={brake_dim} is outside the action "
                             f"({self.action_feature.shape[0]} values).")
        for name in ("masked_state_indices", "start_gate_masked_state_indices", "brake_gate_masked_state_indices"):
            indices = getattr(self, name)
            if not indices:
                continue
            state = self.robot_state_feature
            if state is None:
                raise ValueError(f"{name} needs an 'observation.state' input feature.")
            outside = [i for i in indices if i >= state.shape[0]]
            if outside:
                raise ValueError(f"{name} {outside} are outside observation.state ({state.shape[0]} values).")
        if self.lidar_encoder == "ring":
            lidar = self.env_state_feature
            if lidar is None:
                raise ValueError("lidar_encoder='ring' needs an 'observation.environment_state' input (the LiDAR).")
            if lidar.shape[0] % 4:
                raise ValueError(f"lidar_encoder='ring' needs a ray count divisible by 4 (two stride-2 "
                                 f"convolutions); observation.environment_state has {lidar.shape[0]}.")

    @property
    def lidar_rings(self) -> int:
        """How many rings ``observation.environment_state`` holds: 2 for the driving env's Doppler
        LiDAR (its option ``lidar_doppler``: the ranges, then each ray's radial speed, ``spec.
        env_state_dim(True)`` values), else 1. The ring encoder reads them as input channels at the
        same bearings; the linear encoder sees one vector either way."""
        from kdp_lerobot import spec

        lidar = self.env_state_feature
        return 2 if lidar is not None and tuple(lidar.shape) == (spec.env_state_dim(True),) else 1

    @property
    def observation_features(self) -> dict:
        """The observation features the denoiser consumes, in concatenation order (state, then env)."""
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
    def n_categories(self) -> int:
        """Knowledge categories of the task design (``len(task_names)``; 0 for the other designs)."""
        return len(self.task_names) if self.router_input == "task" else 0

    def category_indices(self, batch: dict, batch_size: int, device=None):
        """The knowledge category [B] (long) of each sample for the ``task`` design: ``batch["task"]``
        (a string or a list of strings) mapped through :attr:`task_names`, else
        ``batch[knowledge_key]`` (indices into :attr:`task_names`). None for the other designs.
        Raises ValueError when the task is missing or unknown."""
        import torch

        if self.router_input != "task":
            return None
        tasks = batch.get("task")
        if tasks is not None:
            tasks = [tasks] if isinstance(tasks, str) else list(tasks)
            if len(tasks) == 1 and batch_size > 1:
                tasks = tasks * batch_size
            if len(tasks) != batch_size:
                raise ValueError(f"batch['task'] has {len(tasks)} task strings for {batch_size} samples.")
            unknown = sorted({t for t in tasks if t not in self.task_names})
            if unknown:
                raise ValueError(
                    f"router_input='task': unknown task {unknown[0]!r}; this policy knows the tasks "
                    f"{self.task_names} (config.task_names)."
                )
            return torch.tensor([self.task_names.index(t) for t in tasks], dtype=torch.long, device=device)
        index = batch.get(self.knowledge_key)
        if index is None:
            raise ValueError(
                "router_input='task' routes by the sample's task, which the batch lacks: pass "
                f"batch['task'] (one of {self.task_names}) or batch[{self.knowledge_key!r}] "
                "(LeRobot passes the env's task string as batch['task'] at inference)."
            )
        index = torch.as_tensor(index, device=device).reshape(-1).long()
        if index.numel() == 1 and batch_size > 1:
            index = index.expand(batch_size)
        if index.numel() != batch_size:
            raise ValueError(f"batch[{self.knowledge_key!r}] has {index.numel()} entries for {batch_size} samples.")
        if bool(((index < 0) | (index >= len(self.task_names))).any()):
            raise ValueError(
                f"router_input='task': {self.knowledge_key} {index.tolist()} outside the "
                f"{len(self.task_names)} categories of config.task_names."
            )
        return index

    @property
    def observation_dim(self) -> int:
        return sum(ft.shape[0] for ft in self.observation_features.values())

    @property
    def observation_delta_indices(self) -> list:
        return [i * self.obs_stride for i in range(1 - self.n_obs_steps, 1)]

    @property
    def observation_window(self) -> int:
        """Frames of observation history the policy keeps at inference (its queue length)."""
        return (self.n_obs_steps - 1) * self.obs_stride + 1

    @property
    def action_delta_indices(self) -> list:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None


def driving_features(lidar_doppler: bool = False) -> dict:
    """``input_features``/``output_features`` of the kdp_lerobot driving envs, for building a
    config without a dataset: ``KDPConfig(**driving_features())``; ``lidar_doppler``: those of the
    env option of that name (480 LiDAR values)."""
    from lerobot.configs import FeatureType, PolicyFeature

    from kdp_lerobot import spec

    return {
        "input_features": {
            "observation.state": PolicyFeature(FeatureType.STATE, (spec.STATE_DIM,)),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, (spec.env_state_dim(lidar_doppler),)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (len(spec.ACTION_NAMES),))},
    }


def validate_low_dim_features(config: PreTrainedConfig, policy: str) -> None:
    """The feature checks KDP and IBC share: a 1-D action, at least one of the two low-dimensional
    observations, each 1-D, and no images. ``policy`` names the policy in the errors; ``config``
    needs an ``observation_features`` property (the features it concatenates)."""
    if config.action_feature is None:
        raise ValueError(f"{policy} needs an 'action' output feature.")
    if len(config.action_feature.shape) != 1:
        raise ValueError(f"{policy} needs a 1-D action feature. Got shape {tuple(config.action_feature.shape)}.")
    if config.robot_state_feature is None and config.env_state_feature is None:
        raise ValueError(
            f"{policy} needs at least one of 'observation.state' and 'observation.environment_state' "
            "among the input features."
        )
    if config.image_features:
        raise ValueError(f"{policy} does not support image inputs. Got {sorted(config.image_features)}.")
    for key, ft in config.observation_features.items():
        if len(ft.shape) != 1:
            raise ValueError(f"{policy} needs 1-D observation features. Got {key} with shape {tuple(ft.shape)}.")
