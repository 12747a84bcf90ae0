"""How a decision's reverse process is computed: one interface, two implementations.

:meth:`KDPModel.sample_actions <kdp_lerobot.policy.modeling_kdp.KDPModel.sample_actions>` only
calls :meth:`Inference.prepare` (once per decision: the observation is encoded here) and then
:meth:`Decision.sample` (the whole reverse process). Which backend computes it is chosen per call:

* :class:`NativeBackend` - the CPU fast path: the C kernel (:mod:`.native`) runs every denoiser call
  and scheduler update of a decision in one call. Used for CPU float32 calls of up to
  :data:`~kdp_lerobot.policy.native.MAX_TOKENS` action tokens when the kernel is built.
* :class:`ModuleBackend` - the ``nn.Module`` denoiser itself (the truth: training, GPU, large
  batches, and the fallback without a compiler or with ``KDP_NATIVE=0``): the observation memory is
  encoded once per decision (``encode_obs``), then the module's own layers run at every step
  (``denoise``).

Routing designs (``config.router_input``): both backends run ``"token"``, ``"scene"`` and
``"token+scene"`` (the native backend computes the scene logits of a decision once, in
:meth:`NativeBackend.prepare`, and the kernel adds them to, or uses them as, every token's router
logits); ``"task"`` runs on the module only (:func:`~kdp_lerobot.policy.native.supports_config` is
False for it), given the samples' categories (``prepare(..., category=)``).

Both capture routing the same way (per layer, per action token, the sums of the top-k weights and
selections over the steps: :attr:`Decision.routing_sums`), which :class:`.RoutingRecorder` reads.
Dropout never applies: a decision runs the module in eval mode.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from typing import Protocol

import torch
from torch import Tensor

from . import native
from .denoiser import KDPDenoiser
from .sampling import Generators, StepCoefficients, randn, sample_loop


@contextmanager
def eval_mode(net: torch.nn.Module) -> Iterator[None]:
    """``net`` in eval mode for the block (a no-op when it is already; toggling costs ~1 ms)."""
    if not net.training:
        yield
        return
    net.eval()
    try:
        yield
    finally:
        net.train(True)


class Decision(Protocol):
    """One decision's state, made by :meth:`InferenceBackend.prepare` for one batch of observations."""

    #: Only while capturing: [2, n_layer, B*H, n_experts] sums of top-k weights ([0]) and selections ([1]).
    routing_sums: Tensor | None

    def denoise(self, sample: Tensor, i: int) -> Tensor:
        """The denoiser's prediction [B, H, A] for ``sample`` [B, H, A] at the schedule's i-th step."""

    def sample(self, coef: StepCoefficients, noise: Tensor, generator: Generators = None) -> Tensor:
        """The reverse process from ``noise`` [B, H, A]; the scheduler's random draws come from
        ``generator`` in the order of :func:`~kdp_lerobot.policy.sampling.sample_loop`."""


class InferenceBackend(Protocol):
    name: str

    def supports(self, obs: Tensor) -> bool:
        """Whether this backend can run a decision on ``obs`` [B, n_obs, obs_dim]."""

    def prepare(self, obs: Tensor, coef: StepCoefficients, capture: bool = False,
                category: Tensor | None = None) -> Decision:
        """Encode ``obs`` once for a decision over the schedule ``coef`` (``category`` [B]: the
        samples' knowledge categories, for ``router_input="task"``)."""


def _capture_buffer(net: KDPDenoiser, obs: Tensor) -> Tensor:
    cfg = net.config
    return obs.new_zeros(2, cfg.n_layer, obs.shape[0] * cfg.horizon, cfg.n_experts, dtype=torch.float32)


