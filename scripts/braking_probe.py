"""Does a policy brake as its teacher would? The expert's label along the policy's own trajectory.

    .venv/bin/python scripts/braking_probe.py --policy checkpoints/kdp_small --scenario Intersection --seed 100056
    .venv/bin/python scripts/braking_probe.py --dataset-root outputs/data_smooth_r2x
    .venv/bin/python scripts/braking_probe.py --dataset-root outputs/data_smooth_r2x --policy checkpoints/kdp_small --scenario Roundabout

With ``--policy``: the checkpoint drives one held-out episode exactly as ``kdp-benchmark`` would (its
own settings or ``--temporal-ensemble-coeff``, the sampler seeded with the episode seed, DDIM-10 by
default), and at every decision
the rule expert (smooth style, the labeler of the training data) says what it would do in that
state, as DAgger would label it. Each printed row: the step, the ego's route position and speed,
the leader the expert follows (``SceneView.leader()``: the nearest car on the ego's path within
60 m, its gap bumper to bumper along the path and its speed), then the policy's and the expert's accelerator
``a2`` (brake below 0, full brake at -1); with ``--cars R`` also the cars within R m (what a
standing leader is waiting for); with ``--samples K`` also how K fresh plans from the same
observation history spread their first ``a2`` (10th, 50th and 90th percentile, the share above
0.05: what the policy might have done instead). Rows start at ``--from-s`` metres and come every
``--every`` decisions; the last row is the end of the episode. A last table averages both
accelerators over every decision of the episode, apart for decisions with and without a leader.
A checkpoint with a start gate (``start_gate``) adds the gate's p(start) to every row where the ego
stands ("-" where it moves and the gate is not asked), and the last table the standing decisions'
mean p(start) and the share at or above the gate's threshold.

With ``--dataset-root``: how often the dataset's labels brake hard (``a2`` below -0.5 and below
-0.9), per scenario: the share of frames a policy sees such a label in, and how many of the hard
brakes (``a2`` < -0.5) hold a standing ego (below ``--standing-speed`` m/s) rather than slow a
moving one (the frames ``kdp-train --brake-min-speed`` leaves out or keeps); the labels of a
standing ego by value; and, after each band of the ego's last accelerator command, the share of
the brake gate's labelled frames that brake hard (what a gate that reads the command history
learns to expect after its own cap).

With both: instead of a trace, can the policy tell a standing ego's labels apart? At up to
``--frames`` recorded frames of ``--scenario`` where the ego stands (below ``--standing-speed``)
and the label holds it (-0.5 < a2 <= 0), and as many where the label starts it (a2 >= 0.15), the
policy samples one plan from the recorded observation history (the frame and the one before, as
in training; each with its own generator) and the table compares its first ``a2`` with the label.
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

import numpy as np

from kdp_lerobot import spec
from kdp_lerobot.training.inmemory import BRAKE_HARD, BRAKE_NONE


def trace(args) -> None:
    import torch

    import kdp_lerobot  # noqa: F401  (registers the envs)
    from kdp_lerobot.evaluation.benchmark import ExpertActor, load_policy_actor, make_env

    torch.set_num_threads(args.threads)
    actor = load_policy_actor(args.policy, "cpu", args.noise_scheduler, args.num_inference_steps,
                              temporal_ensemble_coeff=args.temporal_ensemble_coeff)
    expert = ExpertActor("smooth")
    env = make_env(spec.env_id(args.scenario), actor)
    gate_p = trace_gate(actor)  # the gate's p(start) of the last decision, where it was asked
    actor.reset([args.seed])
    obs, _ = env.reset(seed=args.seed)
    print(f"{args.policy} in {args.scenario}, seed {args.seed}\n")
    traffic = env.unwrapped.traffic
    if args.cars:
        ego_route = traffic.ego.route
        meets = ", ".join(f"route {cv.other} at s = {cv.s_self:.0f} m ({cv.kind}, priority {cv.prio_self} "
                          f"against {cv.prio_other})" for cv in traffic.views[ego_route]) or "no other route"
        print(f"The ego drives route {ego_route}; it meets {meets}.\n")
    cars_col = f" cars within {args.cars:g} m: route, s (m), speed (m/s), stops in (m) |" if args.cars else ""
    samples_col = f" {args.samples} samples' a2: p10, p50, p90, share > 0.05 |" if args.samples else ""
    gate_col = " gate p(start) |" if gate_p is not None else ""
    print(f"| step | s (m) | speed (m/s) | leader: gap (m), speed (m/s) | policy a2 | expert a2 |{gate_col}{samples_col}{cars_col}")
    print("|---|---|---|---|---|---|" + ("---|" if gate_p is not None else "") + ("---|" if args.samples else "")
          + ("---|" if args.cars else ""))
    step, done, row = 0, False, None
    pairs = {"no leader": [], "a leader": []}  # (policy a2, expert a2) of every decision
    standing_p = []  # the gate's p(start) at every decision where the ego stood
    while not done:
        label = expert.act([env], [obs])[0]
        if gate_p is not None:
            gate_p.clear()
        action = actor.act([env], [obs])[0]
        scene = env.unwrapped.scene()
        gap, v_lead = scene.leader()
        row = (f"| {step} | {scene.ego.s:.1f} | {scene.ego.speed:.2f} | "
               f"{'-' if np.isinf(gap) else f'{gap:.1f}, {v_lead:.2f}'} | {action[1]:+.2f} | {label[1]:+.2f} |")
        if gate_p is not None:
            row += f" {gate_p[0]:.2f} |" if gate_p else " - |"
            standing_p.extend(gate_p)
        cars = f" {nearby_cars(traffic, env.unwrapped.ego.pos, args.cars)} |" if args.cars else ""
        pairs["no leader" if np.isinf(gap) else "a leader"].append((action[1], label[1]))
        if scene.ego.s >= args.from_s and step % args.every == 0:
            if args.samples:  # the queues hold this decision's history: draw fresh plans from it
                a2 = fresh_samples(actor, args.samples, seed=args.seed * 1000 + step)
                q = np.percentile(a2, [10, 50, 90])
                row += f" {q[0]:+.2f}, {q[1]:+.2f}, {q[2]:+.2f}, {(a2 > 0.05).mean():.2f} |"
            print(row + cars)
            row = None
        else:
            row += (" - |" if args.samples else "") + cars
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        step += 1
    if row is not None:
        print(row)
    print(f"\nend: {'success' if info['is_success'] else info.get('termination') or 'time limit'} after {step} decisions")
    # the whole episode, every decision: does the policy accelerate as much as its teacher would?
    print("\n| decisions | count | mean policy a2 | mean expert a2 |\n|---|---|---|---|")
    for name, got in pairs.items():
        if got:
            policy_a2, expert_a2 = np.mean(got, axis=0)
            print(f"| {name} | {len(got)} | {policy_a2:+.3f} | {expert_a2:+.3f} |")
    if standing_p:
        threshold = actor.policy.config.start_gate_threshold
        print(f"\nthe start gate at the {len(standing_p)} standing decisions: mean p(start) {np.mean(standing_p):.3f}, "
              f"{np.mean(np.array(standing_p) >= threshold):.2f} of them at or above its threshold {threshold:g}")
    env.close()


def trace_gate(actor) -> list[float] | None:
    """Wrap the policy's start gate (if it has one) so that each decision's p(start) of the first
    env lands in the returned list (empty where no ego stood and the gate was not asked)."""
    import torch

    gate = getattr(getattr(actor.policy, "model", None), "gate", None)
    if gate is None:
        return None
    seen: list[float] = []
    logit = gate.logit

    def traced(obs):
        out = logit(obs)
        seen.append(float(torch.sigmoid(out[0])))
        return out

    gate.logit = traced
    return seen


def fresh_samples(actor, k: int, seed: int) -> np.ndarray:
    """The first a2 of ``k`` plans sampled from the observation history in the policy's queues."""
    import torch

    generators = [torch.Generator().manual_seed(seed * 100 + i) for i in range(k)]
    with torch.inference_mode():
        plans = torch.cat([actor.policy.predict_action_chunk({}, generator=[g], n_actions=1)[:, 0]
                           for g in generators])
        return actor.post(plans).numpy()[:, 1]


