"""kdp-train: its in-memory windows equal LeRobot's delta_timestamps, and it writes usable checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from kdp_lerobot.training.inmemory import WindowSampler, load_columns, main, parse_overrides

SAMPLE = Path(__file__).resolve().parent.parent / "datasets" / "kdp_driving_sample"
REPO = "local/kdp_driving_sample"


def test_windows_match_lerobot_delta_timestamps():
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    obs_d, act_d = [-1, 0], list(range(-1, 7))
    fps = 10
    ds = LeRobotDataset(REPO, root=SAMPLE, video_backend="pyav", delta_timestamps={
        "observation.state": [d / fps for d in obs_d],
        "observation.environment_state": [d / fps for d in obs_d],
        "action": [d / fps for d in act_d]})
    _, cols = load_columns(REPO, SAMPLE)
    sampler = WindowSampler(cols, cols["episode_index"].numpy(), obs_d, act_d)
    ep0 = ds.meta.episodes[0]
    picks = [0, 1, 5, ep0["dataset_to_index"] - 1, ep0["dataset_to_index"], ep0["dataset_to_index"] - 3,
             len(cols["action"]) - 1]
    for i in picks:
        idx = torch.tensor([i])
        obs_idx, obs_pad = sampler._window(idx, sampler.obs_deltas)
        act_idx, act_pad = sampler._window(idx, sampler.action_deltas)
        item = ds[i]
        np.testing.assert_allclose(cols["observation.state"][obs_idx[0]].numpy(), item["observation.state"].numpy())
        np.testing.assert_allclose(cols["action"][act_idx[0]].numpy(), item["action"].numpy())
        assert act_pad[0].tolist() == item["action_is_pad"].tolist()
        assert obs_pad[0].tolist() == item["observation.state_is_pad"].tolist()


def test_drop_last_frames_excludes_episode_ends():
    _, cols = load_columns(REPO, SAMPLE)
    ep = cols["episode_index"].numpy()
    s = WindowSampler(cols, ep, [0], [0], drop_n_last_frames=7)
    ends = np.flatnonzero(np.diff(ep)) .tolist() + [len(ep) - 1]
    assert not set(ends) & set(s.candidates.tolist())
    assert len(s.candidates) == len(ep) - 7 * len(ends)


def test_overrides_parse_json_values():
    assert parse_overrides(["use_moe=false", "preset=small", "down_dims=[64,128]", "lr=1e-4"]) == {
        "use_moe": False, "preset": "small", "down_dims": [64, 128], "lr": 1e-4}
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["nonsense"])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    rc = main(["--dataset-root", str(SAMPLE), "--steps", "3", "--batch-size", "8", "--log-freq", "1",
               "--output-dir", str(out), "--no-progress", "--policy", "num_inference_steps=5",
               "noise_scheduler_type=DDIM"])
    assert rc == 0
    return out


def test_train_a_few_steps_and_act(tiny_run):
    ckpt = tiny_run / "checkpoints" / "last" / "pretrained_model"
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json",
                 "kdp_train.json"):
        assert (ckpt / name).exists(), name
    assert len((tiny_run / "train_log.jsonl").read_text().splitlines()) == 3
    from kdp_lerobot.evaluation.benchmark import PolicyActor

    actor = PolicyActor(str(ckpt))
    obs = {"agent_pos": np.zeros(24, np.float32), "environment_state": np.ones(240, np.float32)}
    action = actor.act([None, None], [obs, obs])
    assert action.shape == (2, 2) and np.all(np.isfinite(action))
    # an existing output dir is refused
    assert main(["--dataset-root", str(SAMPLE), "--steps", "1", "--output-dir", str(tiny_run), "--no-progress"]) == 2


def test_activation_analysis_writes_plots_and_gif(tiny_run, tmp_path):
    import json

    from kdp_lerobot.evaluation.analysis import main as analyze_main

    ckpt = tiny_run / "checkpoints" / "last" / "pretrained_model"
    out = tmp_path / "figs"
    # the time limit keeps the untrained policy's episodes short
    import gymnasium as gym

    from kdp_lerobot.env import ENV_SPECS

    for env_id in ENV_SPECS:
        gym.registry[env_id].max_episode_steps = 6
    try:
        # as kdp-benchmark's: the seed checkpoints store no ensembling and are benchmarked with it
        assert analyze_main(["--policy", str(ckpt), "--episodes", "2", "--scenarios", "InRamp,Intersection",
                             "--temporal-ensemble-coeff", "0.01", "--out", str(out), "--no-progress"]) == 0
    finally:
        for env_id, (_, limit) in ENV_SPECS.items():
            gym.registry[env_id].max_episode_steps = limit
    for name in ("temporal_activation.png", "scenario_activation.png", "scenario_activation_layers.png",
                 "rollout_inramp.gif", "activation.json"):
        assert (out / name).stat().st_size > 0, name
    data = json.loads((out / "activation.json").read_text())
    mean = np.array(data["scenario_mean"]["InRamp"])
    assert mean.shape == (8,) and mean.sum() == pytest.approx(1.0, abs=1e-4)  # renormalized top-k weights
    assert len(data["temporal_first_episode"]["Intersection"]) <= 6
    per_layer = data["specialization"]["per_layer"]
    assert len(per_layer) == len(data["scenario_per_layer"]["InRamp"])  # one entry per MoE layer
    assert all(0.0 <= layer["mi"] <= np.log(2) + 1e-9 for layer in per_layer)
    assert set(data["specialization"]["pooled"]["most_specific"]) == {"InRamp", "Intersection"}


def test_single_frame_observations_when_no_obs_deltas():
    """Policies without observation_delta_indices (ACT) get frames without a time axis."""
    _, cols = load_columns(REPO, SAMPLE)
    s = WindowSampler(cols, cols["episode_index"].numpy(), None, list(range(8)))
    b = s.batch(4, torch.Generator().manual_seed(0))
    assert b["observation.state"].shape == (4, 24) and "observation.state_is_pad" not in b
    assert b["action"].shape == (4, 8, 2) and b["action_is_pad"].shape == (4, 8)


def test_documented_differences_from_lerobot_train(tmp_path):
    """docs/training.md's table, row by row, for kdp-train."""
    from kdp_lerobot.training import inmemory

    # batches with replacement: a batch larger than the dataset is fine and repeats frames
    _, cols = load_columns(REPO, SAMPLE)
    sampler = WindowSampler(cols, cols["episode_index"].numpy(), [-1, 0], list(range(8)))
    n = len(sampler.candidates)
    batch = sampler.batch(n + 50, torch.Generator().manual_seed(0))
    assert len(batch["index"]) == n + 50 and len(set(batch["index"].tolist())) < n + 50
    # CPU only: the config's device is forced
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="CPU only"):
        inmemory.train(str(SAMPLE), REPO, "kdp", {"device": "cuda"}, 2, 4, str(out), progress=False)
    ckpt = inmemory.train(str(SAMPLE), REPO, "kdp", {}, 2, 4, str(out), progress=False)
    import json

    assert json.loads((ckpt / "config.json").read_text())["device"] == "cpu"
    # checkpoint layout: pretrained_model with kdp_train.json, plus kdp-train's own training_state (resume)
    assert (ckpt / "kdp_train.json").is_file() and not (ckpt / "train_config.json").exists()
    assert (ckpt.parent / "training_state" / "training_step.json").is_file()
    assert (out / "train_log.jsonl").is_file()
    doc = (Path(__file__).resolve().parent.parent / "docs" / "training.md").read_text()
    for row in ("drawn with replacement", "CPU only", "image or video features are refused", "`kdp_train.json`",
                "| resume | `--resume` continues from `checkpoints/last`"):
        assert row in doc


