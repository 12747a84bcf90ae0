"""``kdp-train``: train any LeRobot policy on a low-dimensional LeRobot dataset held in memory.

    kdp-train --dataset-root outputs/kdp_driving --policy-type kdp --steps 10000 --output-dir outputs/train/kdp_small

Same model, losses, optimizer and LR schedule presets, normalization processors and checkpoint
layout as ``lerobot-train`` (``<output>/checkpoints/<step>/pretrained_model``, loadable by
``lerobot-eval --policy.path`` and ``kdp-benchmark``). The difference is the data path: the
dataset's columns are loaded once into tensors and the observation/action windows (with LeRobot's
edge padding and ``*_is_pad`` masks) are gathered by indexing. On a 2-core CPU ``lerobot-train``
spends ~80% of a KDP-small step reading frames (0.47 s per batch of 64 against 0.11 s of
optimization); here reading a batch costs about a millisecond. Only for datasets without images.

Where it differs from ``lerobot-train`` (docs/training.md; ``tests/test_training_inmemory.py``
checks each point):

- batches are drawn **with replacement** (each step, uniform over the usable frames), where
  ``lerobot-train`` walks shuffled epochs;
- **CPU only**, one process, no ``accelerate``, no mixed precision;
- **no images or videos** (refused), and the dataset must fit the driving env's features;
- checkpoints hold ``pretrained_model/`` (with ``kdp_train.json`` instead of ``train_config.json``)
  and ``training_state/`` (optimizer, LR scheduler, RNG states, step, EMA weights; kdp-train's own
  files, not LeRobot's, so ``lerobot-train --resume`` cannot read them, nor this one LeRobot's);
- no periodic env evaluation, no Weights & Biases, no hub upload; the log is ``train_log.jsonl``.

Options beyond ``lerobot-train``'s data path:

- ``--ema-decay D`` (0 = off, the default): an exponential moving average of the policy's
  parameters, updated after every optimizer step with decay ``min(D, (1 + t) / (10 + t))`` for the
  t-th update (t = 0, 1, ...); buffers are copied. Kept on the CPU in float32. Every checkpoint's
  ``pretrained_model`` then holds the EMA weights; the raw weights go to ``training_state/``.
- ``--resume --output-dir DIR``: continue from ``DIR/checkpoints/last``. Arguments left out are
  taken from the saved ``kdp_train.json``; those given must equal it (dataset, policy type,
  overrides, steps, batch size, seed, stratify, EMA decay, init, brake weighting, keyframe weighting, history noise,
  held brakes);
  ``--save-freq``, ``--log-freq`` and ``--threads`` may change and, left out, are the saved run's. The run is then the same as
  an uninterrupted one (same batches, same noise, same weights). ``train_log.jsonl`` is appended
  to, after dropping entries past the checkpoint's step.
- ``--brake-weight W`` (1 = off, the default): frames whose recorded action brakes harder than
  ``--brake-threshold`` (a2 < -0.5 by default) are drawn W times as often as the others, within
  each task under ``--stratify``. The rare hard brakes at yield points are what the policies miss
  (docs/results_journal.md, "A DAgger round driven by the shipped checkpoint", the failures that
  repeat); this gives them more of the gradient.
  ``--brake-min-speed V`` (m/s, 0 = every hard brake, the default) weights only the hard brakes
  recorded while the ego moves at V or faster, leaving out the labels that hold a car already
  standing at a yield line (two thirds of them in the shipped data). It did not stop the waiting
  the weight brings (docs/results_journal.md, "Hard brakes of a moving ego").
- ``--keyframe-weight W`` (1 = off, the default): frames whose recorded accelerator label ``a2``
  differs from the accelerator applied one decision before (``action_t-1.accel`` in
  ``observation.state``) by more than ``--keyframe-threshold`` (0.3 by default, above the 0.1 action
  noise of the DART data) are drawn W times as often, within each task under ``--stratify``. These
  are the frames where copying the last action is wrong: the onsets of braking and of
  accelerating, and in DAgger data the decisions where the expert disagrees with what was driven
  (the keyframes of Wen et al., "Keyframe-Focused Visual Imitation Learning", 2021). Unlike
  ``--brake-weight`` it favours no direction. With both flags a frame's weights multiply.
- ``--hold-brake V`` (m/s, 0 = off): train on a2 = -1 wherever the recorded ego stands below V and
  its label does not accelerate (the labels that hold a car at a yield line lie around 0, beside
  the small positive ones that start it); ``--hold-brake-history`` also reads -1 for the past
  accelerator commands in ``observation.state`` that were applied to such a standing ego, as the
  policy's own history then holds. The dataset stays as recorded; the brake weights are drawn by
  the recorded labels.
- ``--history-noise STD`` (0 = off): N(0, STD^2) noise on the past actions in ``observation.state``
  of every drawn sample (clipped to [-1, 1]), so the policy cannot predict its next action by
  copying the last ones (the copycat problem of imitation with an action history).
- A KDP config with ``decision_loss_weight`` > 0 gets the go-or-wait labels of a standing ego
  (``decision_labels``, from the recorded labels) in the batch key ``spec.DECISION_KEY``, added
  after the processors (which keep only LeRobot's keys); lerobot-train has no such labels.
- ``--init-from PATH``: start from a ``pretrained_model``'s weights (same policy type and
  architecture) instead of a random init, e.g. to fine-tune the previous DAgger round's policy;
  it normalizes with the checkpoint's statistics, which its weights expect (``--init-stats
  dataset``: the new dataset's, as lerobot-train does).

Checkpoints are written to ``checkpoints/.tmp-<step>/`` and renamed into place, then ``last`` is
repointed, so an interrupted run (Ctrl-C, SIGTERM, a kill) never leaves a half-written checkpoint
that ``--resume`` would pick up.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import random
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from kdp_lerobot import spec

#: The kdp_train.json fields that define a run: ``--resume`` refuses to continue with other values.
RUN_FIELDS = ("dataset_root", "repo_id", "policy_type", "overrides", "steps", "batch_size", "seed", "stratify",
              "ema_decay", "init_from", "brake_weight", "brake_threshold", "brake_min_speed", "history_noise",
              "keyframe_weight", "keyframe_threshold", "hold_brake", "hold_brake_history", "init_stats")
#: Values of RUN_FIELDS for a kdp_train.json written before the field existed.
LEGACY_RUN_VALUES = {"ema_decay": 0.0, "init_from": None, "brake_weight": 1.0, "brake_threshold": -0.5,
                     "brake_min_speed": 0.0, "history_noise": 0.0, "keyframe_weight": 1.0,
                     "keyframe_threshold": 0.3, "hold_brake": 0.0, "hold_brake_history": False}
#: Where a run's normalization stats come from with ``--init-from``: the checkpoint's own (its weights were trained
#: for them; the default) or the training dataset's (what kdp-train did before 2026-12-25, and lerobot-train does).
INIT_STATS = ("checkpoint", "dataset")


def parse_overrides(items: list[str]) -> dict:
    """``key=value`` pairs; values parsed as JSON when possible (numbers, booleans, lists)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"policy override {item!r} is not key=value")
        key, value = item.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


