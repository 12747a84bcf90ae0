"""``kdp-record``: drive the rule expert in the scenarios and write a LeRobot v3.0 dataset.

Each episode is rolled out in memory first and handed to the dataset only when it is complete (and
successful, unless ``--keep-failed``), so a run stopped by Ctrl-C (SIGINT), SIGTERM or an exception
leaves a dataset that loads with every completed episode and no partial one. A signal stops the run
at once, dropping the episode in progress, except while the dataset writes an episode or finalizes:
there it waits until the write is done, because stopping halfway would corrupt the files. The exit
code of an interrupted run is 128 + the signal (130 for SIGINT, 143 for SIGTERM).

An existing root is never touched without ``--overwrite``. With it, the new dataset is recorded in a
folder beside the old one and swapped in only once it has been finalized; an overwrite that fails,
is interrupted (even during finalizing) or keeps no episode leaves the old dataset as it was and
removes the new one. A new recording that keeps no episode leaves no folder behind, as a LeRobot
dataset without episodes does not load.

DAgger mode (``--policy PATH --beta B``): a checkpoint drives, mixed with the expert per decision:
with probability B the expert's action is executed, else the policy's. The rule expert labels every
frame (``action``), ``executed_action`` is what ran and ``expert_executed`` says who drove. The
mixing coin and the policy's sampler are seeded from the episode seed, so an episode depends only on
its seed. Failed episodes are kept (unless ``--drop-failed``); seeds >= 100000 are refused (held out
for evaluation). ``--merge DS1 DS2 ...`` combines finished recordings (rounds, or shards recorded in
parallel with disjoint seeds) into ``--root`` with LeRobot's ``aggregate_datasets``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kdp_lerobot import spec

logger = logging.getLogger(__name__)

FPS = 10  # the env's decision rate
ROBOT_TYPE = "kdp_driving_car"
IMAGE_KEY = "observation.images.top"


def dataset_features(with_images: bool = False, image_shape=(240, 240, 3), lidar_doppler: bool = False) -> dict:
    """LeRobot feature spec of a recorded dataset; names come from :mod:`kdp_lerobot.spec`.
    ``lidar_doppler``: the env option of that name, which appends radial speeds to the LiDAR."""
    features = {
        "observation.state": {"dtype": "float32", "shape": (spec.STATE_DIM,), "names": spec.STATE_NAMES},
        "observation.environment_state": {"dtype": "float32", "shape": (spec.env_state_dim(lidar_doppler),),
                                          "names": spec.env_state_names(lidar_doppler)},
        "action": {"dtype": "float32", "shape": (2,), "names": spec.ACTION_NAMES},
        "executed_action": {"dtype": "float32", "shape": (2,), "names": spec.ACTION_NAMES},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "scenario_index": {"dtype": "int64", "shape": (1,), "names": None},
        # who drove this frame: always written (all True for plain expert recordings), so plain and
        # DAgger recordings have equal features and LeRobot's aggregation can merge them
        "expert_executed": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if with_images:
        features[IMAGE_KEY] = {"dtype": "video", "shape": image_shape, "names": ["height", "width", "channels"]}
    return features


@dataclass
class Episode:
    scenario: str
    seed: int
    frames: list[dict]
    success: bool
    termination: str


def rollout(env, expert, seed: int, render: bool = False, noise: float = 0.0, driver=None,
            beta: float = 1.0) -> Episode:
    """One expert episode as a list of LeRobot frames (obs before the action, reward after it).

    ``action`` is the expert's command. With ``noise > 0`` the env executes it plus temporally
    correlated Gaussian noise of that standard deviation (``executed_action``), so the episode
    visits states slightly off the expert's path and the labels show how the expert recovers
    (DART, Laskey et al. 2017): behaviour cloning needs that, or the policy's small errors
    compound into states it has never seen. With ``noise = 0`` both columns are equal.

    DAgger (``driver``: an actor with ``reset(seeds)`` and ``act(envs, obs_list)``, e.g.
    :func:`~kdp_lerobot.evaluation.benchmark.load_policy_actor`): per decision a coin with
    probability ``beta`` picks the expert's action to execute, else the driver's (clipped to the
    action space). The coin comes from ``numpy.random.default_rng([seed, 11])``, and the driver is
    reset with ``[seed]`` (kdp: its sampler generator is seeded with the episode seed), so an episode
    depends only on its seed. The driver is queried at every decision, also when the expert's action
    runs, so its action queue follows the episode. ``action`` stays the expert's label for the state.
    """
    obs, info = env.reset(seed=seed)
    scenario = env.unwrapped.scenario
    k = spec.SCENARIOS.index(scenario)
    rng = np.random.default_rng([seed, 7])  # the noise is seeded with the episode
    drift = np.zeros(2)
    coin = np.random.default_rng([seed, 11])
    if driver is not None:
        driver.reset([seed])
    frames: list[dict] = []
    done = False
    while not done:
        action = expert.act(env)
        executed = action
        by_expert = True
        if driver is not None:
            proposal = np.clip(np.asarray(driver.act([env], [obs])[0], dtype=np.float32), -1.0, 1.0)
            by_expert = bool(coin.random() < beta)
            if not by_expert:
                executed = proposal
        elif noise > 0.0:
            # AR(1) with stationary std = noise and a correlation time of ~1 s
            drift = 0.9 * drift + noise * np.sqrt(1 - 0.81) * rng.standard_normal(2)
            executed = np.clip(action + drift, -1.0, 1.0).astype(np.float32)
        frame = {
            "observation.state": obs["agent_pos"].astype(np.float32),
            "observation.environment_state": obs["environment_state"].astype(np.float32),
            "action": action.astype(np.float32),
            "executed_action": np.asarray(executed, dtype=np.float32),
            "scenario_index": np.array([k], dtype=np.int64),
            "expert_executed": np.array([by_expert], dtype=bool),
            "task": spec.TASKS[scenario],
        }
        if render:
            frame[IMAGE_KEY] = env.render()
        obs, reward, terminated, truncated, info = env.step(executed)
        done = terminated or truncated
        frame["next.reward"] = np.array([reward], dtype=np.float32)
        frame["next.done"] = np.array([done], dtype=bool)
        frame["next.success"] = np.array([info["is_success"]], dtype=bool)
        frames.append(frame)
    return Episode(scenario, seed, frames, bool(info["is_success"]), info["termination"] or "time_limit")


@dataclass
class Summary:
    attempted: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    succeeded: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    kept: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    frames: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    failures: list[tuple[str, int, str]] = field(default_factory=list)
    interrupted: bool = False
    signum: int | None = None  # the signal that stopped the run (SIGINT for a plain KeyboardInterrupt)
    written: bool = False  # the root holds this run's dataset
    outcome: str = ""  # one line: what was kept where
    driver: str = "expert"  # who drove: "expert", or the DAgger mixture's description
    expert_frames: int = 0  # kept frames whose executed action was the expert's

    @property
    def total_kept(self) -> int:
        return sum(self.kept.values())

    def table(self) -> str:
        rate = "success rate" if self.driver == "expert" else "driver success rate"
        rows = [f"| scenario | episodes run | {rate} | episodes kept | frames kept |", "|---|---|---|---|---|"]
        for sc in self.attempted:
            n = self.attempted[sc]
            rows.append(f"| {sc} | {n} | {self.succeeded[sc] / max(n, 1):.3f} | {self.kept[sc]} | {self.frames[sc]} |")
        n, s = sum(self.attempted.values()), sum(self.succeeded.values())
        rows.append(f"| all | {n} | {s / max(n, 1):.3f} | {self.total_kept} | {sum(self.frames.values())} |")
        return "\n".join(rows)


class RecordingInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the recording. A KeyboardInterrupt, so code that handles Ctrl-C
    handles both."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Interrupts:
    """While active: SIGINT and SIGTERM raise :class:`RecordingInterrupted`, except inside
    :meth:`deferred` sections, where a signal is only noted and honoured when the section ends.

    Only the first signal stops the run; later ones are logged and ignored, as the run is then
    finalizing, which must not be cut short. Handlers are installed from the main thread only (the
    only one Python delivers signals to) and the previous ones are restored on exit.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None  # the first signal received
        self._pending: int | None = None  # received inside a deferred section, not yet honoured
        self._sections: list[str] = []
        self._previous: dict = {}

    def __enter__(self) -> _Interrupts:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            # None: the previous handler was not installed from Python; the default is the closest
            signal.signal(sig, signal.SIG_DFL if previous is None else previous)
        self._previous.clear()

    def _handle(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.signum is not None:
            where = self._sections[-1] if self._sections else "stopping"
            self._log("%s received again while %s: still deferred, as stopping now would corrupt the dataset",
                      name, where)
            return
        self.signum = signum
        if not self._sections:
            raise RecordingInterrupted(signum)
        self._pending = signum
        self._log("%s received while %s: deferred until that is done", name, self._sections[-1])

    @staticmethod
    def _log(msg, *args) -> None:
        # The signal may land while the main thread writes to stderr itself (the progress bar);
        # a reentrant write raises there, and a lost log line is better than a crash mid-write.
        with contextlib.suppress(Exception):
            logger.warning(msg, *args)

    @contextlib.contextmanager
    def deferred(self, what: str, honour: bool = True):
        """Signals wait until the block is done; with ``honour`` one that arrived is then raised."""
        self._sections.append(what)
        try:
            yield
        finally:
            self._sections.pop()
        if not self._sections and self._pending is not None:
            signum, self._pending = self._pending, None
            if honour:
                raise RecordingInterrupted(signum)


class _TestPause:
    """Test-only hook (tests/test_record.py) to send a real signal at an exact point of a real run.

    ``KDP_RECORD_TEST_PAUSE=<point>[:<n>]`` makes the recorder stop the n-th time (default: the
    first) it reaches ``<point>``, create the file named by ``KDP_RECORD_TEST_MARKER`` and wait until
    that file is removed (at most 60 s). Points: ``rollout`` (before an episode), ``add_frame``
    (after an episode's first frame is buffered), ``save_episode`` and ``finalize`` (inside those
    calls' deferred sections). Unset, it does nothing.
    """

    POINTS = ("rollout", "add_frame", "save_episode", "finalize")

    def __init__(self):
        point, _, n = os.environ.get("KDP_RECORD_TEST_PAUSE", "").partition(":")
        self.marker = os.environ.get("KDP_RECORD_TEST_MARKER")
        if point and point not in self.POINTS:
            raise ValueError(f"KDP_RECORD_TEST_PAUSE: unknown point {point!r}; expected one of {self.POINTS}")
        self.point = point if self.marker else ""
        self.n = int(n or 1)
        self.seen = 0

    def __call__(self, point: str) -> None:
        if point != self.point:
            return
        self.seen += 1
        if self.seen != self.n:
            return
        marker = Path(self.marker)
        marker.write_text(point)
        deadline = time.monotonic() + 60
        while marker.exists() and time.monotonic() < deadline:
            time.sleep(0.02)


def _swap_in(new: Path, root: Path, backup: Path) -> None:
    """Move the directory ``new`` to ``root`` and the old ``root`` to ``backup`` (the caller deletes it).

    If the second move fails the first is undone, so ``root`` holds either the old or the new
    dataset, never neither.
    """
    os.rename(root, backup)
    try:
        os.rename(new, root)
    except BaseException:
        os.rename(backup, root)
        raise


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def record(
    root: str | Path,
    repo_id: str = "local/kdp_driving",
    scenarios: list[str] | None = None,
    episodes: int = 10,
    seed: int = 0,
    keep_failed: bool | None = None,
    overwrite: bool = False,
    video: bool = False,
    progress: bool = True,
    max_episode_steps: int | None = None,
    noise: float = 0.0,
    policy: str | Path | None = None,
    beta: float = 0.0,
    noise_scheduler: str | None = None,
    num_inference_steps: int | None = None,
    device: str = "cpu",
    expert_style: str = "default",
    lidar_doppler: bool = False,
) -> Summary:
    """Record ``episodes`` expert episodes per scenario into a new dataset at ``root``.

    ``expert_style`` names the rule expert's style (``kdp_lerobot.expert.EXPERT_STYLES``), the
    driver of expert recordings and the labeler of DAgger rounds. ``lidar_doppler`` records with
    the env option of that name (each LiDAR ray's radial speed after its range,
    ``spec.LIDAR_DOPPLER_DOC``). A DAgger policy trained on the Doppler LiDAR needs it; one trained
    on the plain LiDAR can drive either way (it reads the ranges), so a plain round can be
    recorded again with the Doppler LiDAR, frame for frame.

    Episode ``i`` of every scenario uses seed ``seed + i``. Returns the summary, whose ``outcome``
    says what was kept where. Ctrl-C or SIGTERM (from the main thread) and exceptions stop the run
    with the completed episodes finalized, so the dataset loads; an interrupted run returns with
    ``interrupted`` set, an exception propagates. With ``overwrite`` an existing root is replaced
    only by a recording that finished (not interrupted, not failed, at least one episode kept);
    otherwise it is left as it was. A recording that keeps no episode leaves no dataset.

    ``keep_failed`` None means: drop failed episodes in expert mode, keep them in DAgger mode.
    DAgger mode (``policy``: a pretrained_model folder, checked and loaded before anything is
    recorded): see :func:`rollout` for the mixing with probability ``beta`` and its seeding. A policy
    with a diffusion sampler samples with ``noise_scheduler`` / ``num_inference_steps`` (default
    DDIM, 10 steps); episode seeds must stay below the evaluation seeds (100000).
    """
    import gymnasium as gym
    from tqdm import tqdm

    import kdp_lerobot  # noqa: F401  (registers the envs)
    from kdp_lerobot.dataset.card import write_card
    from kdp_lerobot.expert import RuleExpert, expert_config

    expert = RuleExpert(expert_config(expert_style))  # an unknown style fails before anything is written
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not 0.0 <= noise <= 0.5:
        raise ValueError(f"noise must be in [0, 0.5], got {noise}")
    if max_episode_steps is not None and max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    driver, dagger = None, None
    if policy is None:
        if keep_failed is None:
            keep_failed = False
    else:
        driver, dagger = _load_driver(policy, beta, noise, seed, episodes, noise_scheduler,
                                      num_inference_steps, device, lidar_doppler)
        if keep_failed is None:
            keep_failed = True
    scenarios = scenarios or list(spec.SCENARIOS)
    root = Path(root)
    replacing = os.path.lexists(root)
    if replacing and not overwrite:
        raise FileExistsError(f"dataset root {root} already exists; pass --overwrite to replace it")
    pause = _TestPause()
    summary = Summary()
    if dagger is not None:
        summary.driver = f"policy mixed with the expert (beta {beta:g})"
    scratch: Path | None = None  # with an overwrite: holds the new dataset, then the old one
    dataset = None
    envs = {}
    bar = None
    stopped_cleanly = False  # finished or interrupted, as opposed to an exception on its way out
    with _Interrupts() as guard:
        try:
            if replacing:
                with guard.deferred("creating the folder for the new recording"):
                    # Beside the old root, so the swap is a rename on one file system. mkdtemp gives
                    # a name no other run uses; the dataset goes inside, as create() needs a new path.
                    scratch = Path(tempfile.mkdtemp(dir=root.parent, prefix=f"{root.name}.recording-"))
            target = scratch / "dataset" if scratch is not None else root
            # Import LeRobot only now: it is slow, and bad arguments should fail fast.
            import datasets as hf_datasets
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            hf_datasets.disable_progress_bars()  # one bar per saved episode would drown ours
            for sc in scenarios:
                kwargs = {"render_mode": "rgb_array"} if video else {}
                if lidar_doppler:
                    kwargs["config"] = {"lidar_doppler": True}
                if max_episode_steps is not None:
                    kwargs["max_episode_steps"] = max_episode_steps
                envs[sc] = gym.make(spec.env_id(sc), **kwargs)
            image_shape = None
            if video:
                envs[scenarios[0]].reset(seed=seed)
                image_shape = envs[scenarios[0]].render().shape
            with guard.deferred("creating the dataset"):
                dataset = LeRobotDataset.create(
                    repo_id=repo_id, fps=FPS, features=dataset_features(video, image_shape, lidar_doppler), root=target,
                    robot_type=ROBOT_TYPE, use_videos=video,
                    # PyAV decodes everywhere; torchcodec needs the system's FFmpeg libraries and
                    # otherwise prints a long traceback before LeRobot falls back to PyAV anyway.
                    video_backend="pyav",
                )
            bar = tqdm(total=episodes * len(scenarios), desc="recording", unit="ep", disable=not progress)
            for sc in scenarios:
                for i in range(episodes):
                    pause("rollout")
                    mix = {} if driver is None else {"driver": driver, "beta": beta}
                    ep = rollout(envs[sc], expert, seed + i, render=video, noise=noise, **mix)
                    summary.attempted[sc] += 1
                    summary.succeeded[sc] += int(ep.success)
                    if not ep.success:
                        summary.failures.append((sc, ep.seed, ep.termination))
                    if ep.success or keep_failed:
                        for j, frame in enumerate(ep.frames):
                            dataset.add_frame(frame)
                            if j == 0:
                                pause("add_frame")
                        # a signal here would leave half-written files: it waits until the episode is saved
                        with guard.deferred("saving an episode"):
                            pause("save_episode")
                            dataset.save_episode()
                            summary.kept[sc] += 1
                            summary.frames[sc] += len(ep.frames)
                            summary.expert_frames += sum(bool(f["expert_executed"][0]) for f in ep.frames)
                    bar.update(1)
                    bar.set_postfix(scenario=sc, kept=summary.total_kept)
            stopped_cleanly = True
        except KeyboardInterrupt as err:
            stopped_cleanly = True
            summary.interrupted = True
            summary.signum = getattr(err, "signum", signal.SIGINT)
            logger.warning("interrupted by %s: finalizing %s",
                           signal.Signals(summary.signum).name, _episodes(summary.total_kept, "completed "))
        finally:
            # From here on nothing stops halfway: a signal is noted and the run ends as interrupted.
            with guard.deferred("finalizing the dataset", honour=False):
                try:
                    if bar is not None:
                        bar.close()
                    try:
                        if dataset is not None:
                            if dataset.has_pending_frames():  # interrupted mid-episode: drop the partial one
                                dataset.clear_episode_buffer()
                            pause("finalize")
                            dataset.finalize()
                    finally:
                        for env in envs.values():
                            env.close()
                    if guard.signum is not None and not summary.interrupted:  # arrived while finalizing
                        summary.interrupted = True
                        summary.signum = guard.signum
                    _settle(summary, root, scratch, dataset is not None, stopped_cleanly,
                            lambda path: write_card(path, repo_id, summary, seed=seed, noise=noise, dagger=dagger,
                                                         expert_style=expert_style, lidar_doppler=lidar_doppler))
                finally:
                    if scratch is not None:  # the new recording if not swapped in, else the old dataset
                        shutil.rmtree(scratch, ignore_errors=True)
    return summary


def _load_driver(policy, beta, noise, seed, episodes, noise_scheduler, num_inference_steps, device,
                 lidar_doppler=False):
    """DAgger mode's checks and the policy actor, all before anything is recorded; returns
    (actor, the round's metadata for the card)."""
    from kdp_lerobot.evaluation.benchmark import load_policy_actor
    from kdp_lerobot.evaluation.checkpoint import check_pretrained_model
    from kdp_lerobot.evaluation.metrics import EVAL_SEED_BASE

    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    if noise > 0.0:
        raise ValueError("--noise and --policy do not combine: in DAgger mode the policy's own errors "
                         "take the car off the expert's path")
    if seed < 0 or seed + episodes - 1 >= EVAL_SEED_BASE:
        raise ValueError(f"DAgger mode records on training seeds: seeds {seed}..{seed + episodes - 1} are "
                         f"outside 0..{EVAL_SEED_BASE - 1} (seeds from {EVAL_SEED_BASE} are held out for "
                         "evaluation, kdp-benchmark)")
    config = check_pretrained_model(policy)
    sampler = None
    if "noise_scheduler_type" in config:
        noise_scheduler = noise_scheduler or "DDIM"
        num_inference_steps = num_inference_steps or 10
        sampler = f"{noise_scheduler}, {num_inference_steps} steps"
    actor = load_policy_actor(os.fspath(policy), device, noise_scheduler, num_inference_steps)
    if actor.env_config.get("lidar_doppler", False) and not lidar_doppler:
        # (the other way round works: a policy of the plain LiDAR reads a Doppler env's ranges)
        raise ValueError(f"{policy} was trained with the Doppler LiDAR; record its DAgger round with --lidar-doppler")
    meta = {"policy": os.fspath(policy), "policy_type": config.get("type"), "beta": beta,
            "sampler": sampler or "none (no diffusion sampler)",
            "seeds": f"{seed}..{seed + episodes - 1} per scenario"}
    return actor, meta


def _settle(summary: Summary, root: Path, scratch: Path | None, created: bool, stopped_cleanly: bool,
            write_card) -> None:
    """Decide what stays at ``root`` once the recording is finalized; sets ``summary.outcome``."""
    kept = summary.total_kept
    if summary.interrupted:
        how = f"interrupted by {signal.Signals(summary.signum).name}"
    else:
        how = None if stopped_cleanly else "failed"
    if scratch is not None:  # an overwrite: swap in only a finished recording
        if how is None and kept > 0:
            write_card(scratch / "dataset")
            _swap_in(scratch / "dataset", root, scratch / "old")
            summary.written = True
            summary.outcome = f"kept {_episodes(kept)} in {root}, replacing the old dataset"
        elif how is not None:
            summary.outcome = (f"{how}: discarded the new recording ({_episodes(kept, 'completed ')}); "
                               f"the old dataset at {root} is unchanged")
        else:
            summary.outcome = f"{_no_episode(summary)}; the old dataset at {root} is unchanged"
    elif kept == 0:
        if created:  # a dataset without episodes does not load: leave nothing rather than that
            _remove(root)
        what = f"{how} before any episode was kept" if how else _no_episode(summary)
        summary.outcome = f"{what}: nothing written at {root}"
    else:
        write_card(root)
        summary.written = True
        summary.outcome = f"{how}: kept {_episodes(kept, 'completed ')} in {root}" if how else f"kept {_episodes(kept)} in {root}"
    if not stopped_cleanly:
        logger.error("%s", summary.outcome)


def _episodes(n: int, adjective: str = "") -> str:
    return f"{n} {adjective}episode" + ("" if n == 1 else "s")


def _no_episode(summary: Summary) -> str:
    n = sum(summary.attempted.values())
    if summary.driver != "expert":
        return f"no episode was kept (the driver failed all {n} and --drop-failed dropped them)"
    return f"no episode was kept (the expert failed all {n}; --keep-failed keeps failed episodes)"


def merge(root: str | Path, sources: list[str | Path], repo_id: str = "local/kdp_driving",
          overwrite: bool = False) -> int:
    """Combine finished recordings (DAgger rounds, parallel shards) into one dataset at ``root`` with
    LeRobot's :func:`lerobot.datasets.aggregate.aggregate_datasets`, which requires equal fps, robot
    type and features (so no recording from before the ``expert_executed`` column). Episodes are
    renumbered in the order of ``sources``; tasks are unified; stats are recomputed. The merge is
    written beside ``root`` and moved there only when complete, so an interrupted or failed merge
    leaves no partial dataset (and, with ``overwrite``, the old one as it was). Returns the number of
    episodes."""
    import json

    root = Path(root)
    if len(sources) < 2:
        raise ValueError("--merge needs at least two datasets")
    metas = []
    for src in map(Path, sources):
        info = src / "meta" / "info.json"
        if not info.is_file():
            raise ValueError(f"--merge: {src} is not a LeRobot dataset (no meta/info.json)")
        metas.append(json.loads(info.read_text()))
        if src.resolve() == root.resolve():
            raise ValueError(f"--merge: the output {root} is also an input")
    for src, meta in zip(sources, metas):
        if set(meta["features"]) != set(metas[0]["features"]):
            diff = sorted(set(meta["features"]) ^ set(metas[0]["features"]))
            raise ValueError(f"--merge: {src} and {sources[0]} have different features ({', '.join(diff)}); "
                             "recordings from before the expert_executed column do not merge with newer ones")
        shapes = {k: (f["shape"], meta["features"][k]["shape"]) for k, f in metas[0]["features"].items()
                  if list(f["shape"]) != list(meta["features"][k]["shape"])}
        if shapes:
            what = ", ".join(f"{k} {list(a)} against {list(b)}" for k, (a, b) in shapes.items())
            raise ValueError(f"--merge: {src} and {sources[0]} have features of different shapes ({what}); "
                             "a recording with --lidar-doppler merges only with others made with it")
    if os.path.lexists(root) and not overwrite:
        raise FileExistsError(f"dataset root {root} already exists; pass --overwrite to replace it")
    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(dir=root.parent, prefix=f"{root.name}.merging-"))
    with _Interrupts() as guard, contextlib.ExitStack() as cleanup:
        cleanup.callback(shutil.rmtree, scratch, ignore_errors=True)
        target = scratch / "dataset"
        aggregate_datasets(repo_ids=[f"local/{Path(s).name}" for s in sources], aggr_repo_id=repo_id,
                           roots=[Path(s) for s in sources], aggr_root=target)
        ds = LeRobotDataset(repo_id, root=target, video_backend="pyav")
        n = ds.num_episodes
        rows = "\n".join(f"| {i} | `{os.fspath(s)}` | {m['total_episodes']} | {m['total_frames']} |"
                         for i, (s, m) in enumerate(zip(sources, metas)))
        cards = "\n\n".join(f"### Source {i}: `{os.fspath(s)}`\n\n" + _card_summary(Path(s))
                             for i, s in enumerate(sources))
        (target / "README.md").write_text(
            f"# {repo_id}\n\nMerged with `kdp-record --merge` (LeRobot's `aggregate_datasets`) from, in "
            f"episode order:\n\n| # | source | episodes | frames |\n|---|---|---|---|\n{rows}\n\n"
            f"{n} episodes, {ds.num_frames} frames. Every source's card follows in part; the feature "
            f"tables are in each source's own card.\n\n{cards}\n")
        with guard.deferred("moving the merged dataset into place"):
            if os.path.lexists(root):
                _swap_in(target, root, scratch / "old")
            else:
                os.rename(target, root)
    return n


