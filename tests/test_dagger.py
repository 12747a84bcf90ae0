"""kdp-record's DAgger mode (--policy/--beta) and --merge, with the shipped checkpoint (DDIM-10)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kdp_lerobot.dataset import record as rec

CKPT = Path(__file__).resolve().parent.parent / "checkpoints" / "kdp_small"
STEPS = 25  # frames per episode (time limit): short, as every DAgger episode is kept
SCEN = ["Intersection"]


def _record(root, beta, seed=1000, episodes=1, scenarios=SCEN, **kw):
    return rec.record(root, scenarios=scenarios, episodes=episodes, seed=seed, progress=False,
                      max_episode_steps=STEPS, policy=CKPT, beta=beta, **kw)


def _columns(root):
    import datasets

    raw = datasets.load_dataset("parquet", data_dir=str(Path(root) / "data"), split="train")
    return {k: np.asarray(raw[k]) for k in ("observation.state", "action", "executed_action",
                                              "expert_executed", "episode_index")}


@pytest.fixture(scope="module")
def rounds(tmp_path_factory):
    base = tmp_path_factory.mktemp("dagger")
    out = {}
    out["expert"] = rec.record(base / "expert", scenarios=SCEN, episodes=1, seed=1000, keep_failed=True,
                               progress=False, max_episode_steps=STEPS)
    for name, beta in (("b1", 1.0), ("b0", 0.0), ("mix", 0.5), ("mix_again", 0.5)):
        out[name] = _record(base / name, beta)
    return base, out


def test_beta_one_equals_the_expert_recording(rounds):
    base, summaries = rounds
    a, b = _columns(base / "expert"), _columns(base / "b1")
    for key in ("observation.state", "action", "executed_action", "expert_executed"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert a["expert_executed"].all()
    assert summaries["b1"].expert_frames == len(a["action"])


def test_beta_zero_executes_the_policy(rounds):
    base, summaries = rounds
    c = _columns(base / "b0")
    assert not c["expert_executed"].any() and summaries["b0"].expert_frames == 0
    assert np.abs(c["executed_action"] - c["action"]).max() > 0.01
    assert summaries["b0"].kept["Intersection"] == 1  # failed or not, DAgger keeps the episode
    card = (base / "b0" / "README.md").read_text()
    assert "## DAgger round" in card and "DDIM, 10 steps" in card and "kdp_small" in card
    assert "| beta | 0 |" in card and "`expert_executed`" in card
    assert "driver success rate" in summaries["b0"].table()


def test_intermediate_beta_mixes_and_depends_only_on_the_seed(rounds):
    base, _ = rounds
    m, again = _columns(base / "mix"), _columns(base / "mix_again")
    for key in m:
        np.testing.assert_array_equal(m[key], again[key], err_msg=key)
    ex = m["expert_executed"].reshape(-1)
    assert 0 < ex.sum() < len(ex)
    # where the expert drove, executed == label; the coin is numpy's default_rng([seed, 11])
    np.testing.assert_array_equal(m["executed_action"][ex], m["action"][ex])
    coin = np.random.default_rng([1000, 11]).random(len(ex)) < 0.5
    np.testing.assert_array_equal(ex, coin)


def test_labels_are_the_experts_action_for_the_state(rounds):
    """Replaying executed_action from the episode's seed reproduces the states, and the expert
    queried in each replayed state gives the stored label."""
    import gymnasium as gym

    from kdp_lerobot.expert import RuleExpert

    base, _ = rounds
    c = _columns(base / "mix")
    env = gym.make("kdp_lerobot/Intersection-v0", max_episode_steps=STEPS)
    expert = RuleExpert()
    obs, _ = env.reset(seed=1000)
    for i in range(len(c["action"])):
        np.testing.assert_allclose(c["observation.state"][i], obs["agent_pos"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(c["action"][i], expert.act(env), rtol=0, atol=1e-6)
        obs, *_ = env.step(c["executed_action"][i])
    env.close()


def test_bad_policy_fails_before_recording(tmp_path, capsys):
    root = tmp_path / "never"
    assert rec.main(["--root", str(root), "--policy", str(tmp_path / "missing"), "--beta", "0.5",
                     "--episodes", "1", "--no-progress"]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert not root.exists()
    (tmp_path / "empty").mkdir()
    assert rec.main(["--root", str(root), "--policy", str(tmp_path / "empty"), "--no-progress"]) == 2
    assert "config.json" in capsys.readouterr().err and not root.exists()


@pytest.mark.parametrize("args, match", [
    (["--beta", "1.5"], "beta"),
    (["--seed", "99999", "--episodes", "2"], "held out for evaluation"),
    (["--noise", "0.1"], "--noise"),
])
def test_bad_dagger_arguments_are_refused(tmp_path, capsys, args, match):
    root = tmp_path / "never"
    assert rec.main(["--root", str(root), "--policy", str(CKPT), "--no-progress", *args]) == 2
    assert match in capsys.readouterr().err and not root.exists()


@pytest.mark.parametrize("flag", [["--beta", "0.5"], ["--threads", "1"]])
def test_dagger_flags_need_a_policy(tmp_path, capsys, flag):
    assert rec.main(["--root", str(tmp_path / "x"), *flag, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "only apply with --policy" in err and flag[0] in err


def test_threads_sets_torch_threads_and_keeps_the_episode(rounds, tmp_path, capsys):
    import torch

    base, _ = rounds
    before = torch.get_num_threads()
    try:
        assert rec.main(["--root", str(tmp_path / "t1"), "--policy", str(CKPT), "--beta", "0", "--seed", "1000",
                         "--scenarios", SCEN[0], "--episodes", "1", "--max-episode-steps", str(STEPS),
                         "--threads", "1", "--no-progress"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    # another thread count may change the last bits of the policy's sums (1e-7 here), not the episode
    a, b = _columns(base / "b0"), _columns(tmp_path / "t1")
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-4, err_msg=key)
    with pytest.raises(SystemExit) as exc:
        rec.main(["--root", str(tmp_path / "t0"), "--policy", str(CKPT), "--threads", "0", "--no-progress"])
    assert exc.value.code == 2
    assert "argument --threads: must be >= 1, got 0" in capsys.readouterr().err and not (tmp_path / "t0").exists()


def test_drop_failed_drops_the_drivers_failures(tmp_path):
    # 25 steps never reach the goal: every episode fails and is dropped, leaving nothing
    summary = _record(tmp_path / "dropped", 0.0, keep_failed=False)
    assert summary.total_kept == 0 and not (tmp_path / "dropped").exists()
    assert "--drop-failed" in summary.outcome


def test_merge_rounds_into_one_dataset(rounds, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    base, summaries = rounds
    out = tmp_path / "merged"
    sources = [base / "expert", base / "b0", base / "mix"]
    assert rec.main(["--root", str(out), "--repo-id", "local/merged",
                     "--merge", *map(str, sources)]) == 0
    assert "merged 3 datasets (3 episodes)" in capsys.readouterr().out
    ds = LeRobotDataset("local/merged", root=out, delta_timestamps={"action": [i / rec.FPS for i in range(8)]})
    parts = [_columns(s) for s in sources]
    assert ds.num_episodes == 3 and ds.num_frames == sum(len(p["action"]) for p in parts)
    assert {"action", "executed_action", "expert_executed"} <= set(ds.meta.features)
    merged = _columns(out)
    for key in ("action", "executed_action", "expert_executed"):
        np.testing.assert_array_equal(merged[key], np.concatenate([p[key] for p in parts]), err_msg=key)
    np.testing.assert_array_equal(np.unique(merged["episode_index"]), [0, 1, 2])
    assert ds[len(parts[0]["action"])]["action"].shape == (8, 2)
    card = (out / "README.md").read_text()
    assert "aggregate_datasets" in card and "DAgger round" in card
    assert not list(tmp_path.glob("merged.merging-*"))
    # an existing root needs --overwrite; a dataset with other features is refused up front
    assert rec.main(["--root", str(out), "--merge", *map(str, sources[:2])]) == 2
    assert rec.main(["--root", str(out), "--repo-id", "local/merged", "--overwrite",
                     "--merge", *map(str, sources[:2])]) == 0
    assert LeRobotDataset("local/merged", root=out).num_episodes == 2
    assert [p.name for p in tmp_path.iterdir()] == ["merged"]
    # recording options mean nothing to a merge: refused by name rather than silently ignored
    assert rec.main(["--root", str(tmp_path / "m3"), "--expert-style", "smooth", "--noise", "0.1",
                     "--merge", *map(str, sources[:2])]) == 2
    err = capsys.readouterr().err
    assert "--expert-style, --noise only apply when recording" in err and not (tmp_path / "m3").exists()
    other = _dataset_without_expert_executed(tmp_path / "old_format")
    assert rec.main(["--root", str(tmp_path / "m2"), "--merge", str(sources[0]), str(other)]) == 2
    assert "expert_executed" in capsys.readouterr().err and not (tmp_path / "m2").exists()


def _dataset_without_expert_executed(root: Path) -> Path:
    """A dataset in the recorder's format before the expert_executed column existed."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {k: v for k, v in rec.dataset_features().items() if k != "expert_executed"}
    ds = LeRobotDataset.create(repo_id="local/old_format", fps=rec.FPS, features=features, root=root,
                               robot_type=rec.ROBOT_TYPE, use_videos=False)
    for _ in range(12):
        frame = {k: np.zeros(f["shape"], dtype=f["dtype"]) for k, f in features.items()}
        ds.add_frame({**frame, "task": "old"})
    ds.save_episode()
    ds.finalize()
    return root
