"""The IBC baseline (implicit behaviour cloning) as the LeRobot policy type ``ibc``.

LeRobot's factory finds it, its config refuses bad values, InfoNCE learns a tiny batch, the
derivative-free optimizer returns actions in the box with per-sample seeded randomness, saving and
loading changes nothing, and ``kdp-train --policy-type ibc`` writes a checkpoint ``kdp-benchmark``
drives. Small models throughout (the defaults are in docs/baselines.md, "IBC").
"""

from __future__ import annotations

import inspect
import json
import subprocess
from pathlib import Path

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_policy, make_policy_config, make_pre_post_processors

import lerobot_policy_kdp  # noqa: F401  (registers ibc)
from clitools import cli_environment, console_script
from kdp_lerobot.baselines.ibc.configuration_ibc import IBCConfig
from kdp_lerobot.baselines.ibc.modeling_ibc import IBCPolicy
from kdp_lerobot.env.registration import MAX_STEPS_VAR
from kdp_lerobot.policy.configuration_kdp import driving_features

SAMPLE = Path(__file__).resolve().parent.parent / "datasets" / "kdp_driving_sample"
OBS_KEYS = ("observation.state", "observation.environment_state")
SMALL = {"encoder_dim": 64, "head_dim": 64, "num_counter_examples": 64, "inference_samples": 128}


def small_policy(**kwargs) -> IBCPolicy:
    torch.manual_seed(0)
    return IBCPolicy(IBCConfig(device="cpu", **{**SMALL, **kwargs}, **driving_features()))


def observations(batch: int, steps: int | None = None, seed: int = 1) -> dict[str, torch.Tensor]:
    """Normalized observations in [-1, 1]: [B, dim], or [B, steps, dim]."""
    g = torch.Generator().manual_seed(seed)
    shape = (batch,) if steps is None else (batch, steps)
    return {"observation.state": torch.rand(*shape, 24, generator=g) * 2 - 1,
            "observation.environment_state": torch.rand(*shape, 240, generator=g) * 2 - 1}


# -------------------------------------------------------------------------------------------------
def test_lerobot_factory_finds_ibc():
    policy_cls = get_policy_class("ibc")
    assert policy_cls is IBCPolicy and policy_cls.name == "ibc" and policy_cls.config_class is IBCConfig
    cfg = make_policy_config("ibc", device="cpu", **SMALL)
    assert type(cfg) is IBCConfig and PreTrainedConfig.get_choice_class("ibc") is IBCConfig
    annotation = inspect.signature(policy_cls.__init__).parameters["config"].annotation
    assert inspect.isclass(annotation) and issubclass(type(cfg), annotation)
    meta = LeRobotDatasetMetadata("local/kdp_driving_sample", root=SAMPLE)
    policy = make_policy(cfg, ds_meta=meta)
    assert isinstance(policy, IBCPolicy)
    assert {k: ft.shape for k, ft in policy.config.input_features.items()} == {
        "observation.state": (24,), "observation.environment_state": (240,)}
    assert cfg.observation_delta_indices == [-1, 0] and cfg.action_delta_indices == [0]
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    out = pre({"observation.state": torch.zeros(24), "observation.environment_state": torch.ones(240)})
    assert out["observation.environment_state"].shape == (1, 240)


@pytest.mark.parametrize("kwargs, match", [
    ({"n_obs_steps": 0}, "n_obs_steps"),
    ({"horizon": 2, "n_action_steps": 3}, "n_action_steps"),
    ({"num_counter_examples": 0}, "num_counter_examples"),
    ({"inference_samples": 0}, "inference_samples"),
    ({"head_dim": 0}, "head_dim"),
    ({"activation": "tanh"}, "activation"),
    ({"dropout": 1.0}, "dropout"),
    ({"temperature": 0.0}, "temperature"),
    ({"action_bound": -1.0}, "action_bound"),
    ({"inference_iterations": -1}, "inference_iterations"),
    ({"inference_noise_init": -0.1}, "inference_noise_init"),
    ({"inference_noise_shrink": 1.5}, "inference_noise_shrink"),
])
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        IBCConfig(**kwargs)


