"""The recorder: round trip through LeRobot and plain parquet, interruption safety, bad input."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from clitools import cli_environment, console_script

from kdp_lerobot import spec
from kdp_lerobot.dataset import record as rec

SHORT = 60  # frames per episode in these tests (time limit), to keep them fast


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "kdp"
    summary = rec.record(root, "local/kdp_test", list(spec.SCENARIOS), episodes=2, seed=3, keep_failed=True,
                         progress=False, max_episode_steps=SHORT)
    return root, summary


def test_round_trip_through_lerobot(small_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, summary = small_dataset
    assert sum(summary.kept.values()) == 6
    ds = LeRobotDataset("local/kdp_test", root=root,
                        delta_timestamps={"action": [i / rec.FPS for i in range(8)],
                                          "observation.state": [-0.1, 0.0]})
    assert ds.num_episodes == 6 and ds.num_frames == sum(summary.frames.values())
    item = ds[5]
    assert item["action"].shape == (8, 2)
    assert item["action_is_pad"].shape == (8,)
    assert item["observation.state"].shape == (2, spec.STATE_DIM)
    assert item["observation.environment_state"].shape == (spec.LIDAR_RAYS,)
    assert ds.meta.features["observation.state"]["names"] == spec.STATE_NAMES
    tasks = set(ds.meta.tasks.index)
    assert tasks == set(spec.TASKS.values())
    # the last frame of an episode pads the chunk beyond the episode's end
    last = ds.meta.episodes[0]["dataset_to_index"] - 1
    assert bool(ds[last]["action_is_pad"][1:].all())


def test_round_trip_through_plain_parquet(small_dataset):
    import datasets

    root, summary = small_dataset
    raw = datasets.load_dataset("parquet", data_dir=str(root / "data"), split="train")
    assert len(raw) == sum(summary.frames.values())
    row = raw[0]
    assert len(row["observation.state"]) == spec.STATE_DIM and len(row["action"]) == 2
    idx = np.array(raw["scenario_index"]).reshape(-1)
    assert sorted(set(idx.tolist())) == [0, 1, 2]
    done = np.array(raw["next.done"]).reshape(-1)
    assert done.sum() == 6  # one terminal frame per episode


def test_recorded_actions_replay_the_episode(small_dataset):
    """What is recorded is exactly what drove the car: replaying the actions gives the same states."""
    import gymnasium as gym

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, _ = small_dataset
    ds = LeRobotDataset("local/kdp_test", root=root)
    ep = ds.meta.episodes[0]
    start, end = ep["dataset_from_index"], ep["dataset_to_index"]
    env = gym.make("kdp_lerobot/InRamp-v0")
    obs, _ = env.reset(seed=3)
    for i in range(start, end):
        frame = ds[i]
        np.testing.assert_allclose(frame["observation.state"].numpy(), obs["agent_pos"], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(frame["action"].numpy(), frame["executed_action"].numpy())  # no noise
        obs, *_ = env.step(frame["action"].numpy())


def test_dataset_card_lists_every_feature(small_dataset):
    root, _ = small_dataset
    card = (root / "README.md").read_text()
    info = json.loads((root / "meta" / "info.json").read_text())
    for key in info["features"]:
        if key not in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            assert f"`{key}`" in card, key
    for name in spec.STATE_NAMES:
        assert f"`{name}`" in card


def test_existing_root_is_never_overwritten(tmp_path):
    root = tmp_path / "taken"
    root.mkdir()
    (root / "keep.txt").write_text("precious")
    with pytest.raises(FileExistsError, match="--overwrite"):
        rec.record(root, episodes=1, progress=False)
    assert (root / "keep.txt").read_text() == "precious"
    assert rec.main(["--root", str(root), "--episodes", "1", "--no-progress"]) == 2


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_interrupted_recording_keeps_completed_episodes(tmp_path, monkeypatch, error):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    real_rollout = rec.rollout
    calls = {"n": 0}

    def flaky_rollout(env, expert, seed, render=False, noise=0.0):
        calls["n"] += 1
        if calls["n"] == 3:
            raise error("stop here")
        return real_rollout(env, expert, seed, render, noise)

    monkeypatch.setattr(rec, "rollout", flaky_rollout)
    root = tmp_path / "interrupted"
    if error is KeyboardInterrupt:
        summary = rec.record(root, scenarios=["InRamp"], episodes=5, keep_failed=True, progress=False,
                             max_episode_steps=30)
        assert summary.interrupted
    else:
        with pytest.raises(RuntimeError):
            rec.record(root, scenarios=["InRamp"], episodes=5, keep_failed=True, progress=False, max_episode_steps=30)
    ds = LeRobotDataset("local/kdp_driving", root=root)
    assert ds.num_episodes == 2 and ds.num_frames == 60
    assert len(ds[ds.num_frames - 1]["action"]) == 2


def test_failed_episodes_are_dropped_unless_kept(tmp_path):
    # 30 steps are too few to reach the goal: every episode fails
    summary = rec.record(tmp_path / "a", scenarios=["Roundabout"], episodes=2, progress=False, max_episode_steps=30)
    assert summary.kept["Roundabout"] == 0 and len(summary.failures) == 2
    assert summary.failures[0][2] == "time_limit"
    # a dataset without episodes does not load: none is left, and the outcome says so
    assert not (tmp_path / "a").exists() and not summary.written
    assert "no episode was kept" in summary.outcome and "nothing written" in summary.outcome


@pytest.mark.parametrize("text", ["Highway", "InRamp,nope", ""])
def test_bad_scenario_names_are_rejected(text):
    with pytest.raises(ValueError, match="scenario"):
        spec.parse_scenarios(text)


def test_scenario_names_are_case_insensitive():
    assert spec.parse_scenarios("inramp, ROUNDABOUT") == ["InRamp", "Roundabout"]
    assert spec.parse_scenarios("all") == list(spec.SCENARIOS)


def test_cli_bad_episodes(tmp_path, capsys):
    assert rec.main(["--root", str(tmp_path / "x"), "--episodes", "0"]) == 2
    assert "episodes" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_shipped_sample_dataset_loads():
    from pathlib import Path

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(__file__).resolve().parent.parent / "datasets" / "kdp_driving_sample"
    ds = LeRobotDataset("local/kdp_driving_sample", root=root,
                        delta_timestamps={"action": [i / rec.FPS for i in range(8)]})
    assert ds.num_episodes == 9
    assert ds[0]["action"].shape == (8, 2)
    assert set(ds.meta.tasks.index) == set(spec.TASKS.values())
    assert (root / "README.md").exists()


def test_dart_noise_keeps_expert_labels_and_replays(tmp_path):
    """With --noise the env executes action + noise; replaying executed_action reproduces the states."""
    import gymnasium as gym

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "dart"
    rec.record(root, scenarios=["Intersection"], episodes=1, seed=4, keep_failed=True, progress=False,
               max_episode_steps=40, noise=0.1)
    ds = LeRobotDataset("local/kdp_driving", root=root)
    env = gym.make("kdp_lerobot/Intersection-v0")
    obs, _ = env.reset(seed=4)
    diffs = []
    for i in range(ds.num_frames):
        frame = ds[i]
        np.testing.assert_allclose(frame["observation.state"].numpy(), obs["agent_pos"], rtol=0, atol=1e-6)
        diffs.append((frame["executed_action"] - frame["action"]).abs().max().item())
        obs, *_ = env.step(frame["executed_action"].numpy())
    assert max(diffs) > 0.01
    assert "Action noise (DART): 0.1" in (root / "README.md").read_text()
    with pytest.raises(ValueError, match="noise"):
        rec.record(tmp_path / "bad", episodes=1, noise=2.0, progress=False)


# ---------------------------------------------------------------------------------------------
# Faults: real signals to a real kdp-record run, failed and interrupted --overwrite. The runs go
# through the test fork server's shim (tests/forkserver.py), which forwards the signals it gets;
# KDP_TEST_NO_FORKSERVER=1 makes them plain processes.

STEPS = 20  # --max-episode-steps of the subprocess runs: every episode is 20 frames (with --keep-failed)
HANG = 240  # s; a hang guard only, no run comes close


def _assert_complete(root: Path, episodes: int, repo_id: str = "local/kdp_driving") -> None:
    """The dataset loads with ``episodes`` whole episodes: lengths in meta match the data, each
    episode ends on its one done frame."""
    import pyarrow.dataset as pads

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    assert ds.num_episodes == episodes
    data = pads.dataset(root / "data", format="parquet").to_table(columns=["episode_index", "next.done"])
    ep_index = np.asarray(data["episode_index"].to_pylist()).reshape(-1)
    done = np.asarray(data["next.done"].to_pylist()).reshape(-1)
    assert ds.num_frames == len(ep_index) == sum(ep["length"] for ep in ds.meta.episodes)
    assert sorted(set(ep_index.tolist())) == list(range(episodes))
    for e, ep in enumerate(ds.meta.episodes):
        rows = np.flatnonzero(ep_index == e)
        assert len(rows) == ep["length"] == ep["dataset_to_index"] - ep["dataset_from_index"]
        assert done[rows[-1]] and not done[rows[:-1]].any()


def _snapshot(root: Path) -> dict[str, bytes]:
    return {os.fspath(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@contextmanager
def _paused_kdp_record(tmp_path: Path, pause: str, *args: str, cwd: Path | None = None):
    """kdp-record ``args`` with the test pause at ``pause`` (stdout and stderr in ``tmp_path``), yielded
    once it is paused there as (process, wait_for, marker): ``wait_for(ready, what)`` polls ``ready``
    and fails if the run exits or hangs first; deleting ``marker`` lets the run go on. Killed on
    leaving if still running."""
    marker, out, err = tmp_path / "paused", tmp_path / "stdout", tmp_path / "stderr"
    env = cli_environment(KDP_RECORD_TEST_PAUSE=pause, KDP_RECORD_TEST_MARKER=str(marker))
    with out.open("w") as fo, err.open("w") as fe:
        proc = subprocess.Popen([os.fspath(console_script("kdp-record")), *args], cwd=cwd, env=env, stdout=fo, stderr=fe)
        deadline = time.monotonic() + HANG

        def wait_for(ready, what):
            while not ready():
                assert proc.poll() is None, f"kdp-record exited ({proc.returncode}) before {what}:\n{err.read_text()}"
                assert time.monotonic() < deadline, f"kdp-record hangs before {what}:\n{err.read_text()}"
                time.sleep(0.05)

        try:
            wait_for(marker.exists, f"pausing at {pause}")
            yield proc, wait_for, marker
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _run_and_signal(tmp_path: Path, root: Path, pause: str, signals: list[tuple[int, str]], *args: str):
    """Start kdp-record with the test pause at ``pause``, wait until it is there, send each signal and
    wait for the recorder's log line acknowledging it, then let it go on. Returns (exit code, stdout, stderr)."""
    err = tmp_path / "stderr"
    with _paused_kdp_record(tmp_path, pause, "--root", os.fspath(root), "--scenarios", "InRamp", "--keep-failed",
                            "--max-episode-steps", str(STEPS), "--no-progress", *args) as (proc, wait_for, marker):
        for signum, ack in signals:
            seen = err.read_text().count(ack)
            proc.send_signal(signum)
            wait_for(lambda: err.read_text().count(ack) > seen, f"acknowledging {signal.Signals(signum).name}")
        marker.unlink(missing_ok=True)
        proc.wait(timeout=HANG)
    return proc.returncode, (tmp_path / "stdout").read_text(), err.read_text()


