"""The KDP noise-prediction network: a Transformer decoder over action tokens with MoE feed-forwards.

Layout follows diffusion_policy's ``TransformerForDiffusion`` (obs_as_cond, time_as_cond, no
condition Transformer layers):

* memory tokens: [diffusion time, obs step 1, ..., obs step n_obs]. The time token is the
  sinusoidal embedding of t; each observation step (state and LiDAR concatenated) is embedded by a
  linear map (or, with ``lidar_encoder="ring"``, the LiDAR by circular convolutions and the state by
  a linear map, summed); both get a learned position embedding and then go through a shared token-wise MLP
  (Linear -> Mish -> Linear). Because that MLP is token-wise, the time tokens and the observation
  tokens can be computed separately, which the inference path uses to encode an observation once per
  decision and all time tokens once per schedule.
* action tokens: linear embedding of the noisy actions plus a learned position embedding.
* ``n_layer`` pre-norm decoder layers: causal self-attention over action tokens -> cross-attention
  to the memory -> feed-forward (sparse MoE, or dense for Baseline-T). Residual branches use dropout.
* final LayerNorm and a linear head to the action dimension (the predicted noise or sample).

This module is the truth: training (autograd, dropout), GPU and large-batch inference, and the
fallback of the CPU fast path (:mod:`.backends`, :mod:`.native`), which tests compare with it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from einops import rearrange
from lerobot.policies.diffusion.modeling_diffusion import DiffusionSinusoidalPosEmb
from torch import Tensor, nn

from .configuration_kdp import KDPConfig
from .moe import DenseFFN, RouterOutput, SparseMoE


class SelfAttention(nn.Module):
    """Multi-head self-attention with one fused QKV projection and ``scaled_dot_product_attention``."""

    def __init__(self, dim: int, n_head: int, p_drop: float, causal: bool):
        super().__init__()
        self.n_head, self.head_dim, self.p_drop, self.causal = n_head, dim // n_head, p_drop, causal
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        q, k, v = rearrange(self.qkv(x), "b n (three h e) -> three b h n e", three=3, h=self.n_head)
        y = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.p_drop if self.training else 0.0, is_causal=self.causal
        )
        return self.out(rearrange(y, "b h n e -> b n (h e)"))


class CrossAttention(nn.Module):
    """Multi-head attention from the action tokens to the memory tokens (fused KV projection)."""

    def __init__(self, dim: int, n_head: int, p_drop: float):
        super().__init__()
        self.n_head, self.head_dim, self.p_drop = n_head, dim // n_head, p_drop
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, memory: Tensor) -> Tensor:
        q = rearrange(self.q(x), "b n (h e) -> b h n e", h=self.n_head)
        k, v = rearrange(self.kv(memory), "b m (two h e) -> two b h m e", two=2, h=self.n_head)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.p_drop if self.training else 0.0)
        return self.out(rearrange(y, "b h n e -> b n (h e)"))


#: ``lidar_motion``: the factor on a ray's change between two steps (a few hundredths of [-1, 1]).
LIDAR_MOTION_SCALE = 10.0


class RingEncoder(nn.Module):
    """A LiDAR ring [..., R] -> [..., d]: two circular, stride-2 1-D convolutions (Mish), then a
    linear map of the [C, R / 4] feature map. Circular padding because ray 0 and ray R - 1 are
    neighbours; the final linear map keeps where around the car a feature is."""

    def __init__(self, rays: int, d: int, channels: tuple[int, int], in_channels: int = 1):
        super().__init__()
        c1, c2 = channels
        self.convs = nn.Sequential(
            nn.Conv1d(in_channels, c1, 5, stride=2, padding=2, padding_mode="circular"), nn.Mish(),
            nn.Conv1d(c1, c2, 5, stride=2, padding=2, padding_mode="circular"), nn.Mish(),
        )
        self.proj = nn.Linear(c2 * (rays // 4), d)

    def forward(self, rays: Tensor) -> Tensor:
        """rays [..., R], or [..., in_channels, R] for more than one channel."""
        in_channels = self.convs[0].in_channels
        lead = rays.shape[:-1] if in_channels == 1 else rays.shape[:-2]
        features = self.convs(rays.reshape(-1, in_channels, rays.shape[-1]))
        return self.proj(features.flatten(1)).reshape(*lead, -1)


class DecoderLayer(nn.Module):
    def __init__(self, config: KDPConfig):
        super().__init__()
        d, p = config.n_emb, config.p_drop_attn
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = SelfAttention(d, config.n_head, p, config.causal_attn)
        self.cross_attn = CrossAttention(d, config.n_head, p)
        if config.use_moe:
            self.ffn = SparseMoE(
                d, config.expert_hidden_dim, config.n_experts, config.top_k, config.ffn_activation,
                router_input=config.router_input, n_categories=config.n_categories,
                detach_input=config.router_detach, shared_hidden=config.shared_expert_hidden_dim,
            )
        else:
            # Baseline-T: one dense block as wide as the k experts a token activates.
            self.ffn = DenseFFN(d, config.top_k * config.expert_hidden_dim, config.ffn_activation)
        self.drop = nn.Dropout(p)

    def forward(self, x: Tensor, memory: Tensor, scene: Tensor | None = None, category: Tensor | None = None
                ) -> tuple[Tensor, RouterOutput | None]:
        x = x + self.drop(self.self_attn(self.ln1(x)))
        x = x + self.drop(self.cross_attn(self.ln2(x), memory))
        if isinstance(self.ffn, SparseMoE) and self.ffn.router_input != "token":
            y, routing = self.ffn(self.ln3(x), scene, category)
        else:
            y, routing = self.ffn(self.ln3(x))
        return x + self.drop(y), routing


class KDPDenoiser(nn.Module):
    """eps_theta(a_t, o, t): noisy action sequence [B, H, A] -> prediction [B, H, A]."""

    def __init__(self, config: KDPConfig, obs_dim: int, action_dim: int):
        super().__init__()
        self.config = config
        d = config.n_emb
        self.n_memory = 1 + config.n_obs_steps
        # Memory (condition) tokens.
        self.time_emb = DiffusionSinusoidalPosEmb(d)
        if config.lidar_encoder is None:
            raise ValueError("config.lidar_encoder is unresolved: call config.validate_features() once its "
                             "input_features are set (KDPPolicy does).")
        if config.lidar_encoder == "ring":
            # The LiDAR is the last feature of the observation vector (state, then env): one ring of
            # ranges, or (the Doppler LiDAR) the ranges and then each ray's radial speed.
            self.n_lidar = config.env_state_feature.shape[0]
            self.n_rings = config.lidar_rings
            self.n_rays = self.n_lidar // self.n_rings
            self.obs_emb = nn.Linear(obs_dim - self.n_lidar, d) if obs_dim > self.n_lidar else None
            in_channels = self.n_rings + (1 if config.lidar_motion else 0)
            self.lidar_emb = RingEncoder(self.n_rays, d, config.ring_channels, in_channels)
        else:
            self.n_lidar = self.n_rays = 0
            self.obs_emb = nn.Linear(obs_dim, d)
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, self.n_memory, d))
        self.cond_encoder = nn.Sequential(nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        # Action tokens.
        self.input_emb = nn.Linear(action_dim, d)
        self.pos_emb = nn.Parameter(torch.zeros(1, config.horizon, d))
        self.drop = nn.Dropout(config.p_drop_emb)
        self.layers = nn.ModuleList(DecoderLayer(config) for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, action_dim)
        # The go-or-wait head on the scene encoding (decision_loss_weight > 0), and with
        # decision_conditioning the embedding its "start" adds to the observation tokens.
        self.decision_head = nn.Linear(d, 1) if config.decision_loss_weight > 0 else None
        self.start_emb = nn.Parameter(torch.zeros(d)) if config.decision_conditioning else None
        self.apply(self._init_weights)
        nn.init.normal_(self.pos_emb, std=0.02)
        nn.init.normal_(self.cond_pos_emb, std=0.02)
        if self.start_emb is not None:
            nn.init.normal_(self.start_emb, std=0.02)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        # diffusion_policy's TransformerForDiffusion init (which follows minGPT).
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    # Memory encoding, split so the inference path can reuse the pieces.
    def encode_time(self, timesteps: Tensor) -> Tensor:
        """timesteps [S] -> time memory tokens [S, d]."""
        tok = self.time_emb(timesteps.float()) + self.cond_pos_emb[0, 0]
        return self.cond_encoder(self.drop(tok))

    def encode_obs(self, obs: Tensor) -> Tensor:
        """obs [B, n_obs, obs_dim] (normalized, state then env) -> observation memory tokens [B, n_obs, d]."""
        if self.n_lidar:
            lidar = obs[..., -self.n_lidar:]
            rings = lidar.unflatten(-1, (self.n_rings, self.n_rays))  # [B, n_obs, rings, R]
            if self.config.lidar_motion:
                # Each ray's change of range since the previous step, scaled towards the scan's range.
                ranges = rings[..., 0, :]
                motion = torch.diff(ranges, dim=1, prepend=ranges[:, :1])
                rings = torch.cat([rings, LIDAR_MOTION_SCALE * motion.unsqueeze(-2)], dim=-2)
            tok = self.lidar_emb(rings if rings.shape[-2] > 1 else lidar)
            if self.obs_emb is not None:
                tok = tok + self.obs_emb(obs[..., : -self.n_lidar])
        else:
            tok = self.obs_emb(obs)
        tok = tok + self.cond_pos_emb[:, 1:]
        return self.cond_encoder(self.drop(tok))

    def decision_logit(self, obs_tokens: Tensor) -> Tensor:
        """The go-or-wait head's logit that the label starts a standing ego: [B, n_obs, d] -> [B]."""
        return self.decision_head(self.scene_encoding(obs_tokens))[:, 0]

    def condition(self, obs_tokens: Tensor, start: Tensor | None = None) -> Tensor:
        """With ``decision_conditioning``: the observation tokens with the start embedding added
        where ``start`` [B] is 1 (training: the label), or where the head's logit is >= 0 when
        ``start`` is None (inference). Without it, the tokens as they are."""
        if self.start_emb is None:
            return obs_tokens
        if start is None:
            start = self.decision_logit(obs_tokens) >= 0
        return obs_tokens + start.to(obs_tokens.dtype)[:, None, None] * self.start_emb

    @staticmethod
    def scene_encoding(obs_tokens: Tensor) -> Tensor:
        """The scene encoding the ``"scene"`` / ``"token+scene"`` routers read: the mean of the
        observation memory tokens [B, n_obs, d] -> [B, d] (once per decision, shared by all layers)."""
        return obs_tokens.mean(dim=1)

    def forward(
        self, sample: Tensor, timesteps: Tensor, obs: Tensor, category: Tensor | None = None
    ) -> tuple[Tensor, list[RouterOutput]]:
        """sample [B, H, A], timesteps [B] (int), obs [B, n_obs, obs_dim] -> (pred [B, H, A], routing).

        ``routing`` holds one :class:`RouterOutput` per MoE layer (empty for the dense variant), with
        leading shape [B, H] ([B] for ``router_input="scene"``). ``category`` [B]: the knowledge
        category of each sample (``router_input="task"`` only).
        """
        return self.denoise(sample, self.encode_time(timesteps), self.condition(self.encode_obs(obs)), category)

    def denoise(
        self, sample: Tensor, time_tokens: Tensor, obs_tokens: Tensor, category: Tensor | None = None
    ) -> tuple[Tensor, list[RouterOutput]]:
        """The network after the memory encoders: sample [B, H, A], time tokens [B, d]
        (:meth:`encode_time`), observation tokens [B, n_obs, d] (:meth:`encode_obs`) -> (pred, routing).

        Inference encodes an observation once per decision and calls this at every denoising step.
        """
        memory = torch.cat([time_tokens.unsqueeze(1), obs_tokens], dim=1)
        x = self.drop(self.input_emb(sample) + self.pos_emb)
        mode = self.config.router_input if self.config.use_moe else "token"
        if mode == "task" and category is None:
            raise ValueError("router_input='task' needs the knowledge category of every sample (category [B])")
        scene = self.scene_encoding(obs_tokens) if mode in ("scene", "token+scene") else None
        routing = []
        for layer in self.layers:
            x, r = layer(x, memory, scene, category)
            if r is not None:
                routing.append(r)
        return self.head(self.ln_f(x)), routing
