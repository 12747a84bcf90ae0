"""The trained KDP-small checkpoint shipped in checkpoints/ loads and drives."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

import kdp_lerobot  # noqa: F401

CKPT = Path(__file__).resolve().parent.parent / "checkpoints" / "kdp_small"


def test_shipped_checkpoint_loads_and_acts():
    from kdp_lerobot.evaluation.benchmark import load_policy_actor

    actor = load_policy_actor(str(CKPT), "cpu", "DDIM", 10)
    assert actor.name == "kdp" and actor.config.preset == "small" and actor.config.use_moe
    env = gym.make("kdp_lerobot/InRamp-v0")
    obs, _ = env.reset(seed=100000)
    actor.reset()
    for _ in range(5):
        action = actor.act([env], [obs])[0]
        assert action.shape == (2,) and np.all(np.abs(action) <= 1.0 + 1e-6)
        obs, _, term, trunc, _ = env.step(action)
        assert not term  # a trained policy does not crash or leave the road in the first half second


def test_demo_needs_a_checkpoint(tmp_path, capsys):
    from kdp_lerobot.evaluation.demo import main

    assert main(["--policy", str(tmp_path / "missing")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