class WindowSampler:
    """Windows of observation/action frames around sample frames, clamped at episode edges."""

    def __init__(self, columns: dict[str, torch.Tensor], episode_index: np.ndarray, obs_deltas, action_deltas,
                 drop_n_last_frames: int = 0):
        self.columns = columns
        n = len(episode_index)
        ep = np.asarray(episode_index)
        change = np.flatnonzero(np.diff(ep)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [n]])
        first = np.empty(n, dtype=np.int64)
        last = np.empty(n, dtype=np.int64)
        usable = np.zeros(n, dtype=bool)
        for s, e in zip(starts, ends):
            first[s:e], last[s:e] = s, e - 1
            usable[s:max(s, e - drop_n_last_frames)] = True
        self.first, self.last = torch.from_numpy(first), torch.from_numpy(last)
        self.candidates = torch.from_numpy(np.flatnonzero(usable))
        # None (e.g. ACT): single frames without a time axis, as LeRobot gives without delta_timestamps
        self.obs_deltas = torch.tensor(list(obs_deltas)) if obs_deltas is not None else None
        self.action_deltas = torch.tensor(list(action_deltas))
        self.obs_keys = [k for k in columns if k.startswith("observation.")]

    def _window(self, idx: torch.Tensor, deltas: torch.Tensor):
        raw = idx[:, None] + deltas[None, :]
        lo, hi = self.first[idx][:, None], self.last[idx][:, None]
        return raw.clamp(lo, hi), (raw < lo) | (raw > hi)

    def stratify_by(self, category: torch.Tensor) -> None:
        """Draw every batch with all categories (e.g. ``task_index``) in equal shares, as Mod-Squad
        estimates I(K, E) from batches holding every task; the remainder of ``size / K`` goes to
        categories picked at random. Within a category, frames are drawn with replacement."""
        cat = category[self.candidates]
        self.strata = [self.candidates[cat == k] for k in torch.unique(cat).tolist()]

    def weight_frames(self, weight: torch.Tensor) -> None:
        """Draw frames in proportion to ``weight`` (one value > 0 per dataset frame) instead of
        uniformly; with ``stratify_by`` the categories keep their equal shares and the weights act
        within each. Without a call the draws are the uniform ones, number for number."""
        weight = torch.as_tensor(weight, dtype=torch.float64)
        if weight.shape != (len(self.first),) or not bool((weight > 0).all()) or not bool(weight.isfinite().all()):
            raise ValueError(f"frame weights must be {len(self.first)} finite values > 0, got shape "
                             f"{tuple(weight.shape)}")
        self.frame_weight = weight

    def add_history_noise(self, std: float, columns: list[int], low: float = -1.0, high: float = 1.0) -> None:
        """Add N(0, std^2) noise to the ``columns`` of every drawn ``observation.state`` (the past
        actions in the ego state), clipped to [low, high], a fresh draw per sample and observation
        step; the actions to predict stay as recorded."""
        if std < 0 or not math.isfinite(std):
            raise ValueError(f"history noise must be a finite std >= 0, got {std}")
        self.history_noise = (float(std), torch.tensor(columns, dtype=torch.long), low, high)

    def _pick(self, pool: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
        weight = getattr(self, "frame_weight", None)
        if weight is None:
            return pool[torch.randint(len(pool), (n,), generator=generator)]
        return pool[torch.multinomial(weight[pool], n, replacement=True, generator=generator)]

    def _draw(self, size: int, generator: torch.Generator) -> torch.Tensor:
        strata = getattr(self, "strata", None)
        if not strata:
            return self._pick(self.candidates, size, generator)
        k = len(strata)
        counts = [size // k] * k
        for j in torch.randperm(k, generator=generator)[: size % k].tolist():
            counts[j] += 1
        return torch.cat([self._pick(s, n, generator) for s, n in zip(strata, counts)])

    def batch(self, size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        idx = self._draw(size, generator)
        act_idx, act_pad = self._window(idx, self.action_deltas)
        if self.obs_deltas is None:
            out = {k: self.columns[k][idx] for k in self.obs_keys}
        else:
            obs_idx, obs_pad = self._window(idx, self.obs_deltas)
            out = {k: self.columns[k][obs_idx] for k in self.obs_keys}
            for k in self.obs_keys:
                out[f"{k}_is_pad"] = obs_pad
        noise = getattr(self, "history_noise", None)
        if noise is not None and noise[0] > 0:
            std, cols, low, high = noise
            state = out["observation.state"]  # a fresh tensor from indexing: the dataset stays as recorded
            picked = state[..., cols]
            jitter = torch.randn(picked.shape, generator=generator, dtype=picked.dtype) * std
            state[..., cols] = (picked + jitter).clamp(low, high)
        out["action"] = self.columns["action"][act_idx]
        out["action_is_pad"] = act_pad
        for k in ("task_index", "episode_index", "index", spec.DECISION_KEY):
            if k in self.columns:
                out[k] = self.columns[k][idx]
        return out


def load_columns(repo_id: str, root: str | Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
    visual = [k for k, f in ds.meta.features.items() if f["dtype"] in ("image", "video")]
    if visual:
        raise ValueError(f"kdp-train holds low-dimensional datasets in memory; {root} has image features {visual}")
    # Refuse, before any training, a dataset a trained policy could not drive the env with.
    inputs = {k: tuple(f["shape"]) for k, f in ds.meta.features.items() if k.startswith("observation.")}
    action = ds.meta.features.get("action")
    problems = spec.feature_mismatches(inputs, None if action is None else tuple(action["shape"]))
    if problems:
        raise ValueError(f"dataset {root} does not match the driving env's features: " + "; ".join(problems))
    table = ds.hf_dataset.data  # the Arrow table: flatten list columns instead of row-wise numpy
    n = table.num_rows
    columns = {}
    for key in ds.meta.features:
        if key.startswith("observation.") or key == "action":
            flat = table.column(key).combine_chunks().flatten().to_numpy()
            columns[key] = torch.from_numpy(flat.astype(np.float32).reshape(n, -1))
    for key in ("task_index", "episode_index", "index"):
        columns[key] = torch.from_numpy(table.column(key).to_numpy().reshape(-1).astype(np.int64))
    return ds, columns


def brake_weights(action: torch.Tensor, weight: float, threshold: float, state: torch.Tensor | None = None,
                  min_speed: float = 0.0) -> torch.Tensor:
    """Per-frame sampling weights: ``weight`` for frames whose recorded action brakes harder than
    ``threshold`` (a2 < threshold, a2 in [-1, 1]; the expert's label in DAgger data), 1 elsewhere.
    With ``min_speed`` > 0 (m/s) only frames whose ``observation.state`` (``state``) has the ego at
    that speed or faster count as hard brakes."""
    if not weight > 0 or not math.isfinite(weight):
        raise ValueError(f"--brake-weight must be a finite number > 0 (1 = off), got {weight}")
    if not -1.0 < threshold < 1.0:
        raise ValueError(f"--brake-threshold must lie in (-1, 1) (a2 in [-1, 1]), got {threshold}")
    if not 0.0 <= min_speed < spec.MAX_SPEED:
        raise ValueError(f"--brake-min-speed must lie in [0, {spec.MAX_SPEED:.2f}) m/s (0 = every hard brake), "
                         f"got {min_speed}")
    hard = action[:, spec.ACTION_NAMES.index("accel")] < threshold
    if min_speed > 0:
        if state is None:
            raise ValueError("--brake-min-speed needs the frames' observation.state")
        hard = hard & (spec.ego_speed(state) >= min_speed)
    return torch.where(hard, torch.tensor(float(weight)), torch.tensor(1.0)).to(torch.float64)


def keyframe_weights(action: torch.Tensor, state: torch.Tensor, weight: float, threshold: float) -> torch.Tensor:
    """Per-frame sampling weights: ``weight`` for frames whose recorded accelerator ``a2`` differs
    from the one applied a decision before (``action_t-1.accel`` in ``observation.state``) by more
    than ``threshold``, 1 elsewhere."""
    if not weight > 0 or not math.isfinite(weight):
        raise ValueError(f"--keyframe-weight must be a finite number > 0 (1 = off), got {weight}")
    if not 0.0 < threshold < 2.0:
        raise ValueError(f"--keyframe-threshold must lie in (0, 2) (a change of a2 in [-1, 1]), got {threshold}")
    change = action[:, spec.ACTION_NAMES.index("accel")] - state[:, spec.STATE_NAMES.index("action_t-1.accel")]
    return torch.where(change.abs() > threshold, torch.tensor(float(weight)), torch.tensor(1.0)).to(torch.float64)


def _held(a2: torch.Tensor, standing: torch.Tensor, max_speed: float) -> torch.Tensor:
    """Where ``--hold-brake max_speed`` reads -1: a standing ego and an accelerator command ``a2``
    that does not accelerate and is not already -1. Refuses a speed outside (0, MAX_SPEED)."""
    if not 0.0 < max_speed < spec.MAX_SPEED:
        raise ValueError(f"--hold-brake must lie in (0, {spec.MAX_SPEED:.2f}) m/s (0 = off), got {max_speed}")
    return standing & (a2 <= 0.0) & (a2 > -1.0)


def hold_brake_labels(action: torch.Tensor, state: torch.Tensor, max_speed: float) -> tuple[torch.Tensor, int]:
    """``(action', n)``: the recorded actions with the accelerator label ``a2`` set to -1 (full brake)
    in every frame whose ego stands below ``max_speed`` m/s (its ``observation.state``) and whose
    label does not accelerate (``a2 <= 0``); ``n`` frames changed.

    Why: a car that stands at a yield line is held by the expert's IDM at its equilibrium, with labels
    of about 0 (-0.5 to 0 in the recorded data), right beside the small positive ones with which it
    starts or creeps. A policy whose samples scatter around such a label creeps into the conflict.
    A standing car brakes at -1 to the same effect on its motion (the ego cannot roll back), so the
    label that holds it can be the unambiguous one."""
    accel = spec.ACTION_NAMES.index("accel")
    hold = _held(action[:, accel], spec.ego_speed(state) < max_speed, max_speed)
    out = action.clone()
    out[hold, accel] = -1.0
    return out, int(hold.sum())


def held_brake_history(state: torch.Tensor, episode_index: torch.Tensor, max_speed: float) -> tuple[torch.Tensor, int]:
    """``(state', n)``: ``observation.state`` with every past accelerator command
    (``action_t-k.accel``) set to -1 where it was applied (k frames earlier, same episode) to an ego
    standing below ``max_speed`` m/s and did not accelerate (a2 <= 0); ``n`` entries changed.

    The history half of ``--hold-brake``: a policy trained on held-brake labels drives with -1 in
    its own history at a standstill, and the recorded histories rarely hold one there (the
    recorder stores the applied action, about 0 at a yield line). Frames before an episode's start
    (zero padding) stay as they are."""
    out, n = state.clone(), 0
    standing = spec.ego_speed(state) < max_speed
    for k in range(1, spec.ACTION_HISTORY + 1):
        col = spec.STATE_NAMES.index(f"action_t-{k}.accel")
        later = torch.arange(k, len(state))  # frame i reads the command applied in frame i - k
        same = episode_index[later] == episode_index[later - k]
        hold = same & _held(state[later, col], standing[later - k], max_speed)
        out[later[hold], col] = -1.0
        n += int(hold.sum())
    return out, n


#: The go-or-wait labels of ``KDPConfig.decision_loss_weight``: at an ego standing below
#: DECISION_STANDING_SPEED m/s, an accelerator label a2 >= DECISION_START starts it and a2 <= DECISION_HOLD
#: holds it (labels between are a creep, neither).
DECISION_STANDING_SPEED, DECISION_START, DECISION_HOLD = 0.5, 0.15, 0.0


def decision_labels(action: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """Per frame: 1 where the recorded label starts a standing ego, 0 where it holds it, -1 elsewhere
    (a moving ego, or a creep)."""
    a2 = action[:, spec.ACTION_NAMES.index("accel")]
    standing = spec.ego_speed(state) < DECISION_STANDING_SPEED
    out = torch.full(a2.shape, -1.0)
    out[standing & (a2 <= DECISION_HOLD)] = 0.0
    out[standing & (a2 >= DECISION_START)] = 1.0
    return out


#: The brake labels of a moving ego (``kdp-gate --gate brake``): at DECISION_STANDING_SPEED m/s or
#: faster, an accelerator label a2 <= BRAKE_HARD brakes hard and a2 >= BRAKE_NONE does not brake
#: (milder brakes between are neither).
BRAKE_HARD, BRAKE_NONE = -0.5, 0.0


def brake_labels(action: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """Per frame: 1 where the recorded label brakes a moving ego hard, 0 where it does not brake, -1
    elsewhere (a standing ego, or a milder brake)."""
    a2 = action[:, spec.ACTION_NAMES.index("accel")]
    moving = spec.ego_speed(state) >= DECISION_STANDING_SPEED
    out = torch.full(a2.shape, -1.0)
    out[moving & (a2 >= BRAKE_NONE)] = 0.0
    out[moving & (a2 <= BRAKE_HARD)] = 1.0
    return out


def history_columns() -> list[int]:
    """The indices of the past actions (``action_t-k.*``) in ``observation.state``."""
    return [i for i, name in enumerate(spec.STATE_NAMES) if name.startswith("action_t-")]


class WeightEMA:
    """Exponential moving average of a module's parameters (buffers are copied), on the CPU in float32.

    ``update()`` after the t-th optimizer step (t = 0, 1, ...) does
    ``shadow = d * shadow + (1 - d) * param`` with ``d = min(decay, (1 + t) / (10 + t))``: the warm-up
    keeps the first steps from being dominated by the random init."""

    def __init__(self, module: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"--ema-decay must be in (0, 1) (0 turns it off), got {decay}")
        self.decay, self.updates = decay, 0
        self.names = [n for n, _ in module.named_parameters()]
        self.buffer_names = [n for n, _ in module.named_buffers()]
        # detached views of the live tensors: the optimizer updates them in place
        self._params = [p.detach() for _, p in module.named_parameters()]
        self._buffers = [b for _, b in module.named_buffers()]
        self.shadow = {n: t.detach().to("cpu", torch.float32, copy=True)
                       for n, t in zip(self.names + self.buffer_names, self._params + self._buffers)}
        pairs = [(p, self.shadow[n]) for n, p in zip(self.names, self._params)]
        fast = [(p, s) for p, s in pairs if p.dtype == torch.float32 and p.device.type == "cpu"]
        self._fast_src, self._fast_dst = [p for p, _ in fast], [s for _, s in fast]
        self._slow = [(p, s) for p, s in pairs if not (p.dtype == torch.float32 and p.device.type == "cpu")]

    def current_decay(self) -> float:
        t = self.updates
        return min(self.decay, (1 + t) / (10 + t))

    @torch.no_grad()
    def update(self) -> None:
        weight = 1.0 - self.current_decay()
        if self._fast_dst:
            torch._foreach_lerp_(self._fast_dst, self._fast_src, weight)
        for src, dst in self._slow:
            if dst.is_floating_point():
                dst.lerp_(src.to("cpu", torch.float32), weight)
            else:
                dst.copy_(src)
        for name, buf in zip(self.buffer_names, self._buffers):
            self.shadow[name].copy_(buf)
        self.updates += 1

    def load_shadow(self, tensors: dict[str, torch.Tensor], updates: int) -> None:
        missing = set(self.shadow) - set(tensors)
        if missing:
            raise ValueError(f"saved EMA weights lack {sorted(missing)[:5]}")
        with torch.no_grad():
            for name, t in self.shadow.items():
                t.copy_(tensors[name])
        self.updates = updates

    @contextlib.contextmanager
    def swapped_into(self, module: torch.nn.Module):
        """The module holds the EMA weights inside the block and its own ones again after it."""
        live = dict(module.named_parameters())
        live.update(dict(module.named_buffers()))
        saved = {n: t.detach().clone() for n, t in live.items()}
        with torch.no_grad():
            for n, t in live.items():
                t.copy_(self.shadow[n])
        try:
            yield module
        finally:
            with torch.no_grad():
                for n, t in live.items():
                    t.copy_(saved[n])


def _rng_state(gen: torch.Generator) -> dict:
    np_state = np.random.get_state()
    return {"torch": torch.get_rng_state(), "batch_generator": gen.get_state(),
            "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "numpy_rest": [int(np_state[2]), int(np_state[3]), float(np_state[4])],
            "python": random.getstate()}


def _set_rng_state(state: dict, gen: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    gen.set_state(state["batch_generator"])
    pos, has_gauss, cached = state["numpy_rest"]
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate(state["python"])


def save_training_state(folder: Path, step: int, optimizer, scheduler, gen: torch.Generator, policy,
                        ema: WeightEMA | None, loss_ema: float | None, wall_time_s: float) -> None:
    """What ``--resume`` needs beyond ``pretrained_model``: optimizer, scheduler, RNG states, step,
    loss EMA and, with ``--ema-decay``, the EMA weights and the raw (trained) weights."""
    from safetensors.torch import save_file, save_model

    folder.mkdir(parents=True)
    torch.save(optimizer.state_dict(), folder / "optimizer_state.pt")
    if scheduler is not None:
        torch.save(scheduler.state_dict(), folder / "scheduler_state.pt")
    torch.save(_rng_state(gen), folder / "rng_state.pt")
    if ema is not None:
        save_file({k: v.contiguous() for k, v in ema.shadow.items()}, str(folder / "ema_shadow.safetensors"))
        save_model(policy, str(folder / "policy_raw.safetensors"))
    (folder / "training_step.json").write_text(json.dumps(
        {"step": step, "loss_ema": loss_ema, "wall_time_s": wall_time_s,
         "ema_updates": None if ema is None else ema.updates}, indent=1))


def save_checkpoint(out_dir: Path, step: int, policy, pre, post, record: dict, write_state=None,
                    ema: WeightEMA | None = None) -> Path:
    """``checkpoints/<step>/{pretrained_model,training_state}``, written under a temporary name and
    renamed into place, then ``checkpoints/last`` repointed: an interrupted write leaves ``last`` on
    the previous complete checkpoint. ``write_state(folder)`` writes ``training_state``."""
    root = out_dir / "checkpoints"
    name = f"{step:06d}"
    tmp = root / f".tmp-{name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    ckpt = tmp / "pretrained_model"
    ckpt.mkdir(parents=True)
    with ema.swapped_into(policy) if ema is not None else contextlib.nullcontext():
        policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    (ckpt / "kdp_train.json").write_text(json.dumps(record, indent=1))
    if write_state is not None:
        write_state(tmp / "training_state")
    final = root / name
    if final.exists():  # left by an interrupted run past the checkpoint being resumed from
        shutil.rmtree(final)
    tmp.rename(final)
    from kdp_lerobot.evaluation.checkpoint import point_link

    point_link(root, "last", name)
    return final / "pretrained_model"


def saved_record(output_dir: str | Path) -> tuple[dict, Path]:
    """The ``kdp_train.json`` of ``output_dir``'s last checkpoint and that checkpoint's folder, or a
    ValueError saying why there is nothing to resume."""
    out = Path(output_dir)
    if not out.is_dir():
        raise ValueError(f"--resume: output dir {out} does not exist (nothing to resume)")
    last = out / "checkpoints" / "last"
    if not last.exists():
        raise ValueError(f"--resume: {out} has no checkpoint to resume from ({last} is missing)")
    folder = last.resolve()
    record_file = folder / "pretrained_model" / "kdp_train.json"
    if not (folder / "training_state" / "training_step.json").is_file() or not record_file.is_file():
        raise ValueError(f"--resume: {folder} has no training_state/ (written by a kdp-train without resume "
                         "support?); it cannot be resumed")
    return json.loads(record_file.read_text()), folder


def _normalized(value):
    return json.loads(json.dumps(value))


def _check_same_run(saved: dict, wanted: dict) -> None:
    for field in RUN_FIELDS:
        legacy = LEGACY_RUN_VALUES.get(field)
        if field == "init_stats":  # before the field: an init took the dataset's stats
            legacy = "dataset" if saved.get("init_from") else None
        have, want = saved.get(field, legacy), wanted[field]
        if field == "dataset_root" and have is not None and Path(have).resolve() == Path(want).resolve():
            continue
        if _normalized(have) != _normalized(want):
            raise ValueError(f"--resume: {field} differs from the saved run's kdp_train.json: saved {have!r}, "
                             f"given {want!r}")


def checkpoint_stats(path: str | Path) -> dict[str, dict[str, torch.Tensor]]:
    """The normalization stats a pretrained_model's preprocessor holds ({feature: {stat: tensor}}), as
    ``make_pre_post_processors(dataset_stats=...)`` takes them."""
    from safetensors.torch import load_file

    from kdp_lerobot.evaluation.checkpoint import CheckpointError

    folder = Path(path)
    steps = json.loads((folder / "policy_preprocessor.json").read_text())["steps"]
    files = [st["state_file"] for st in steps if st.get("registry_name") == "normalizer_processor" and "state_file" in st]
    if not files:
        raise CheckpointError(f"--init-from {folder}: its preprocessor has no normalizer with saved stats "
                              "(use --init-stats dataset)")
    stats: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in load_file(str(folder / files[0])).items():
        feature, stat = key.rsplit(".", 1)
        stats.setdefault(feature, {})[stat] = value
    return stats


def load_init_weights(policy, path: str | Path, policy_type: str) -> None:
    """Load a pretrained_model's weights into ``policy``; CheckpointError when the folder is not a
    checkpoint of ``policy_type`` or its tensors do not fit ``policy``'s architecture."""
    from safetensors import safe_open
    from safetensors.torch import load_model

    from kdp_lerobot.evaluation.checkpoint import CheckpointError, check_pretrained_model

    folder = Path(path)
    check_pretrained_model(folder, require_type=policy_type)
    want = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    with safe_open(str(folder / "model.safetensors"), framework="pt") as f:
        have = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    unexpected = sorted(set(have) - set(want))
    shapes = [f"{k}: checkpoint {have[k]}, this policy {want[k]}" for k in sorted(set(have) & set(want))
              if have[k] != want[k]]
    hint = " (pass the --policy overrides the checkpoint was trained with; its config.json has them)"
    if unexpected or shapes:
        detail = "; ".join(shapes[:3] + [f"unexpected tensor {k}" for k in unexpected[:3]])
        raise CheckpointError(f"--init-from {folder}: architecture differs from this policy's: {detail}{hint}")
    missing, _ = load_model(policy, str(folder / "model.safetensors"), strict=False)
    if missing:
        raise CheckpointError(f"--init-from {folder}: architecture differs from this policy's: the checkpoint "
                              f"lacks {', '.join(sorted(missing)[:3])}{hint}")


def train(dataset_root: str, repo_id: str, policy_type: str, overrides: dict, steps: int, batch_size: int,
          output_dir: str, seed: int = 0, save_freq: int | None = None, log_freq: int = 100,
          progress: bool = True, stratify: bool = False, ema_decay: float = 0.0, init_from: str | None = None,
          resume: bool = False, brake_weight: float = 1.0, brake_threshold: float = -0.5,
          brake_min_speed: float = 0.0, history_noise: float = 0.0, keyframe_weight: float = 1.0,
          keyframe_threshold: float = 0.3, hold_brake: float = 0.0, hold_brake_history: bool = False,
          init_stats: str | None = None) -> Path:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from tqdm import tqdm

    import lerobot_policy_kdp  # noqa: F401  (registers kdp)

    out = Path(output_dir)
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps and batch size must be >= 1, got {steps} and {batch_size}")
    if not 0.0 <= ema_decay < 1.0:
        raise ValueError(f"--ema-decay must be in [0, 1) (0 turns it off), got {ema_decay}")
    if brake_weight != 1.0:  # refuse bad values before loading anything
        brake_weights(torch.zeros(1, len(spec.ACTION_NAMES)), brake_weight, brake_threshold,
                      torch.zeros(1, len(spec.STATE_NAMES)), brake_min_speed)
    elif brake_min_speed != 0.0:
        raise ValueError(f"--brake-min-speed {brake_min_speed} needs --brake-weight (the weight of the hard brakes "
                         "it selects)")
    if history_noise < 0 or not math.isfinite(history_noise):
        raise ValueError(f"--history-noise must be a finite std >= 0 (0 = off), got {history_noise}")
    keyframe_weights(torch.zeros(1, len(spec.ACTION_NAMES)), torch.zeros(1, len(spec.STATE_NAMES)),
                     keyframe_weight, keyframe_threshold)  # refuse bad values before loading anything
    if keyframe_weight == 1.0 and keyframe_threshold != 0.3:
        raise ValueError(f"--keyframe-threshold {keyframe_threshold} needs --keyframe-weight (the weight of the "
                         "keyframes it selects)")
    if hold_brake != 0.0:  # refuse bad values before loading anything
        hold_brake_labels(torch.zeros(1, len(spec.ACTION_NAMES)), torch.zeros(1, len(spec.STATE_NAMES)), hold_brake)
    if hold_brake_history and hold_brake == 0.0:
        raise ValueError("--hold-brake-history needs --hold-brake (the speed below which a brake is held)")
    if init_from is not None:
        init_from = str(Path(init_from).resolve())
        init_stats = init_stats or "checkpoint"
        if init_stats not in INIT_STATS:
            raise ValueError(f"--init-stats must be one of {', '.join(INIT_STATS)}, got {init_stats!r}")
    elif init_stats is not None:
        raise ValueError(f"--init-stats {init_stats} needs --init-from (the checkpoint whose stats it names)")
    record = {"dataset_root": str(dataset_root), "repo_id": repo_id, "policy_type": policy_type,
              "overrides": overrides, "steps": steps, "batch_size": batch_size, "seed": seed, "stratify": stratify,
              "ema_decay": float(ema_decay), "init_from": init_from, "brake_weight": float(brake_weight),
              "brake_threshold": float(brake_threshold), "brake_min_speed": float(brake_min_speed),
              "history_noise": float(history_noise), "keyframe_weight": float(keyframe_weight),
              "keyframe_threshold": float(keyframe_threshold), "hold_brake": float(hold_brake),
              "hold_brake_history": bool(hold_brake_history), "init_stats": init_stats, "save_freq": save_freq,
              "log_freq": log_freq}
    if resume:
        saved, resume_dir = saved_record(out)
        _check_same_run(saved, record)
        record["dataset_root"] = saved["dataset_root"]
    elif out.exists():
        raise FileExistsError(f"output dir {out} already exists; choose a new one (or --resume it)")
    if init_from is not None and not resume:
        from kdp_lerobot.evaluation.checkpoint import check_pretrained_model

        check_pretrained_model(init_from, require_type=policy_type)  # before loading any data
    torch.manual_seed(seed)
    cfg_cls = PreTrainedConfig.get_choice_class(policy_type)
    if overrides.get("device", "cpu") != "cpu":
        raise ValueError(f"kdp-train runs on the CPU only (got device={overrides['device']!r}); use lerobot-train "
                         "--policy.device=cuda for a GPU")
    if resume:
        # The saved config, not today's defaults: a field whose default changed since the run began
        # keeps the run's value (KDPConfig.from_pretrained reads an older config.json as it was
        # meant; the overrides were checked equal to the saved ones above).
        cfg = cfg_cls.from_pretrained(str(resume_dir / "pretrained_model"))
        cfg.device = "cpu"
    else:
        cfg = cfg_cls(**{"push_to_hub": False, **overrides, "device": "cpu"})
    ds, columns = load_columns(repo_id, dataset_root)
    record.update({"frames": int(len(columns["action"])), "episodes": int(ds.meta.total_episodes),
                   "torch_threads": torch.get_num_threads()})
    if resume:
        for field in ("frames", "episodes"):
            if saved.get(field) != record[field]:
                raise ValueError(f"--resume: the dataset changed since the saved run: {field} was "
                                 f"{saved.get(field)}, is {record[field]}")
    policy = make_policy(cfg, ds_meta=ds.meta)
    if init_from is not None and not resume:
        load_init_weights(policy, init_from, policy_type)
    stats = ds.meta.stats
    if init_stats == "checkpoint":  # the init's weights expect its own input scale (MIN_MAX shifts with the data)
        # on --resume, the run's own saved copy of them: the init folder need not be there any more
        stats = {**ds.meta.stats, **checkpoint_stats(resume_dir / "pretrained_model" if resume else init_from)}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    sampler = WindowSampler(columns, columns["episode_index"].numpy(), cfg.observation_delta_indices,
                            cfg.action_delta_indices, getattr(cfg, "drop_n_last_frames", 0) or 0)
    if stratify:
        sampler.stratify_by(columns["task_index"])
        if batch_size < len(sampler.strata):
            raise ValueError(f"--stratify needs a batch of at least one frame per task ({len(sampler.strata)}), "
                             f"got {batch_size}")
    weights = None
    if brake_weight != 1.0:
        weights = brake_weights(columns["action"], brake_weight, brake_threshold, columns["observation.state"],
                                brake_min_speed)
        record["brake_frames"] = int((weights != 1.0).sum())
    if keyframe_weight != 1.0:
        keyframes = keyframe_weights(columns["action"], columns["observation.state"], keyframe_weight,
                                     keyframe_threshold)
        record["keyframe_frames"] = int((keyframes != 1.0).sum())
        weights = keyframes if weights is None else weights * keyframes
    if weights is not None:
        sampler.weight_frames(weights)
    recorded_action = columns["action"]
    if hold_brake != 0.0:  # after the weights: they are drawn by the recorded labels
        columns["action"], record["hold_frames"] = hold_brake_labels(columns["action"], columns["observation.state"],
                                                                     hold_brake)
        if hold_brake_history:
            columns["observation.state"], record["hold_history_entries"] = held_brake_history(
                columns["observation.state"], columns["episode_index"], hold_brake)
    if history_noise > 0:
        sampler.add_history_noise(history_noise, history_columns())
    if getattr(cfg, "decision_loss_weight", 0.0) > 0:  # from the recorded labels, before --hold-brake's
        columns[spec.DECISION_KEY] = decision_labels(recorded_action, columns["observation.state"])
        record["decision_frames"] = {"start": int((columns[spec.DECISION_KEY] == 1).sum()),
                                     "hold": int((columns[spec.DECISION_KEY] == 0).sum())}
    opt_cfg = cfg.get_optimizer_preset()
    optimizer = opt_cfg.build(policy.get_optim_params())
    sched_cfg = cfg.get_scheduler_preset()
    scheduler = sched_cfg.build(optimizer, steps) if sched_cfg is not None else None
    gen = torch.Generator().manual_seed(seed)
    ema = WeightEMA(policy, ema_decay) if ema_decay > 0 else None
    start, loss_ema, wall0 = 0, None, 0.0
    if resume:
        start, loss_ema, wall0 = _load_training_state(resume_dir, policy, optimizer, scheduler, gen, ema)
        for stale in (out / "checkpoints").glob(".tmp-*"):
            shutil.rmtree(stale)
        log_file = out / "train_log.jsonl"
        kept = [line for line in (log_file.read_text().splitlines() if log_file.exists() else [])
                if line.strip() and json.loads(line).get("step", 0) <= start]
        log_file.write_text("".join(line + "\n" for line in kept))
        log = log_file.open("a")
        ckpt = resume_dir / "pretrained_model"
    else:
        out.mkdir(parents=True)
        log = (out / "train_log.jsonl").open("w")
    policy.train()
    t0 = time.perf_counter() - wall0
    bar = tqdm(range(start + 1, steps + 1), desc=f"train {policy_type}", disable=not progress,
               initial=start, total=steps)
    try:
        for step in bar:
            drawn = sampler.batch(batch_size, gen)
            batch = pre(drawn)
            if spec.DECISION_KEY in drawn:  # not a LeRobot key: the processors drop it
                batch[spec.DECISION_KEY] = drawn[spec.DECISION_KEY]
            loss, info = policy.forward(batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss is {loss.item()} at step {step}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), opt_cfg.grad_clip_norm or math.inf)
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            if hasattr(policy, "update"):
                policy.update()
            if ema is not None:
                ema.update()
            loss_ema = loss.item() if loss_ema is None else 0.98 * loss_ema + 0.02 * loss.item()
            if step % log_freq == 0 or step == steps:
                entry = {"step": step, "loss": loss.item(), "grad_norm": float(grad_norm),
                         "lr": optimizer.param_groups[0]["lr"], "time_s": time.perf_counter() - t0}
                entry.update({k: float(v) for k, v in (info or {}).items() if isinstance(v, (int, float))})
                log.write(json.dumps(entry) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{loss_ema:.4f}")
            if (save_freq and step % save_freq == 0) or step == steps:
                wall = time.perf_counter() - t0
                record.update({"trained_steps": step, "wall_time_s": wall, "loss_ema": loss_ema})

                def write_state(folder, step=step, wall=wall):
                    save_training_state(folder, step, optimizer, scheduler, gen, policy, ema, loss_ema, wall)

                ckpt = save_checkpoint(out, step, policy, pre, post, record, write_state, ema)
                policy.train()
    finally:
        log.close()
    return ckpt


def _load_training_state(folder: Path, policy, optimizer, scheduler, gen, ema) -> tuple[int, float | None, float]:
    from safetensors.torch import load_file, load_model

    ts = folder / "training_state"
    meta = json.loads((ts / "training_step.json").read_text())
    if ema is not None:
        load_model(policy, str(ts / "policy_raw.safetensors"))
        ema.load_shadow(load_file(str(ts / "ema_shadow.safetensors")), meta["ema_updates"])
    else:
        load_model(policy, str(folder / "pretrained_model" / "model.safetensors"))
    optimizer.load_state_dict(torch.load(ts / "optimizer_state.pt", weights_only=True))
    if scheduler is not None:
        scheduler.load_state_dict(torch.load(ts / "scheduler_state.pt", weights_only=True))
    _set_rng_state(torch.load(ts / "rng_state.pt", weights_only=True), gen)
    return int(meta["step"]), meta["loss_ema"], float(meta["wall_time_s"])


#: Defaults of the arguments that define a run; with --resume, those left out come from kdp_train.json.
RUN_DEFAULTS = {"policy_type": "kdp", "policy": [], "steps": 10000, "batch_size": 64, "seed": 0, "stratify": False,
                "ema_decay": 0.0, "init_from": None, "brake_weight": 1.0, "brake_threshold": -0.5,
                "brake_min_speed": 0.0, "history_noise": 0.0, "keyframe_weight": 1.0, "keyframe_threshold": 0.3,
                "hold_brake": 0.0, "hold_brake_history": False, "init_stats": None}


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kdp-train", description=__doc__.splitlines()[0],
                                formatter_class=spec.HelpFormatter)
    keep = argparse.SUPPRESS  # left out: the default, or with --resume the saved run's value
    p.add_argument("--dataset-root", default=keep, help="required unless --resume")
    p.add_argument("--repo-id", default=keep, help="default: local/<root folder name>")
    p.add_argument("--policy-type", default=keep,
                   help="any registered LeRobot policy type (kdp, diffusion, act, ...); default: kdp")
    p.add_argument("--policy", nargs="*", default=keep, metavar="KEY=VALUE",
                   help="config overrides, e.g. preset=small use_moe=false horizon=8")
    p.add_argument("--steps", type=int, default=keep, help="default: 10000")
    p.add_argument("--batch-size", type=int, default=keep, help="default: 64")
    p.add_argument("--seed", type=int, default=keep, help="default: 0")
    p.add_argument("--save-freq", type=int, default=None,
                   help="also checkpoint every N steps (with --resume: the saved run's, unless given)")
    p.add_argument("--log-freq", type=int, default=None, help="default: 100 (with --resume: the saved run's)")
    p.add_argument("--threads", type=spec.threads_arg, default=None,
                   help="torch threads (default: torch's choice; with --resume: the saved run's)")
    p.add_argument("--output-dir", required=True)
    p.add_argument("--stratify", action="store_true", default=keep,
                   help="every batch holds all tasks in equal shares (the mutual-information term is then "
                        "estimated over all knowledge categories in every step, as in Mod-Squad)")
    p.add_argument("--ema-decay", type=float, default=keep,
                   help="keep an EMA of the weights with this decay (warm-up min(D, (1+t)/(10+t))); checkpoints "
                        "then hold the EMA weights. Default: 0 (off)")
    p.add_argument("--init-from", default=keep, metavar="PRETRAINED_MODEL",
                   help="start from this checkpoint's weights (same policy type and architecture) instead of a "
                        "random init")
    p.add_argument("--init-stats", choices=INIT_STATS, default=keep,
                   help="with --init-from: normalize with the checkpoint's stats (default; its weights were trained "
                        "for them) or with --dataset-root's (as lerobot-train does when fine-tuning)")
    p.add_argument("--brake-weight", type=float, default=keep, metavar="W",
                   help="draw the frames whose recorded action brakes harder than --brake-threshold W times as "
                        "often as the others (within each task with --stratify); default: 1 (off)")
    p.add_argument("--brake-threshold", type=float, default=keep, metavar="A2",
                   help="with --brake-weight: a frame brakes hard when its a2 is below this; default: -0.5")
    p.add_argument("--brake-min-speed", type=float, default=keep, metavar="V",
                   help="with --brake-weight: only hard brakes recorded at V m/s or faster count (not those that "
                        "hold a standing car); default: 0 (every hard brake)")
    p.add_argument("--history-noise", type=float, default=keep, metavar="STD",
                   help="add N(0, STD^2) noise to the past actions in observation.state of every drawn sample "
                        "(clipped to [-1, 1]; the actions to predict stay as recorded); default: 0 (off)")
    p.add_argument("--keyframe-weight", type=float, default=keep, metavar="W",
                   help="draw the frames whose recorded a2 differs from the last applied one (action_t-1.accel) "
                        "by more than --keyframe-threshold W times as often (within each task with --stratify); "
                        "default: 1 (off)")
    p.add_argument("--keyframe-threshold", type=float, default=keep, metavar="D",
                   help="with --keyframe-weight: the change of a2 that makes a frame a keyframe; default: 0.3")
    p.add_argument("--hold-brake", type=float, default=keep, metavar="V",
                   help="train on a2 = -1 (full brake) wherever the recorded ego stands below V m/s and its label "
                        "does not accelerate (a2 <= 0), the labels that hold a car at a yield line; default: 0 (off)")
    p.add_argument("--hold-brake-history", action="store_true", default=keep,
                   help="with --hold-brake: also read -1 for the past accelerator commands in observation.state "
                        "that were applied to a standing ego without accelerating (as the policy's own history "
                        "then holds)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --output-dir from checkpoints/last; other run arguments, if given, "
                        "must equal the saved kdp_train.json")
    p.add_argument("--no-progress", action="store_true")
    args = vars(p.parse_args(argv))
    try:
        if args["resume"]:
            saved, _ = saved_record(args["output_dir"])
            # Not part of what the run is, but a resumed run goes on as it began: two runs resumed
            # side by side with torch's default threads each would oversubscribe the cores several-fold,
            # and one without its save cadence would checkpoint only at the end.
            for key, saved_key in (("save_freq", "save_freq"), ("log_freq", "log_freq"), ("threads", "torch_threads")):
                if args[key] is None:
                    args[key] = saved.get(saved_key)
            saved_args = {"dataset_root": saved["dataset_root"], "repo_id": saved["repo_id"],
                          "policy": None, **{k: saved.get(k, v) for k, v in RUN_DEFAULTS.items() if k != "policy"}}
            run = {**saved_args, **args}
            overrides = parse_overrides(args["policy"]) if "policy" in args else saved["overrides"]
        else:
            if "dataset_root" not in args:
                p.error("--dataset-root is required (unless --resume)")
            run = {**RUN_DEFAULTS, **args}
            run.setdefault("repo_id", f"local/{Path(run['dataset_root']).name}")
            overrides = parse_overrides(run["policy"])
        if run["log_freq"] is None:  # neither given nor saved
            run["log_freq"] = 100
        if args["threads"] is not None:
            torch.set_num_threads(args["threads"])
        in_main_thread = threading.current_thread() is threading.main_thread()
        if in_main_thread:
            previous = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM ends the run like Ctrl-C
        try:
            ckpt = train(run["dataset_root"], run["repo_id"], run["policy_type"], overrides, run["steps"],
                         run["batch_size"], run["output_dir"], run["seed"], run["save_freq"], run["log_freq"],
                         not run["no_progress"], stratify=run["stratify"], ema_decay=run["ema_decay"],
                         init_from=run["init_from"], resume=run["resume"], brake_weight=run["brake_weight"],
                         brake_threshold=run["brake_threshold"], brake_min_speed=run["brake_min_speed"],
                         history_noise=run["history_noise"], keyframe_weight=run["keyframe_weight"],
                         keyframe_threshold=run["keyframe_threshold"], hold_brake=run["hold_brake"],
                         hold_brake_history=run["hold_brake_history"], init_stats=run["init_stats"])
        finally:
            if in_main_thread:
                signal.signal(signal.SIGTERM, previous)
    except (ValueError, FileExistsError) as err:
        print(f"kdp-train: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"kdp-train: interrupted; checkpoints/last is the last complete checkpoint: continue with "
              f"kdp-train --resume --output-dir {args['output_dir']}", file=sys.stderr)
        return 130
    print(f"checkpoint: {ckpt}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