# -------------------------------------------------------------------------------------------------
class ModuleDecision:
    def __init__(self, net: KDPDenoiser, obs_tok: Tensor, time_tok: Tensor, routing_sums: Tensor | None,
                 category: Tensor | None = None):
        self.net, self.obs_tok, self.time_tok, self.routing_sums = net, obs_tok, time_tok, routing_sums
        self.category = category

    def denoise(self, sample: Tensor, i: int) -> Tensor:
        b = self.obs_tok.shape[0]
        with torch.no_grad(), eval_mode(self.net):
            pred, routing = self.net.denoise(sample, self.time_tok[i].expand(b, -1), self.obs_tok, self.category)
        sums = self.routing_sums
        if sums is not None:
            for layer, r in enumerate(routing):
                k = r.topk_idx.shape[-1]
                idx, w = r.per_token(b, sample.shape[1])  # per-sample routing serves every token
                idx, w = idx.reshape(-1, k), w.reshape(-1, k).to(sums.dtype)
                sums[0, layer].scatter_add_(1, idx, w)
                sums[1, layer].scatter_add_(1, idx, torch.ones_like(w))
        return pred

    def sample(self, coef: StepCoefficients, noise: Tensor, generator: Generators = None) -> Tensor:
        return sample_loop(self.denoise, coef, noise, generator)


class ModuleBackend:
    """The ``nn.Module`` denoiser: observation encoded once per decision, its layers at every step."""

    name = "module"

    def __init__(self, net: KDPDenoiser):
        self.net = net

    def supports(self, obs: Tensor) -> bool:
        return True

    def prepare(self, obs: Tensor, coef: StepCoefficients, capture: bool = False,
                category: Tensor | None = None) -> ModuleDecision:
        net = self.net
        with torch.no_grad(), eval_mode(net):
            obs_tok = net.condition(net.encode_obs(obs))
            time_tok = net.encode_time(torch.tensor(coef.timesteps, device=obs.device))
        return ModuleDecision(net, obs_tok, time_tok, _capture_buffer(net, obs) if capture else None, category)


# -------------------------------------------------------------------------------------------------
class NativeDecision:
    def __init__(self, kernel: native.Kernel, obs_tok: Tensor, time_tok: Tensor, time_memory: Tensor,
                 timesteps: tuple[int, ...], routing_sums: Tensor | None, scene_logits: Tensor | None = None):
        self.kernel, self.obs_tok, self.time_tok, self.timesteps = kernel, obs_tok, time_tok, timesteps
        self.time_memory = time_memory
        self.routing_sums, self.scene_logits = routing_sums, scene_logits

    def denoise(self, sample: Tensor, i: int) -> Tensor:
        if not 0 <= i < len(self.timesteps):
            raise IndexError(f"step {i} outside the schedule's {len(self.timesteps)} steps")
        sample = sample.to(torch.float32).contiguous()
        return self.kernel.denoise(self.obs_tok, self.time_tok[i], sample, self.routing_sums, self.scene_logits)

    def sample(self, coef: StepCoefficients, noise: Tensor, generator: Generators = None) -> Tensor:
        if coef.timesteps != self.timesteps:
            raise ValueError(f"coefficients for timesteps {coef.timesteps[:3]}... on a decision prepared for "
                             f"{self.timesteps[:3]}...")
        shape = self.kernel.sample_shape
        if tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape} (batch, horizon, action), got {tuple(noise.shape)}")
        # The scheduler's draws, made first with the same generator in the same order as the loop.
        draws = torch.zeros(coef.num_steps, *shape, dtype=torch.float32)
        for i, draw in enumerate(coef.draws_noise):
            if draw:
                draws[i] = randn(shape, generator)
        return self.kernel.sample(self.obs_tok, self.time_memory, _coefficients(coef), noise, draws,
                                  self.routing_sums, self.scene_logits)


@cache
def _coefficients(coef: StepCoefficients) -> Tensor:
    return native.coefficient_table(coef)


