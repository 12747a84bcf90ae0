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

from kdp_lerobot.evaluation.analysis import specialization


def main(path: str) -> None:
    activation = json.loads(open(path).read())
    means = activation["scenario_mean"]
    names = list(means)
    n_e = len(next(iter(means.values())))
    pooled = specialization(means)
    mi, h, best = pooled["mi"], pooled["entropy"], pooled["most_specific"]
    print(f"I(K, E) from scenario-level mean weights: {mi:.3f} nats (max ln {len(names)} = {math.log(len(names)):.3f})")
    print(f"H(E), entropy of the mean weights over all scenarios: {h:.3f} nats (max ln {n_e} = {math.log(n_e):.3f})")
    print("| scenario | most specific expert | weight there | largest weight elsewhere | ratio |")
    print("|---|---|---|---|---|")
    for k, b in best.items():
        print(f"| {k} | {b['expert'] + 1} | {b['weight']:.3f} | {b['elsewhere']:.3f} | {b['ratio']:.2f} |")
    per_layer = activation.get("scenario_per_layer")
    if per_layer:
        print()
        print("| MoE layer | I(K, E) (nats) | H(E) (nats) | " + " | ".join(f"{k}: expert, ratio" for k in names) + " |")
        print("|---|---|---|" + "---|" * len(names))
        for layer in range(len(per_layer[names[0]])):
            one = specialization({k: per_layer[k][layer] for k in names})
            cells = " | ".join(f"{b['expert'] + 1}, {b['ratio']:.2f}" for b in one["most_specific"].values())
            print(f"| {layer + 1} | {one['mi']:.3f} | {one['entropy']:.3f} | {cells} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: routing_mi.py ACTIVATION_JSON (written by kdp-analyze)")
    main(sys.argv[1])
