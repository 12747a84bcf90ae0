"""Can what the policy sees tell a start from a hold at a yield line? Classifiers against the policy.

    .venv/bin/python scripts/go_wait_probe.py --train-root outputs/data_smooth_r1x_doppler_rb --test-root outputs/dagger_doppler_rb2_e outputs/dagger_doppler_rb2_f --policy checkpoints/kdp_small --scenario Roundabout
    .venv/bin/python scripts/go_wait_probe.py --decision brake --train-root outputs/kdp_driving_smooth --test-root outputs/dagger_smooth_r1_a --policy checkpoints/kdp_small

The frames: a standing ego (below 0.5 m/s) in ``--scenario`` whose label starts it (``a2 >= 0.15``)
or holds it (``a2 <= 0``), the labels of ``kdp-train``'s ``decision_loss_weight``, with the frame
before it of the same episode (the two-step history the policy reads). Classifiers learn from the frames of ``--train-root`` (the
policy's training data) and every score is read on the frames of ``--test-root``: other episodes,
e.g. the next DAgger round's shards, that neither the classifiers nor the policy were trained on.
"Onsets" are the test frames where the ego was not already accelerating (the last executed
accelerator command <= 0.05): the decision itself, not its continuation.

``--decision brake`` asks the same of a moving ego (at or above 0.5 m/s): does the label brake hard
(``a2 <= -0.5``, the positive class) or not brake (``a2 >= 0``)? The policy's score is then the
share of its plans whose first ``a2`` is at or below -0.5, and the onsets are the frames whose last
executed accelerator is above -0.5 (the ego not yet braking hard): whether a separate classifier
could tell the policy when to yield while it drives, as the start gate tells it when to go.

The scorers, each giving a start frame a higher score than a hold frame when it can tell them apart:
- ``policy``: the share of ``--samples`` plans, each from its own generator, whose first ``a2`` is
  above 0.05 (how often the policy starts there; it samples one plan per decision);
- ``probe: policy encoding``: logistic regression on the policy's frozen scene encoding (the mean
  of its observation tokens, what a scene router reads);
- ``logistic: observation`` and ``logistic: state only``: logistic regression on the normalized
  two-step observation, and on its ego state and navigation features alone (no LiDAR);
- ``encoder from scratch``: the policy's observation encoder, freshly initialized and trained for
  this decision alone (``--steps`` minibatches), with a linear head on its scene encoding;
- ``the policy's go-or-wait head`` (a policy trained with ``decision_loss_weight``): its probability
  of a start;
- ``the policy's start gate`` (a checkpoint written by ``kdp-gate``): its probability of a start;
  ``the policy's brake gate`` (``kdp-gate --gate brake``): its probability of a hard brake.

The table gives each scorer's AUC (the chance that a random start frame scores above a random hold
frame; 0.5 is no information) with a 95 % interval from resampling test episodes, over all test
frames and over the onsets, and its balanced accuracy (the mean of the two classes' hit rates) at
the threshold 0.5. A classifier well above the policy means the observation holds a distinction
the policy has not learnt; a classifier level with it, that the observation (or the data) lacks it.
"""

from __future__ import annotations

import argparse

import numpy as np

from braking_probe import (brake_labels, history_batch, parquet_files, previous_in_episode, read_frames,
                           require_two_frame_history)

from kdp_lerobot import spec
from kdp_lerobot.training.inmemory import BRAKE_HARD, BRAKE_NONE, DECISION_STANDING_SPEED

ONSET_ACCEL = 0.05  # the last executed accelerator at or below this: the ego was not yet starting


def standing_frames(frames: dict[str, np.ndarray], scenario: str, decision: str = "start") -> tuple[np.ndarray, np.ndarray]:
    """Indices of the frames of ``scenario`` whose label starts or holds a standing ego (kdp-train's
    ``decision_labels``, the labels of ``decision_loss_weight``; with ``decision="brake"``: whose
    label brakes a moving ego hard or not at all) and whose frame before is of the same episode, and
    their labels (1 = start, or brake)."""
    import torch

    from kdp_lerobot.training.inmemory import decision_labels

    if decision == "brake":
        label = brake_labels(frames["a2"], frames["state"])
    else:
        label = decision_labels(torch.from_numpy(frames["a2"][:, None]).expand(-1, 2), torch.from_numpy(frames["state"])).numpy()
    idx = np.flatnonzero(previous_in_episode((frames["scenario"] == spec.SCENARIOS.index(scenario)) & (label >= 0),
                                             frames["episode"]))
    return idx, label[idx].astype(np.float32)