def test_stratified_batches_hold_every_task_in_equal_shares():
    _, cols = load_columns(REPO, SAMPLE)
    sampler = WindowSampler(cols, cols["episode_index"].numpy(), [-1, 0], list(range(8)))
    sampler.stratify_by(cols["task_index"])
    tasks = sorted(set(cols["task_index"].tolist()))
    assert len(sampler.strata) == len(tasks) == 3
    gen = torch.Generator().manual_seed(0)
    for size in (6, 64, 65):
        counts = torch.bincount(sampler.batch(size, gen)["task_index"], minlength=3).tolist()
        assert sum(counts) == size and max(counts) - min(counts) <= 1, counts
    # without stratification a small dataset's batch is whatever the draw gives
    plain = WindowSampler(cols, cols["episode_index"].numpy(), [-1, 0], list(range(8)))
    assert len(plain.batch(64, gen)["task_index"]) == 64


def test_stratify_flag_trains_and_is_recorded(tmp_path):
    import json

    out = tmp_path / "strat"
    assert main(["--dataset-root", str(SAMPLE), "--steps", "2", "--batch-size", "6", "--stratify",
                 "--output-dir", str(out), "--no-progress"]) == 0
    record = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "kdp_train.json").read_text())
    assert record["stratify"] is True
    assert main(["--dataset-root", str(SAMPLE), "--steps", "2", "--batch-size", "2", "--stratify",
                 "--output-dir", str(tmp_path / "too_small"), "--no-progress"]) == 2


# -- EMA, resume, init-from ------------------------------------------------------------------------
#: A policy small enough for a step in milliseconds; a large LR without warm-up makes the weights move
#: by far more than the tolerances below.
TINY = ["preset=custom", "n_emb=32", "n_head=2", "n_layer=1", "optimizer_lr=0.01", "scheduler_warmup_steps=0"]


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _tiny(out, *extra, steps=4, policy=TINY):
    return main(["--dataset-root", str(SAMPLE), "--steps", str(steps), "--batch-size", "4", "--log-freq", "1",
                 "--output-dir", str(out), "--no-progress", *extra, "--policy", *policy])


