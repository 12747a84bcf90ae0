"""``kdp-gate``: give a KDP checkpoint a start gate (or a brake gate), trained on the frames of its data.

    kdp-gate --policy outputs/train/run/checkpoints/last/pretrained_model --dataset-root outputs/data --output-dir outputs/train/run_gate

The start gate (:mod:`kdp_lerobot.policy.gate`) is a go-or-wait classifier with its own observation
encoder. This trains it: the frames are those of ``--dataset-root`` where the recorded ego stands
and its label starts it or holds it (``kdp-train``'s go-or-wait labels, ``decision_labels``), each
with the observation history the policy reads; minibatches hold both labels in equal shares;
binary cross-entropy, AdamW. The policy's own weights, config and processors are copied unchanged;
the written ``pretrained_model`` has ``start_gate=true`` and loads wherever the checkpoint did
(kdp-benchmark, lerobot-eval). The gate's standing speed (``decision_labels``' 0.5 m/s) and the
accelerator's normalization are stored in the policy's normalized units, read from the checkpoint's
own processors; the capped (no throttle) and the forced accelerator (``start_gate_start``) are
converted from the config at each decision. ``--policy-option key=value`` sets the gate's config fields
(``start_gate_threshold``, ``start_gate_frames``, ``start_gate_start``, ``start_gate_veto``,
``start_gate_masked_state_indices``).

``--gate brake`` trains the brake gate instead (``brake_gate``): on the frames where the recorded
ego moves (at 0.5 m/s or faster) and its label brakes hard (a2 <= -0.5) or not at all (a2 >= 0),
``brake_labels``, in equal shares; ``--policy-option`` then sets ``brake_gate_threshold``,
``brake_gate_frames``, ``brake_gate_brake`` and ``brake_gate_masked_state_indices``. A checkpoint
with a start gate keeps it, so the two gates can be trained one after the other.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from kdp_lerobot import spec

#: The config fields of each gate that --policy-option may set.
GATE_FIELDS = {"start": ("start_gate_threshold", "start_gate_frames", "start_gate_start", "start_gate_veto",
                         "start_gate_masked_state_indices"),
               "brake": ("brake_gate_threshold", "brake_gate_frames", "brake_gate_brake",
                         "brake_gate_masked_state_indices")}
#: Per gate: its config switch, its module in KDPModel, and the names of its two labels (1, 0).
GATES = {"start": ("start_gate", "gate", ("start", "hold")), "brake": ("brake_gate", "brake_gate", ("brake", "no_brake"))}


def normalization(actor, standing_speed: float) -> tuple[float, float, float]:
    """The standing speed (m/s) in the policy's normalized units, and its accelerator map raw ->
    normalized (scale, shift), by its own processors: the preprocessor maps a state row, the
    postprocessor's inverse the accelerator (its map is affine: two points give it)."""
    import torch

    state = torch.zeros(1, spec.STATE_DIM)
    state[0, spec.STATE_NAMES.index("speed")] = standing_speed / spec.MAX_SPEED
    lidar = torch.zeros(1, actor.config.input_features["observation.environment_state"].shape[0])
    batch = actor.pre({"observation.state": state, "observation.environment_state": lidar})
    speed = float(batch["observation.state"][0, spec.STATE_NAMES.index("speed")])
    accel = spec.ACTION_NAMES.index("accel")
    a0 = float(actor.post(torch.zeros(1, len(spec.ACTION_NAMES)))[0, accel])
    a1 = float(actor.post(torch.ones(1, len(spec.ACTION_NAMES)))[0, accel])
    if a1 == a0:
        raise ValueError("the checkpoint's action normalization maps every accelerator to one value")

    return speed, 1.0 / (a1 - a0), -a0 / (a1 - a0)