def nearby_cars(traffic, ego_pos, radius: float) -> str:
    """The background cars within ``radius`` of the ego: route, position along it, speed, and where
    the traffic rules make it stop (``Traffic.yield_distance``; "-" when it may go)."""
    out = []
    for car in traffic.cars:
        if np.hypot(*(car.pos - ego_pos)) <= radius:
            stop = traffic.yield_distance(car.route, car.s, car.v, car.ticket, car.params.politeness)
            out.append(f"{car.route}, {car.s:.0f}, {car.v:.1f}, {'-' if np.isinf(stop) else f'{stop:.1f}'}")
    return "; ".join(out) or "-"


def parquet_files(root: str) -> list[str]:
    """The data files of a LeRobot v3.0 dataset root."""
    files = sorted(glob.glob(str(Path(root) / "data" / "*" / "*.parquet")))
    if not files:
        raise SystemExit(f"braking_probe: no data/*/*.parquet under {root} (a LeRobot v3.0 dataset root?)")
    return files


def read_frames(root: str, lidar: bool = False, executed: bool = False) -> dict[str, np.ndarray]:
    """Every frame of a LeRobot v3.0 dataset: ``state``, ``a2`` (the accelerator label), ``episode``,
    ``scenario`` (index into ``spec.SCENARIOS``), with ``lidar`` also ``lidar``, and with
    ``executed`` also ``executed_a2`` (the accelerator a DAgger recording's driver executed)."""
    import pyarrow.parquet as pq

    files = parquet_files(root)
    columns = ["action", "observation.state", "episode_index", "scenario_index"]
    columns += ["observation.environment_state"] if lidar else []
    columns += ["executed_action"] if executed else []
    # one thread: pyarrow's reader threads can abort the interpreter at exit in a short script
    tables = [pq.read_table(f, columns=columns, use_threads=False) for f in files]

    def column(name, dtype=np.float32):
        return np.concatenate([np.asarray(t.column(name).to_pylist(), dtype=dtype) for t in tables])

    frames = {"state": column("observation.state"), "a2": column("action")[:, 1],
              "episode": column("episode_index", np.int64), "scenario": column("scenario_index", np.int64).ravel()}
    if lidar:
        frames["lidar"] = column("observation.environment_state")
    if executed:
        frames["executed_a2"] = column("executed_action")[:, 1]
    return frames


