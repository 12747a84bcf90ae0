"""Inference path of the KDP denoiser, laid out for a denoising loop of ~100 calls on a small CPU.

At 8 action tokens per observation every matmul is tiny, so one denoiser call costs the number of
tensor ops times a few microseconds each, not arithmetic. This module computes exactly the function
of :class:`~kdp_lerobot.policy.denoiser.KDPDenoiser` in eval mode (tests check it) with as few ops
per call as possible:

* **Once per parameter version** (:class:`FastWeights`): transposed, contiguous copies of the
  weight matrices (``torch.mm`` with a contiguous right operand is ~2x faster than ``F.linear`` at
  8 rows), per-expert views (no indexing ops at run time) and a concatenated all-expert layout.
  Rebuilt automatically when any parameter changes (optimizer step, ``load_state_dict``, ``.to()``),
  detected from the parameters' storage pointers and version counters.
* **Once per parameter version and schedule**: the time memory tokens of every timestep of the
  schedule and their cross-attention keys/values (folded as below), per layer.
* **Once per decision** (:meth:`FastDenoiser.prepare`): the observation memory tokens and, per
  layer, their cross-attention keys and values with the query and output projections folded in:
  ``score_hm = LN(x) . (W_q,h^T k_hm) / sqrt(d_h) + b_q,h . k_hm / sqrt(d_h)`` and
  ``out = sum_hm P_hm (W_o,h v_hm + b_o / n_head)`` (each head's P sums to 1). Cross-attention then
  costs one ``baddbmm`` for the scores, a softmax and one in-place ``baddbmm`` into the residual
  stream: no q, k, v or output projection at all. Only the time token's columns change from step to
  step; they are copied in from a per-schedule table.
* **Per denoiser call** (:meth:`FastDenoiser.step`): self-attention with one fused QKV ``addmm`` and
  ``scaled_dot_product_attention``; the MoE through :func:`moe_inference`.

Dropout is never applied here: sampling always has eval semantics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from . import native
from .denoiser import KDPDenoiser
from .moe import SparseMoE

#: Per call, the MoE runs only the chosen experts (each on all tokens of the call, gated) when the
#: tokens chose at most this many distinct experts, and otherwise all experts in two concatenated
#: matmuls, gated. At 8 tokens a matmul costs mostly its fixed overhead plus reading the weights
#: (KDP-small's experts do not fit in L2 together): on the 2-core reference CPU one chosen expert
#: costs ~45 us and all eight together ~250 us per call (docs/policy.md), so the crossover is ~4-5.
SPARSE_MAX_EXPERTS = 4
#: From this many tokens per call on (large batched decisions), tokens are gathered per expert
#: instead, as in training (:meth:`SparseMoE._dispatch`).
GATHER_MIN_TOKENS = 64
#: Up to this many action tokens per call (B * horizon) a denoiser call runs in the C kernel
#: (:mod:`~kdp_lerobot.policy.native`) when it is available; above, MKL's matmuls win.
NATIVE_MAX_TOKENS = 128


def _t(w: Tensor) -> Tensor:
    return w.detach().t().contiguous()


def _eval_mode_call(net: torch.nn.Module, fn, *args):
    """fn(*args) with ``net`` in eval mode (the memory encoder has dropout). Toggling a module tree's
    mode costs ~1 ms of Python, so it is done only when the net is in training mode."""
    if not net.training:
        return fn(*args)
    net.eval()
    try:
        return fn(*args)
    finally:
        net.train(True)


@dataclass
class MoEWeights:
    module: SparseMoE
    router_t: Tensor  # [d, N]
    experts: list[tuple[Tensor, Tensor, Tensor, Tensor]]  # per expert (w1 [d,h], b1, w2 [h,d], b2) views
    w1_cat: Tensor  # [d, N*h]: expert e's columns at e*h
    b1_cat: Tensor  # [N*h]
    w2_cat: Tensor  # [N*h, d]
    b2_all: Tensor  # [N, d]
    stacked: tuple[Tensor, Tensor, Tensor, Tensor]  # contiguous w1 [N,d,h], b1 [N,h], w2 [N,h,d], b2 [N,d]

    @classmethod
    def from_module(cls, moe: SparseMoE) -> MoEWeights:
        w1, b1, w2, b2 = (p.detach() for p in (moe.w1, moe.b1, moe.w2, moe.b2))
        n, d, h = w1.shape
        return cls(
            module=moe,
            router_t=_t(moe.router.weight),
            experts=list(zip(w1.unbind(0), b1.unbind(0), w2.unbind(0), b2.unbind(0), strict=True)),
            w1_cat=w1.permute(1, 0, 2).reshape(d, n * h).contiguous(),
            b1_cat=b1.reshape(n * h).contiguous(),
            w2_cat=w2.reshape(n * h, d).contiguous(),
            b2_all=b2.contiguous(),
            stacked=(w1.contiguous(), b1.contiguous(), w2.contiguous(), b2.contiguous()),
        )


def moe_inference(
    x2d: Tensor, mw: MoEWeights, out: Tensor | None = None, strategy: str = "auto"
) -> tuple[Tensor, Tensor, Tensor]:
    """The MoE on a few tokens without autograd: x2d [T, d] -> (y, topk_idx [T, k], topk_weight [T, k]).

    With ``out`` the result is added into it in place (the residual stream; saves an op) and returned.
    ``strategy``: "auto" (below), or "sparse" / "dense" / "gather" to force one (tests, benchmark):

    * sparse: only the experts some token chose run, each on all T tokens, gated by the tokens'
      weights (0 for tokens that did not choose it); experts nobody chose are never touched.
    * dense: all experts in two concatenated matmuls, gated the same way (same result).
    * gather: tokens grouped per chosen expert (training's dispatch), for large T.
    """
    moe = mw.module
    logits = torch.mm(x2d, mw.router_t)
    # softmax is monotonic, so the top-k logits are the top-k probabilities, and a softmax over just
    # those k logits equals the renormalized top-k probabilities.
    top_logits, topk_idx = logits.topk(moe.top_k, dim=-1)
    topk_weight = top_logits.softmax(dim=-1)
    n_tokens = x2d.shape[0]
    chosen = None
    if strategy == "auto":
        if n_tokens >= GATHER_MIN_TOKENS:
            strategy = "gather"
        else:
            chosen = sorted(set(topk_idx.flatten().tolist()))
            strategy = "sparse" if len(chosen) <= SPARSE_MAX_EXPERTS else "dense"
    if strategy == "gather":
        y = moe._dispatch(x2d, topk_idx, topk_weight)
        return (y if out is None else out.add_(y)), topk_idx, topk_weight

    gate = torch.zeros(n_tokens, moe.n_experts, dtype=x2d.dtype, device=x2d.device)
    gate.scatter_(1, topk_idx, topk_weight)
    if out is None:
        out = torch.zeros_like(x2d)
    if strategy == "sparse":
        for e in chosen if chosen is not None else sorted(set(topk_idx.flatten().tolist())):
            w1, b1, w2, b2 = mw.experts[e]
            y = torch.addmm(b2, moe.act(torch.addmm(b1, x2d, w1)), w2)
            out.addcmul_(y, gate[:, e : e + 1])
    elif strategy == "dense":
        h = moe.act(torch.addmm(mw.b1_cat, x2d, mw.w1_cat))
        h.view(n_tokens, moe.n_experts, -1).mul_(gate.unsqueeze(-1))
        out.addmm_(h, mw.w2_cat).addmm_(gate, mw.b2_all)  # sum_e g_e (W2_e h_e + b2_e)
    else:
        raise ValueError(f"Unknown MoE inference strategy {strategy!r}.")
    return out, topk_idx, topk_weight


@dataclass
class _LayerWeights:
    ln1: tuple[Tensor, Tensor]
    qkv_t: Tensor  # [d, 3d]
    qkv_b: Tensor
    sa_out_t: Tensor  # [d, d]
    sa_out_b: Tensor
    ln2: tuple[Tensor, Tensor]
    ca_q_w: Tensor  # [d, d] (out, in): folded into the keys
    ca_q_b: Tensor
    ca_kv_t: Tensor  # [d, 2d]
    ca_kv_b: Tensor
    ca_out_w: Tensor  # [d, d] (out, in): folded into the values
    ca_out_t: Tensor  # [d, d] (in, out): the same, for the C kernel's fold
    ca_out_b: Tensor
    ln3: tuple[Tensor, Tensor]
    moe: MoEWeights | None
    ffn: tuple[Tensor, Tensor, Tensor, Tensor] | None  # dense FFN: fc1_t, fc1_b, fc2_t, fc2_b
    act: object  # activation of the dense FFN


class FastWeights:
    """Inference layout of a denoiser's parameters (built under ``torch.inference_mode``)."""

    def __init__(self, net: KDPDenoiser):
        d = lambda t: t.detach()  # noqa: E731
        self.in_t, self.in_b = _t(net.input_emb.weight), d(net.input_emb.bias)
        self.pos = d(net.pos_emb[0])  # [H, d]
        self.ln_f = (d(net.ln_f.weight), d(net.ln_f.bias))
        self.head_t, self.head_b = _t(net.head.weight), d(net.head.bias)
        #: schedule timesteps -> per-layer time-token tables (see FastDenoiser._time_tables)
        self.time_tables: dict[tuple[int, ...], list] = {}
        #: schedule timesteps -> the same tables as C pointer arrays (native kernel)
        self.native_time_tables: dict[tuple[int, ...], native.TimeTables] = {}
        self.layers: list[_LayerWeights] = []
        for layer in net.layers:
            sa, ca, ffn = layer.self_attn, layer.cross_attn, layer.ffn
            is_moe = isinstance(ffn, SparseMoE)
            self.layers.append(
                _LayerWeights(
                    ln1=(d(layer.ln1.weight), d(layer.ln1.bias)),
                    qkv_t=_t(sa.qkv.weight),
                    qkv_b=d(sa.qkv.bias),
                    sa_out_t=_t(sa.out.weight),
                    sa_out_b=d(sa.out.bias),
                    ln2=(d(layer.ln2.weight), d(layer.ln2.bias)),
                    ca_q_w=d(ca.q.weight),
                    ca_q_b=d(ca.q.bias),
                    ca_kv_t=_t(ca.kv.weight),
                    ca_kv_b=d(ca.kv.bias),
                    ca_out_w=d(ca.out.weight),
                    ca_out_t=_t(ca.out.weight),
                    ca_out_b=d(ca.out.bias),
                    ln3=(d(layer.ln3.weight), d(layer.ln3.bias)),
                    moe=MoEWeights.from_module(ffn) if is_moe else None,
                    ffn=None
                    if is_moe
                    else (_t(ffn.fc1.weight), d(ffn.fc1.bias), _t(ffn.fc2.weight), d(ffn.fc2.bias)),
                    act=ffn.act,
                )
            )


@dataclass
class _LayerContext:
    keys: Tensor  # [B, d, M*nh]: folded keys, column m*nh + h (m = 0 is the time token)
    key_bias: Tensor  # [B, 1, M*nh]
    values: Tensor  # [B, M*nh, d]: folded values (output projection and its bias included)
    time_keys: list[Tensor]  # per step [d, nh]
    time_key_bias: list[Tensor]  # per step [1, nh]
    time_values: list[Tensor]  # per step [nh, d]


@dataclass
class DecisionContext:
    """What a decision's denoising loop reuses across steps."""

    batch_size: int
    x_bias: Tensor  # [B*H, d]: input embedding bias + position embedding
    layers: list[_LayerContext]
    #: Only while capturing routing: per layer [B*H, N] sums of top-k weights / selections.
    routing_weight_sums: list[Tensor] | None = None
    routing_selection_sums: list[Tensor] | None = None
    #: The C kernel's call state when the native path runs this decision.
    native: native.NativeStep | None = None


class FastDenoiser:
    """Runs a :class:`KDPDenoiser`'s eval-mode function through the cached inference layout."""

    def __init__(self, net: KDPDenoiser):
        self.net = net
        cfg = net.config
        self.d, self.n_head, self.horizon = cfg.n_emb, cfg.n_head, cfg.horizon
        self.head_dim = self.d // self.n_head
        self.n_memory = net.n_memory
        self.causal = cfg.causal_attn
        self.moe_strategy = "auto"
        #: Run calls in the C kernel when it is available (and the call is small, see NATIVE_MAX_TOKENS).
        self.use_native = True
        self._weights: FastWeights | None = None
        self._weights_key: tuple | None = None
        self._params = list(net.parameters())  # the denoiser's parameter set is fixed

    def weights(self) -> FastWeights:
        key = tuple((p.data_ptr(), p._version) for p in self._params)
        if key != self._weights_key:
            with torch.inference_mode():
                self._weights = FastWeights(self.net)
            self._weights_key = key
        return self._weights

    # ---------------------------------------------------------------------------------------------
    def _fold(self, lw: _LayerWeights, tokens: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Cross-attention keys/values of memory tokens [R, d] with the q and output projections
        folded in: keys [R, d, nh] = W_q,h^T k_rh / sqrt(dh), key bias [R, nh] = b_q,h . k_rh / sqrt(dh),
        values [R, nh, d] = W_o,h v_rh + b_o / nh. Two bmm over heads."""
        nh, dh, d = self.n_head, self.head_dim, self.d
        scale = 1.0 / math.sqrt(dh)
        k, v = torch.addmm(lw.ca_kv_b, tokens, lw.ca_kv_t).view(-1, 2, nh, dh).unbind(1)  # [R, nh, dh]
        keys = torch.bmm(k.transpose(0, 1), lw.ca_q_w.view(nh, dh, d)).mul_(scale)  # [nh, R, d]
        key_bias = (k * lw.ca_q_b.view(nh, dh)).sum(-1).mul_(scale)  # [R, nh]
        wo_t = lw.ca_out_w.view(d, nh, dh).permute(1, 2, 0)  # [nh, dh, d]
        values = torch.bmm(v.transpose(0, 1), wo_t).add_(lw.ca_out_b / nh)  # [nh, R, d]
        return keys.permute(1, 2, 0), key_bias, values.transpose(0, 1)

    def _time_tables(self, w: FastWeights, timesteps: tuple[int, ...]) -> list[tuple[list, list, list]]:
        """Per layer, per step: the time token's folded key columns, key bias and values.

        They depend only on the weights and the schedule, so they are cached with the weights and
        computed once, not per decision (the time MLP alone, with its Mish, costs ~0.2 ms at 100 steps).
        """
        if timesteps not in w.time_tables:
            net = self.net
            time_tok = _eval_mode_call(net, net.encode_time, torch.tensor(timesteps, device=w.in_b.device))  # [S, d]
            tables = []
            for lw in w.layers:
                keys, key_bias, values = self._fold(lw, time_tok)
                tables.append(
                    (
                        list(keys.contiguous().unbind(0)),  # [d, nh] per step
                        list(key_bias.unsqueeze(1).contiguous().unbind(0)),  # [1, nh]
                        list(values.contiguous().unbind(0)),  # [nh, d]
                    )
                )
            w.time_tables[timesteps] = tables
        return w.time_tables[timesteps]

    @torch.inference_mode()
    def prepare(self, obs: Tensor, timesteps: tuple[int, ...], capture: bool = False) -> DecisionContext:
        """obs [B, n_obs, obs_dim] (normalized); timesteps of the schedule in the order of use."""
        net, w = self.net, self.weights()
        b, nh, d = obs.shape[0], self.n_head, self.d
        obs_tok = _eval_mode_call(net, net.encode_obs, obs).reshape(-1, d)  # [B*n_obs, d]
        timesteps = tuple(timesteps)
        time_tables = self._time_tables(w, timesteps)
        run_native = (
            self.use_native
            and self.moe_strategy == "auto"
            and b * self.horizon <= NATIVE_MAX_TOKENS
            and native.supports(obs)
            and native.available()
        )
        if run_native:
            dims = self._native_dims(w, b)
            mn = self.n_memory * nh
            folded = [(obs.new_empty(b, d, mn), obs.new_empty(b, 1, mn), obs.new_empty(b, mn, d)) for _ in w.layers]
            tables = []
            for lw, bufs in zip(w.layers, folded, strict=True):
                tables += [lw.ca_kv_t, lw.ca_kv_b, lw.ca_q_w, lw.ca_q_b, lw.ca_out_t, lw.ca_out_b, *bufs]
            native.fold_memory(dims, tables, obs_tok.contiguous())
        layers = []
        for li, (lw, (t_keys, t_bias, t_values)) in enumerate(zip(w.layers, time_tables, strict=True)):
            if run_native:  # the C kernel reads the time token's columns from the tables directly
                layers.append(_LayerContext(*folded[li], t_keys, t_bias, t_values))
                continue
            o_keys, o_bias, o_values = self._fold(lw, obs_tok)
            # Buffers in column layout m*nh + h: the time token's nh columns come first and are
            # overwritten at every step; the observation columns stay.
            keys = torch.cat(
                [t_keys[0].expand(b, d, nh), o_keys.reshape(b, -1, d, nh).transpose(1, 2).reshape(b, d, -1)],
                dim=-1,
            )
            key_bias = torch.cat([t_bias[0].expand(b, 1, nh), o_bias.reshape(b, 1, -1)], dim=-1)
            values = torch.cat([t_values[0].expand(b, nh, d), o_values.reshape(b, -1, d)], dim=1)
            layers.append(_LayerContext(keys, key_bias, values, t_keys, t_bias, t_values))
        ctx = DecisionContext(batch_size=b, x_bias=(w.in_b + w.pos).repeat(b, 1), layers=layers)
        if capture:
            n = net.config.n_experts
            ctx.routing_weight_sums = [obs.new_zeros(b * self.horizon, n) for _ in layers]
            ctx.routing_selection_sums = [obs.new_zeros(b * self.horizon, n) for _ in layers]
        if run_native:
            ctx.native = self._native_step(w, ctx, timesteps, dims)
        return ctx

    def _native_dims(self, w: FastWeights, batch_size: int) -> list[int]:
        """The C kernel's dims vector (enum D_* in kernels/kdp_step.c)."""
        cfg = self.net.config
        moe = w.layers[0].moe
        if moe is not None:  # sizes from the weights themselves: they size the C workspace
            n_experts, _, hidden = moe.stacked[0].shape
            top_k = moe.module.top_k
        else:
            n_experts, top_k, hidden = 1, 1, w.layers[0].ffn[0].shape[1]
        return [batch_size, self.horizon, w.in_t.shape[0], self.d, self.n_head, self.n_memory,
                len(w.layers), n_experts, top_k, hidden,
                int(self.causal), native.ACTIVATION_CODES[cfg.ffn_activation], int(moe is not None)]

    def _native_step(self, w: FastWeights, ctx: DecisionContext, timesteps: tuple[int, ...],
                     dims: list[int]) -> native.NativeStep:
        if timesteps not in w.native_time_tables:
            w.native_time_tables[timesteps] = native.TimeTables(
                [[t[i] for lt in w.time_tables[timesteps] for t in lt] for i in range(len(timesteps))]
            )
        ptrs: list[Tensor | None] = [w.in_t, ctx.x_bias, *w.ln_f, w.head_t, w.head_b]
        for lw, lc in zip(w.layers, ctx.layers, strict=True):
            ffn = (lw.moe.router_t, *lw.moe.stacked) if lw.moe is not None else (None, *lw.ffn)
            ptrs += [*lw.ln1, lw.qkv_t, lw.qkv_b, lw.sa_out_t, lw.sa_out_b, *lw.ln2,
                     lc.keys, lc.key_bias, lc.values, *lw.ln3, *ffn]
        return native.NativeStep(dims, ptrs, w.native_time_tables[timesteps],
                                 ctx.routing_weight_sums, ctx.routing_selection_sums)

    # ---------------------------------------------------------------------------------------------
    @torch.inference_mode()
    def step(self, ctx: DecisionContext, sample: Tensor, i: int) -> Tensor:
        """One denoiser call at the schedule's i-th timestep: sample [B, H, A] -> prediction [B, H, A]."""
        if ctx.native is not None and self.use_native and self.moe_strategy == "auto":
            return ctx.native(sample, i)
        w = self._weights  # prepare() made it current
        b, h, d, nh, dh = ctx.batch_size, self.horizon, self.d, self.n_head, self.head_dim
        bh = b * h
        x = torch.addmm(ctx.x_bias, sample.reshape(bh, -1), w.in_t)  # residual stream [B*H, d]
        x3 = x.view(b, h, d)
        for li, (lw, lc) in enumerate(zip(w.layers, ctx.layers, strict=True)):
            # Causal self-attention over the action tokens.
            y = F.layer_norm(x, (d,), *lw.ln1)
            q, k, v = torch.addmm(lw.qkv_b, y, lw.qkv_t).view(b, h, 3, nh, dh).permute(2, 0, 3, 1, 4)
            o = F.scaled_dot_product_attention(q, k, v, is_causal=self.causal)
            x.add_(torch.addmm(lw.sa_out_b, o.transpose(1, 2).reshape(bh, d), lw.sa_out_t))
            # Cross-attention to the memory, folded keys/values; refresh the time token's columns.
            lc.keys[:, :, :nh].copy_(lc.time_keys[i])
            lc.key_bias[:, :, :nh].copy_(lc.time_key_bias[i])
            lc.values[:, :nh].copy_(lc.time_values[i])
            y = F.layer_norm(x3, (d,), *lw.ln2)
            p = torch.baddbmm(lc.key_bias, y, lc.keys).view(b, h, self.n_memory, nh).softmax(dim=2)
            x3.baddbmm_(p.view(b, h, -1), lc.values)
            # Feed-forward: MoE (accumulates into x) or dense.
            y = F.layer_norm(x, (d,), *lw.ln3)
            if lw.moe is not None:
                _, idx, gate = moe_inference(y, lw.moe, out=x, strategy=self.moe_strategy)
                if ctx.routing_weight_sums is not None:
                    ctx.routing_weight_sums[li].scatter_add_(1, idx, gate)
                    ctx.routing_selection_sums[li].scatter_add_(1, idx, torch.ones_like(gate))
            else:
                fc1_t, fc1_b, fc2_t, fc2_b = lw.ffn
                x.add_(torch.addmm(fc2_b, lw.act(torch.addmm(fc1_b, y, fc1_t)), fc2_t))
        y = F.layer_norm(x, (d,), *w.ln_f)
        return torch.addmm(w.head_b, y, w.head_t).view(b, h, -1)