class NativeBackend:
    """The CPU fast path: the C kernel, on the module's own parameters (packed per parameter version)."""

    name = "native"

    def __init__(self, net: KDPDenoiser, max_tokens: int = native.MAX_TOKENS):
        self.net, self.max_tokens = net, max_tokens
        self._params = list(net.parameters())  # the denoiser's parameter set is fixed
        self._version: tuple | None = None
        self._kernels: dict[int, native.Kernel] = {}  # batch size -> kernel
        # schedule -> its time tokens [S, d] and their cross-attention keys/values [L, S, 2d]
        self._time: dict[tuple[int, ...], tuple[Tensor, Tensor]] = {}

    def __getstate__(self) -> dict:
        """Copies and pickles (``copy.deepcopy(policy)``) leave the caches behind: bound kernels hold
        ctypes pointer tables, which cannot be copied; the copy packs its own weights on first use."""
        return {**self.__dict__, "_version": None, "_kernels": {}, "_time": {}}

    @staticmethod
    def available() -> bool:
        return native.available()

    def supports(self, obs: Tensor) -> bool:
        p = self._params[0]
        return (obs.device.type == "cpu" and obs.dtype == torch.float32 and p.device.type == "cpu"
                and p.dtype == torch.float32 and obs.shape[0] * self.net.config.horizon <= self.max_tokens
                and native.supports_config(self.net.config) and native.available())

    def _current(self) -> None:
        """Drop packed weights and time tokens when any parameter changed (optimizer step,
        ``load_state_dict``, ``.to()``): storage pointers and version counters of every parameter."""
        version = tuple((p.data_ptr(), p._version) for p in self._params)
        if version != self._version:
            self._kernels.clear()
            self._time.clear()
            self._version = version

    def prepare(self, obs: Tensor, coef: StepCoefficients, capture: bool = False,
                category: Tensor | None = None) -> NativeDecision:
        """``category`` is accepted for the interface's sake: no design the kernel runs reads it."""
        net, b = self.net, obs.shape[0]
        self._current()
        with torch.inference_mode(), eval_mode(net):
            if b not in self._kernels:
                self._kernels[b] = native.Kernel(net, b)
            if coef.timesteps not in self._time:
                time_tok = net.encode_time(torch.tensor(coef.timesteps)).contiguous()
                self._time[coef.timesteps] = time_tok, self._kernels[b].time_memory(time_tok)
            obs_tok = net.condition(net.encode_obs(obs)).contiguous()
            scene_logits = None
            if native.routes_by_scene(net.config):  # once per decision: [L, B, N], per layer's router
                scene = net.scene_encoding(obs_tok)
                scene_logits = torch.stack([layer.ffn.scene_logits(scene) for layer in net.layers]).float()
                scene_logits = scene_logits.contiguous()
        return NativeDecision(self._kernels[b], obs_tok, *self._time[coef.timesteps], coef.timesteps,
                              _capture_buffer(net, obs) if capture else None, scene_logits)


# -------------------------------------------------------------------------------------------------
class Inference:
    """The backends of one denoiser and the choice between them, made per call.

    ``preference``: "auto" (the fast path when it supports the call, else the module), "module" or
    "native" (forced; "native" raises where it cannot run).
    """

    def __init__(self, net: KDPDenoiser):
        self.module = ModuleBackend(net)
        self.native = NativeBackend(net)
        self.preference = "auto"

    def choose(self, obs: Tensor) -> InferenceBackend:
        if self.preference == "module":
            return self.module
        if self.preference == "native":
            if not self.native.supports(obs):
                raise RuntimeError(f"the native backend cannot run this call (B={obs.shape[0]}, {obs.dtype}, "
                                   f"{obs.device}, kernel available: {native.available()})")
            return self.native
        if self.preference != "auto":
            raise ValueError(f"preference must be 'auto', 'module' or 'native', got {self.preference!r}")
        return self.native if self.native.supports(obs) else self.module

    def prepare(self, obs: Tensor, coef: StepCoefficients, capture: bool = False,
                category: Tensor | None = None) -> Decision:
        return self.choose(obs).prepare(obs, coef, capture, category)