def test_features_validation():
    from lerobot.configs.types import FeatureType, PolicyFeature

    features = driving_features()
    with pytest.raises(ValueError, match="action"):
        IBCPolicy(IBCConfig(input_features=features["input_features"], output_features={}))
    images = {**features["input_features"], "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 8, 8))}
    with pytest.raises(ValueError, match="image"):
        IBCPolicy(IBCConfig(input_features=images, output_features=features["output_features"]))


def test_infonce_loss_is_finite_and_decreases_on_a_tiny_batch():
    policy = small_policy()
    target = torch.rand(8, 1, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    batch = {**observations(8, steps=2), "action": target}
    opt = torch.optim.Adam(policy.get_optim_params(), lr=2e-3)
    losses, ranks = [], []
    policy.train()
    for _ in range(80):
        loss, info = policy.forward(batch)
        assert torch.isfinite(loss) and loss.ndim == 0
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        ranks.append(info["expert_rank0"])
    assert losses[0] == pytest.approx(torch.log(torch.tensor(65.0)).item(), rel=0.05)  # uniform over 1 + 64
    assert sum(losses[-10:]) / 10 < 0.5 * losses[0]
    assert sum(ranks[-10:]) / 10 > sum(ranks[:10]) / 10
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (8,)
    # After overfitting, the optimizer finds actions near the expert's.
    policy.eval()
    policy.reset()
    with torch.no_grad():
        act = policy.predict_action_chunk({k: batch[k] for k in OBS_KEYS}, generator=torch.Generator().manual_seed(0))
    err = (act[:, 0] - batch["action"][:, 0]).abs().max(dim=1).values
    assert (err < 0.25).float().mean() >= 0.75, err


def test_select_action_shape_bounds_and_chunk_queue():
    policy = small_policy(horizon=3, n_action_steps=3, action_bound=0.5).eval()
    obs = observations(4)
    gens = [torch.Generator().manual_seed(s) for s in range(4)]
    calls = []
    original = policy.model.optimize
    policy.model.optimize = lambda *a, **k: calls.append(1) or original(*a, **k)
    actions = [policy.select_action(obs, generator=gens) for _ in range(4)]
    assert len(calls) == 2  # one optimization per 3 actions
    for a in actions:
        assert a.shape == (4, 2) and torch.isfinite(a).all() and (a.abs() <= 0.5).all()
    with pytest.raises(ValueError, match="one per sample"):
        policy.reset()
        policy.select_action(obs, generator=gens[:3])


def test_per_sample_generators_make_actions_batch_independent():
    """kdp-benchmark gives each episode its own generator: a sample's action depends on its seed only."""
    policy = small_policy().eval()
    obs = observations(3)
    both = policy.predict_action_chunk(obs, generator=[torch.Generator().manual_seed(s) for s in (7, 8, 9)])
    alone = policy.predict_action_chunk({k: v[1:2] for k, v in obs.items()},
                                        generator=[torch.Generator().manual_seed(8)])
    torch.testing.assert_close(alone[0], both[1], rtol=0, atol=0)
    again = policy.predict_action_chunk(obs, generator=[torch.Generator().manual_seed(s) for s in (7, 8, 9)])
    torch.testing.assert_close(again, both, rtol=0, atol=0)


def test_save_and_load_round_trip(tmp_path):
    policy = small_policy()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    policy.eval().save_pretrained(tmp_path)
    loaded = IBCPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config == policy.config
    torch.testing.assert_close(list(loaded.parameters()), list(policy.parameters()), rtol=0, atol=0)
    obs = observations(2)

    def act(p: IBCPolicy) -> torch.Tensor:
        p.reset()
        return p.select_action(obs, generator=torch.Generator().manual_seed(3))

    torch.testing.assert_close(act(loaded), act(policy), rtol=0, atol=0)


def test_kdp_train_and_kdp_benchmark(tmp_path):
    from kdp_lerobot.evaluation.benchmark import PolicyActor
    from kdp_lerobot.training.inmemory import main as train_main

    out = tmp_path / "run"
    overrides = [f"{k}={v}" for k, v in SMALL.items()]
    assert train_main(["--dataset-root", str(SAMPLE), "--policy-type", "ibc", "--policy", *overrides, "--steps", "3",
                       "--batch-size", "8", "--log-freq", "1", "--output-dir", str(out), "--no-progress"]) == 0
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert len(log) == 3 and all("infonce_loss" in e for e in log)
    actor = PolicyActor(str(ckpt))
    assert actor.name == "ibc" and actor.per_episode_noise  # the benchmark seeds it per episode

    bench = tmp_path / "bench"
    proc = subprocess.run(
        [str(console_script("kdp-benchmark")), "--policy", str(ckpt), "--label", "IBC", "--episodes", "1",
         "--scenarios", "InRamp,Roundabout", "--batch-envs", "2", "--threads", "1", "--no-progress",
         "--out", str(bench)],
        env=cli_environment(**{MAX_STEPS_VAR: "10"}), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:]
    result = json.loads((bench / "results.json").read_text())
    assert result["label"] == "IBC" and result["policy"] == "ibc"
    assert len(result["episodes"]) == 2 and all(1 <= ep["steps"] <= 10 for ep in result["episodes"])
