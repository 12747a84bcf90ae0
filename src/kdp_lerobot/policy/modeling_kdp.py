"""Knowledge-Driven Diffusion Policy (KDP) as a LeRobot policy.

A diffusion policy over action sequences whose Transformer denoiser routes each token through a
sparse Mixture of Experts (:mod:`.denoiser`, :mod:`.moe`). Training minimizes
``L = L_denoise + lambda_balance * L_balance - gamma_mi * I(K, E)``, where K is the knowledge
category of a sample (its scenario's ``task_index``). Inference goes through one backend interface
(:mod:`.backends`: the C kernel on CPU, else the module itself) and can record expert activations
(:meth:`KDPPolicy.capture_routing`).
"""

# No `from __future__ import annotations`: LeRobot reads `KDPPolicy.__init__`'s `config` annotation
# at runtime (issubclass check in its generic policy tests), so it must be the class, not a string.
import logging
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F  # noqa: N812
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from kdp_lerobot.spec import DECISION_KEY

from .capture import RoutingRecorder
from .configuration_kdp import KDPConfig, saved_config_dict, upgrade_saved_config
from .backends import Inference
from .denoiser import KDPDenoiser
from .gate import make_start_gate
from .moe import (
    RouterOutput,
    SparseMoE,
    balance_loss,
    mutual_information,
    selection_entropy,
    selection_fractions,
)
from .sampling import EpisodeNoise, Generators, StepCoefficients, randn, schedule_coefficients

logger = logging.getLogger(__name__)


def make_noise_scheduler(config: KDPConfig) -> DDPMScheduler | DDIMScheduler:
    cls = {"DDPM": DDPMScheduler, "DDIM": DDIMScheduler}[config.noise_scheduler_type]
    return cls(
        num_train_timesteps=config.num_train_timesteps,
        beta_start=config.beta_start,
        beta_end=config.beta_end,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        clip_sample_range=config.clip_sample_range,
        prediction_type=config.prediction_type,
    )


