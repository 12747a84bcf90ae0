"""The trained KDP-small checkpoint shipped in checkpoints/ loads and drives."""

from __future__ import annotations

import numpy as np
import pytest

SEEDS_PER_SCENARIO = 2  # held-out seeds 100000, 100001 of every scenario


class RandomActor:
    """Uniform random actions in [-1, 1]^2, seeded per wave (the reference to beat)."""

    name = "random"
    batched = True

    def reset(self, seeds=None):
        self.rng = np.random.default_rng(seeds)

    def act(self, envs, obs_list):
        return self.rng.uniform(-1.0, 1.0, size=(len(envs), 2)).astype(np.float32)


@pytest.fixture(scope="module")
def shipped_vs_random(shipped_checkpoint):
    from kdp_lerobot import spec
    from kdp_lerobot.evaluation.benchmark import benchmark, load_policy_actor

    actor = load_policy_actor(str(shipped_checkpoint), "cpu", "DDIM", 10)
    scenarios = list(spec.SCENARIOS)
    kdp = benchmark(actor, scenarios, SEEDS_PER_SCENARIO, batch_envs=SEEDS_PER_SCENARIO, progress=False)
    rnd = benchmark(RandomActor(), scenarios, SEEDS_PER_SCENARIO, batch_envs=SEEDS_PER_SCENARIO, progress=False)
    return actor, kdp, rnd


def test_shipped_checkpoint_is_the_documented_model(shipped_vs_random):
    actor, _, _ = shipped_vs_random
    assert actor.name == "kdp" and actor.config.preset == "small" and actor.config.use_moe
    # docs/results.md, "The shipped checkpoint": scene routing with the weak MI term, the ring LiDAR
    # encoder and a shared expert beside eight narrow ones, trained on twice the smooth DART data
    # with hard brakes drawn twice as often, driving with temporal ensembling.
    assert actor.config.router_input == "scene" and actor.config.lidar_encoder == "ring"
    assert actor.config.gamma_mi == 0.1 and actor.config.lambda_balance == 0.01
    assert (actor.config.expert_hidden_dim, actor.config.shared_expert_hidden_dim) == (128, 256)
    assert actor.config.temporal_ensemble_coeff == 0.01 and actor.policy._ensembler is not None
    assert actor.config.noise_scheduler_type == "DDIM" and actor.config.num_inference_steps == 10
    assert actor.policy.model.gate is not None and actor.policy.model.gate.trained  # the start gate


def test_shipped_checkpoint_samples_as_measured(shipped_checkpoint):
    """``lerobot-eval --policy.path`` takes the sampler from config.json: the shipped checkpoint
    keeps the one every number in docs/results.md was measured with (DDIM-10, ensembling 0.01),
    not the training default DDPM-100, with which it crashes in 0.18 of the Roundabout episodes
    (docs/results_journal.md, "The shipped checkpoint with the paper's sampler")."""
    from kdp_lerobot.policy.configuration_kdp import KDPConfig
    from kdp_lerobot.policy.modeling_kdp import KDPPolicy

    cfg = KDPConfig.from_pretrained(str(shipped_checkpoint))
    assert (cfg.noise_scheduler_type, cfg.num_inference_steps, cfg.temporal_ensemble_coeff) == ("DDIM", 10, 0.01)
    default = KDPConfig()  # the paper's sampler, for training
    assert (default.noise_scheduler_type, default.num_inference_steps) == ("DDPM", None)
    policy = KDPPolicy.from_pretrained(str(shipped_checkpoint))
    assert type(policy.model.noise_scheduler).__name__ == "DDIMScheduler" and policy.model.num_inference_steps == 10


def test_shipped_checkpoint_records_the_documented_training(shipped_checkpoint):
    """recipes/README.md, "Hard-brake weighting": kdp-train's record of the run matches the recipe."""
    import json

    run = json.loads((shipped_checkpoint / "kdp_train.json").read_text())
    assert (run["dataset_root"], run["policy_type"], run["seed"]) == ("outputs/data_smooth_r1x", "kdp", 0)
    assert (run["steps"], run["trained_steps"], run["batch_size"]) == (8000, 8000, 64)
    assert run["stratify"] is True and run["ema_decay"] == 0.999 and run["init_from"] is None
    assert (run["brake_weight"], run["brake_threshold"], run["history_noise"]) == (2.0, -0.5, 0.0)
    assert run["episodes"] == 950 and run["brake_frames"] > 0


def test_shipped_checkpoint_is_the_previous_policy_with_a_start_gate(shipped_checkpoint):
    """docs/results.md, "The shipped checkpoint": the checkpoint shipped 2026-12-21 to 24
    (``checkpoints/kdp_small_bw2``) with a start gate that only starts, written by the recipe's
    ``kdp-gate`` command; the policy's own weights are byte-identical."""
    import json

    from safetensors.torch import load_file

    from kdp_lerobot.policy.configuration_kdp import KDPConfig

    cfg = KDPConfig.from_pretrained(str(shipped_checkpoint))
    assert cfg.start_gate and not cfg.start_gate_veto and cfg.start_gate_start == 0.25
    assert (cfg.start_gate_threshold, cfg.start_gate_frames) == (0.5, 3)
    record = json.loads((shipped_checkpoint / "kdp_gate.json").read_text())
    assert (record["policy"], record["dataset_root"]) == ("checkpoints/kdp_small_bw2", "outputs/kdp_driving_smooth")
    assert (record["steps"], record["seed"]) == (1000, 0)
    previous = shipped_checkpoint.parent / "kdp_small_bw2"
    before, after = load_file(str(previous / "model.safetensors")), load_file(str(shipped_checkpoint / "model.safetensors"))
    assert set(after) - set(before) and all(k.startswith("model.gate.") for k in set(after) - set(before))
    assert all((before[k] == after[k]).all() for k in before), "the policy's weights are the previous checkpoint's"
    assert (previous / "kdp_train.json").read_text() == (shipped_checkpoint / "kdp_train.json").read_text()


def test_shipped_checkpoint_drives_far_better_than_random(shipped_vs_random):
    """On a fixed seed set: a broken load (wrong normalizer, shuffled weights, a dead sampler) drives
    like the random policy, which leaves the road within seconds."""
    _, kdp, rnd = shipped_vs_random
    for sc in kdp["summary"]:
        k, r = kdp["summary"][sc], rnd["summary"][sc]
        assert r["success_rate"] == 0.0, f"a random policy finished {sc}?"
        assert k["avg_episodic_reward"] > r["avg_episodic_reward"] + 30.0, (sc, k, r)
    successes = sum(ep["success"] for ep in kdp["episodes"])
    assert successes >= 4, f"only {successes} of {len(kdp['episodes'])} held-out episodes succeeded"


def test_demo_needs_a_checkpoint(tmp_path, capsys):
    from kdp_lerobot.evaluation.demo import main

    assert main(["--policy", str(tmp_path / "missing")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
