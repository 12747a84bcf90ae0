"""Sparse Mixture-of-Experts feed-forward block (Mixtral-style top-k routing) and its dense twin.

Routing, per token x:  g = softmax(x W_r) over N experts,  S = top-k(g),  g~ = g|S / sum(g|S),
y = sum_{i in S} g~_i E_i(x),  E_i(x) = W2_i act(W1_i x + b1_i) + b2_i;  with a shared expert
(``shared_hidden`` > 0, DeepSeekMoE's "shared expert isolation") y += E_s(x), a dense FFN every token
runs, so knowledge all scenarios use (following a car, braking to a stop) need not be learned by
every routed expert again.

Implementations of the same function, one per use:

* :meth:`SparseMoE.forward` - training and batched evaluation. Truly sparse: the (token, expert)
  assignments are grouped per expert and each expert runs only on its own tokens
  (``index_select`` -> two matmuls -> ``index_add_``), so top-2 of 8 costs about a quarter of all 8.
* the C kernel (:mod:`kdp_lerobot.policy.native`) - the CPU fast path of inference: per token the
  top-k, then each expert once on exactly the tokens that chose it (tests compare it with this module).
* :meth:`SparseMoE.forward_reference` - a readable loop over tokens; used only by the tests to check
  the fast paths.

Router inputs (``router_input``, docs/policy.md "Routing designs"): ``"token"`` routes each token
by ``x W_r``; ``"scene"`` routes each *sample* once by ``s W_r`` (s: the scene encoding [B, d]), so its
experts serve all its tokens (the :class:`RouterOutput` then has leading shape [B], one row per
sample); ``"token+scene"`` adds the scene logits ``s W_s`` to every token's logits; ``"task"`` picks
the token router of the sample's knowledge category, ``x W_r[c]``.

Expert weights are stored stacked (``w1[N, d, h]`` ...) rather than as N ``nn.Linear`` modules so
that every path indexes the same tensors without Python-level module lookups.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

ACTIVATIONS = {"silu": F.silu, "gelu": F.gelu, "relu": F.relu}

@dataclass
class RouterOutput:
    """What one MoE layer's router decided for a batch of tokens (training path).

    Leading shape [...] = the tokens' ([B, H] from the denoiser) for per-token designs, [B] (one
    decision per sample, serving all its tokens) for ``router_input="scene"``.
    """

    #: Full softmax over experts, float32, [..., N]. Carries gradient (balance and MI losses).
    probs: Tensor
    #: Chosen experts, [..., k].
    topk_idx: Tensor
    #: Renormalized weights of the chosen experts, [..., k] (sum to 1 over k).
    topk_weight: Tensor

    def per_token(self, batch: int, tokens: int) -> tuple[Tensor, Tensor]:
        """(topk_idx, topk_weight) as [batch, tokens, k]: per-sample routing repeated over the tokens."""
        k = self.topk_idx.shape[-1]
        idx, w = self.topk_idx.reshape(batch, -1, k), self.topk_weight.reshape(batch, -1, k)
        if idx.shape[1] == 1 and tokens != 1:
            idx, w = idx.expand(batch, tokens, k), w.expand(batch, tokens, k)
        return idx, w


class SparseMoE(nn.Module):
    """Top-k MoE feed-forward. ``router_input``: what the router reads (module docstring);
    ``n_categories``: the categories of the ``"task"`` design (one router each)."""

    def __init__(self, dim: int, hidden: int, n_experts: int, top_k: int, activation: str = "silu",
                 router_input: str = "token", n_categories: int = 0, detach_input: bool = False,
                 shared_hidden: int = 0):
        super().__init__()
        # True: the routers read their input through a stop-gradient (KDPConfig.router_detach).
        self.detach_input = detach_input
        self.dim, self.hidden, self.n_experts, self.top_k = dim, hidden, n_experts, top_k
        self.activation_name = activation
        self.act = ACTIVATIONS[activation]
        self.router_input = router_input
        if router_input == "task":
            if n_categories < 1:
                raise ValueError("router_input='task' needs n_categories >= 1")
            # One bias-free router per knowledge category, [J, N, d] (nn.Linear's [out, in] each).
            self.task_router = nn.Parameter(torch.empty(n_categories, n_experts, dim))
        elif router_input in ("token", "scene", "token+scene"):
            # Mixtral: the router is a bias-free linear map to one logit per expert. For "scene" it
            # reads the scene encoding instead of the token.
            self.router = nn.Linear(dim, n_experts, bias=False)
            if router_input == "token+scene":
                self.scene_router = nn.Linear(dim, n_experts, bias=False)
        else:
            raise ValueError(f"unknown router_input {router_input!r}")
        self.w1 = nn.Parameter(torch.empty(n_experts, dim, hidden))
        self.b1 = nn.Parameter(torch.zeros(n_experts, hidden))
        self.w2 = nn.Parameter(torch.empty(n_experts, hidden, dim))
        self.b2 = nn.Parameter(torch.zeros(n_experts, dim))
        # The shared expert, outside the routing (no gate): every token runs it.
        self.shared = DenseFFN(dim, shared_hidden, activation) if shared_hidden > 0 else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Same init as the rest of the denoiser (diffusion_policy's TransformerForDiffusion): N(0, 0.02).
        routers = [getattr(self, n).weight for n in ("router", "scene_router") if hasattr(self, n)]
        if hasattr(self, "task_router"):
            routers.append(self.task_router)
        shared = [] if self.shared is None else [self.shared.fc1, self.shared.fc2]
        for w in (self.w1, self.w2, *routers, *(layer.weight for layer in shared)):
            nn.init.normal_(w, mean=0.0, std=0.02)
        for b in (self.b1, self.b2, *(layer.bias for layer in shared)):
            nn.init.zeros_(b)

    def expert_parameter_count(self) -> int:
        """Parameters of one expert (what top-k routing leaves inactive per unused expert)."""
        return 2 * self.dim * self.hidden + self.hidden + self.dim

    # ---------------------------------------------------------------------------------------------
    # Routing.
    # ---------------------------------------------------------------------------------------------
    def route(self, x2d: Tensor) -> RouterOutput:
        """Token routing of rows x2d [R, d] (``"token"``)."""
        # Softmax in float32: the balance and MI losses take logs of (averages of) these.
        return self._topk(self.logits(x2d).float().softmax(dim=-1))

    def _topk(self, probs: Tensor) -> RouterOutput:
        topk_weight, topk_idx = probs.topk(self.top_k, dim=-1)
        topk_weight = topk_weight / topk_weight.sum(dim=-1, keepdim=True)
        return RouterOutput(probs=probs, topk_idx=topk_idx, topk_weight=topk_weight)

    def scene_logits(self, scene: Tensor) -> Tensor:
        """The logits the scene encoding [B, d] adds per sample, [B, N] (``"scene"``: all of them;
        ``"token+scene"``: the scene router's part). Constant over a decision's tokens and steps."""
        return (self.router if self.router_input == "scene" else self.scene_router)(scene)

    def logits(self, x: Tensor, scene: Tensor | None = None, category: Tensor | None = None) -> Tensor:
        """Router logits: [..., N] for the token designs (x [B, T, d] for "token+scene" and "task"),
        [B, N] for "scene"."""
        mode = self.router_input
        if self.detach_input:
            x = x.detach()
            scene = scene.detach() if scene is not None else None
        if mode == "token":
            return self.router(x)
        if mode == "task":
            if category is None:
                raise ValueError("router_input='task' needs the knowledge category of every sample")
            return torch.einsum("btd,bnd->btn", x, self.task_router[category])
        if scene is None:
            raise ValueError(f"router_input={mode!r} needs the scene encoding")
        if mode == "scene":
            return self.scene_logits(scene)
        return self.router(x) + self.scene_logits(scene).unsqueeze(1)

    # ---------------------------------------------------------------------------------------------
    # Training path: grouped sparse dispatch.
    # ---------------------------------------------------------------------------------------------
    def forward(self, x: Tensor, scene: Tensor | None = None, category: Tensor | None = None
                ) -> tuple[Tensor, RouterOutput]:
        """x: [..., d] ([B, T, d] unless "token"); scene [B, d]; category [B] -> (y [..., d], router
        output with leading shape [...], or [B] for "scene")."""
        lead = x.shape[:-1]
        x2d = x.reshape(-1, self.dim)
        if self.router_input == "token":
            routing = self.route(x2d)
            idx, w = routing.topk_idx, routing.topk_weight
            out_lead = lead
        else:
            routing = self._topk(self.logits(x, scene, category).float().softmax(dim=-1))
            out_lead = routing.probs.shape[:-1]
            # Per sample ("scene"): each sample's k experts serve all its tokens.
            idx, w = (t.reshape(-1, self.top_k) for t in routing.per_token(x.shape[0], x.shape[1]))
        y = self._dispatch(x2d, idx, w.to(x.dtype))
        if self.shared is not None:
            y = y + self.shared(x2d)[0]
        return y.view(*lead, self.dim), RouterOutput(
            probs=routing.probs.view(*out_lead, self.n_experts),
            topk_idx=routing.topk_idx.view(*out_lead, self.top_k),
            topk_weight=routing.topk_weight.view(*out_lead, self.top_k),
        )

    def _dispatch(self, x2d: Tensor, topk_idx: Tensor, topk_weight: Tensor) -> Tensor:
        """Run each expert on exactly the tokens routed to it and scatter-add the weighted results."""
        k = topk_idx.shape[-1]
        flat_expert = topk_idx.reshape(-1)  # assignment a = token * k + slot
        order = torch.argsort(flat_expert, stable=True)
        token_of = order // k
        weight_of = topk_weight.reshape(-1, 1)[order]
        counts = torch.bincount(flat_expert, minlength=self.n_experts).tolist()
        out = torch.zeros_like(x2d)
        start = 0
        for e, count in enumerate(counts):
            if count == 0:
                continue
            tokens = token_of[start : start + count]
            h = self.act(torch.addmm(self.b1[e], x2d.index_select(0, tokens), self.w1[e]))
            y = torch.addmm(self.b2[e], h, self.w2[e]) * weight_of[start : start + count]
            out.index_add_(0, tokens, y)
            start += count
        return out

    # ---------------------------------------------------------------------------------------------
    # Reference path (tests only).
    # ---------------------------------------------------------------------------------------------
    def forward_reference(self, x: Tensor, scene: Tensor | None = None, category: Tensor | None = None) -> Tensor:
        """Token-by-token loop straight from the equations; slow, for checking the fast paths."""
        x2d = x.reshape(-1, self.dim)
        if self.router_input == "token":
            logits = x2d @ self.router.weight.T
        elif self.router_input == "task":
            logits = torch.stack([x[b] @ self.task_router[c].T for b, c in enumerate(category.tolist())])
        else:
            s = scene @ (self.router if self.router_input == "scene" else self.scene_router).weight.T  # [B, N]
            tok = x @ self.router.weight.T if self.router_input == "token+scene" else 0.0
            logits = tok + s[:, None, :].expand(x.shape[0], x.shape[1], -1)
        probs = torch.softmax(logits.reshape(-1, self.n_experts), dim=-1)
        out = torch.zeros_like(x2d)
        for t in range(x2d.shape[0]):
            weights, experts = probs[t].topk(self.top_k)
            weights = weights / weights.sum()
            for w, e in zip(weights, experts.tolist(), strict=True):
                h = self.act(x2d[t] @ self.w1[e] + self.b1[e])
                out[t] += w * (h @ self.w2[e] + self.b2[e])
            if self.shared is not None:
                h = self.act(x2d[t] @ self.shared.fc1.weight.T + self.shared.fc1.bias)
                out[t] += h @ self.shared.fc2.weight.T + self.shared.fc2.bias
        return out.view_as(x)


class DenseFFN(nn.Module):
    """Dense feed-forward block (``use_moe=False``): Linear -> act -> Linear."""

    def __init__(self, dim: int, hidden: int, activation: str = "silu"):
        super().__init__()
        self.dim, self.hidden = dim, hidden
        self.act = ACTIVATIONS[activation]
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> tuple[Tensor, None]:
        return self.fc2(self.act(self.fc1(x))), None


# -------------------------------------------------------------------------------------------------
# Routing regularizers.
# -------------------------------------------------------------------------------------------------
def selection_fractions(topk_idx: Tensor, n_experts: int) -> Tensor:
    """f_i: share of all (token, slot) assignments that went to expert i. Sums to 1. No gradient."""
    counts = torch.bincount(topk_idx.reshape(-1), minlength=n_experts).float()
    return counts / counts.sum().clamp_min(1.0)


def balance_loss(routing: RouterOutput) -> Tensor:
    """Switch-Transformer load balancing: N * sum_i f_i * P_i.

    Per-sample routing (``"scene"``, probs [B, N]): one decision serves the sample's H tokens, and
    every sample has H tokens, so the per-sample f and P equal the per-token ones (the same loss as
    the routing repeated over the tokens; a test checks it).

    f_i (selection fractions) has no gradient, P_i (mean router probability) has, so the gradient
    pushes probability away from over-selected experts. It equals 1 when routing is uniform. The
    paper's entropy of the selection frequencies has no gradient (it only counts indicator values), so
    it is logged (:func:`selection_entropy`) but not optimized.
    """
    n = routing.probs.shape[-1]
    f = selection_fractions(routing.topk_idx, n)
    p = routing.probs.reshape(-1, n).mean(dim=0)
    return n * torch.sum(f * p)


def selection_entropy(routing: RouterOutput) -> Tensor:
    """Entropy (nats) of the selection fractions, -sum_i f_i log f_i; log(N) when balanced."""
    f = selection_fractions(routing.topk_idx, routing.probs.shape[-1])
    return -(f * torch.log(f.clamp_min(1e-12))).sum()


def mutual_information(routing: RouterOutput, knowledge: Tensor | None) -> Tensor:
    """I(K, E) between the knowledge category of a sample and the expert, from router probabilities.

    p(K) is uniform over the categories present in the batch (as in the paper); p(E | K = j) is the
    router probability averaged over the tokens of all samples of category j; p(E) = mean_j p(E | j);
    I = mean_j sum_E p(E | j) log(p(E | j) / p(E)). Differentiable in the router probabilities.
    Zero when ``knowledge`` is None or the batch holds fewer than 2 categories (I is 0 then anyway).

    routing.probs: [B, ..., N] ([B, N] for per-sample routing: the per-sample mean is the row
    itself); knowledge: [B] integer categories.
    """
    probs = routing.probs
    zero = probs.new_zeros(())
    if knowledge is None:
        return zero
    knowledge = knowledge.reshape(-1).to(probs.device)
    categories, inverse = torch.unique(knowledge, return_inverse=True)
    if categories.numel() < 2:
        return zero
    per_sample = probs.reshape(probs.shape[0], -1, probs.shape[-1]).mean(dim=1)  # [B, N]
    one_hot = F.one_hot(inverse, categories.numel()).to(per_sample.dtype)  # [B, J]
    p_e_given_k = (one_hot.T @ per_sample) / one_hot.sum(dim=0)[:, None]  # [J, N]
    p_e = p_e_given_k.mean(dim=0, keepdim=True)
    eps = 1e-9
    kl = (p_e_given_k * (torch.log(p_e_given_k + eps) - torch.log(p_e + eps))).sum(dim=-1)
    return kl.mean()


def max_mutual_information(n_categories: int, n_experts: int) -> float:
    """Upper bound of :func:`mutual_information`: log(min(J, N))."""
    return math.log(min(n_categories, n_experts))
