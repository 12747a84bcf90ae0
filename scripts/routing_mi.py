"""Scenario-level expert specialization from a ``kdp-analyze`` activation file.

    .venv/bin/python scripts/routing_mi.py outputs/analysis/kdp_scene_mi1/activation.json

Reads each scenario's mean routing weight per expert (``scenario_mean``: averaged over layers,
decisions and episodes of closed-loop rollouts) and prints I(K, E) with the scenarios equally
likely, P(e | k) = that scenario's normalized mean weights, and, per scenario, its most specific
expert: the one with the largest ratio of its weight there to its largest weight in any other
scenario (the goal asks for a ratio of at least 2 in every scenario).

The same per MoE layer follows (``scenario_per_layer``): expert e of one layer and expert e of
another are different weights, so the pooled figure mixes unrelated units wherever the layers'
routers give the scenarios different experts.
"""

from __future__ import annotations

import json
import math
import sys


def specialization(means: dict[str, list[float]]) -> tuple[float, float, dict[str, tuple[float, int, float, float]]]:
    """I(K, E) and H(E) of scenario -> mean expert weights (scenarios equally likely), and per
    scenario its most specific expert: (ratio, expert index, weight there, largest weight elsewhere)."""
    names = list(means)
    p = {k: [w / sum(v) for w in v] for k, v in means.items()}
    n_e = len(next(iter(p.values())))
    pe = [sum(p[k][e] for k in names) / len(names) for e in range(n_e)]
    mi = sum(p[k][e] / len(names) * math.log(p[k][e] / pe[e]) for k in names for e in range(n_e) if p[k][e] > 0)
    h = -sum(w * math.log(w) for w in pe if w > 0)
    best = {}
    for k in names:
        ratios = []
        for e in range(n_e):
            elsewhere = max(p[o][e] for o in names if o != k)
            ratios.append((p[k][e] / max(elsewhere, 1e-9), e, p[k][e], elsewhere))
        best[k] = max(ratios)
    return mi, h, best


def main(path: str) -> None:
    activation = json.loads(open(path).read())
    means = activation["scenario_mean"]
    names = list(means)
    n_e = len(next(iter(means.values())))
    mi, h, best = specialization(means)
    print(f"I(K, E) from scenario-level mean weights: {mi:.3f} nats (max ln {len(names)} = {math.log(len(names)):.3f})")
    print(f"H(E), entropy of the mean weights over all scenarios: {h:.3f} nats (max ln {n_e} = {math.log(n_e):.3f})")
    print("| scenario | most specific expert | weight there | largest weight elsewhere | ratio |")
    print("|---|---|---|---|---|")
    for k, (ratio, e, there, elsewhere) in best.items():
        print(f"| {k} | {e + 1} | {there:.3f} | {elsewhere:.3f} | {min(ratio, 999):.2f} |")
    per_layer = activation.get("scenario_per_layer")
    if per_layer:
        print()
        print("| MoE layer | I(K, E) (nats) | H(E) (nats) | " + " | ".join(f"{k}: expert, ratio" for k in names) + " |")
        print("|---|---|---|" + "---|" * len(names))
        for layer in range(len(per_layer[names[0]])):
            mi, h, best = specialization({k: per_layer[k][layer] for k in names})
            cells = " | ".join(f"{best[k][1] + 1}, {min(best[k][0], 999):.2f}" for k in names)
            print(f"| {layer + 1} | {mi:.3f} | {h:.3f} | {cells} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: routing_mi.py ACTIVATION_JSON (written by kdp-analyze)")
    main(sys.argv[1])
