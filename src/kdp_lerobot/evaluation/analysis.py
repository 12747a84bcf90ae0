"""Expert-activation analysis from closed-loop rollouts, and rollout GIFs.

    kdp-analyze --policy CKPT --episodes 5 --out docs/figures

For each scenario, runs ``--episodes`` episodes with the policy (one env, so the recorder's batch is
1) inside ``KDPPolicy.capture_routing()`` and writes:

- ``temporal_activation.png``: experts x decision step, one panel per scenario (first episode),
  the router's renormalized top-k weight per expert averaged over MoE layers, action tokens and
  denoising steps (the paper's "activation probability");
- ``scenario_activation.png``: experts x scenarios, the same weights averaged over all decisions
  of all episodes;
- ``scenario_activation_layers.png``: the same, one panel per MoE layer. Expert e of one layer and
  expert e of another are different weights with nothing in common but the index, so the pooled
  figure mixes unrelated units wherever the layers' routers give the scenarios different experts;
  the training loss's I(K, E) is per layer too (its mean over layers);
- ``rollout_<scenario>.gif``: the first episode, rendered;
- ``activation.json``: the numbers behind the plots, and :func:`specialization` of the pooled and of
  each layer's scenario means (``specialization``).

``--scenarios Route`` (alone or beside scenarios) drives ``--episodes`` continuous routes
(``kdp_lerobot/Route-v0``, seeds ``--seed + i``, ``--batch-envs`` of them in lockstep with a
sampler seeded per route, as ``kdp-benchmark`` does) and writes, per decision, the mean weight per
expert (over layers) with the block the ego is in or approaching (``info["block_index"]``,
``info["block_type"]``) and whether it is inside that block yet:

- ``route_activation.png``: experts x decisions along the first route, the blocks marked above it
  (trained blocks filled, blocks absent from the dataset hatched);
- ``route_activation_blocks.png``: block types x experts, the mean weight over the decisions
  inside blocks of that type on all routes;
- ``route_activation.json``: the per-decision records, each route's blocks, the per-block-type
  means, and the cosine similarity of each unseen block type's mean to each trained one's.
``--route-driver expert``: the rule expert drives and the policy is only asked at every decision
(its actions discarded), so its routing is seen in every block even when it would not get there
itself; the figures are then ``route_activation_expert_driven*.png``.
No GIF for routes (thousands of frames).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from kdp_lerobot import spec
from kdp_lerobot.evaluation.metrics import EVAL_SEED_BASE


def specialization(means: dict[str, list[float]]) -> dict:
    """Scenario-level specialization of scenario -> mean expert weights, the scenarios equally likely:
    ``mi`` I(K, E) and ``entropy`` H(E) in nats, with P(e | k) the scenario's normalized weights, and
    per scenario its most specific expert (``expert``, 0-based; ``ratio`` of its weight there,
    ``weight``, to its largest weight in any other scenario, ``elsewhere``; the ratio is capped at
    999, an expert no other scenario uses; among ties the heavier one)."""
    names = list(means)
    if len(names) < 2:
        raise ValueError(f"specialization compares scenarios: needs at least two, got {names}")
    p = np.stack([np.asarray(means[k], dtype=np.float64) for k in names])
    p = p / p.sum(axis=1, keepdims=True)  # [K, E]
    pe = p.mean(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        mi = float(np.where(p > 0, p * np.log(p / pe), 0.0).sum() / len(names))
    entropy = float(-(pe[pe > 0] * np.log(pe[pe > 0])).sum())
    best = {}
    for i, k in enumerate(names):
        elsewhere = np.delete(p, i, axis=0).max(axis=0)
        ratio = np.minimum(p[i] / np.maximum(elsewhere, 1e-9), 999.0)
        e = max(range(len(ratio)), key=lambda j: (ratio[j], p[i, j]))  # ties (unused elsewhere): the heavier
        best[k] = {"expert": e, "ratio": float(ratio[e]), "weight": float(p[i, e]), "elsewhere": float(elsewhere[e])}
    return {"mi": mi, "entropy": entropy, "most_specific": best}


def rollout_routing(actor, env, seed: int, render: bool = False):
    """One episode with routing capture: (weights [T, n_layer, n_experts], frames, info)."""
    policy = actor.policy
    actor.reset([seed])
    obs, info = env.reset(seed=seed)
    frames = [env.render()] if render else []
    with policy.capture_routing() as rec:
        while True:
            action = actor.act([env], [obs])[0]
            obs, _, term, trunc, info = env.step(action)
            if render:
                frames.append(env.render())
            if term or trunc:
                break
    weights = rec.stack("weights")[:, 0].numpy()  # batch of one
    return weights, frames, info


def save_gif(frames: list[np.ndarray], path: Path, fps: int = 10, scale: float = 0.5) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    if scale != 1.0:
        size = (int(images[0].width * scale), int(images[0].height * scale))
        images = [im.resize(size, Image.BILINEAR) for im in images]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=True)


def plot_temporal(temporal: dict[str, np.ndarray], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(temporal), 1, figsize=(10, 2.2 * len(temporal)), squeeze=False)
    for ax, (sc, w) in zip(axes[:, 0], temporal.items()):
        im = ax.imshow(w.T, aspect="auto", origin="lower", cmap="viridis", vmin=0.0, vmax=max(0.5, float(w.max())),
                       interpolation="nearest")
        ax.set_title(f"{sc}: expert activation over one episode")
        ax.set_ylabel("expert")
        ax.set_yticks(range(w.shape[1]), [str(i + 1) for i in range(w.shape[1])])
        fig.colorbar(im, ax=ax, label="weight")
    axes[-1, 0].set_xlabel("decision step (10 per second)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scenario(scenario_mean: dict[str, np.ndarray], path: Path,
                  title: str = "scenario-level expert activation (mean over decisions, layers)") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(scenario_mean)
    m = np.stack([scenario_mean[n] for n in names])  # [S, E]
    fig, ax = plt.subplots(figsize=(8, 0.8 * len(names) + 1.5))
    im = ax.imshow(m, aspect="auto", cmap="viridis", vmin=0.0)
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", color="w" if m[i, j] < m.max() * 0.6 else "k")
    ax.set_xticks(range(m.shape[1]), [str(j + 1) for j in range(m.shape[1])])
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("expert")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label="weight")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scenario_layers(per_layer: dict[str, np.ndarray], path: Path, mi: list[float] | None = None) -> None:
    """One experts x scenarios panel per MoE layer, each titled with that layer's I(K, E) ``mi[layer]``
    where given (None: one scenario, which has none)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(per_layer)
    n_layer = len(per_layer[names[0]])
    fig, axes = plt.subplots(n_layer, 1, figsize=(8, (0.6 * len(names) + 1.0) * n_layer), squeeze=False)
    for layer, ax in enumerate(axes[:, 0]):
        m = np.stack([np.asarray(per_layer[n][layer]) for n in names])  # [S, E]
        ax.imshow(m, aspect="auto", cmap="viridis", vmin=0.0, vmax=1.0)
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", color="w" if m[i, j] < 0.6 else "k",
                        fontsize=8)
        ax.set_xticks(range(m.shape[1]), [str(j + 1) for j in range(m.shape[1])])
        ax.set_yticks(range(len(names)), names)
        ax.set_title(f"MoE layer {layer + 1}" + (f": I(K, E) = {mi[layer]:.3f} nats" if mi else ""), fontsize=10)
    axes[-1, 0].set_xlabel("expert")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def analyze(actor, scenarios: list[str], episodes: int, out: Path, seed: int = EVAL_SEED_BASE,
            gif: bool = True, progress: bool = True) -> dict:
    from tqdm import tqdm

    from kdp_lerobot.evaluation.benchmark import make_env

    if not getattr(actor.policy.config, "use_moe", False):
        raise ValueError("expert-activation analysis needs a kdp policy with use_moe=True")
    out.mkdir(parents=True, exist_ok=True)
    temporal, scenario_mean, per_layer, outcomes = {}, {}, {}, {}
    with tqdm(total=episodes * len(scenarios), desc="routing analysis", disable=not progress) as bar:
        for sc in scenarios:
            env = make_env(spec.env_id(sc), actor, render_mode="rgb_array" if gif else None)
            all_w = []
            for i in range(episodes):
                w, frames, info = rollout_routing(actor, env, seed + i, render=gif and i == 0)
                all_w.append(w)
                outcomes.setdefault(sc, []).append(info["termination"] or "time_limit")
                if i == 0:
                    temporal[sc] = w.mean(axis=1)  # [T, E], mean over layers
                    if gif:
                        save_gif(frames, out / f"rollout_{sc.lower()}.gif")
                bar.update(1)
            cat = np.concatenate(all_w)  # [sum T, L, E]
            scenario_mean[sc] = cat.mean(axis=(0, 1))
            per_layer[sc] = cat.mean(axis=0)
            env.close()
    plot_temporal(temporal, out / "temporal_activation.png")
    plot_scenario(scenario_mean, out / "scenario_activation.png")
    n_layer = next(iter(per_layer.values())).shape[0]
    several = len(scenarios) > 1  # specialization compares scenarios
    layers = ([specialization({k: v[layer] for k, v in per_layer.items()}) for layer in range(n_layer)]
              if several else None)
    plot_scenario_layers(per_layer, out / "scenario_activation_layers.png",
                         [x["mi"] for x in layers] if several else None)
    result = {
        "seeds": f"{seed}..{seed + episodes - 1} per scenario",
        "outcomes": outcomes,
        "scenario_mean": {k: v.tolist() for k, v in scenario_mean.items()},
        "scenario_per_layer": {k: v.tolist() for k, v in per_layer.items()},
        "temporal_first_episode": {k: v.tolist() for k, v in temporal.items()},
        "specialization": {"pooled": specialization(scenario_mean) if several else None, "per_layer": layers},
    }
    (out / "activation.json").write_text(json.dumps(result, indent=1))
    return result