def _card_summary(src: Path) -> str:
    """The round-describing part of a source's card (up to its scenario table), demoted one level."""
    card = src / "README.md"
    if not card.is_file():
        return "(no card)"
    text = card.read_text().split("## Scenarios")[0]
    body = text.split("\n# ", 1)[-1].split("\n", 1)[-1] if "\n# " in text else text
    return body.replace("\n## ", "\n#### ").strip()


def main(argv: list[str] | None = None) -> int:
    from kdp_lerobot.expert import EXPERT_STYLES  # the style names (light: no LeRobot, no torch)

    p = argparse.ArgumentParser(prog="kdp-record", description=__doc__.splitlines()[0],
                                formatter_class=spec.HelpFormatter)
    p.add_argument("--root", required=True, help="dataset directory to create (must not exist, unless --overwrite)")
    p.add_argument("--repo-id", default="local/kdp_driving", help="dataset repo id (user/name)")
    p.add_argument("--scenarios", type=spec.scenarios_arg, default="all", help=spec.SCENARIOS_HELP)
    p.add_argument("--episodes", type=int, default=10, help="episodes per scenario")
    p.add_argument("--seed", type=int, default=0, help="episode i of each scenario uses seed + i")
    failed = p.add_mutually_exclusive_group()
    failed.add_argument("--keep-failed", action="store_true", default=None,
                        help="also keep failed episodes (default: dropped in expert mode, kept with --policy)")
    failed.add_argument("--drop-failed", action="store_true",
                        help="with --policy: drop the episodes the driver failed (kept by default)")
    # SUPPRESS: its default is described in the help, not the "(default: None)" the formatter would add
    p.add_argument("--max-episode-steps", type=int, default=argparse.SUPPRESS,
                   help="cap each episode's length (default: the scenario's time limit); capped episodes "
                        "that time out are failures unless --keep-failed")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing dataset root: the new dataset is recorded beside it and swapped in "
                        "once finalized; if the run fails, is interrupted or keeps no episode, the old dataset "
                        "stays as it was")
    p.add_argument("--video", action="store_true", help=f"also record rendered frames as {IMAGE_KEY}")
    p.add_argument("--expert-style", choices=list(EXPERT_STYLES), default="default",
                   help="the rule expert's driving style, as driver and as labeler (docs/expert.md)")
    p.add_argument("--lidar-doppler", action="store_true",
                   help="record with the env option lidar_doppler: each LiDAR ray's ground-relative radial speed "
                        "after the ranges (observation.environment_state gets 480 values)")
    p.add_argument("--noise", type=float, default=0.0,
                   help="std of the correlated noise added to the executed action (DART); labels stay the expert's")
    p.add_argument("--policy", default=None,
                   help="DAgger mode: a pretrained_model folder that drives, mixed with the expert (--beta); "
                        "the expert labels every frame")
    p.add_argument("--beta", type=float, default=0.0,
                   help="with --policy: per decision, the probability that the expert's action is executed "
                        "instead of the policy's (coin seeded with the episode seed)")
    p.add_argument("--noise-scheduler", choices=["DDPM", "DDIM"], default=None,
                   help="with --policy, kdp/diffusion: sampler (default DDIM)")
    p.add_argument("--num-inference-steps", type=int, default=None,
                   help="with --policy, kdp/diffusion: denoising steps (default 10)")
    p.add_argument("--device", default="cpu", help="with --policy: torch device of the policy")
    p.add_argument("--threads", type=spec.threads_arg, default=None,
                   help="with --policy: torch threads (default: torch's choice, one per core); on a shared CPU "
                        "give each of the recordings running side by side 1, or they oversubscribe the cores")
    p.add_argument("--merge", nargs="+", metavar="DATASET", default=None,
                   help="instead of recording: combine these finished datasets (equal features) into --root "
                        "with LeRobot's aggregate_datasets")
    p.add_argument("--push-to-hub", action="store_true", help="upload to the Hugging Face Hub when done")
    p.add_argument("--private", action="store_true", help="with --push-to-hub: create a private repo")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.epilog = ("Ctrl-C or SIGTERM stops the run and finalizes the completed episodes (exit code 130 or 143); "
                "while an episode is being saved or the dataset finalized, the signal waits until that is done.")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    if args.merge is not None:
        # a merge copies finished episodes: a recording option given with it would be silently ignored
        defaults = vars(p.parse_args(["--root", os.fspath(args.root)]))  # type-converted, as parsed
        dests = {flag: flag[2:].replace("-", "_") for flag in _RECORDING_FLAGS}
        recording_only = [flag for flag, dest in dests.items()
                          if hasattr(args, dest) and getattr(args, dest) != defaults.get(dest)]
        if recording_only:
            print(f"kdp-record: error: {', '.join(recording_only)} only apply when recording, not with --merge "
                  "(a merge copies finished episodes as they are)", file=sys.stderr)
            return 2
        return _main_merge(args)
    if args.policy is None:
        dagger_only = [flag for flag, on in (("--drop-failed", args.drop_failed), ("--beta", args.beta != 0.0),
                       ("--noise-scheduler", args.noise_scheduler), ("--num-inference-steps", args.num_inference_steps),
                       ("--threads", args.threads is not None)) if on]
        if dagger_only:
            print(f"kdp-record: error: {', '.join(dagger_only)} only apply with --policy", file=sys.stderr)
            return 2
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    keep_failed = False if args.drop_failed else args.keep_failed
    try:
        summary = record(args.root, args.repo_id, args.scenarios, args.episodes, args.seed, keep_failed,
                         args.overwrite, args.video, progress=not args.no_progress,
                         max_episode_steps=getattr(args, "max_episode_steps", None), noise=args.noise,
                         policy=args.policy, beta=args.beta, noise_scheduler=args.noise_scheduler,
                         num_inference_steps=args.num_inference_steps, device=args.device,
                         expert_style=args.expert_style, lidar_doppler=args.lidar_doppler)
    except (ValueError, FileExistsError) as err:
        print(f"kdp-record: error: {err}", file=sys.stderr)
        return 2
    if summary.driver != "expert":
        print(f"driver: {summary.driver}; labels: the expert's; "
              f"{summary.expert_frames} of {sum(summary.frames.values())} kept frames executed the expert's action")
    print(summary.table())
    if summary.failures:
        who = "expert" if summary.driver == "expert" else "driver"
        print(f"{who} failures (scenario, seed, reason): " + ", ".join(f"{a}/{b}/{c}" for a, b, c in summary.failures))
    ok = summary.written and not summary.interrupted
    print(f"kdp-record: {summary.outcome}", file=sys.stdout if ok else sys.stderr)
    if summary.interrupted:
        return 128 + summary.signum
    if not summary.written:
        return 1
    print(f"dataset: {os.fspath(args.root)} (repo id {args.repo_id})")
    if args.push_to_hub:
        return push(args.repo_id, args.root, args.private)
    return 0


