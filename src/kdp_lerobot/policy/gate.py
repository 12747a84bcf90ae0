"""The start gate: may a standing ego start? A go-or-wait classifier beside the diffusion policy.

At a yield line the policy must choose between holding and starting; its samples barely tell the
two apart (docs/results_journal.md, "Go or wait: what the observation holds": AUC 0.63 on unseen
Roundabout frames), while the same observation encoder trained for that decision alone separates
them at about 0.86. The gate is that classifier, kept inside the policy:

* its own observation encoder (the denoiser's memory encoder, separate weights: trained beside the
  denoising loss, a shared encoder did not learn the decision) and a linear head on its scene
  encoding, giving p(start) for the observation history the policy reads;
* where the ego stands (its normalized speed below ``standing_speed``), the executed accelerator is
  capped at :data:`HOLD_ACCEL` (no throttle) until p(start) >= ``start_gate_threshold`` held for
  ``start_gate_frames`` decisions in a row: one confident frame in a long wait is not enough, as
  with temporal ensembling. Once permitted, the policy's own action is executed (or, with
  ``start_gate_start``, at least that accelerator); with ``start_gate_veto=False`` nothing is
  capped, and the gate only starts a standing ego it has said "start" for.

The brake gate (``brake_gate``, :class:`BrakeGate`) is the same classifier asked the other question of
a moving ego: would the teacher brake hard here? Where p(brake) >= ``brake_gate_threshold`` has
held for ``brake_gate_frames`` decisions in a row, the executed accelerator is capped at
``brake_gate_brake``; a standing ego is left to the policy and the start gate.

``kdp-gate`` (:mod:`kdp_lerobot.training.gate`) trains either on an existing checkpoint's data and sets
the standing speed and the accelerator's (affine) normalization from the checkpoint's processors, so
the capped and the forced accelerator follow the config's raw values; a gate that was never
trained refuses to drive.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch
from torch import Tensor, nn

from .configuration_kdp import KDPConfig
from .denoiser import KDPDenoiser

#: The capped accelerator of a standing ego, raw: no throttle (kdp-train's go-or-wait "hold").
HOLD_ACCEL = 0.0


def encoder_config(config: KDPConfig) -> KDPConfig:
    """The policy's config for an observation encoder alone: the denoiser's memory encoders, no
    decoder layers, experts or heads (a copy; not re-validated, since no layers is no valid policy)."""
    enc = copy.copy(config)
    enc.n_layer, enc.use_moe = 0, False
    enc.decision_loss_weight, enc.decision_conditioning, enc.start_gate, enc.brake_gate = 0.0, False, False, False
    return enc


def make_start_gate(config: KDPConfig, kind: str = "start") -> StartGate:
    """The start gate (``kind="start"``) or the brake gate (``"brake"``), each blind to its own masked
    state indices, of a driving-env policy config (its state and action layouts are the env's), whose
    features ``KDPConfig.validate_features`` has checked (the masked state indices among them)."""
    from kdp_lerobot import spec

    state = config.robot_state_feature
    if state is None or state.shape[0] != spec.STATE_DIM:
        raise ValueError(f"start_gate reads the ego's speed from the driving env's observation.state "
                         f"({spec.STATE_DIM} values); this policy's is {None if state is None else state.shape[0]}")
    keys = list(config.observation_features)
    state_offset = sum(config.observation_features[k].shape[0] for k in keys[:keys.index("observation.state")])
    brake = kind == "brake"
    indices = config.brake_gate_masked_state_indices if brake else config.start_gate_masked_state_indices
    return (BrakeGate if brake else StartGate)(config, config.observation_dim, config.action_feature.shape[0],
                                               spec.STATE_NAMES.index("speed"), spec.ACTION_NAMES.index("accel"),
                                               [state_offset + i for i in indices])


class StartGate(nn.Module):
    """p(start) of a standing ego from its normalized observation history, and the gating rule."""

    kind = "start"  # the config's ``<kind>_gate`` field, named by the never-trained refusal

    def __init__(self, config: KDPConfig, obs_dim: int, action_dim: int, speed_index: int, accel_index: int,
                 masked_obs_indices: list[int] | None = None):
        super().__init__()
        self.config = config
        self.speed_index, self.accel_index = speed_index, accel_index
        self.masked_obs_indices = list(masked_obs_indices or [])  # columns of obs the gate does not read
        self.encoder = KDPDenoiser(encoder_config(config), obs_dim, action_dim)
        self.head = nn.Linear(config.n_emb, 1)
        # Set by kdp-gate from the checkpoint's processors (NaN: never trained): the standing speed in
        # normalized units, and the accelerator's map raw -> normalized (a * scale + shift), so that
        # the config's raw accelerators are converted at each decision rather than stored twice.
        self.register_buffer("standing_speed", torch.tensor(float("nan")))
        self.register_buffer("accel_scale", torch.tensor(float("nan")))
        self.register_buffer("accel_shift", torch.tensor(float("nan")))

    def logit(self, obs: Tensor) -> Tensor:
        """obs [B, n_obs, obs_dim] (normalized, as the denoiser reads it) -> the logit of a start [B]."""
        if self.masked_obs_indices:
            obs = obs.clone()
            obs[..., self.masked_obs_indices] = 0.0
        return self.head(self.encoder.scene_encoding(self.encoder.encode_obs(obs)))[:, 0]

    @property
    def trained(self) -> bool:
        return all(bool(torch.isfinite(b)) for b in (self.standing_speed, self.accel_scale, self.accel_shift))

    def set_normalization(self, standing_speed: float, accel_scale: float, accel_shift: float) -> None:
        """The standing speed in the policy's normalized units, and its accelerator normalization
        (normalized = raw * accel_scale + accel_shift)."""
        self.standing_speed.fill_(standing_speed)
        self.accel_scale.fill_(accel_scale)
        self.accel_shift.fill_(accel_shift)

    def normalized_accel(self, raw: float) -> Tensor:
        """A raw accelerator in the policy's normalized units."""
        return raw * self.accel_scale + self.accel_shift

    def standing(self, state: Tensor) -> Tensor:
        """[B] whether the ego of each normalized ``observation.state`` row [B, state_dim] stands."""
        return state[:, self.speed_index] < self.standing_speed

    def count(self, history: Callable[[], Tensor], where: Tensor, threshold: float,
              run: Tensor | None) -> Tensor:
        """Each env's new count of consecutive decisions, where ``where`` [B] holds, with the gate's
        p >= ``threshold`` (0 elsewhere; ``run`` None: a new episode). ``history()`` is built only
        where some env needs the gate. A gate that was never trained refuses."""
        if not self.trained:
            flag = " --gate brake" if self.kind == "brake" else ""
            raise ValueError(f"this policy's {self.kind} gate was never trained ({self.kind}_gate=True without "
                             f"kdp-gate): train it with `kdp-gate{flag} --policy ... --dataset-root ... --output-dir ...`")
        with torch.inference_mode():
            p = torch.sigmoid(self.logit(history())) if bool(where.any()) else torch.zeros(len(where))
        run = torch.zeros(len(where), dtype=torch.long) if run is None else run
        return torch.where(where & (p >= threshold), run + 1, torch.zeros_like(run))

    def apply(self, history: Callable[[], Tensor], state: Tensor, action: Tensor,
              run: Tensor | None) -> tuple[Tensor, Tensor]:
        """Gate the normalized actions [B, A] of one decision. ``history()``: the normalized
        observation history [B, n_obs, obs_dim] as the denoiser reads it, built only when an ego
        stands; ``state`` [B, state_dim]: the current normalized state. ``run`` [B]: each env's count
        of consecutive standing decisions with p(start) >= threshold so far (None: a new episode).
        Returns the executed actions and the new counts."""
        cfg = self.config
        standing = self.standing(state)
        run = self.count(history, standing, cfg.start_gate_threshold, run)
        action = action.clone()
        a = action[:, self.accel_index]
        hold = standing & (run < cfg.start_gate_frames)
        if cfg.start_gate_veto:
            cap = self.normalized_accel(HOLD_ACCEL).to(a.dtype)
            action[:, self.accel_index] = torch.where(hold, torch.minimum(a, cap), a)
        if cfg.start_gate_start is not None:
            start, a = standing & ~hold, action[:, self.accel_index]
            floor = self.normalized_accel(cfg.start_gate_start).to(a.dtype)
            action[:, self.accel_index] = torch.where(start, torch.maximum(a, floor), a)
        return action, run


class BrakeGate(StartGate):
    """p(hard brake) of a moving ego from its normalized observation history, and the braking rule."""

    kind = "brake"

    def apply(self, history: Callable[[], Tensor], state: Tensor, action: Tensor,
              run: Tensor | None) -> tuple[Tensor, Tensor]:
        """As :meth:`StartGate.apply`, for a moving ego: ``run`` counts its consecutive decisions
        with p(brake) >= threshold; from ``brake_gate_frames`` on, the accelerator is at most
        ``brake_gate_brake``."""
        cfg = self.config
        run = self.count(history, ~self.standing(state), cfg.brake_gate_threshold, run)
        action = action.clone()
        a = action[:, self.accel_index]
        cap = self.normalized_accel(cfg.brake_gate_brake).to(a.dtype)
        action[:, self.accel_index] = torch.where(run >= cfg.brake_gate_frames, torch.minimum(a, cap), a)
        return action, run