class KDPModel(nn.Module):
    """Denoiser + noise schedule: the training loss and action generation."""

    def __init__(self, config: KDPConfig):
        super().__init__()
        self.config = config
        self.obs_keys = list(config.observation_features)
        self.action_dim = config.action_feature.shape[0]
        self.denoiser = KDPDenoiser(config, config.observation_dim, self.action_dim)
        # start_gate: the go-or-wait classifier of a standing ego (trained afterwards by kdp-gate)
        self.gate = make_start_gate(config) if config.start_gate else None
        # brake_gate: would the teacher brake a moving ego hard? (trained afterwards by kdp-gate --gate brake)
        self.brake_gate = make_start_gate(config, "brake") if config.brake_gate else None
        self.noise_scheduler = make_noise_scheduler(config)
        self.num_inference_steps = config.num_inference_steps or config.num_train_timesteps
        # Not a submodule: the inference backends over the denoiser's own parameters.
        self.inference = Inference(self.denoiser)
        self._coefficients: dict[tuple[int, float], StepCoefficients] = {}  # (steps, eta) -> table

    def coefficients(self) -> StepCoefficients:
        key = (self.num_inference_steps, self.config.ddim_eta)
        if key not in self._coefficients:
            self._coefficients[key] = schedule_coefficients(self.noise_scheduler, *key)
        return self._coefficients[key]

    def build_obs(self, batch: dict[str, Tensor]) -> Tensor:
        """Concatenate the observation features: [B, n_obs, obs_dim], with the state features of
        ``masked_state_indices`` set to 0 (the one place both training and inference read)."""
        parts = [batch[k] for k in self.obs_keys]
        masked = self.config.masked_state_indices
        if masked:
            j = self.obs_keys.index(OBS_STATE)
            parts[j] = parts[j].clone()
            parts[j][..., list(masked)] = 0.0
        return torch.cat(parts, dim=-1)

    # ---------------------------------------------------------------------------------------------
    # Training.
    # ---------------------------------------------------------------------------------------------
    def compute_loss(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        cfg = self.config
        obs = self.build_obs(batch)
        actions = batch[ACTION]
        if obs.shape[1] != cfg.n_obs_steps or actions.shape[1] != cfg.horizon:
            raise ValueError(
                f"Expected {cfg.n_obs_steps} observation steps and {cfg.horizon} actions per sample, got "
                f"observations {tuple(obs.shape)} and actions {tuple(actions.shape)}. Were the dataset's "
                "delta_timestamps built from this config?"
            )
        eps = torch.randn(actions.shape, device=actions.device, dtype=actions.dtype)
        timesteps = torch.randint(
            0, cfg.num_train_timesteps, (actions.shape[0],), device=actions.device, dtype=torch.long
        )
        noisy = self.noise_scheduler.add_noise(actions, eps, timesteps)
        category = cfg.category_indices(batch, actions.shape[0], actions.device)  # "task" design only
        time_tokens = self.denoiser.encode_time(timesteps)  # the order of KDPDenoiser.forward
        obs_tokens = self.denoiser.encode_obs(obs)
        decision = None
        if self.denoiser.decision_head is not None:
            label = self.decision_labels(batch, obs_tokens)
            decision = self.decision_loss(label, obs_tokens)
            # decision_conditioning: the denoiser is told the teacher's decision (the head's at inference)
            obs_tokens_in = self.denoiser.condition(obs_tokens, label == 1)
        else:
            obs_tokens_in = obs_tokens
        pred, routing = self.denoiser.denoise(noisy, time_tokens, obs_tokens_in, category)
        target = eps if cfg.prediction_type == "epsilon" else actions

        err = F.mse_loss(pred, target, reduction="none")
        if cfg.do_mask_loss_for_padding:
            if "action_is_pad" not in batch:
                raise ValueError("do_mask_loss_for_padding=True needs 'action_is_pad' in the batch.")
            mask = (~batch["action_is_pad"]).unsqueeze(-1).to(err.dtype)
            per_sample = (err * mask).sum(dim=(1, 2)) / (mask.sum(dim=(1, 2)) * err.shape[-1]).clamp_min(1)
        else:
            per_sample = err.mean(dim=(1, 2))
        denoise = per_sample.mean()
        metrics = {"denoise_loss": denoise.item()}

        aux = denoise.new_zeros(())
        if routing:
            terms = routing_terms(routing, batch.get(cfg.knowledge_key))
            aux = cfg.lambda_balance * terms["balance_loss"] - cfg.gamma_mi * terms["mi"]
            metrics.update(routing_metrics(terms, routing))
        if decision is not None:
            aux = aux + cfg.decision_loss_weight * decision
            metrics["decision_loss"] = decision.item()
        loss = per_sample + aux if reduction == "none" else denoise + aux
        return loss, metrics

    def decision_labels(self, batch: dict[str, Tensor], obs_tokens: Tensor) -> Tensor:
        """The go-or-wait labels [B] of the batch (1 start, 0 hold, -1 none), from kdp-train."""
        if DECISION_KEY not in batch:
            raise ValueError(
                f"decision_loss_weight={self.config.decision_loss_weight} needs the go-or-wait labels of the batch "
                f"key {DECISION_KEY!r}, which kdp-train adds; lerobot-train's batches lack it (set "
                "decision_loss_weight=0 there)"
            )
        return batch[DECISION_KEY].reshape(-1).to(obs_tokens.dtype)

    def decision_loss(self, label: Tensor, obs_tokens: Tensor) -> Tensor:
        """Binary cross-entropy of the go-or-wait head: over the samples with a label (0 without any),
        or with ``decision_conditioning`` over every sample, "start" against everything else."""
        logit = self.denoiser.decision_logit(obs_tokens)
        target = (label == 1).to(logit.dtype)
        bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
        if self.config.decision_conditioning:
            return bce.mean()
        known = (label >= 0).to(logit.dtype)
        return (bce * known).sum() / known.sum().clamp_min(1)

    # ---------------------------------------------------------------------------------------------
    # Inference.
    # ---------------------------------------------------------------------------------------------
    def sample_actions(
        self,
        obs: Tensor,
        noise: Tensor | None = None,
        generator: Generators = None,
        recorder: RoutingRecorder | None = None,
        category: Tensor | None = None,
    ) -> Tensor:
        """Full denoised action sequences [B, horizon, A] for normalized obs [B, n_obs, obs_dim]
        (``category`` [B]: the knowledge categories, needed by ``router_input="task"`` only).
        ``generator``: one for the batch, or one per sample (then a sample's actions do not depend
        on the other samples of the call). Drawn noise is scaled by ``sampler_temperature`` (after
        the draw, so every temperature consumes the generators alike); given ``noise`` is used as is."""
        coef = self.coefficients()
        b = obs.shape[0]
        if noise is None:
            noise = randn((b, self.config.horizon, self.action_dim), generator, obs.device, obs.dtype)
            if self.config.sampler_temperature != 1.0:
                noise = noise.mul_(self.config.sampler_temperature)
        with torch.inference_mode():
            decision = self.inference.prepare(obs, coef, capture=recorder is not None, category=category)
            out = decision.sample(coef, noise, generator)
        if recorder is not None:
            sums = decision.routing_sums
            recorder.add(list(sums[0]), list(sums[1]), b, self.config.horizon * coef.num_steps)
        return out.clone()  # a normal tensor again (outside inference mode)

    def sample_actions_reference(
        self, obs: Tensor, noise: Tensor, generator: Generators = None, category: Tensor | None = None
    ) -> Tensor:
        """The plain path: training-path denoiser in eval mode + diffusers' ``scheduler.step``.

        Slow; the tests use it to check :meth:`sample_actions`.
        """
        was_training = self.denoiser.training
        self.denoiser.eval()
        try:
            self.noise_scheduler.set_timesteps(self.num_inference_steps)
            extra = {"eta": self.config.ddim_eta} if isinstance(self.noise_scheduler, DDIMScheduler) else {}
            gen = generator if generator is None or isinstance(generator, torch.Generator) else list(generator)
            sample = noise
            with torch.no_grad():
                for t in self.noise_scheduler.timesteps:
                    ts = torch.full((obs.shape[0],), int(t), dtype=torch.long, device=obs.device)
                    pred, _ = self.denoiser(sample, ts, obs, category)
                    sample = self.noise_scheduler.step(pred, t, sample, generator=gen, **extra).prev_sample
        finally:
            self.denoiser.train(was_training)
        return sample

    def generate_actions(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, recorder: RoutingRecorder | None = None,
        generator: Generators = None, n_actions: int | None = None,
    ) -> Tensor:
        """Executable actions [B, n_actions, A] from the current observation on (default
        ``n_action_steps``; at most :attr:`plan_length`). The ``task`` design reads the samples'
        categories from ``batch["task"]`` (or ``batch[knowledge_key]``)."""
        obs = self.build_obs(batch)
        category = self.config.category_indices(batch, obs.shape[0], obs.device)
        actions = self.sample_actions(obs, noise=noise, generator=generator, recorder=recorder, category=category)
        start = self.config.n_obs_steps - 1
        return actions[:, start : start + (n_actions or self.config.n_action_steps)]

    @property
    def plan_length(self) -> int:
        """Actions a sampled sequence holds from the current observation on."""
        return self.config.horizon - self.config.n_obs_steps + 1


def routing_terms(routing: list[RouterOutput], knowledge: Tensor | None) -> dict[str, Tensor]:
    """Balance loss, I(K, E) and selection entropy, each averaged over the MoE layers."""
    n = len(routing)
    return {
        "balance_loss": sum(balance_loss(r) for r in routing) / n,
        "mi": sum(mutual_information(r, knowledge) for r in routing) / n,
        "selection_entropy": sum(selection_entropy(r) for r in routing) / n,
    }


def routing_metrics(terms: dict[str, Tensor], routing: list[RouterOutput]) -> dict[str, float]:
    """Loggable floats: the routing terms and per-expert selection fractions (mean over layers)."""
    n_experts = routing[0].probs.shape[-1]
    frac = torch.stack([selection_fractions(r.topk_idx, n_experts) for r in routing]).mean(dim=0)
    metrics = {k: float(v.detach()) for k, v in terms.items()}
    metrics.update({f"expert_frac_{i}": float(f) for i, f in enumerate(frac)})
    metrics["expert_frac_max"] = float(frac.max())
    metrics["expert_frac_min"] = float(frac.min())
    return metrics


class KDPPolicy(PreTrainedPolicy):
    """Knowledge-Driven Diffusion Policy: a Transformer diffusion policy with MoE knowledge routing."""

    config_class = KDPConfig
    name = "kdp"

    def __init__(self, config: KDPConfig, **kwargs):
        """``dataset_stats``/``dataset_meta`` may be passed by LeRobot's factory; normalization lives
        in the processors (:mod:`.processor_kdp`), so they are not needed here."""
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = KDPModel(config)
        self._recorder: RoutingRecorder | None = None
        self._queues: dict[str, deque] = {}
        self._episode_noise = EpisodeNoise()
        self._ensembler = None
        self._gate_run: Tensor | None = None  # start_gate: consecutive "start" decisions per env
        self._brake_run: Tensor | None = None  # brake_gate: consecutive "brake" decisions per env
        if config.temporal_ensemble_coeff is not None:
            from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

            self._ensembler = ACTTemporalEnsembler(config.temporal_ensemble_coeff, self.model.plan_length)
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """LeRobot's loading, with the saved ``config.json`` read as what it meant when it was written
        (:func:`~.configuration_kdp.upgrade_saved_config`): a checkpoint saved before a field existed
        loads as the model it was, e.g. ``checkpoints/kdp_small_v2`` keeps its token routing and
        linear LiDAR map. ``config`` (what ``lerobot-eval`` passes) is upgraded in place."""
        from lerobot.configs.policies import PreTrainedConfig

        saved = saved_config_dict(pretrained_name_or_path, kwargs)
        if config is None:
            config = PreTrainedConfig.from_pretrained(
                pretrained_name_or_path, **{k: v for k, v in kwargs.items() if k != "strict"})
        if saved is not None and isinstance(config, KDPConfig):
            upgraded = upgrade_saved_config(config, saved)
            if upgraded:
                logger.info("%s was saved before %s existed: loaded with %s", pretrained_name_or_path,
                             ", ".join(upgraded), {k: getattr(config, k) for k in upgraded})
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    # ---------------------------------------------------------------------------------------------
    def get_optim_params(self) -> list[dict]:
        """Two groups, as diffusion_policy's Transformer: weight matrices decay; biases, norms and
        position embeddings do not."""
        decay, no_decay = [], []
        for module in self.model.modules():
            for name, param in module.named_parameters(recurse=False):
                is_matrix = (isinstance(module, (nn.Linear, nn.Conv1d)) and name == "weight") or (
                    isinstance(module, SparseMoE) and name in ("w1", "w2", "task_router")
                )
                (decay if is_matrix else no_decay).append(param)
        return [{"params": decay}, {"params": no_decay, "weight_decay": 0.0}]

    def reset(self) -> None:
        """Clear the observation and action queues; call on ``env.reset()``."""
        self._queues = {key: deque(maxlen=self.config.observation_window) for key in self.model.obs_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)
        self._episode_noise.clear()  # sampler_noise="episode": the next episode draws its own
        self._gate_run = self._brake_run = None
        if self._ensembler is not None:
            self._ensembler.reset()

    # ---------------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Training loss and loggable scalars: denoise_loss, balance_loss, mi, selection_entropy,
        expert_frac_{i}/max/min (MoE only). ``reduction="none"`` gives per-sample losses (the batch-
        level routing terms are added to each)."""
        return self.model.compute_loss(batch, reduction=reduction)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                             generator: Generators = None, n_actions: int | None = None, **kwargs) -> Tensor:
        """Actions [B, n_actions, A] (normalized; default ``n_action_steps``). Uses the observation
        queues when ``select_action`` filled them, else the batch itself ([B, n_obs, dim] or [B, dim]).
        ``generator``: the sampler's randomness, one for the batch or one per sample."""
        if any(len(self._queues[k]) > 0 for k in self.model.obs_keys):
            obs_batch = self._history()
        else:
            obs_batch = {}
            for k in self.model.obs_keys:
                v = batch[k]
                obs_batch[k] = v.unsqueeze(1).expand(-1, self.config.n_obs_steps, -1) if v.ndim == 2 else v
        obs_batch.update(self._task_keys(batch))
        return self.model.generate_actions(obs_batch, noise=noise, recorder=self._recorder, generator=generator,
                                           n_actions=n_actions)

    def _history(self) -> dict[str, Tensor]:
        """The queued observation history [B, n_obs, dim] per key: every obs_stride-th frame, ending
        at the current one (the dataset's observation_delta_indices)."""
        stride = self.config.obs_stride
        return {k: torch.stack(list(self._queues[k])[::stride], dim=1) for k in self.model.obs_keys}

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                      generator: Generators = None, **kwargs) -> Tensor:
        """One action [B, A] per observation of the batch; re-plans every ``n_action_steps`` calls.

        The first observation of an episode fills the whole history (LeRobot's ``populate_queues``).
        ``router_input="task"`` also needs ``batch["task"]`` (LeRobot passes the env's task string).
        With ``sampler_noise="episode"`` every decision until ``reset()`` replays the draws that
        ``generator`` (or torch's global generator) gave the first one. With
        ``temporal_ensemble_coeff`` every call samples a whole plan and returns the ensembled action
        (with ``temporal_ensemble_brake_dim``, that dimension the lower of the ensemble's and the newest
        plan's). With ``start_gate``, the start gate then sets the accelerator of a standing ego,
        with ``brake_gate`` the brake gate that of a moving one (:mod:`.gate`).
        """
        task = self._task_keys(batch)
        batch = {k: batch[k] for k in self.model.obs_keys}
        self._queues = populate_queues(self._queues, batch)
        action = self._policy_action({**batch, **task}, noise, generator)
        gate, brake_gate = self.model.gate, self.model.brake_gate
        if gate is None and brake_gate is None:
            return action
        state_now = self._queues[OBS_STATE][-1]  # the current frame ends the history
        built: list[Tensor] = []

        def history() -> Tensor:  # built once per decision, only if a gate reads it
            if not built:
                built.append(self.model.build_obs(self._history()))
            return built[0]

        if gate is not None:
            action, self._gate_run = gate.apply(history, state_now, action, self._gate_run)
        if brake_gate is not None:
            action, self._brake_run = brake_gate.apply(history, state_now, action, self._brake_run)
        return action

    def _policy_action(self, batch: dict[str, Tensor], noise: Tensor | None, generator: Generators) -> Tensor:
        """The diffusion policy's own action once the observation queues hold the current frame
        (:meth:`select_action` before the start gate)."""
        if len(self._queues[ACTION]) == 0:
            if self.config.sampler_noise == "episode":
                generator = self._episode_noise.generators(generator, next(iter(batch.values())).device)
            if self._ensembler is not None:
                plan = self.predict_action_chunk(batch, noise=noise, generator=generator,
                                                 n_actions=self.model.plan_length)
                action = self._ensembler.update(plan)
                brake_dim = self.config.temporal_ensemble_brake_dim
                if brake_dim is not None:  # a brake the newest plan asks for is executed at once
                    action = action.clone()  # a view of the ensembler's buffer
                    action[:, brake_dim] = torch.minimum(action[:, brake_dim], plan[:, 0, brake_dim])
                return action
            actions = self.predict_action_chunk(batch, noise=noise, generator=generator)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()

    def _task_keys(self, batch: dict) -> dict:
        """What the ``task`` design routes by (``task``, ``knowledge_key``), when the batch has it."""
        return {k: batch[k] for k in ("task", self.config.knowledge_key) if k in batch}

    # ---------------------------------------------------------------------------------------------
    @contextmanager
    def capture_routing(self) -> Iterator[RoutingRecorder]:
        """Record per-decision, per-layer expert weights while the block runs (see :mod:`.capture`)."""
        if not self.config.use_moe:
            raise ValueError("capture_routing needs a MoE policy (use_moe=True).")
        recorder = RoutingRecorder(self.config.n_layer, self.config.n_experts, self.config.top_k)
        previous, self._recorder = self._recorder, recorder
        try:
            yield recorder
        finally:
            self._recorder = previous


def parameter_counts(config: KDPConfig) -> dict[str, int]:
    """Total parameters (TP) and activated parameters per token (AP) of the denoiser.

    AP = all parameters except the (n_experts - top_k) unused experts of every MoE layer (the
    router and everything outside the MoE are shared). Built on the meta device: no memory, no time.
    """
    with torch.device("meta"):
        net = KDPDenoiser(config, config.observation_dim, config.action_feature.shape[0])
    total = sum(p.numel() for p in net.parameters())
    inactive = sum(
        (m.n_experts - m.top_k) * m.expert_parameter_count() for m in net.modules() if isinstance(m, SparseMoE)
    )
    return {"total": total, "activated": total - inactive}