# the options that only mean something while episodes are being recorded (argparse dest: the name
# without "--", dashes as underscores)
_RECORDING_FLAGS = ("--scenarios", "--episodes", "--seed", "--keep-failed", "--drop-failed", "--max-episode-steps",
                    "--video", "--expert-style", "--lidar-doppler", "--noise", "--policy", "--beta", "--noise-scheduler",
                    "--num-inference-steps", "--device", "--threads")


def _main_merge(args) -> int:
    try:
        n = merge(args.root, args.merge, args.repo_id, args.overwrite)
    except (ValueError, FileExistsError) as err:
        print(f"kdp-record: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        signum = getattr(err, "signum", signal.SIGINT)
        print(f"kdp-record: merge interrupted by {signal.Signals(signum).name}: nothing written at {args.root}",
              file=sys.stderr)
        return 128 + signum
    print(f"kdp-record: merged {len(args.merge)} datasets ({_episodes(n)}) into {args.root}")
    print(f"dataset: {os.fspath(args.root)} (repo id {args.repo_id})")
    if args.push_to_hub:
        return push(args.repo_id, args.root, args.private)
    return 0


def push(repo_id: str, root: str | Path, private: bool = False) -> int:
    """Upload a finalized dataset; a failure (no network, no login, no rights) is reported in one
    message that says the dataset on disk is complete and how to retry."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        LeRobotDataset(repo_id, root=root, video_backend="pyav").push_to_hub(
            private=private, tags=["kdp", "driving", "highway-env"])
    except Exception as err:  # noqa: BLE001  (hub, network and auth errors have no common base)
        retry = (f'python -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset; '
                 f"LeRobotDataset('{repo_id}', root='{os.fspath(root)}').push_to_hub()\"")
        print(f"kdp-record: error: pushing to the hub failed ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}). "
              f"The dataset at {os.fspath(root)} is complete; log in with `huggingface-cli login` and retry with: {retry}",
              file=sys.stderr)
        return 1
    print(f"pushed to the hub as {repo_id}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