# -- continuous routes (kdp_lerobot/Route-v0): expert activation along the block sequence
ROUTE_ENV = "kdp_lerobot/Route-v0"


def rollout_routes(actor, envs, seeds: list[int], driver=None) -> list[tuple[np.ndarray, list[dict], dict]]:
    """One route per env (seeded), stepped in lockstep as ``kdp-benchmark`` does (one batched policy
    call per decision, a per-episode sampler generator), with routing capture. Per route:
    (weights [decisions, n_layer, n_experts], one record per decision of the state it was made in,
    the final info).

    A decision is a policy call that ran the denoiser (a new record in the recorder); its record holds
    the block of the observation it was made from (the reset's or the previous step's info). A finished
    route keeps feeding its last observation until all are done; those decisions are dropped.
    ``driver`` (an actor, e.g. ``ExpertActor``): it drives instead, the policy is still asked at every
    decision (so its routing is recorded along the driver's path) and its actions are discarded.
    """
    policy = actor.policy
    actor.reset(list(seeds))
    obs, infos = map(list, zip(*(env.reset(seed=s) for env, s in zip(envs, seeds))))
    n = len(envs)
    done = [False] * n
    records: list[list[dict]] = [[] for _ in range(n)]
    rows: list[list[int]] = [[] for _ in range(n)]  # the recorder's decision index of each record
    step = 0
    with policy.capture_routing() as rec:
        while not all(done):
            before = len(rec)
            state = []
            for env, info in zip(envs, infos):
                u, k = env.unwrapped, int(info["block_index"])
                blk, s = u.blocks[k], float(u.ego.s)
                state.append({"step": step, "block_index": k, "block_type": info["block_type"],
                              "in_block": bool(blk.s_start <= s < blk.s_end), "s": round(s, 2)})
            actions = actor.act(envs, obs)
            if driver is not None:
                actions = driver.act(envs, obs)
            decided = len(rec) > before  # the denoiser ran (with n_action_steps > 1 a call may replay a plan)
            for i, env in enumerate(envs):
                if done[i]:
                    continue
                if decided:
                    records[i].append(state[i])
                    rows[i].append(len(rec) - 1)
                obs[i], _, term, trunc, infos[i] = env.step(actions[i])
                done[i] = bool(term or trunc)
            step += 1
    weights = rec.stack("weights").numpy()  # [decisions, B, n_layer, n_experts]
    return [(weights[rows[i], i], records[i], infos[i]) for i in range(n)]