def _processes_working_in(folder: Path) -> list[int]:
    """The processes whose working directory is ``folder``."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and Path(os.readlink(entry / "cwd")) == folder:
                pids.append(int(entry.name))
        except OSError:
            pass  # gone meanwhile, or a zombie
    return pids


def test_killed_kdp_record_leaves_no_process_behind(tmp_path):
    """SIGKILL to kdp-record, as a hang guard sends it: nothing of the run keeps running (through the
    fork server, the shim's forked run is killed with the shim)."""
    cwd = tmp_path / "run"
    cwd.mkdir()
    with _paused_kdp_record(tmp_path, "rollout", "--root", "data/kdp", "--scenarios", "InRamp", "--episodes", "1",
                            "--no-progress", cwd=cwd) as (proc, _, marker):
        assert _processes_working_in(cwd), "the paused run is not found by its working directory"
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + HANG
        while (left := _processes_working_in(cwd)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not left, f"processes of the killed run still running: {left}"
        marker.unlink()


@pytest.mark.parametrize("pause", ["rollout:2", "add_frame:2"])
def test_sigterm_mid_recording_keeps_completed_episodes(tmp_path, pause):
    """SIGTERM before the 2nd episode, or with its first frame already buffered: 1 whole episode."""
    root = tmp_path / "data" / "kdp"
    rc, out, err = _run_and_signal(tmp_path, root, pause, [(signal.SIGTERM, "interrupted by SIGTERM")],
                                   "--episodes", "3")
    assert rc == 128 + signal.SIGTERM, err
    assert "interrupted by SIGTERM: kept 1 completed episode in" in err
    _assert_complete(root, 1)
    assert (root / "README.md").exists()
    assert [p.name for p in root.parent.iterdir()] == ["kdp"]


@pytest.mark.parametrize("pause, signals, episodes", [
    ("save_episode", [signal.SIGTERM], 1),
    ("save_episode", [signal.SIGINT], 1),
    ("finalize", [signal.SIGTERM], 2),
    ("finalize", [signal.SIGINT, signal.SIGINT], 2),  # a second Ctrl-C is deferred as well
])
def test_signal_inside_save_or_finalize_waits_until_done(tmp_path, pause, signals, episodes):
    """The 1st episode's save (or the final finalize) completes; then the signal stops the run."""
    root = tmp_path / "data" / "kdp"
    where = "saving an episode" if pause == "save_episode" else "finalizing the dataset"
    acks = [f"received while {where}: deferred"] + [f"received again while {where}: still deferred"] * (len(signals) - 1)
    rc, out, err = _run_and_signal(tmp_path, root, pause, list(zip(signals, acks)), "--episodes", "2")
    assert rc == 128 + signals[0], err
    assert f"interrupted by {signals[0].name}: kept {rec._episodes(episodes, 'completed ')} in" in err
    _assert_complete(root, episodes)


@pytest.fixture
def old_dataset(tmp_path):
    """A finished 1-episode dataset (seed 7) and a snapshot of its bytes."""
    root = tmp_path / "data" / "kdp"
    rec.record(root, scenarios=["InRamp"], episodes=1, seed=7, keep_failed=True, progress=False, max_episode_steps=STEPS)
    return root, _snapshot(root)


def _assert_unchanged(root: Path, snapshot: dict[str, bytes]) -> None:
    assert _snapshot(root) == snapshot
    _assert_complete(root, 1)
    assert [p.name for p in root.parent.iterdir()] == [root.name]  # no half-written recording beside it


@pytest.mark.parametrize("pause", ["rollout:2", "finalize"])
def test_interrupted_overwrite_keeps_the_old_dataset(tmp_path, old_dataset, pause):
    """SIGTERM mid-recording, or while the complete new recording finalizes: the old one stays."""
    root, snapshot = old_dataset
    ack = "interrupted by SIGTERM" if pause.startswith("rollout") else "received while finalizing the dataset"
    rc, out, err = _run_and_signal(tmp_path, root, pause, [(signal.SIGTERM, ack)],
                                   "--episodes", "2", "--overwrite")
    assert rc == 128 + signal.SIGTERM, err
    assert "discarded the new recording" in err and "is unchanged" in err
    _assert_unchanged(root, snapshot)


def test_failed_overwrite_keeps_the_old_dataset(old_dataset, monkeypatch):
    root, snapshot = old_dataset
    real_rollout = rec.rollout
    calls = {"n": 0}

    def flaky_rollout(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("injected")
        return real_rollout(*args, **kwargs)

    monkeypatch.setattr(rec, "rollout", flaky_rollout)
    with pytest.raises(RuntimeError, match="injected"):
        rec.record(root, scenarios=["InRamp"], episodes=3, keep_failed=True, overwrite=True, progress=False,
                   max_episode_steps=STEPS)
    _assert_unchanged(root, snapshot)


def test_overwrite_that_keeps_no_episode_keeps_the_old_dataset(old_dataset):
    root, snapshot = old_dataset
    # 5 steps never reach the goal and failed episodes are dropped: nothing to replace it with
    summary = rec.record(root, scenarios=["InRamp"], episodes=1, overwrite=True, progress=False, max_episode_steps=5)
    assert summary.total_kept == 0 and not summary.written
    assert "is unchanged" in summary.outcome
    _assert_unchanged(root, snapshot)


def test_overwrite_replaces_the_dataset(old_dataset, capsys):
    root, snapshot = old_dataset
    assert rec.main(["--root", str(root), "--scenarios", "InRamp", "--episodes", "2", "--keep-failed",
                     "--max-episode-steps", str(STEPS), "--overwrite", "--no-progress"]) == 0
    assert "replacing the old dataset" in capsys.readouterr().out
    _assert_complete(root, 2)
    assert [p.name for p in root.parent.iterdir()] == [root.name]


def test_failed_swap_restores_the_old_dataset(tmp_path, monkeypatch):
    old, new, backup = tmp_path / "kdp", tmp_path / "new", tmp_path / "backup"
    old.mkdir()
    (old / "keep.txt").write_text("old")
    new.mkdir()
    real_rename = os.rename
    calls = {"n": 0}

    def rename(src, dst):
        calls["n"] += 1
        if calls["n"] == 2:  # moving the new dataset into place
            raise OSError("injected")
        real_rename(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OSError, match="injected"):
        rec._swap_in(new, old, backup)
    assert (old / "keep.txt").read_text() == "old" and new.is_dir() and not backup.exists()


def test_record_restores_signal_handlers_and_runs_off_the_main_thread(tmp_path):
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    rec.record(tmp_path / "main", scenarios=["InRamp"], episodes=1, keep_failed=True, progress=False, max_episode_steps=5)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    # off the main thread signal handlers cannot be installed: record() must not try
    result = {}
    thread = threading.Thread(target=lambda: result.update(s=rec.record(
        tmp_path / "thread", scenarios=["InRamp"], episodes=1, keep_failed=True, progress=False, max_episode_steps=5)))
    thread.start()
    thread.join(timeout=HANG)
    assert result["s"].total_kept == 1
    _assert_complete(tmp_path / "thread", 1)


# ---------------------------------------------------------------------------------------------
# The same fault handling in DAgger mode (--policy; the mode itself is tested in test_dagger.py)

CKPT = Path(__file__).resolve().parent.parent / "checkpoints" / "kdp_small"


def test_sigterm_mid_dagger_recording_keeps_completed_episodes(tmp_path):
    root = tmp_path / "data" / "kdp"
    rc, out, err = _run_and_signal(tmp_path, root, "rollout:2", [(signal.SIGTERM, "interrupted by SIGTERM")],
                                   "--episodes", "3", "--seed", "500", "--policy", os.fspath(CKPT), "--beta", "0.5")
    assert rc == 128 + signal.SIGTERM, err
    assert "interrupted by SIGTERM: kept 1 completed episode in" in err
    _assert_complete(root, 1)
    assert "## DAgger round" in (root / "README.md").read_text()
    assert [p.name for p in root.parent.iterdir()] == ["kdp"]


def test_dagger_overwrite_replaces_the_dataset(old_dataset, capsys):
    root, snapshot = old_dataset
    assert rec.main(["--root", str(root), "--scenarios", "InRamp", "--episodes", "2", "--seed", "500",
                     "--policy", os.fspath(CKPT), "--beta", "0.3", "--max-episode-steps", str(STEPS),
                     "--overwrite", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "replacing the old dataset" in out and "driver success rate" in out
    _assert_complete(root, 2)
    assert [p.name for p in root.parent.iterdir()] == [root.name]



def test_expert_styles(tmp_path):
    """The smooth style is IDM with a gentler a and b: its throttle never exceeds max_acc (IDM's
    acceleration is at most a), where the default style's does; an unknown style names the choices
    before anything is written, and the card says which style drove."""
    import gymnasium as gym

    from kdp_lerobot.dataset.card import card_text
    from kdp_lerobot.expert import EXPERT_STYLES, RuleExpert, expert_config

    assert expert_config("default") == expert_config() and set(EXPERT_STYLES) == {"default", "smooth", "sighted", "planless"}
    smooth = expert_config("smooth")
    assert (smooth.max_acc, smooth.comfort_dec) == (1.0, 1.5)
    assert expert_config("sighted") == dataclasses.replace(smooth, sight_range=spec.LIDAR_RANGE)
    assert expert_config("planless") == dataclasses.replace(expert_config("sighted"), unseen_plans=True)
    env = gym.make(spec.env_id("InRamp"), max_episode_steps=SHORT)  # it starts below its desired speed
    peaks = {}
    for style in EXPERT_STYLES:
        expert = RuleExpert(expert_config(style))
        env.reset(seed=5)
        throttle = []
        for _ in range(SHORT):
            action = expert.act(env)
            throttle.append(float(action[1]))
            if any(env.step(action)[2:4]):
                break
        peaks[style] = max(throttle)
    env.close()
    assert peaks["smooth"] <= smooth.max_acc / spec.MAX_THROTTLE_ACC + 1e-6 < peaks["default"], peaks
    with pytest.raises(ValueError, match="unknown expert style 'fast'; choose one of default, smooth, sighted, planless"):
        rec.record(tmp_path / "never", expert_style="fast")
    assert not (tmp_path / "never").exists()
    card = card_text("local/x", rec.Summary(), seed=0, expert_style="smooth")
    assert "Expert style: `smooth` (`max_acc` 1, `comfort_dec` 1.5; the other parameters as in `ExpertConfig`)" in card
    assert "Expert style: `default`." in card_text("local/x", rec.Summary(), seed=0)
    assert "`sight_range` 50, `unseen_plans` true;" in card_text("local/x", rec.Summary(), seed=0, expert_style="planless")
