"""The Doppler LiDAR (env option ``lidar_doppler``) from recording to training, benchmark, DAgger
and ``lerobot-eval``'s env config: every tool that makes an env for a checkpoint gives it the LiDAR
it was trained on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kdp_lerobot import spec
from kdp_lerobot.dataset import record as rec

SHIPPED = Path(__file__).resolve().parent.parent / "checkpoints" / "kdp_small"
STEPS = 20  # frames per episode: short, the episodes only have to exist


def _env_states(root: Path) -> np.ndarray:
    import datasets

    raw = datasets.load_dataset("parquet", data_dir=str(root / "data"), split="train")
    return np.asarray(raw["observation.environment_state"]), np.asarray(raw["executed_action"])


@pytest.fixture(scope="module")
def doppler_run(tmp_path_factory):
    """A Doppler recording (one short episode per scenario, kept whatever the outcome) and a KDP
    trained on it for two steps."""
    from kdp_lerobot.training.inmemory import main as train_main

    base = tmp_path_factory.mktemp("doppler")
    assert rec.main(["--root", str(base / "data"), "--episodes", "1", "--seed", "0", "--lidar-doppler",
                     "--keep-failed", "--max-episode-steps", str(STEPS), "--no-progress"]) == 0
    assert train_main(["--dataset-root", str(base / "data"), "--steps", "2", "--batch-size", "4",
                       "--output-dir", str(base / "run"), "--no-progress", "--policy", "preset=custom", "n_emb=32",
                       "n_head=2", "n_layer=1", "noise_scheduler_type=DDIM", "num_inference_steps=2"]) == 0
    return base


def test_recording_holds_ranges_then_radial_speeds(doppler_run):
    info = json.loads((doppler_run / "data" / "meta" / "info.json").read_text())
    feature = info["features"]["observation.environment_state"]
    assert feature["shape"] == [2 * spec.LIDAR_RAYS]
    assert feature["names"] == spec.LIDAR_NAMES + spec.LIDAR_DOPPLER_NAMES
    env_state, _ = _env_states(doppler_run / "data")
    assert env_state.shape[1] == 2 * spec.LIDAR_RAYS
    ranges, speeds = env_state[:, : spec.LIDAR_RAYS], env_state[:, spec.LIDAR_RAYS:]
    assert ranges.min() >= 0.0 and speeds.min() >= -1.0 and speeds.max() <= 1.0
    assert np.all(speeds[ranges == 1.0] == 0.0) and np.any(speeds != 0.0)
    assert "LiDAR: with the env option `lidar_doppler`" in (doppler_run / "data" / "README.md").read_text()


def test_trained_policy_gets_its_lidar_from_every_tool(doppler_run):
    from kdp_lerobot.evaluation.benchmark import benchmark, load_policy_actor, make_env

    ckpt = doppler_run / "run" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["input_features"]["observation.environment_state"]["shape"] == [2 * spec.LIDAR_RAYS]
    assert config["lidar_encoder"] == "ring"
    actor = load_policy_actor(str(ckpt))
    assert actor.env_config == {"lidar_doppler": True}
    env = make_env(spec.env_id("Roundabout"), actor)
    assert env.observation_space["environment_state"].shape == (2 * spec.LIDAR_RAYS,)
    result = benchmark(actor, ["Roundabout"], episodes=2, batch_envs=2, progress=False, max_episode_steps=5)
    assert result["summary"]["Roundabout"]["episodes"] == 2 and result["env_config"] == {"lidar_doppler": True}


def test_plain_policy_drives_a_doppler_recording_frame_for_frame(tmp_path):
    """A DAgger round of a plain-LiDAR policy recorded again with the Doppler LiDAR: the policy reads
    the ranges, so the round is the same, with the radial speeds beside it."""
    kw = dict(scenarios=["Roundabout"], episodes=1, seed=1000, progress=False, max_episode_steps=STEPS,
              policy=SHIPPED, beta=0.0)
    rec.record(tmp_path / "plain", **kw)
    rec.record(tmp_path / "doppler", lidar_doppler=True, **kw)
    (plain, plain_actions), (doppler, doppler_actions) = _env_states(tmp_path / "plain"), _env_states(tmp_path / "doppler")
    np.testing.assert_array_equal(doppler[:, : spec.LIDAR_RAYS], plain)
    np.testing.assert_array_equal(doppler_actions, plain_actions)


def test_doppler_policy_refuses_a_plain_recording_before_anything_is_written(doppler_run, tmp_path, capsys):
    ckpt = doppler_run / "run" / "checkpoints" / "last" / "pretrained_model"
    root = tmp_path / "never"
    assert rec.main(["--root", str(root), "--policy", str(ckpt), "--episodes", "1", "--no-progress"]) == 2
    assert "trained with the Doppler LiDAR" in capsys.readouterr().err and not root.exists()


def test_plain_dataset_and_doppler_dataset_do_not_merge(doppler_run, tmp_path, capsys):
    rec.main(["--root", str(tmp_path / "plain"), "--episodes", "1", "--scenarios", "InRamp", "--keep-failed",
              "--max-episode-steps", "5", "--no-progress"])
    capsys.readouterr()
    out = tmp_path / "merged"
    assert rec.main(["--root", str(out), "--merge", str(tmp_path / "plain"), str(doppler_run / "data")]) == 2
    err = capsys.readouterr().err
    assert "observation.environment_state [240] against [480]" in err and "--lidar-doppler" in err
    assert not out.exists()


def test_lerobot_env_config_option():
    import lerobot_policy_kdp  # noqa: F401
    from lerobot.envs.configs import EnvConfig

    cls = EnvConfig.get_choice_class("kdp_driving")
    cfg = cls(task="Roundabout-v0", lidar_doppler=True)
    assert cfg.features["environment_state"].shape == (2 * spec.LIDAR_RAYS,)
    assert cfg.gym_kwargs["config"] == {"lidar_doppler": True}
    vec = cfg.create_envs(n_envs=2)["kdp_driving"][0]
    obs, _ = vec.reset(seed=0)
    assert obs["environment_state"].shape == (2, 2 * spec.LIDAR_RAYS)
    vec.close()
    plain = cls(task="Roundabout-v0")
    assert plain.features["environment_state"].shape == (spec.LIDAR_RAYS,) and "config" not in plain.gym_kwargs
    with pytest.raises(ValueError, match="lidar_doppler"):
        cls(task="Roundabout-v0", lidar_doppler="yes")


def test_doppler_checkpoint_in_a_plain_env_names_the_flag(doppler_run, tmp_path):
    """The saved preprocessor checks the observation sizes: lerobot-eval of a Doppler checkpoint
    without --env.lidar_doppler=true stops at the first step with the flag to pass, instead of
    LeRobot's normalizer's tensor size mismatch."""
    import subprocess

    import torch
    from clitools import cli_environment, console_script
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from kdp_lerobot.policy.processor_kdp import ObservationSizeCheckStep

    ckpt = doppler_run / "run" / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((ckpt / "policy_preprocessor.json").read_text())
    assert any(step.get("class", "").endswith(".ObservationSizeCheckStep") for step in saved["steps"])
    config = PreTrainedConfig.from_pretrained(str(ckpt))
    pre, _ = make_pre_post_processors(config, pretrained_path=str(ckpt))
    [check] = [step for step in pre.steps if isinstance(step, ObservationSizeCheckStep)]
    assert check.sizes == {"observation.state": spec.STATE_DIM, "observation.environment_state": 2 * spec.LIDAR_RAYS}
    fits = {"observation.state": torch.zeros(spec.STATE_DIM), "observation.environment_state": torch.zeros(480)}
    assert pre(fits)["observation.environment_state"].shape == (1, 2 * spec.LIDAR_RAYS)
    with pytest.raises(ValueError, match=r"240 values per step, but this checkpoint was trained on 480: "
                                         r"run lerobot-eval with --env\.lidar_doppler=true"):
        pre({**fits, "observation.environment_state": torch.zeros(spec.LIDAR_RAYS)})

    proc = subprocess.run([str(console_script("lerobot-eval")), f"--policy.path={ckpt}", "--env.type=kdp_driving",
                           "--env.task=Roundabout-v0", "--env.episode_length=3", "--eval.n_episodes=2",
                           "--eval.batch_size=2", "--policy.device=cpu", f"--output_dir={tmp_path / 'eval'}"],
                          cwd=tmp_path, env=cli_environment(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, timeout=600)
    assert proc.returncode != 0
    assert "--env.lidar_doppler=true" in proc.stdout and "must match the size" not in proc.stdout, proc.stdout[-3000:]


def test_add_size_check_upgrades_an_older_checkpoint_in_place(tmp_path):
    """scripts/add_size_check.py: a checkpoint saved without the check gets it, with the same
    normalizer statistics under the step's new index; a second run changes nothing."""
    import importlib.util
    import shutil

    import torch
    from lerobot.processor import PolicyProcessorPipeline
    from safetensors.torch import load_file

    from kdp_lerobot.policy.processor_kdp import add_size_check

    ckpt = tmp_path / "old"
    shutil.copytree(SHIPPED.parent / "kdp_small_r1x", ckpt)
    [old_stats] = ckpt.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
    before = load_file(old_stats)
    assert "ObservationSizeCheckStep" not in (ckpt / "policy_preprocessor.json").read_text()
    spec_ = importlib.util.spec_from_file_location("add_size_check", SHIPPED.parents[1] / "scripts" / "add_size_check.py")
    script = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(script)
    assert script.main([str(ckpt)]) == 0
    [new_stats] = ckpt.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
    assert new_stats.name != old_stats.name and not old_stats.exists() and not list(ckpt.glob(".tmp-*"))
    after = load_file(new_stats)
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    pre = PolicyProcessorPipeline.from_pretrained(ckpt, config_filename="policy_preprocessor.json")
    with pytest.raises(ValueError, match="trained on 240: run lerobot-eval with --env.lidar_doppler=false"):
        pre({"observation.state": torch.zeros(spec.STATE_DIM), "observation.environment_state": torch.zeros(480)})
    text = (ckpt / "policy_preprocessor.json").read_text()
    assert add_size_check(ckpt) is False and (ckpt / "policy_preprocessor.json").read_text() == text
    assert script.main([str(tmp_path / "missing")]) == 2  # named, and nothing written
    assert not (tmp_path / "missing").exists()


def test_shipped_checkpoint_keeps_the_plain_lidar():
    """A checkpoint of the plain LiDAR (240 values) loads as before and gets the plain env."""
    from kdp_lerobot.evaluation.benchmark import load_policy_actor

    actor = load_policy_actor(str(SHIPPED))
    assert actor.env_config == {}
    assert actor.policy.model.denoiser.lidar_emb.convs[0].in_channels == 1