def _route_blocks(env, records: list[dict]) -> list[dict]:
    """The route's blocks, with the decisions at which the ego entered and left each (None: never)."""
    from kdp_lerobot.env.route import TRAINED_BLOCKS

    s = np.array([r["s"] for r in records])
    out = []
    for b in env.unwrapped.blocks:
        enter, leave = np.flatnonzero(s >= b.s_start), np.flatnonzero(s >= b.s_end)
        out.append({"index": b.index, "type": b.kind, "variant": b.variant, "trained": b.kind in TRAINED_BLOCKS,
                    "s_start": round(float(b.s_start), 1), "s_end": round(float(b.s_end), 1),
                    "enter_decision": int(enter[0]) if enter.size else None,
                    "exit_decision": int(leave[0]) if leave.size else None})
    return out


def plot_route(w: np.ndarray, blocks: list[dict], path: Path, title: str) -> None:
    """Experts x decisions along one route, its blocks drawn as a band above (unseen ones hatched)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch, Rectangle

    n = len(w)
    fig, (band, ax) = plt.subplots(2, 1, figsize=(12, 3.8), sharex=True, gridspec_kw={"height_ratios": [1, 5]})
    band.set_xlim(-0.5, n - 0.5)
    band.set_ylim(0, 1)
    band.axis("off")
    for b in blocks:
        if b["enter_decision"] is None:
            continue
        x0 = b["enter_decision"] - 0.5
        x1 = (b["exit_decision"] if b["exit_decision"] is not None else n) - 0.5
        band.add_patch(Rectangle((x0, 0.05), x1 - x0, 0.9, facecolor="tab:blue" if b["trained"] else "tab:orange",
                                 hatch=None if b["trained"] else "///", edgecolor="k", alpha=0.8))
        band.text((x0 + x1) / 2, 0.5, b["type"], ha="center", va="center", fontsize=8, fontweight="bold")
        for x in (x0, x1) if b["exit_decision"] is not None else (x0,):
            ax.axvline(x, color="w", lw=1.0, ls="--")
    band.legend(handles=[Patch(facecolor="tab:blue", edgecolor="k", label="trained block"),
                         Patch(facecolor="tab:orange", hatch="///", edgecolor="k", label="unseen block")],
                loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, fontsize=8, frameon=False)
    band.set_title(title, loc="left", fontsize=10)
    im = ax.imshow(w.T, aspect="auto", origin="lower", cmap="viridis", vmin=0.0, vmax=max(0.5, float(w.max())),
                   interpolation="nearest")
    ax.set_ylabel("expert")
    ax.set_yticks(range(w.shape[1]), [str(i + 1) for i in range(w.shape[1])])
    ax.set_xlabel("decision (10 per second); dashed: block entry and exit, connectors between")
    fig.colorbar(im, ax=[band, ax], label="weight", fraction=0.03, pad=0.01)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def plot_block_types(means: dict[str, list[float]], counts: dict[str, int], path: Path) -> None:
    from kdp_lerobot.env.route import TRAINED_BLOCKS

    names = list(means)
    labels = [f"{k} ({'trained' if k in TRAINED_BLOCKS else 'unseen'}, {counts[k]} dec.)" for k in names]
    plot_scenario({lab: np.asarray(means[k]) for lab, k in zip(labels, names)}, path,
                  title="expert activation per block type (mean over decisions inside the blocks)")


def _cosine(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))


def analyze_routes(actor, episodes: int, out: Path, seed: int = EVAL_SEED_BASE, config: dict | None = None,
                   progress: bool = True, json_path: Path | None = None, batch_envs: int = 1,
                   driver: str = "policy") -> dict:
    """Expert activation along ``episodes`` routes (seeds ``seed + i``, ``batch_envs`` stepped together);
    see the module docstring. ``driver="expert"``: the rule expert drives, the policy is only asked."""
    from tqdm import tqdm

    from kdp_lerobot.env.route import BLOCK_TYPES, NEW_BLOCKS, TRAINED_BLOCKS
    from kdp_lerobot.evaluation.benchmark import make_env

    if not getattr(actor.policy.config, "use_moe", False):
        raise ValueError("expert-activation analysis needs a kdp policy with use_moe=True")
    if batch_envs < 1:
        raise ValueError(f"batch_envs must be >= 1, got {batch_envs}")
    if driver not in ("policy", "expert"):
        raise ValueError(f"driver must be 'policy' or 'expert', got {driver!r}")
    if driver == "expert":
        from kdp_lerobot.evaluation.benchmark import ExpertActor

        expert = ExpertActor()
    out.mkdir(parents=True, exist_ok=True)
    kwargs = {"config": config} if config else {}
    t_start = time.perf_counter()
    routes, inside, around = [], {}, {}
    first = None
    with tqdm(total=episodes, desc="route routing analysis", unit="route", disable=not progress) as bar:
        for start in range(0, episodes, batch_envs):
            seeds = [seed + i for i in range(start, min(start + batch_envs, episodes))]
            envs = [make_env(ROUTE_ENV, actor, **kwargs) for _ in seeds]
            done = rollout_routes(actor, envs, seeds, expert if driver == "expert" else None)
            for env, s, (w, records, info) in zip(envs, seeds, done):
                w = w.mean(axis=1)  # [T, E], mean over layers
                for r, row in zip(records, w):
                    r["weights"] = [round(float(x), 4) for x in row]
                    around.setdefault(r["block_type"], []).append(row)
                    if r["in_block"]:
                        inside.setdefault(r["block_type"], []).append(row)
                blocks = _route_blocks(env, records)
                routes.append({"seed": s, "route_blocks": info["route_blocks"], "blocks": blocks,
                               "outcome": info["termination"] or "time_limit",
                               "blocks_passed": int(info["blocks_passed"]),
                               "route_completion": round(float(info["route_completion"]), 4), "decisions": records})
                if first is None:
                    first = (w, blocks, s, info)
                env.close()
            bar.update(len(seeds))
    order = [k for k in BLOCK_TYPES if k in inside]
    mean_inside = {k: np.mean(inside[k], axis=0).tolist() for k in order}
    mean_around = {k: np.mean(around[k], axis=0).tolist() for k in BLOCK_TYPES if k in around}
    similarity = {u: {t: round(_cosine(mean_inside[u], mean_inside[t]), 3) for t in TRAINED_BLOCKS if t in mean_inside}
                  for u in NEW_BLOCKS if u in mean_inside}
    result = {
        "seeds": f"{seed}..{seed + episodes - 1}",
        "env_config": config or {},
        "batch_envs": batch_envs,
        "driver": driver,
        "weights": "router's renormalized top-k weight per expert, mean over MoE layers, action tokens and "
                   "denoising steps, per decision; block_type: the block the ego is in or approaching",
        "block_type_mean": mean_inside,
        "block_type_decisions": {k: len(inside[k]) for k in order},
        "block_type_mean_with_approach": mean_around,
        "unseen_to_trained_cosine": similarity,
        "wall_time_s": round(time.perf_counter() - t_start, 1),
        "routes": routes,
    }
    json_path = json_path or out / "route_activation.json"
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(result, indent=None, separators=(",", ":")) + "\n")
    w, blocks, s0, info = first
    name = "route_activation" + ("_expert_driven" if driver == "expert" else "")
    who = "the rule expert driving" if driver == "expert" else "closed loop"
    plot_route(w, blocks, out / f"{name}.png", f"expert activation along route seed {s0}, {who} "
               f"({info['termination'] or 'time_limit'}, {int(info['blocks_passed'])}/{len(blocks)} blocks passed)")
    if mean_inside:
        plot_block_types(mean_inside, {k: len(inside[k]) for k in order}, out / f"{name}_blocks.png")
    return result


def main(argv: list[str] | None = None) -> int:
    from kdp_lerobot.evaluation.benchmark import ROUTE, ensemble_coeff_arg, load_policy_actor, scenarios_arg

    p = argparse.ArgumentParser(prog="kdp-analyze", description=__doc__.splitlines()[0],
                                formatter_class=spec.HelpFormatter)
    p.add_argument("--policy", required=True, help="a kdp pretrained_model directory")
    p.add_argument("--scenarios", type=scenarios_arg, default="all",
                   help=spec.SCENARIOS_HELP + "; or Route, continuous routes (activation along the blocks)")
    p.add_argument("--episodes", type=int, default=5, help="per scenario (routes for Route)")
    p.add_argument("--seed", type=int, default=EVAL_SEED_BASE)
    p.add_argument("--noise-scheduler", choices=["DDPM", "DDIM"], default=None)
    p.add_argument("--num-inference-steps", type=int, default=None)
    p.add_argument("--temporal-ensemble-coeff", type=ensemble_coeff_arg, default=None, metavar="COEFF|off",
                   help="as kdp-benchmark's: drive with temporal ensembling at this weight, or 'off' "
                        "(default: the checkpoint's)")
    p.add_argument("--no-gif", action="store_true")
    p.add_argument("--threads", type=spec.threads_arg, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--out", default="outputs/analysis")
    p.add_argument("--route-config", type=json.loads, default=None,
                   help='Route: the env config as JSON, e.g. \'{"blocks": ["SCurve", "TJunction"]}\' '
                        "(default: Route-v0's, five blocks drawn from the seed)")
    p.add_argument("--batch-envs", type=int, default=1,
                   help="Route: routes stepped together, one batched policy call (per-route sampler seeds, "
                        "as in kdp-benchmark)")
    p.add_argument("--route-driver", choices=["policy", "expert"], default="policy",
                   help="Route: who drives; expert: the rule expert drives every block and the policy is only "
                        "asked (its routing along the expert's path), for a policy that does not get far")
    p.add_argument("--route-json", default=None,
                   help="Route: where to write the JSON (default: OUT/route_activation.json)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    scenarios = [sc for sc in args.scenarios if sc != ROUTE]
    try:
        if args.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {args.episodes}")
        actor = load_policy_actor(args.policy, "cpu", args.noise_scheduler, args.num_inference_steps,
                                  require_type="kdp", temporal_ensemble_coeff=args.temporal_ensemble_coeff)
        result = analyze(actor, scenarios, args.episodes, Path(args.out), args.seed, gif=not args.no_gif,
                         progress=not args.no_progress) if scenarios else None
        routes = None
        if ROUTE in args.scenarios:
            routes = analyze_routes(actor, args.episodes, Path(args.out), args.seed, args.route_config,
                                    not args.no_progress, Path(args.route_json) if args.route_json else None,
                                    args.batch_envs, args.route_driver)
    except ValueError as err:
        print(f"kdp-analyze: error: {err}", file=sys.stderr)
        return 2
    for sc, m in (result["scenario_mean"] if result else {}).items():
        top = np.argsort(m)[::-1][:2] + 1
        print(f"{sc}: most active experts {top.tolist()}, outcomes {result['outcomes'][sc]}")
    if result and result["specialization"]["pooled"]:
        spec_ = result["specialization"]
        print(f"I(K, E): {spec_['pooled']['mi']:.3f} nats over the layers' mean weights; per MoE layer "
              + ", ".join(f"{layer['mi']:.3f}" for layer in spec_["per_layer"]))
    if routes:
        for kind, m in routes["block_type_mean"].items():
            top = np.argsort(m)[::-1][:2] + 1
            print(f"Route, {kind} blocks: most active experts {top.tolist()} "
                  f"({routes['block_type_decisions'][kind]} decisions)")
        print("Route outcomes: " + ", ".join(f"{r['seed']} {r['outcome']} ({r['blocks_passed']}/{len(r['blocks'])} "
                                             f"blocks)" for r in routes["routes"]))
        for unseen, sims in routes["unseen_to_trained_cosine"].items():
            print(f"Route, {unseen}: cosine to trained blocks {sims}")
    print(f"wrote figures to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