def auc(score: np.ndarray, y: np.ndarray) -> float:
    """P(score of a random positive > score of a random negative), ties counted half."""
    pos, neg = score[y == 1], score[y == 0]
    if not len(pos) or not len(neg):
        return float("nan")
    order = np.sort(neg)
    below = np.searchsorted(order, pos, side="left")
    ties = np.searchsorted(order, pos, side="right") - below
    return float((below + 0.5 * ties).sum() / (len(pos) * len(neg)))


def fmt(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.3f}"


def auc_cell(score: np.ndarray, y: np.ndarray, episode: np.ndarray) -> str:
    """``AUC [lo, hi]``, or "-" where the frames hold one label only."""
    value = auc(score, y)
    if not np.isfinite(value):
        return "-"
    lo, hi = auc_interval(score, y, episode)
    return f"{value:.3f} [{fmt(lo)}, {fmt(hi)}]"


def auc_interval(score: np.ndarray, y: np.ndarray, episode: np.ndarray, n: int = 400) -> tuple[float, float]:
    """A 95 % percentile interval of the AUC, resampling whole episodes (frames of one wait are alike)."""
    rng = np.random.default_rng(0)
    groups = [np.flatnonzero(episode == e) for e in np.unique(episode)]
    values = []
    for _ in range(n):
        pick = np.concatenate([groups[i] for i in rng.integers(len(groups), size=len(groups))])
        values.append(auc(score[pick], y[pick]))
    values = np.asarray(values)
    if not np.isfinite(values).any():
        return float("nan"), float("nan")
    lo, hi = np.percentile(values[np.isfinite(values)], [2.5, 97.5])
    return float(lo), float(hi)