def train_gate(policy_path: str, dataset_root: str, output_dir: str, steps: int = 2000, batch_size: int = 256,
               lr: float = 1e-3, seed: int = 0, options: dict | None = None, log_every: int = 100,
               kind: str = "start") -> Path:
    """Train the start gate (``kind="start"``) or the brake gate (``"brake"``) of ``policy_path`` on
    ``dataset_root``; write ``output_dir/pretrained_model``."""
    import torch
    from tqdm import tqdm

    from kdp_lerobot.evaluation.benchmark import load_policy_actor
    from kdp_lerobot.policy.gate import HOLD_ACCEL, make_start_gate

    from .inmemory import DECISION_STANDING_SPEED, WindowSampler, brake_labels, decision_labels, load_columns

    out = Path(output_dir)
    if out.exists():
        raise FileExistsError(f"output dir {out} already exists; choose a new one")
    if kind not in GATES:
        raise ValueError(f"--gate must be one of {', '.join(GATES)}, got {kind!r}")
    switch, slot, names = GATES[kind]
    options = dict(options or {})
    unknown = sorted(set(options) - set(GATE_FIELDS[kind]))
    if unknown:
        raise ValueError(f"--policy-option: {', '.join(unknown)} is no {kind}-gate field "
                         f"(one of {', '.join(GATE_FIELDS[kind])})")
    actor = load_policy_actor(policy_path, require_type="kdp")
    cfg, policy = actor.config, actor.policy
    if getattr(cfg, switch):
        raise ValueError(f"{policy_path} already has a {kind} gate; train from the checkpoint without one")
    for key, value in options.items():
        setattr(cfg, key, value)
    setattr(cfg, switch, True)
    cfg.__post_init__()  # the gate's fields, validated
    cfg.validate_features()  # and those that depend on the features (state indices)
    _, columns = load_columns(f"local/{Path(dataset_root).name}", dataset_root)
    label = (brake_labels if kind == "brake" else decision_labels)(columns["action"], columns["observation.state"])
    columns[spec.DECISION_KEY] = label  # what each drawn sample carries
    counts = {names[0]: int((label == 1).sum()), names[1]: int((label == 0).sum())}
    if min(counts.values()) == 0:
        frames = "moving" if kind == "brake" else "standing"
        raise ValueError(f"{dataset_root} has no {frames} frames of each label ({names[0]} {counts[names[0]]}, "
                         f"{names[1]} {counts[names[1]]}): the gate needs both")
    sampler = WindowSampler(columns, columns["episode_index"].numpy(), cfg.observation_delta_indices,
                            cfg.action_delta_indices)
    sampler.candidates = sampler.candidates[label[sampler.candidates] >= 0]
    sampler.stratify_by(label.long())  # both labels in equal shares
    torch.manual_seed(seed)
    gate = make_start_gate(cfg, kind)
    speed, scale, shift = normalization(actor, DECISION_STANDING_SPEED)
    gate.set_normalization(speed, scale, shift)
    opt = torch.optim.AdamW(gate.parameters(), lr=lr, weight_decay=1e-3)
    gen = torch.Generator().manual_seed(seed)
    log, t0 = [], time.perf_counter()
    gate.train()
    bar = tqdm(range(1, steps + 1), desc=f"{kind} gate", unit="step", mininterval=2)
    for step in bar:
        drawn = sampler.batch(batch_size, gen)
        target = (drawn[spec.DECISION_KEY] == 1).float()
        with torch.no_grad():
            obs = policy.model.build_obs(actor.pre({k: drawn[k] for k in policy.model.obs_keys}))
        loss = torch.nn.functional.binary_cross_entropy_with_logits(gate.logit(obs), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % log_every == 0 or step == steps:
            log.append({"step": step, "loss": loss.item(), "time_s": round(time.perf_counter() - t0, 2)})
            bar.set_postfix(loss=f"{loss.item():.3f}")
    gate.eval()
    setattr(policy.model, slot, gate)
    tmp = out.parent / f".tmp-{out.name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    ckpt = tmp / "pretrained_model"
    ckpt.mkdir(parents=True)
    policy.config.device = "cpu"
    policy.save_pretrained(ckpt)
    actor.pre.save_pretrained(ckpt)
    actor.post.save_pretrained(ckpt)
    trained = Path(policy_path) / "kdp_train.json"  # the policy's own training record, kept beside the gate's
    if trained.is_file():
        shutil.copy(trained, ckpt / trained.name)
    record = {"gate": kind, "policy": str(policy_path), "dataset_root": str(dataset_root), "steps": steps,
              "batch_size": batch_size,
              "lr": lr, "seed": seed, "options": options, "frames": counts,
              "standing_speed_mps": DECISION_STANDING_SPEED, "hold_accel": HOLD_ACCEL,
              "normalized": {"standing_speed": speed, "accel_scale": scale, "accel_shift": shift}, "log": log}
    earlier = Path(policy_path) / "kdp_gate.json"  # a start gate's record, when a brake gate joins it
    (ckpt / ("kdp_brake_gate.json" if kind == "brake" else "kdp_gate.json")).write_text(json.dumps(record, indent=1))
    if kind == "brake" and earlier.is_file():
        shutil.copy(earlier, ckpt / earlier.name)
    tmp.rename(out)
    return out / "pretrained_model"


def main(argv: list[str] | None = None) -> int:
    import torch

    from .inmemory import parse_overrides

    p = argparse.ArgumentParser(prog="kdp-gate", description=__doc__.splitlines()[0],
                                formatter_class=spec.HelpFormatter)
    p.add_argument("--policy", required=True, help="a kdp pretrained_model folder without the gate to train")
    p.add_argument("--gate", choices=tuple(GATES), default="start",
                   help="start: may a standing ego start; brake: would the teacher brake a moving ego hard")
    p.add_argument("--dataset-root", required=True, help="the LeRobot dataset to train the gate on (the policy's own)")
    p.add_argument("--output-dir", required=True, help="where the gated pretrained_model is written (must not exist)")
    p.add_argument("--steps", type=int, default=2000, help="training minibatches")
    p.add_argument("--batch-size", type=int, default=256, help="frames per minibatch (half of each label)")
    p.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate")
    p.add_argument("--seed", type=int, default=0, help="the gate's initialization and minibatches")
    p.add_argument("--policy-option", nargs="*", default=[], metavar="KEY=VALUE",
                   help=f"the gate's config fields (start: {', '.join(GATE_FIELDS['start'])}; "
                        f"brake: {', '.join(GATE_FIELDS['brake'])})")
    p.add_argument("--threads", type=spec.threads_arg, default=1)
    args = p.parse_args(argv)
    if args.steps < 1 or args.batch_size < 2 or not args.lr > 0:
        p.error(f"--steps >= 1, --batch-size >= 2 and --lr > 0 needed; got {args.steps}, {args.batch_size}, {args.lr}")
    torch.set_num_threads(args.threads)
    try:
        path = train_gate(args.policy, args.dataset_root, args.output_dir, args.steps, args.batch_size, args.lr,
                          args.seed, parse_overrides(args.policy_option), kind=args.gate)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        p.error(str(exc))
    print(f"kdp-gate: wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