def previous_in_episode(ok: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """``ok`` where the frame before is of the same episode (the two-frame history a policy reads)."""
    ok = ok.copy()
    ok[0] = False
    ok[1:] &= episode[1:] == episode[:-1]
    return ok


def history_batch(frames: dict[str, np.ndarray], idx: np.ndarray) -> dict:
    """The recorded two-frame histories (the frame before and the frame) of the frames ``idx``."""
    import torch

    return {"observation.state": torch.from_numpy(np.stack([frames["state"][idx - 1], frames["state"][idx]], 1)),
            "observation.environment_state": torch.from_numpy(np.stack([frames["lidar"][idx - 1], frames["lidar"][idx]], 1))}


def require_two_frame_history(config, script: str) -> None:
    """Refuse a policy whose observation history is not two consecutive frames."""
    if config.n_obs_steps != 2 or config.obs_stride != 1:
        raise SystemExit(f"{script}: histories are two consecutive frames (n_obs_steps 2, obs_stride 1); "
                         f"this policy has {config.n_obs_steps}, {config.obs_stride}")


def label_stats(root: str, frames: dict[str, np.ndarray], standing_speed: float = 0.5) -> None:
    a2, k = frames["a2"], frames["scenario"]
    speed = spec.ego_speed(frames["state"])
    print(f"{root}: labels that brake hard\n")
    print(f"| scenario | frames | a2 < -0.5 | a2 < -0.9 | a2 < -0.5 frames | of them standing (< {standing_speed:g} m/s) |")
    print("|---|---|---|---|---|---|")
    for i, scenario in enumerate(spec.SCENARIOS):
        m = k == i
        if m.any():
            hard = m & (a2 < -0.5)
            print(f"| {scenario} | {int(m.sum())} | {(a2[m] < -0.5).mean():.4f} | {(a2[m] < -0.9).mean():.4f} | "
                  f"{int(hard.sum())} | {int((hard & (speed < standing_speed)).sum())} |")
    print(f"\nthe labels of a standing ego (below {standing_speed:g} m/s): `kdp-train --hold-brake {standing_speed:g}` "
          "turns those with -1 < a2 <= 0 into -1\n")
    print("| scenario | standing frames | a2 = -1 | -1 < a2 <= -0.5 | -0.5 < a2 <= 0 | 0 < a2 <= 0.2 | a2 > 0.2 |")
    print("|---|---|---|---|---|---|---|")
    for i, scenario in enumerate(spec.SCENARIOS):
        m = (k == i) & (speed < standing_speed)
        if m.any():
            x = a2[m]
            counts = [(x <= -1).sum(), ((x > -1) & (x <= -0.5)).sum(), ((x > -0.5) & (x <= 0)).sum(),
                      ((x > 0) & (x <= 0.2)).sum(), (x > 0.2).sum()]
            print(f"| {scenario} | {int(m.sum())} | " + " | ".join(str(int(c)) for c in counts) + " |")
    print("\nthe brake gate's labels (a moving ego's hard brake a2 <= -0.5 or none a2 >= 0, "
          "kdp-gate --gate brake) after the ego's last accelerator command\n")
    print("| last command | labelled moving frames | share that brake hard |")
    print("|---|---|---|")
    for name, n, share in brakes_after_last_command(frames):
        print(f"| {name} | {n} | {share:.3f} |")


def brake_labels(a2: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Per frame: 1 where a moving ego's label brakes hard, 0 where it does not brake, -1 otherwise
    (kdp-gate's brake labels, ``training.inmemory.brake_labels``)."""
    import torch

    from kdp_lerobot.training.inmemory import brake_labels as labels

    return labels(torch.from_numpy(np.stack([np.zeros_like(a2), a2], 1)), torch.from_numpy(state)).numpy()


#: Bands of the ego's last executed accelerator command (``action_t-1.accel``), for the brake labels.
LAST_COMMAND_BANDS = (("a2 <= -0.5", lambda a: a <= BRAKE_HARD),
                      ("-0.5 < a2 < 0", lambda a: (a > BRAKE_HARD) & (a < BRAKE_NONE)),
                      ("a2 >= 0", lambda a: a >= BRAKE_NONE))


def brakes_after_last_command(frames: dict[str, np.ndarray]) -> list[tuple[str, int, float]]:
    """Per band of the ego's last accelerator command: the moving frames with a brake label
    (kdp-gate's, ``training.inmemory.brake_labels``: a hard brake or none) and the share of hard brakes."""
    label = brake_labels(frames["a2"], frames["state"])
    last = frames["state"][:, spec.STATE_NAMES.index("action_t-1.accel")]
    rows = []
    for name, band in LAST_COMMAND_BANDS:
        m = (label >= 0) & band(last)
        rows.append((name, int(m.sum()), float(label[m].mean()) if m.any() else float("nan")))
    return rows


def standing_test(args, frames: dict[str, np.ndarray]) -> None:
    """The policy's first a2 at recorded standing frames whose label holds or starts the ego."""
    import torch

    from kdp_lerobot.evaluation.benchmark import load_policy_actor

    torch.set_num_threads(args.threads)
    state, a2 = frames["state"], frames["a2"]
    ok = previous_in_episode((frames["scenario"] == spec.SCENARIOS.index(args.scenario))
                             & (spec.ego_speed(state) < args.standing_speed), frames["episode"])
    actor = load_policy_actor(args.policy, "cpu", args.noise_scheduler, args.num_inference_steps)
    require_two_frame_history(actor.config, "braking_probe")
    rng = np.random.default_rng(0)
    print(f"\n{args.policy} at standing {args.scenario} frames of {args.dataset_root} (below "
          f"{args.standing_speed:g} m/s; one sample each)\n")
    print("| label | frames there | tested | mean label a2 | mean policy a2 | policy a2 > 0.05 | policy a2 <= 0 |")
    print("|---|---|---|---|---|---|---|")
    for name, where in (("holds: -0.5 < a2 <= 0", ok & (a2 > -0.5) & (a2 <= 0)), ("starts: a2 >= 0.15", ok & (a2 >= 0.15))):
        idx = np.flatnonzero(where)
        if not len(idx):
            print(f"| {name} | 0 | 0 | - | - | - | - |")
            continue
        pick = np.sort(rng.choice(idx, size=min(args.frames, len(idx)), replace=False))
        got = []
        for chunk in np.array_split(pick, -(-len(pick) // 100)):
            batch = history_batch(frames, chunk)
            actor.policy.reset()
            generators = [torch.Generator().manual_seed(int(i)) for i in chunk]
            with torch.inference_mode():
                first = actor.policy.predict_action_chunk(actor.pre(batch), generator=generators, n_actions=1)[:, 0]
                got.append(actor.post(first).numpy()[:, 1])
        got = np.concatenate(got)
        print(f"| {name} | {len(idx)} | {len(pick)} | {a2[pick].mean():+.3f} | {got.mean():+.3f} | "
              f"{(got > 0.05).mean():.2f} | {(got <= 0).mean():.2f} |")


def main() -> None:
    from kdp_lerobot.evaluation.benchmark import ensemble_coeff_arg

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=spec.HelpFormatter)
    p.add_argument("--policy", help="a pretrained_model directory: trace one episode")
    p.add_argument("--scenario", type=spec.scenario_name, default="Intersection")
    p.add_argument("--seed", type=int, default=100056, help="the episode's seed (held-out seeds start at 100000)")
    p.add_argument("--from-s", type=float, default=60.0, help="print rows from this route position (m)")
    p.add_argument("--every", type=int, default=3, help="print every n-th decision")
    p.add_argument("--noise-scheduler", default="DDIM")
    p.add_argument("--num-inference-steps", type=int, default=10)
    p.add_argument("--temporal-ensemble-coeff", type=ensemble_coeff_arg, default=None, metavar="COEFF|off",
                   help="as in kdp-benchmark (default: the checkpoint's)")
    p.add_argument("--threads", type=spec.threads_arg, default=1)
    p.add_argument("--samples", type=int, default=0, metavar="K",
                   help="also show how K fresh plans from the same history spread their first a2, in every printed row")
    p.add_argument("--cars", type=float, default=0.0, metavar="R",
                   help="also list the background cars within R m of the ego in every row (route, route "
                        "position, speed, where the yield rules stop it), after the conflicts of the ego's route")
    p.add_argument("--dataset-root", help="a LeRobot dataset root: the share of hard-braking labels")
    p.add_argument("--standing-speed", type=float, default=0.5,
                   help="with --dataset-root: a hard brake below this speed (m/s) holds a standing ego")
    p.add_argument("--frames", type=int, default=600,
                   help="with --dataset-root and --policy: standing frames tested per kind of label")
    args = p.parse_args()
    if args.samples < 0 or args.frames < 1:
        p.error(f"--samples must be >= 0 and --frames >= 1, got {args.samples} and {args.frames}")
    if not args.policy and not args.dataset_root:
        p.error("give --policy (trace an episode) or --dataset-root (label statistics)")
    if args.dataset_root:
        frames = read_frames(args.dataset_root, lidar=bool(args.policy))  # read once for both tables
        label_stats(args.dataset_root, frames, args.standing_speed)
        if args.policy:
            standing_test(args, frames)
    elif args.policy:
        trace(args)


if __name__ == "__main__":
    main()