def _weights(path):
    from safetensors.torch import load_file

    return load_file(str(path))


def test_ema_weights_equal_a_hand_computed_average_from_the_init(tmp_path, one_thread):
    import json

    assert _tiny(tmp_path / "base", steps=1) == 0
    init = tmp_path / "base" / "checkpoints" / "last" / "pretrained_model"
    run = tmp_path / "ema"
    assert _tiny(run, "--ema-decay", "0.9", "--init-from", str(init), "--save-freq", "1", steps=3) == 0
    ema = _weights(init / "model.safetensors")  # --init-from: the average starts at the given weights
    for t in range(3):
        folder = run / "checkpoints" / f"{t + 1:06d}"
        raw = _weights(folder / "training_state" / "policy_raw.safetensors")
        saved = _weights(folder / "pretrained_model" / "model.safetensors")
        d = min(0.9, (1 + t) / (10 + t))
        ema = {k: d * ema[k] + (1 - d) * raw[k] for k in raw}
        assert saved.keys() == raw.keys()
        assert max((saved[k] - raw[k]).abs().max().item() for k in raw) > 1e-3  # the EMA is not the raw weights
        for k in raw:
            torch.testing.assert_close(saved[k], ema[k], atol=1e-6, rtol=0, msg=k)
    record = json.loads((run / "checkpoints" / "last" / "pretrained_model" / "kdp_train.json").read_text())
    assert record["ema_decay"] == 0.9 and record["init_from"] == str(init.resolve())


@pytest.mark.parametrize("ema", ["0", "0.9"])
def test_resume_after_an_interrupted_checkpoint_equals_an_uninterrupted_run(tmp_path, monkeypatch, one_thread, ema):
    import json
    import os
    import signal

    from kdp_lerobot.training import inmemory

    assert _tiny(tmp_path / "full", "--ema-decay", ema, "--save-freq", "2") == 0
    run = tmp_path / "cut"
    real = inmemory.save_training_state

    def interrupted_at_4(folder, step, *args):
        if step == 4:  # stopped while the step-4 checkpoint is being written: SIGTERM, or Ctrl-C
            if ema == "0":
                os.kill(os.getpid(), signal.SIGTERM)  # kdp-train turns it into a KeyboardInterrupt
                raise AssertionError("SIGTERM did not stop the run")
            raise KeyboardInterrupt
        real(folder, step, *args)

    monkeypatch.setattr(inmemory, "save_training_state", interrupted_at_4)
    assert _tiny(run, "--ema-decay", ema, "--save-freq", "2") == 130
    ckpts = run / "checkpoints"
    assert (ckpts / "last").resolve().name == "000002" and not (ckpts / "000004").exists()
    monkeypatch.setattr(inmemory, "save_training_state", real)
    # left-out arguments come from kdp_train.json
    assert main(["--resume", "--output-dir", str(run), "--no-progress", "--log-freq", "1"]) == 0
    assert (ckpts / "last").resolve().name == "000004" and not list(ckpts.glob(".tmp-*"))
    files = ["pretrained_model/model.safetensors"] + (["training_state/policy_raw.safetensors"] if ema != "0" else [])
    for name in files:
        want, got = _weights(tmp_path / "full" / "checkpoints" / "000004" / name), _weights(ckpts / "000004" / name)
        assert want.keys() == got.keys()
        for k in want:
            torch.testing.assert_close(got[k], want[k], atol=1e-6, rtol=0, msg=f"{name}: {k}")
    steps = [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]


