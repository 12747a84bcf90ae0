"""Recording which experts the router activates, for the expert-activation analysis.

Use through :meth:`KDPPolicy.capture_routing`::

    with policy.capture_routing() as rec:
        for step in episode:
            action = policy.select_action(obs)   # one record per denoising run (decision)
    weights = rec.stack()                        # [decisions, B, n_layer, n_experts]

Per decision, per observation in the batch and per MoE layer, a record holds the router's
renormalized top-k weight of each expert averaged over the ``horizon`` action tokens and all
denoising steps of that decision (tokens that did not select an expert contribute 0), so each
[n_experts] row sums to 1. ``selection`` is the share of (token, step) pairs that selected each expert,
summing to top_k. Averaging ``weights`` over decisions gives the scenario-level activation; plotting
it over decisions gives the temporal pattern. Nothing is recorded, and nothing is computed, outside
the context manager.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor


@dataclass
class RoutingRecord:
    #: [B, n_layer, n_experts], rows sum to 1.
    weights: Tensor
    #: [B, n_layer, n_experts], rows sum to top_k.
    selection: Tensor


@dataclass
class RoutingRecorder:
    n_layer: int
    n_experts: int
    top_k: int
    records: list[RoutingRecord] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.records)

    def add(self, weight_sums: list[Tensor], selection_sums: list[Tensor], batch_size: int, count: int) -> None:
        """Accumulators [B*H, N] per layer, summed over ``count`` = horizon * steps (token, step) pairs."""

        def per_layer(sums: list[Tensor]) -> Tensor:
            rows = [s.view(batch_size, -1, self.n_experts).sum(dim=1) / count for s in sums]
            return torch.stack(rows, dim=1).clone()  # clone: leave inference mode's tensors behind

        self.records.append(RoutingRecord(per_layer(weight_sums), per_layer(selection_sums)))

    def stack(self, kind: str = "weights") -> Tensor:
        """All records as one tensor [decisions, B, n_layer, n_experts] (``kind``: weights/selection)."""
        if kind not in ("weights", "selection"):
            raise ValueError(f"kind must be 'weights' or 'selection'. Got {kind!r}.")
        if not self.records:
            return torch.zeros(0, 0, self.n_layer, self.n_experts)
        return torch.stack([getattr(r, kind) for r in self.records])

    def clear(self) -> None:
        self.records.clear()