def fit_logistic(x: np.ndarray, y: np.ndarray, x_test: np.ndarray, steps: int = 500, decay: float = 1e-3) -> np.ndarray:
    """Class-balanced L2 logistic regression on standardized features; the test frames' probabilities."""
    import torch

    mean, std = x.mean(0), x.std(0) + 1e-6
    xt, yt = torch.from_numpy((x - mean) / std), torch.from_numpy(y)
    w = torch.zeros(x.shape[1], requires_grad=True)
    b = torch.zeros(1, requires_grad=True)
    pos = torch.tensor(float(y.mean()))
    weight = torch.where(yt > 0, 0.5 / pos, 0.5 / (1 - pos))
    opt = torch.optim.LBFGS([w, b], max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(xt @ w + b, yt, weight=weight) + decay * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return torch.sigmoid(torch.from_numpy((x_test - mean) / std) @ w + b).numpy()


def fit_encoder(config, obs: np.ndarray, y: np.ndarray, obs_test: np.ndarray, steps: int, seed: int = 0) -> np.ndarray:
    """The policy's observation encoder, fresh, with a linear head on its scene encoding, trained
    with class-balanced BCE on normalized histories [N, n_obs, dim]; the test frames' probabilities."""
    import torch

    from kdp_lerobot.policy.denoiser import KDPDenoiser

    torch.manual_seed(seed)
    encoder = KDPDenoiser(config, obs.shape[-1], config.action_feature.shape[0])
    head = torch.nn.Linear(config.n_emb, 1)
    params = list(encoder.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-3)
    xt, yt = torch.from_numpy(obs), torch.from_numpy(y)
    pos = float(y.mean())
    rng = np.random.default_rng(seed)

    def logits(x):
        return head(encoder.scene_encoding(encoder.encode_obs(x)))[:, 0]

    encoder.train()
    for _ in range(steps):
        i = torch.from_numpy(rng.integers(len(obs), size=256))
        weight = torch.where(yt[i] > 0, 0.5 / pos, 0.5 / (1 - pos))
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits(xt[i]), yt[i], weight=weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
    encoder.eval()
    with torch.no_grad():
        return torch.cat([torch.sigmoid(logits(c)) for c in torch.from_numpy(obs_test).split(1024)]).numpy()


class PolicyView:
    """A checkpoint's view of recorded frames: normalized histories, its scene encoding, its starts."""

    def __init__(self, path: str, num_inference_steps: int):
        from kdp_lerobot.evaluation.benchmark import load_policy_actor

        self.actor = load_policy_actor(path, "cpu", "DDIM", num_inference_steps)
        require_two_frame_history(self.actor.config, "go_wait_probe")
        self.model = self.actor.policy.model

    def observations(self, frames, idx: np.ndarray) -> np.ndarray:
        """Normalized histories [N, 2, dim], as the denoiser reads them."""
        import torch

        with torch.inference_mode():
            return np.concatenate([self.model.build_obs(self.actor.pre(history_batch(frames, c))).numpy()
                                   for c in np.array_split(idx, -(-len(idx) // 2048))])

    @staticmethod
    def _per_chunk(fn, obs: np.ndarray) -> np.ndarray:
        """``fn`` of the normalized histories, 2048 at a time, without autograd."""
        import torch

        with torch.inference_mode():
            return torch.cat([fn(c) for c in torch.from_numpy(obs).split(2048)]).numpy()

    def head(self, obs: np.ndarray) -> np.ndarray | None:
        """The policy's own go-or-wait head (``decision_loss_weight``), as a probability; None without one."""
        import torch

        den = self.model.denoiser
        if den.decision_head is None:
            return None
        return self._per_chunk(lambda c: torch.sigmoid(den.decision_logit(den.encode_obs(c))), obs)

    def gate(self, obs: np.ndarray, brake: bool = False) -> np.ndarray | None:
        """The policy's start gate (``kdp-gate``), as a probability of a start (``brake``: its brake
        gate, of a hard brake); None without one."""
        import torch

        gate = self.model.brake_gate if brake else self.model.gate
        if gate is None:
            return None
        return self._per_chunk(lambda c: torch.sigmoid(gate.logit(c)), obs)

    def encoding(self, obs: np.ndarray) -> np.ndarray:
        den = self.model.denoiser
        return self._per_chunk(lambda c: den.scene_encoding(den.encode_obs(c)), obs)

    def start_share(self, frames, idx: np.ndarray, samples: int, brake: bool = False) -> np.ndarray:
        """The share of ``samples`` plans per frame whose first a2 is above 0.05 (``brake``: at or
        below :data:`BRAKE_HARD`)."""
        import torch

        starts = np.zeros(len(idx))
        for chunk_pos in np.array_split(np.arange(len(idx)), -(-len(idx) // 100)):
            chunk = idx[chunk_pos]
            batch = self.actor.pre(history_batch(frames, chunk))
            for k in range(samples):
                self.actor.policy.reset()
                generators = [torch.Generator().manual_seed(int(i) * 100 + k) for i in chunk]
                with torch.inference_mode():
                    first = self.actor.policy.predict_action_chunk(batch, generator=generators, n_actions=1)[:, 0]
                a2 = self.actor.post(first).numpy()[:, 1]
                starts[chunk_pos] += (a2 <= BRAKE_HARD) if brake else (a2 > 0.05)
        return starts / samples


def executed_brakes(roots: list[str], scenario: str) -> str | None:
    """What the driver of recorded DAgger episodes did where its labeler would brake a moving ego
    hard: a line from their ``executed_action`` column, or None if the datasets have none."""
    import pyarrow.parquet as pq

    if any("executed_action" not in pq.read_schema(f).names for r in roots for f in parquet_files(r)):
        return None
    parts = [read_frames(r, executed=True) for r in roots]
    state, a2, done = (np.concatenate([f[k] for f in parts]) for k in ("state", "a2", "executed_a2"))
    here = np.concatenate([f["scenario"] for f in parts]) == spec.SCENARIOS.index(scenario)
    moving = here & (spec.ego_speed(state) >= DECISION_STANDING_SPEED)
    hard = here & (brake_labels(a2, state) == 1)
    if not hard.any():
        return None
    q10, q50, q90 = np.quantile(done[hard], [0.1, 0.5, 0.9])
    return (f"the recorded driver executed a2 <= {BRAKE_HARD:g} in {int((moving & (done <= BRAKE_HARD)).sum())} of "
            f"{int(moving.sum())} moving {scenario} frames; where its labeler brakes hard ({int(hard.sum())} frames) it "
            f"executed a2 {q50:+.2f} (10-90 %: {q10:+.2f} to {q90:+.2f}), below 0 in {(done[hard] < 0).mean():.0%}\n")


def read_roots(roots: list[str]) -> dict[str, np.ndarray]:
    """Frames of several datasets, episodes numbered apart."""

    parts = [read_frames(r, lidar=True) for r in roots]
    offset = 0
    for p in parts:
        p["episode"] = p["episode"] + offset
        offset = int(p["episode"].max()) + 1
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def main() -> None:
    import torch

    from kdp_lerobot.training.inmemory import DECISION_HOLD, DECISION_STANDING_SPEED, DECISION_START

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=spec.HelpFormatter)
    p.add_argument("--train-root", required=True, help="the dataset the classifiers learn from (the policy's training data)")
    p.add_argument("--test-root", required=True, nargs="+", help="datasets of other episodes, where every score is read")
    p.add_argument("--policy", required=True, help="a pretrained_model directory (its normalization and encoder)")
    p.add_argument("--scenario", type=spec.scenario_name, default="Roundabout")
    p.add_argument("--decision", choices=("start", "brake"), default="start",
                   help="start: a standing ego starts or holds; brake: a moving ego brakes hard or not")
    p.add_argument("--frames", type=int, default=1000, help="test frames per label (a random subset)")
    p.add_argument("--samples", type=int, default=8, help="plans per test frame for the policy's start share")
    p.add_argument("--num-inference-steps", type=int, default=5, help="DDIM steps of the policy's sampler")
    p.add_argument("--steps", type=int, default=2000, help="training minibatches of the encoder from scratch")
    p.add_argument("--threads", type=spec.threads_arg, default=1)
    args = p.parse_args()
    if args.frames < 1 or args.samples < 1 or args.steps < 1:
        p.error(f"--frames, --samples and --steps must be >= 1, got {args.frames}, {args.samples}, {args.steps}")
    torch.set_num_threads(args.threads)

    view = PolicyView(args.policy, args.num_inference_steps)
    train, test = read_roots([args.train_root]), read_roots(args.test_root)
    brake = args.decision == "brake"
    tr_idx, tr_y = standing_frames(train, args.scenario, args.decision)
    te_idx, te_y = standing_frames(test, args.scenario, args.decision)
    pos, neg = ("hard brakes", "no brakes") if brake else ("starts", "holds")
    if min(tr_y.sum(), (1 - tr_y).sum()) < 1 or not len(te_y):
        raise SystemExit(f"go_wait_probe: too few {'moving' if brake else 'standing'} {args.scenario} frames of "
                         f"each label (train {int(tr_y.sum())} {pos} / {int((1 - tr_y).sum())} {neg}, "
                         f"test {int(te_y.sum())} / {int((1 - te_y).sum())})")
    rng = np.random.default_rng(0)
    keep = np.concatenate([np.sort(rng.choice(np.flatnonzero(te_y == c), size=min(args.frames, int((te_y == c).sum())),
                                              replace=False)) for c in (1, 0)]).astype(np.int64)
    te_idx, te_y = te_idx[keep], te_y[keep]
    last_accel = test["state"][te_idx, spec.STATE_NAMES.index("action_t-1.accel")]
    onset = last_accel > BRAKE_HARD if brake else last_accel <= ONSET_ACCEL

    obs_tr, obs_te = view.observations(train, tr_idx), view.observations(test, te_idx)
    n_state = obs_tr.shape[-1] - view.model.denoiser.n_lidar if view.model.denoiser.n_lidar else obs_tr.shape[-1]
    scores = {
        f"policy (share of plans that {'brake hard' if brake else 'start'})": view.start_share(test, te_idx, args.samples, brake),
        "probe: policy encoding": fit_logistic(view.encoding(obs_tr), tr_y, view.encoding(obs_te)),
        "logistic: observation": fit_logistic(obs_tr.reshape(len(obs_tr), -1), tr_y, obs_te.reshape(len(obs_te), -1)),
        "logistic: state only": fit_logistic(obs_tr[..., :n_state].reshape(len(obs_tr), -1), tr_y,
                                             obs_te[..., :n_state].reshape(len(obs_te), -1)),
        "encoder from scratch": fit_encoder(view.actor.config, obs_tr, tr_y, obs_te, args.steps),
    }
    head = view.head(obs_te)
    if head is not None:
        scores["the policy's go-or-wait head"] = head
    for name, gate in (("start gate", view.gate(obs_te)), ("brake gate", view.gate(obs_te, brake=True))):
        if gate is not None:
            scores[f"the policy's {name}"] = gate
    episodes = test["episode"][te_idx]
    frames_said = (f"moving frames (at or above {DECISION_STANDING_SPEED:g} m/s), label hard brake a2 <= {BRAKE_HARD:g}, "
                   f"no brake a2 >= {BRAKE_NONE:g}" if brake else
                   f"standing frames (below {DECISION_STANDING_SPEED:g} m/s), label start a2 >= {DECISION_START:g}, "
                   f"hold a2 <= {DECISION_HOLD:g}")
    print(f"{args.scenario}: {frames_said}\ntrain {args.train_root}: {len(tr_idx)} frames ({int(tr_y.sum())} {pos}) of "
          f"{len(np.unique(train['episode'][tr_idx]))} episodes\ntest {' '.join(args.test_root)}: {len(te_idx)} frames "
          f"({int(te_y.sum())} {pos}) of {len(np.unique(episodes))} episodes, {int(onset.sum())} onsets "
          f"({int(te_y[onset].sum())} {pos})\n")
    executed = executed_brakes(args.test_root, args.scenario) if brake else None
    if executed:
        print(executed)
    print("| scorer | AUC, test frames [95 %] | AUC, onsets [95 %] | balanced accuracy at 0.5 |")
    print("|---|---|---|---|")
    for name, s in scores.items():
        hit = s >= 0.5
        rates = [hit[te_y == 1].mean() if (te_y == 1).any() else np.nan,
                 (~hit[te_y == 0]).mean() if (te_y == 0).any() else np.nan]
        print(f"| {name} | {auc_cell(s, te_y, episodes)} | {auc_cell(s[onset], te_y[onset], episodes[onset])} | "
              f"{fmt(np.mean(rates))} |")


if __name__ == "__main__":
    main()