def test_resume_of_a_run_begun_under_older_defaults_keeps_its_design(tmp_path, one_thread):
    """A run started when the defaults were token routing and the linear LiDAR map (before those
    fields existed, so neither its overrides nor its config.json name them) resumes as that design,
    not today's defaults, and ends where the uninterrupted run ends."""
    import json
    import shutil

    from kdp_lerobot.evaluation.checkpoint import point_link

    legacy = {"router_input": "token", "lidar_encoder": "linear"}
    assert _tiny(tmp_path / "full", "--save-freq", "2", policy=[*TINY, *(f"{k}={v}" for k, v in legacy.items())]) == 0
    run = tmp_path / "cut"
    shutil.copytree(tmp_path / "full", run, symlinks=True)
    ckpts = run / "checkpoints"
    shutil.rmtree(ckpts / "000004")
    point_link(ckpts, "last", "000002")
    folder = ckpts / "000002" / "pretrained_model"
    for name, drop in (("kdp_train.json", "overrides"), ("config.json", None)):
        saved = json.loads((folder / name).read_text())
        for key in legacy:
            (saved[drop] if drop else saved).pop(key)
        (folder / name).write_text(json.dumps(saved))
    assert main(["--resume", "--output-dir", str(run), "--no-progress", "--log-freq", "1"]) == 0
    config = json.loads((ckpts / "000004" / "pretrained_model" / "config.json").read_text())
    assert {k: config[k] for k in legacy} == legacy
    want = _weights(tmp_path / "full" / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors")
    got = _weights(ckpts / "000004" / "pretrained_model" / "model.safetensors")
    assert want.keys() == got.keys()
    for k in want:
        torch.testing.assert_close(got[k], want[k], atol=1e-6, rtol=0, msg=k)


def test_resume_and_init_from_refuse_what_does_not_fit(tmp_path, capsys, one_thread):
    def error(*argv):
        assert main([*argv, "--no-progress"]) == 2
        return capsys.readouterr().err

    assert "does not exist" in error("--resume", "--output-dir", str(tmp_path / "nothing"))
    (tmp_path / "empty").mkdir()
    assert "no checkpoint to resume from" in error("--resume", "--output-dir", str(tmp_path / "empty"))
    run = tmp_path / "run"
    assert _tiny(run, steps=1) == 0
    assert "already exists" in error("--dataset-root", str(SAMPLE), "--output-dir", str(run))
    err = error("--resume", "--output-dir", str(run), "--seed", "1")
    assert "seed differs" in err and "saved 0, given 1" in err
    assert "overrides differs" in error("--resume", "--output-dir", str(run), "--policy", "preset=small")
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    base = ["--dataset-root", str(SAMPLE), "--steps", "1", "--batch-size", "4"]
    assert "is not a LeRobot pretrained_model" in error(*base, "--output-dir", str(tmp_path / "a"),
                                                        "--init-from", str(tmp_path))
    assert "holds a 'kdp' policy" in error(*base, "--output-dir", str(tmp_path / "b"), "--init-from", str(ckpt),
                                           "--policy-type", "diffusion")
    err = error(*base, "--output-dir", str(tmp_path / "c"), "--init-from", str(ckpt))  # preset small, not TINY
    assert "architecture differs" in err and "--policy overrides" in err
    assert not (tmp_path / "c").exists(), "a refused init writes nothing"


def test_init_from_normalizes_with_the_checkpoints_stats_unless_told_the_datasets(tmp_path, capsys, one_thread):
    """The init's weights were trained for its own input scale: MIN_MAX stats shift with the data, and
    the shipped policy renormalized by a fine-tuning set's stats crashed 0.28 of its Intersection episodes."""
    import json

    from safetensors.torch import load_file, save_file

    def normalizer_file(folder):
        steps = json.loads((folder / "policy_preprocessor.json").read_text())["steps"]
        return folder / next(st["state_file"] for st in steps if st.get("registry_name") == "normalizer_processor")

    def saved_state_max(run):
        folder = run / "checkpoints" / "last" / "pretrained_model"
        record = json.loads((folder / "kdp_train.json").read_text())
        return load_file(str(normalizer_file(folder)))["observation.state.max"], record["init_stats"]

    assert _tiny(tmp_path / "base", steps=1) == 0
    init = tmp_path / "base" / "checkpoints" / "last" / "pretrained_model"
    stats = load_file(str(normalizer_file(init)))
    dataset_max = stats["observation.state.max"].clone()
    stats["observation.state.max"] = dataset_max + 1.0  # as if trained on other data
    save_file(stats, str(normalizer_file(init)))

    assert _tiny(tmp_path / "own", "--init-from", str(init), steps=1) == 0
    got, how = saved_state_max(tmp_path / "own")
    assert how == "checkpoint" and torch.equal(got, stats["observation.state.max"])
    assert _tiny(tmp_path / "data", "--init-from", str(init), "--init-stats", "dataset", steps=1) == 0
    got, how = saved_state_max(tmp_path / "data")
    assert how == "dataset" and torch.equal(got, dataset_max)
    assert saved_state_max(tmp_path / "base")[1] is None  # no init, nothing to choose
    assert _tiny(tmp_path / "alone", "--init-stats", "dataset", steps=1) == 2
    assert "--init-stats dataset needs --init-from" in capsys.readouterr().err
    assert not (tmp_path / "alone").exists()


# -- brake weighting, history noise ----------------------------------------------------------------
def test_brake_weighting_draws_hard_brakes_more_often_within_each_task():
    from kdp_lerobot.training.inmemory import brake_weights

    _, cols = load_columns(REPO, SAMPLE)
    accel = cols["action"][:, 1]
    weights = brake_weights(cols["action"], 10.0, -0.5)
    hard = accel < -0.5
    assert hard.any() and (~hard).any()
    assert torch.equal(weights == 10.0, hard) and bool((weights[~hard] == 1.0).all())

    def hard_share(weight):
        sampler = WindowSampler(cols, cols["episode_index"].numpy(), [-1, 0], list(range(8)))
        sampler.stratify_by(cols["task_index"])
        if weight is not None:
            sampler.weight_frames(weight)
        gen = torch.Generator().manual_seed(0)
        idx = torch.cat([sampler.batch(60, gen)["index"] for _ in range(50)])
        counts = torch.bincount(cols["task_index"][idx], minlength=3)
        assert counts.tolist() == [1000, 1000, 1000]  # the tasks keep their equal shares
        return hard[idx].float().mean().item()

    base, weighted = hard_share(None), hard_share(weights)
    n_hard = hard[WindowSampler(cols, cols["episode_index"].numpy(), [0], [0]).candidates].float().mean().item()
    assert abs(base - n_hard) < 0.05
    assert weighted > 2 * base, (base, weighted)
    # a uniform weight draws the same frames' distribution; the unweighted draw is untouched
    a = WindowSampler(cols, cols["episode_index"].numpy(), [0], [0])
    b = WindowSampler(cols, cols["episode_index"].numpy(), [0], [0])
    ga, gb = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(a.batch(16, ga)["index"], a.candidates[torch.randint(len(a.candidates), (16,), generator=gb)])
    with pytest.raises(ValueError, match="frame weights"):
        b.weight_frames(torch.zeros(len(cols["action"])))
    with pytest.raises(ValueError, match="brake-weight"):
        brake_weights(cols["action"], 0.0, -0.5)
    with pytest.raises(ValueError, match="brake-threshold"):
        brake_weights(cols["action"], 2.0, -1.5)


def test_brake_min_speed_weights_only_the_hard_brakes_of_a_moving_ego():
    from kdp_lerobot import spec
    from kdp_lerobot.training.inmemory import brake_weights

    _, cols = load_columns(REPO, SAMPLE)
    speed = cols["observation.state"][:, spec.STATE_NAMES.index("speed")] * spec.MAX_SPEED
    hard = cols["action"][:, 1] < -0.5
    moving = speed >= 0.5
    assert (hard & moving).any() and (hard & ~moving).any(), "the sample data holds both kinds of hard brake"
    weights = brake_weights(cols["action"], 3.0, -0.5, cols["observation.state"], 0.5)
    assert torch.equal(weights == 3.0, hard & moving) and bool((weights[~(hard & moving)] == 1.0).all())
    # 0 keeps every hard brake, as without the state
    assert torch.equal(brake_weights(cols["action"], 3.0, -0.5, cols["observation.state"], 0.0),
                       brake_weights(cols["action"], 3.0, -0.5))
    with pytest.raises(ValueError, match="brake-min-speed must lie"):
        brake_weights(cols["action"], 2.0, -0.5, cols["observation.state"], -1.0)
    with pytest.raises(ValueError, match="needs the frames' observation.state"):
        brake_weights(cols["action"], 2.0, -0.5, None, 0.5)


def test_history_noise_touches_only_the_past_actions_in_the_state():
    from kdp_lerobot import spec
    from kdp_lerobot.training.inmemory import history_columns

    hist = history_columns()
    assert [spec.STATE_NAMES[i] for i in hist] == [f"action_t-{k}.{a}" for k in range(1, spec.ACTION_HISTORY + 1)
                                                   for a in spec.ACTION_NAMES]
    _, cols = load_columns(REPO, SAMPLE)
    recorded = cols["observation.state"].clone()
    plain = WindowSampler(cols, cols["episode_index"].numpy(), [-1, 0], list(range(8)))
    noisy = WindowSampler(cols, cols["episode_index"].numpy(), [-1, 0], list(range(8)))
    noisy.add_history_noise(0.3, hist)
    a = plain.batch(256, torch.Generator().manual_seed(1))
    b = noisy.batch(256, torch.Generator().manual_seed(1))
    assert torch.equal(a["index"], b["index"]) and torch.equal(a["action"], b["action"])
    other = [i for i in range(spec.STATE_DIM) if i not in hist]
    assert torch.equal(a["observation.state"][..., other], b["observation.state"][..., other])
    diff = b["observation.state"][..., hist] - a["observation.state"][..., hist]
    assert 0.25 < diff.std().item() < 0.35  # std 0.3 (3072 draws), a little less where the clip bites
    assert b["observation.state"][..., hist].abs().max() <= 1.0
    assert torch.equal(cols["observation.state"], recorded), "the dataset columns stay as recorded"
    with pytest.raises(ValueError, match="history noise"):
        noisy.add_history_noise(-0.1, hist)


def test_brake_and_history_flags_train_are_recorded_and_resumed(tmp_path, capsys, one_thread):
    import json

    run = tmp_path / "run"
    flags = ["--brake-weight", "4", "--brake-threshold", "-0.4", "--history-noise", "0.2"]
    assert _tiny(run, *flags, "--save-freq", "1", steps=2) == 0
    record = json.loads((run / "checkpoints" / "last" / "pretrained_model" / "kdp_train.json").read_text())
    assert (record["brake_weight"], record["brake_threshold"], record["history_noise"]) == (4.0, -0.4, 0.2)
    assert 0 < record["brake_frames"] < record["frames"]
    # resume takes the saved values when left out and refuses other ones
    assert main(["--resume", "--output-dir", str(run), "--steps", "3", "--no-progress"]) == 2  # steps differ
    assert "steps differs" in capsys.readouterr().err
    assert main(["--resume", "--output-dir", str(run), "--brake-weight", "2", "--no-progress"]) == 2
    assert "brake_weight differs" in capsys.readouterr().err
    assert main(["--dataset-root", str(SAMPLE), "--output-dir", str(tmp_path / "bad"), "--brake-weight", "-1",
                 "--no-progress"]) == 2
    assert "--brake-weight must be" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert main(["--dataset-root", str(SAMPLE), "--output-dir", str(tmp_path / "bad"), "--history-noise", "-1",
                 "--no-progress"]) == 2
    assert "--history-noise must be" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert main(["--dataset-root", str(SAMPLE), "--output-dir", str(tmp_path / "bad"), "--brake-min-speed", "1",
                 "--no-progress"]) == 2
    assert "needs --brake-weight" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    gated = tmp_path / "gated"
    assert _tiny(gated, "--brake-weight", "4", "--brake-min-speed", "0.5", steps=1) == 0
    gated_record = json.loads((gated / "checkpoints" / "last" / "pretrained_model" / "kdp_train.json").read_text())
    assert gated_record["brake_min_speed"] == 0.5 and record["brake_min_speed"] == 0.0
    assert 0 < gated_record["brake_frames"] < record["brake_frames"], "standing hard brakes are left out"
    assert main(["--resume", "--output-dir", str(gated), "--brake-min-speed", "1", "--no-progress"]) == 2
    assert "brake_min_speed differs" in capsys.readouterr().err


def test_keyframe_weights_mark_the_frames_where_a2_departs_from_the_last_applied_one():
    from kdp_lerobot import spec
    from kdp_lerobot.training.inmemory import keyframe_weights

    _, cols = load_columns(REPO, SAMPLE)
    change = cols["action"][:, 1] - cols["observation.state"][:, spec.STATE_NAMES.index("action_t-1.accel")]
    key = change.abs() > 0.3
    assert key.any() and (~key).any() and (change[key] > 0).any() and (change[key] < 0).any(), \
        "the sample data holds keyframes of both signs (onsets of accelerating and of braking)"
    weights = keyframe_weights(cols["action"], cols["observation.state"], 3.0, 0.3)
    assert weights.dtype == torch.float64
    assert torch.equal(weights == 3.0, key) and bool((weights[~key] == 1.0).all())
    # a lower threshold keeps every keyframe of a higher one
    wider = keyframe_weights(cols["action"], cols["observation.state"], 3.0, 0.1) == 3.0
    assert bool(wider[key].all()) and int(wider.sum()) > int(key.sum())
    with pytest.raises(ValueError, match="keyframe-weight must be"):
        keyframe_weights(cols["action"], cols["observation.state"], 0.0, 0.3)
    with pytest.raises(ValueError, match="keyframe-threshold must lie"):
        keyframe_weights(cols["action"], cols["observation.state"], 2.0, 0.0)


def test_keyframe_flags_are_recorded_resumed_and_multiply_with_the_brake_weight(tmp_path, capsys, one_thread):
    import json

    from kdp_lerobot.training import inmemory

    def record(run):
        return json.loads((run / "checkpoints" / "last" / "pretrained_model" / "kdp_train.json").read_text())

    plain = tmp_path / "plain"
    assert _tiny(plain, steps=1) == 0
    assert (record(plain)["keyframe_weight"], record(plain)["keyframe_threshold"]) == (1.0, 0.3)
    assert "keyframe_frames" not in record(plain)
    run = tmp_path / "run"
    seen = []
    original = inmemory.WindowSampler.weight_frames
    inmemory.WindowSampler.weight_frames = lambda self, w: (seen.append(w.clone()), original(self, w))[1]
    try:
        assert _tiny(run, "--keyframe-weight", "3", "--keyframe-threshold", "0.2", "--brake-weight", "2",
                     "--save-freq", "1", steps=2) == 0
    finally:
        inmemory.WindowSampler.weight_frames = original
    rec = record(run)
    assert (rec["keyframe_weight"], rec["keyframe_threshold"]) == (3.0, 0.2)
    assert 0 < rec["keyframe_frames"] < rec["frames"] and 0 < rec["brake_frames"] < rec["frames"]
    (weights,) = seen
    assert set(weights.unique().tolist()) <= {1.0, 2.0, 3.0, 6.0} and 6.0 in weights.tolist(), \
        "a hard brake that is also a keyframe gets both weights"
    assert int((weights % 3 == 0).sum()) == rec["keyframe_frames"]
    assert main(["--resume", "--output-dir", str(run), "--keyframe-weight", "2", "--no-progress"]) == 2
    assert "keyframe_weight differs" in capsys.readouterr().err
    for flags, message in ((["--keyframe-weight", "0"], "--keyframe-weight must be"),
                           (["--keyframe-weight", "2", "--keyframe-threshold", "2"], "--keyframe-threshold must lie"),
                           (["--keyframe-threshold", "0.2"], "needs --keyframe-weight")):
        assert main(["--dataset-root", str(SAMPLE), "--output-dir", str(tmp_path / "bad"), *flags,
                     "--no-progress"]) == 2
        assert message in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_resume_keeps_the_save_cadence_and_thread_count_of_the_run(tmp_path, monkeypatch, one_thread):
    """A resumed run left without --save-freq/--threads goes on as it began: it checkpoints as often,
    and with the thread count it ran with, not torch's default (which oversubscribes parallel runs)."""
    import json

    from kdp_lerobot.training import inmemory

    run = tmp_path / "cut"
    real = inmemory.save_training_state

    def interrupted_at_2(folder, step, *args):
        real(folder, step, *args)
        if step == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(inmemory, "save_training_state", interrupted_at_2)
    assert _tiny(run, "--save-freq", "1", "--threads", "1", steps=5) == 130
    monkeypatch.setattr(inmemory, "save_training_state", real)
    torch.set_num_threads(2)  # a fresh process: torch's own default
    assert main(["--resume", "--output-dir", str(run), "--no-progress"]) == 0
    assert torch.get_num_threads() == 1
    ckpts = run / "checkpoints"
    assert sorted(p.name for p in ckpts.glob("0*")) == [f"{s:06d}" for s in range(1, 6)]  # every step, as begun
    record = json.loads((ckpts / "last" / "pretrained_model" / "kdp_train.json").read_text())
    assert (record["save_freq"], record["log_freq"], record["torch_threads"]) == (1, 1, 1)


def test_hold_brake_sets_the_labels_of_a_standing_ego_that_does_not_accelerate_to_full_brake():
    from kdp_lerobot import spec
    from kdp_lerobot.training.inmemory import hold_brake_labels

    _, cols = load_columns(REPO, SAMPLE)
    action, state = cols["action"], cols["observation.state"]
    speed = spec.ego_speed(state)
    a2 = action[:, 1]
    hold = (speed < 0.5) & (a2 <= 0) & (a2 > -1)
    assert hold.any() and ((speed < 0.5) & (a2 > 0)).any(), "the sample data stands both holding and starting"
    out, n = hold_brake_labels(action, state, 0.5)
    assert n == int(hold.sum())
    assert bool((out[hold, 1] == -1.0).all())
    assert torch.equal(out[~hold], action[~hold]) and torch.equal(out[:, 0], action[:, 0]), \
        "steering and every other frame keep their recorded labels"
    assert not torch.equal(out, action) and bool((action[hold, 1] > -1).all()), "the input is not modified"
    for bad in (0.0, -0.5, spec.MAX_SPEED):
        with pytest.raises(ValueError, match="--hold-brake must lie"):
            hold_brake_labels(action, state, bad)


def test_hold_brake_trains_on_the_changed_labels_and_is_recorded_and_resumed(tmp_path, capsys, one_thread):
    import json

    from kdp_lerobot.training import inmemory

    def record(run):
        return json.loads((run / "checkpoints" / "last" / "pretrained_model" / "kdp_train.json").read_text())

    plain = tmp_path / "plain"
    assert _tiny(plain, steps=1) == 0
    assert record(plain)["hold_brake"] == 0.0 and "hold_frames" not in record(plain)
    run = tmp_path / "run"
    drawn = []
    original = inmemory.WindowSampler.batch
    inmemory.WindowSampler.batch = lambda self, *a, **k: (drawn.append(self.columns["action"]), original(self, *a, **k))[1]
    try:
        assert _tiny(run, "--hold-brake", "0.5", "--brake-weight", "2", "--save-freq", "1", steps=2) == 0
    finally:
        inmemory.WindowSampler.batch = original
    rec = record(run)
    assert rec["hold_brake"] == 0.5 and 0 < rec["hold_frames"] < rec["frames"]
    _, cols = load_columns(REPO, SAMPLE)
    expected, _ = inmemory.hold_brake_labels(cols["action"], cols["observation.state"], 0.5)
    assert drawn and torch.equal(drawn[0], expected), "the batches are drawn from the changed labels"
    assert rec["brake_frames"] == int((cols["action"][:, 1] < -0.5).sum()), \
        "the brake weight is drawn by the recorded labels"
    assert rec["hold_brake_history"] is False and "hold_history_entries" not in rec
    assert main(["--resume", "--output-dir", str(run), "--hold-brake", "0.3", "--no-progress"]) == 2
    assert "hold_brake differs" in capsys.readouterr().err
    both = tmp_path / "both"
    assert _tiny(both, "--hold-brake", "0.5", "--hold-brake-history", steps=1) == 0
    assert record(both)["hold_brake_history"] is True
    _, n = inmemory.held_brake_history(cols["observation.state"], cols["episode_index"], 0.5)
    assert record(both)["hold_history_entries"] == n > 0
    assert main(["--dataset-root", str(SAMPLE), "--output-dir", str(tmp_path / "bad"), "--hold-brake-history",
                 "--no-progress"]) == 2
    assert "--hold-brake-history needs --hold-brake" in capsys.readouterr().err
    assert main(["--dataset-root", str(SAMPLE), "--output-dir", str(tmp_path / "bad"), "--hold-brake", "-1",
                 "--no-progress"]) == 2
    assert "--hold-brake must lie" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_hold_brake_history_reads_minus_one_for_held_commands_of_the_same_episode():
    from kdp_lerobot import spec
    from kdp_lerobot.training.inmemory import held_brake_history

    _, cols = load_columns(REPO, SAMPLE)
    state, ep = cols["observation.state"], cols["episode_index"]
    out, n = held_brake_history(state, ep, 0.5)
    standing = spec.ego_speed(state) < 0.5
    changed = 0
    for k in (1, 2, 3):
        col = spec.STATE_NAMES.index(f"action_t-{k}.accel")
        for i in range(len(state)):
            applied = float(state[i, col])
            held = i >= k and ep[i] == ep[i - k] and bool(standing[i - k]) and -1.0 < applied <= 0.0
            assert float(out[i, col]) == (-1.0 if held else applied)
            changed += held
    assert n == changed > 0
    others = [i for i, name in enumerate(spec.STATE_NAMES) if not name.endswith(".accel")]
    assert torch.equal(out[:, others], state[:, others]), "only the past accelerator commands change"
    with pytest.raises(ValueError, match="--hold-brake must lie"):
        held_brake_history(state, ep, 0.0)


def test_decision_labels_mark_the_starts_and_holds_of_a_standing_ego():
    from kdp_lerobot import spec
    from kdp_lerobot.training.inmemory import decision_labels

    _, cols = load_columns(REPO, SAMPLE)
    action, state = cols["action"], cols["observation.state"]
    label = decision_labels(action, state)
    standing, a2 = spec.ego_speed(state) < 0.5, action[:, 1]
    assert torch.equal(label == 1, standing & (a2 >= 0.15))
    assert torch.equal(label == 0, standing & (a2 <= 0))
    assert torch.equal(label == -1, ~standing | ((a2 > 0) & (a2 < 0.15))), "a moving ego and a creep are no decision"
    assert (label == 1).any() and (label == 0).any(), "the sample data stands both holding and starting"


def test_decision_loss_trains_its_head_from_kdp_trains_labels_and_is_recorded(tmp_path, one_thread):
    import json

    from kdp_lerobot.training import inmemory

    seen = []
    original = inmemory.WindowSampler.batch
    inmemory.WindowSampler.batch = lambda self, *a, **k: (seen.append(out := original(self, *a, **k)), out)[1]
    run = tmp_path / "run"
    try:
        assert _tiny(run, "--hold-brake", "0.5", steps=3, policy=[*TINY, "decision_loss_weight=0.5"]) == 0
    finally:
        inmemory.WindowSampler.batch = original
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    rec = json.loads((ckpt / "kdp_train.json").read_text())
    _, cols = load_columns(REPO, SAMPLE)
    expected = inmemory.decision_labels(cols["action"], cols["observation.state"])
    assert rec["decision_frames"] == {"start": int((expected == 1).sum()), "hold": int((expected == 0).sum())}, \
        "the labels come from the recorded actions, before --hold-brake turns the holds into -1"
    assert all(torch.equal(b["decision"], expected[b["index"]]) for b in seen), "each sample carries its frame's label"
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(e["decision_loss"]) and e["decision_loss"] >= 0 for e in log)
    weights = _weights(ckpt / "model.safetensors")
    assert {"model.denoiser.decision_head.weight", "model.denoiser.decision_head.bias"} <= set(weights)
    from kdp_lerobot.evaluation.benchmark import PolicyActor

    actor = PolicyActor(str(ckpt))  # loads with its head, and drives without it
    obs = {"agent_pos": np.zeros(24, np.float32), "environment_state": np.ones(240, np.float32)}
    assert np.all(np.isfinite(actor.act([None], [obs])))
