"""Tests of the `kdp` policy: config, MoE paths, losses, sampler, inference backends, processors, I/O.

Everything runs on synthetic data and small models (whole file well under 2 minutes on 2 cores).
"""

from __future__ import annotations

import math

import pytest
import torch

# Imported once per module: lerobot and diffusers take several seconds to import.
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.processor import PolicyProcessorPipeline

from kdp_lerobot.policy import PRESETS, KDPConfig
from kdp_lerobot.policy.denoiser import KDPDenoiser
from kdp_lerobot.policy.backends import ModuleBackend
from kdp_lerobot.policy.modeling_kdp import KDPPolicy, make_noise_scheduler, parameter_counts, routing_terms
from kdp_lerobot.policy.moe import RouterOutput, SparseMoE, balance_loss, mutual_information
from kdp_lerobot.policy.configuration_kdp import driving_features
from kdp_lerobot.policy.processor_kdp import make_kdp_pre_post_processors
from kdp_lerobot.policy.sampling import sample_loop, schedule_coefficients, scheduler_step

STATE_DIM, ENV_DIM, ACTION_DIM = 24, 240, 2
ACTION_MIN = torch.tensor([-0.5, -1.0])
ACTION_MAX = torch.tensor([0.5, 1.0])


def features() -> dict:
    return driving_features()


def make_config(**kwargs) -> KDPConfig:
    return KDPConfig(device="cpu", **features(), **kwargs)


def dataset_stats() -> dict:
    return {
        "observation.state": {
            "min": -torch.ones(STATE_DIM) * 2,
            "max": torch.ones(STATE_DIM) * 2,
            "mean": torch.zeros(STATE_DIM),
            "std": torch.ones(STATE_DIM),
        },
        "observation.environment_state": {
            "min": torch.zeros(ENV_DIM),
            "max": torch.ones(ENV_DIM),
            "mean": torch.full((ENV_DIM,), 0.7),
            "std": torch.full((ENV_DIM,), 0.2),
        },
        "action": {
            "min": ACTION_MIN,
            "max": ACTION_MAX,
            "mean": torch.zeros(ACTION_DIM),
            "std": torch.full((ACTION_DIM,), 0.3),
        },
    }


def training_batch(cfg: KDPConfig, b: int = 6, seed: int = 0, with_task: bool = True) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.state": torch.randn(b, cfg.n_obs_steps, STATE_DIM, generator=g),
        "observation.environment_state": torch.rand(b, cfg.n_obs_steps, ENV_DIM, generator=g) * 2 - 1,
        "action": torch.rand(b, cfg.horizon, ACTION_DIM, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(b, cfg.horizon, dtype=torch.bool),
    }
    if with_task:
        batch["task_index"] = torch.arange(b) % 3
    return batch


def raw_observation(b: int | None = None, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    lead = () if b is None else (b,)
    return {
        "observation.state": torch.randn(*lead, STATE_DIM, generator=g),
        "observation.environment_state": torch.rand(*lead, ENV_DIM, generator=g),
    }


@pytest.fixture(scope="module")
def small_policy() -> KDPPolicy:
    torch.manual_seed(0)
    return KDPPolicy(make_config(num_inference_steps=10, noise_scheduler_type="DDIM")).eval()


# -------------------------------------------------------------------------------------------------
# Config.
# -------------------------------------------------------------------------------------------------
def test_config_defaults_and_presets():
    cfg = make_config()
    assert (cfg.n_emb, cfg.n_head, cfg.n_layer) == PRESETS["small"] == (128, 2, 4)
    # Routed experts of n_emb beside a shared one of 2 * n_emb: Baseline-T's 4 * n_emb units per token.
    assert (cfg.expert_hidden_dim, cfg.shared_expert_hidden_dim) == (128, 256)
    assert cfg.top_k * cfg.expert_hidden_dim + cfg.shared_expert_hidden_dim == 4 * cfg.n_emb
    assert (cfg.horizon, cfg.n_action_steps, cfg.n_obs_steps) == (8, 1, 2)
    assert cfg.observation_delta_indices == [-1, 0]
    assert cfg.action_delta_indices == list(range(-1, 7))
    assert cfg.reward_delta_indices is None
    assert {"STATE", "ENV", "ACTION"} <= set(cfg.normalization_mapping)
    assert cfg.get_optimizer_preset().betas == (0.95, 0.999)
    assert cfg.get_scheduler_preset().name == "cosine"
    for name, sizes in PRESETS.items():
        c = make_config(preset=name)
        assert (c.n_emb, c.n_head, c.n_layer) == sizes
    custom = make_config(preset="custom", n_emb=64, n_head=4, n_layer=2)
    assert (custom.n_emb, custom.n_head, custom.n_layer) == (64, 4, 2)
    assert make_config(preset="small", n_emb=128).n_emb == 128  # agreeing value is fine
    assert cfg.task_names is None  # routing designs: test_routing_designs.py


def test_defaults_train_the_shipped_design():
    """``--policy.type=kdp`` with no other flag is the shipped checkpoint's design: scene routing,
    the ring LiDAR encoder, MI 0.1, balance 0.01, lr 3e-4 (docs/results.md measures it)."""
    import json
    from pathlib import Path

    shipped = json.loads((Path(__file__).parents[1] / "checkpoints/kdp_small/config.json").read_text())
    cfg = make_config()
    for name in ("router_input", "lidar_encoder", "gamma_mi", "lambda_balance", "optimizer_lr", "preset",
                 "n_experts", "top_k", "expert_hidden_dim", "shared_expert_hidden_dim", "horizon", "n_obs_steps",
                 "obs_stride", "n_action_steps"):
        assert getattr(cfg, name) == shipped[name], name
    # Temporal ensembling is an inference setting: LeRobot's default (None, as ACT's) for training,
    # set in the shipped checkpoint's config.json.
    assert cfg.temporal_ensemble_coeff is None and shipped["temporal_ensemble_coeff"] == 0.01
    # The paper's MoE (no shared expert) keeps its 2 * n_emb experts; the dense twin has no shared expert.
    assert (make_config(shared_expert_hidden_dim=0).expert_hidden_dim, make_config(use_moe=False).shared_expert_hidden_dim) == (256, 0)
    # The defaults resolve by what the policy has: no router without experts, no ring without a LiDAR
    # of 4k rays; the resolved value is what config.json keeps.
    assert make_config(use_moe=False).router_input == "token"
    state_only = KDPConfig(device="cpu", input_features={"observation.state": features()["input_features"]["observation.state"]},
                           output_features=features()["output_features"])
    assert state_only.lidar_encoder == "linear"
    odd = {**features()["input_features"], "observation.environment_state": PolicyFeature(FeatureType.ENV, (30,))}
    assert KDPConfig(device="cpu", input_features=odd, output_features=features()["output_features"]).lidar_encoder == "linear"
    late = KDPConfig(device="cpu")  # lerobot-train sets the features after the config is parsed
    assert late.lidar_encoder is None
    late.input_features, late.output_features = features()["input_features"], features()["output_features"]
    late.validate_features()
    assert late.lidar_encoder == "ring"
    with pytest.raises(ValueError, match="lidar_encoder is unresolved"):
        KDPDenoiser(KDPConfig(device="cpu"), 264, 2)


@pytest.mark.parametrize("missing", [("router_input", "lidar_encoder"), ("lidar_encoder",), ("shared_expert_hidden_dim",),
                                     ("router_input", "lidar_encoder", "shared_expert_hidden_dim")])
def test_config_saved_before_a_field_loads_as_it_was(tmp_path, missing):
    """A config.json written before ``router_input`` / ``lidar_encoder`` / ``shared_expert_hidden_dim``
    existed trained token routing, the linear LiDAR map and no shared expert; loading it must not give
    it today's defaults (scene routing has the same tensor shapes, so LeRobot's non-strict load would
    take the weights silently)."""
    import json

    from lerobot.configs.policies import PreTrainedConfig

    policy = KDPPolicy(make_config(router_input="token", lidar_encoder="linear", shared_expert_hidden_dim=0))
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    for name in missing:
        del saved[name]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    for config in (KDPConfig.from_pretrained(tmp_path), None):
        loaded = KDPPolicy.from_pretrained(tmp_path, config=config)
        assert (loaded.config.router_input, loaded.config.lidar_encoder) == ("token", "linear")
        assert (loaded.config.shared_expert_hidden_dim, loaded.config.expert_hidden_dim) == (0, 256)
    # lerobot-eval parses with the base class (today's defaults) and hands the config to the
    # policy, which upgrades it in place before building the model.
    parsed = PreTrainedConfig.from_pretrained(tmp_path)
    loaded = KDPPolicy.from_pretrained(tmp_path, config=parsed)
    assert loaded.config is parsed and (parsed.router_input, parsed.lidar_encoder) == ("token", "linear")
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    # A field the file holds is never touched, whatever its value.
    full = tmp_path / "full"
    KDPPolicy(make_config()).save_pretrained(full)
    full_config = KDPPolicy.from_pretrained(full).config
    assert (full_config.router_input, full_config.shared_expert_hidden_dim) == ("scene", 256)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"preset": "huge"}, r"preset must be one of \['small', 'medium', 'large', 'giant', 'custom'\]"),
        ({"n_emb": 256}, r"n_emb=256 conflicts with preset 'small' \(n_emb=128\)"),
        ({"preset": "custom", "n_emb": 64}, r"preset='custom' needs n_emb, n_head and n_layer; missing: n_head, n_layer"),
        ({"preset": "custom", "n_emb": 100, "n_head": 3, "n_layer": 2}, r"n_emb \(100\) must be divisible by n_head \(3\)"),
        ({"top_k": 9}, r"top_k \(9\) must be between 1 and n_experts \(8\)"),
        ({"top_k": 0}, r"top_k \(0\) must be between 1 and n_experts \(8\)"),
        ({"horizon": 4, "n_action_steps": 5}, r"horizon \(4\) must be >= n_action_steps \(5\)"),
        ({"horizon": 8, "n_action_steps": 8}, r"n_action_steps \(8\) must be <= horizon - n_obs_steps \+ 1 \(7\)"),
        ({"n_obs_steps": 0}, r"n_obs_steps must be >= 1"),
        ({"obs_stride": 0}, r"obs_stride must be an integer >= 1. Got 0"),
        ({"lidar_encoder": "cnn"}, r"lidar_encoder must be one of \['linear', 'ring'\]"),
        ({"lidar_encoder": "ring", "ring_channels": (16,)}, r"ring_channels must be two positive integers"),
        ({"lidar_encoder": "linear", "lidar_motion": True}, r"lidar_motion=True needs lidar_encoder='ring'"),
        ({"lidar_motion": True, "n_obs_steps": 1}, r"lidar_motion=True needs n_obs_steps >= 2"),
        ({"lidar_motion": 1}, r"lidar_motion must be True or False. Got 1"),
        ({"obs_stride": 2.5}, r"obs_stride must be an integer >= 1. Got 2.5"),
        ({"noise_scheduler_type": "EULER"}, r"noise_scheduler_type must be one of \['DDPM', 'DDIM'\]"),
        ({"prediction_type": "v_prediction"}, r"prediction_type must be one of \['epsilon', 'sample'\]"),
        ({"num_inference_steps": 101}, r"num_inference_steps must be None or between 1 and num_train_timesteps \(100\)"),
        ({"p_drop_attn": 1.0}, r"p_drop_attn must be in \[0, 1\)"),
        ({"lambda_balance": -1.0}, r"lambda_balance must be >= 0"),
        ({"ffn_activation": "tanh"}, r"ffn_activation must be one of \['silu', 'gelu', 'relu'\]"),
        ({"n_experts": 0}, r"n_experts must be >= 1"),
        ({"router_input": "lidar"}, r"router_input must be one of \['token', 'scene', 'token\+scene', 'task'\]"),
        ({"router_input": "token+scene", "use_moe": False}, r"router_input='token\+scene' needs use_moe=True"),
        ({"masked_state_indices": [8, 8]}, r"masked_state_indices must be distinct integers >= 0"),
        ({"masked_state_indices": [-1]}, r"masked_state_indices must be distinct integers >= 0"),
        ({"temporal_ensemble_coeff": 0.01, "n_action_steps": 2},
         r"temporal_ensemble_coeff=0.01 averages plans made at every step; it needs n_action_steps=1. Got 2"),
        ({"temporal_ensemble_brake_dim": 1},
         r"temporal_ensemble_brake_dim=1 acts on the ensemble of temporal ensembling; set temporal_ensemble_coeff too"),
        ({"temporal_ensemble_coeff": 0.01, "temporal_ensemble_brake_dim": -1},
         r"temporal_ensemble_brake_dim must be >= 0. Got -1"),
    ],
)
def test_config_validation_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_config(**kwargs)


def test_validate_features_errors():
    no_action = KDPConfig(device="cpu", input_features=features()["input_features"], output_features={})
    with pytest.raises(ValueError, match="KDP needs an 'action' output feature"):
        no_action.validate_features()
    no_obs = KDPConfig(device="cpu", input_features={}, output_features=features()["output_features"])
    with pytest.raises(ValueError, match="at least one of 'observation.state' and 'observation.environment_state'"):
        no_obs.validate_features()
    with_image = make_config()
    with_image.input_features["observation.image"] = PolicyFeature(FeatureType.VISUAL, (3, 8, 8))
    with pytest.raises(ValueError, match="KDP does not support image inputs"):
        with_image.validate_features()
    # Either observation alone is enough; dims are read from the features.
    only_env = KDPConfig(
        device="cpu",
        input_features={"observation.environment_state": PolicyFeature(FeatureType.ENV, (10,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (3,))},
    )
    only_env.validate_features()
    assert only_env.observation_dim == 10


def test_masked_state_indices_hide_those_features_in_training_and_inference():
    with pytest.raises(ValueError, match=r"masked_state_indices \[24\] are outside observation.state \(24 values\)"):
        make_config(masked_state_indices=[8, 24]).validate_features()
    torch.manual_seed(0)
    masked = KDPPolicy(make_config(num_inference_steps=4, noise_scheduler_type="DDIM", masked_state_indices=[8, 10, 12]))
    torch.manual_seed(0)
    plain = KDPPolicy(make_config(num_inference_steps=4, noise_scheduler_type="DDIM"))
    batch = training_batch(masked.config)
    other = {k: v.clone() for k, v in batch.items()}
    other["observation.state"][..., [8, 10, 12]] += 5.0  # only the masked features change
    for policy, same in ((masked, True), (plain, False)):
        losses = []
        for b in (batch, other):
            torch.manual_seed(1)
            losses.append(policy.forward(b)[0].item())
        assert (losses[0] == losses[1]) is same, (policy.config.masked_state_indices, losses)
        policy.eval()
        actions = []
        for b in (batch, other):
            obs = {k: b[k] for k in ("observation.state", "observation.environment_state")}
            actions.append(policy.model.generate_actions(obs, generator=torch.Generator().manual_seed(2)))
        assert torch.equal(actions[0], actions[1]) is same
        policy.train()


def test_obs_stride_inference_sees_the_frames_training_sees():
    """With obs_stride s the select_action queue gives the denoiser the frames t - s*(n-1), ..., t, the
    same window (clamped at the episode's first frame) that training draws through
    observation_delta_indices."""
    from kdp_lerobot.training.inmemory import WindowSampler

    cfg = make_config(n_obs_steps=3, obs_stride=2, num_inference_steps=2, noise_scheduler_type="DDIM")
    assert cfg.observation_delta_indices == [-4, -2, 0] and cfg.observation_window == 5
    assert cfg.action_delta_indices == list(range(-2, 6))  # the action sequence does not stride
    policy = KDPPolicy(cfg).eval()
    seen = []
    generate = policy.model.generate_actions
    policy.model.generate_actions = lambda batch, **kw: (seen.append(batch["observation.state"][0, :, 0].clone()),
                                                         generate(batch, **kw))[1]
    frames = 7
    states = torch.arange(frames, dtype=torch.float32)[:, None].expand(frames, STATE_DIM).contiguous()
    lidar = torch.zeros(frames, ENV_DIM)
    policy.reset()
    for t in range(frames):
        policy.select_action({"observation.state": states[t:t + 1], "observation.environment_state": lidar[t:t + 1]})
    columns = {"observation.state": states, "observation.environment_state": lidar,
               "action": torch.zeros(frames, ACTION_DIM), "episode_index": torch.zeros(frames, dtype=torch.long)}
    sampler = WindowSampler(columns, columns["episode_index"].numpy(), cfg.observation_delta_indices,
                            cfg.action_delta_indices)
    windows, _ = sampler._window(torch.arange(frames), sampler.obs_deltas)
    expected = states[windows][:, :, 0]
    assert torch.equal(torch.stack(seen), expected)
    assert expected[6].tolist() == [2.0, 4.0, 6.0] and expected[1].tolist() == [0.0, 0.0, 1.0]


def test_ring_encoder_follows_the_lidar_around_the_car():
    """Turning the scene by 4 rays (the two convolutions' total stride) turns the ring encoder's
    feature map by one position, seam included: the features of an object do not depend on its
    bearing, and a car behind the ego (rays 238, 239, 0, 1) is one object, not two halves."""
    from kdp_lerobot.policy.denoiser import RingEncoder

    torch.manual_seed(0)
    enc = RingEncoder(ENV_DIM, 32, (4, 8))
    rays = torch.rand(3, ENV_DIM)
    with torch.no_grad():
        plain = enc.convs(rays[:, None])
        turned = enc.convs(torch.roll(rays, 4, dims=-1)[:, None])
        torch.testing.assert_close(turned, torch.roll(plain, 1, dims=-1))
        assert enc(rays[None]).shape == (1, 3, 32)
    with pytest.raises(ValueError, match="lidar_encoder='ring' needs an 'observation.environment_state'"):
        KDPConfig(device="cpu", lidar_encoder="ring",
                  input_features={"observation.state": PolicyFeature(FeatureType.STATE, (4,))},
                  output_features=features()["output_features"]).validate_features()
    odd = features()
    odd["input_features"]["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (242,))
    with pytest.raises(ValueError, match="ray count divisible by 4"):
        KDPConfig(device="cpu", lidar_encoder="ring", **odd).validate_features()


def test_lidar_motion_lets_the_current_token_see_the_previous_scan():
    """Without ``lidar_motion`` a step's memory token reads its own scan only; with it the current
    token changes with the previous scan (the ray-wise difference), the oldest does not, and a
    scene that stands still gives the same tokens as two copies of one scan (the edge padding of an
    episode's first frame)."""
    torch.manual_seed(0)
    obs = torch.rand(2, 2, STATE_DIM + ENV_DIM)
    moved = obs.clone()
    moved[:, 0, -ENV_DIM:] += 0.1  # the previous scan only
    for motion in (False, True):
        net = KDPPolicy(make_config(lidar_encoder="ring", lidar_motion=motion)).model.denoiser.eval()
        assert net.lidar_emb.convs[0].in_channels == (2 if motion else 1)
        with torch.no_grad():
            a, b = net.encode_obs(obs), net.encode_obs(moved)
            still = obs.clone()
            still[:, 0] = still[:, 1]
            assert net.encode_obs(still).shape == (2, 2, net.config.n_emb)
        assert not torch.equal(a[:, 0], b[:, 0])
        assert torch.equal(a[:, 1], b[:, 1]) is (not motion)
    with torch.no_grad():
        # With motion, a standing scene's current token equals that of the plain scan beside a zero change.
        tok = net.encode_obs(still)
        rays = still[:, 1, -ENV_DIM:]
        direct = net.lidar_emb(torch.stack([rays, torch.zeros_like(rays)], dim=-2)) + net.obs_emb(still[:, 1, :-ENV_DIM])
        torch.testing.assert_close(tok[:, 1], net.cond_encoder(direct + net.cond_pos_emb[:, 2]))


def test_doppler_lidar_is_a_second_ring_at_the_same_bearings():
    """With the Doppler LiDAR (480 values: ranges, then radial speeds) the ring encoder reads the two
    halves as two channels of one ring of 240 rays (three with ``lidar_motion``, whose change is of
    the ranges only); the linear encoder sees the 480 values as one vector."""
    from kdp_lerobot.policy.configuration_kdp import driving_features

    torch.manual_seed(0)
    cfg = KDPConfig(device="cpu", lidar_encoder="ring", **driving_features(lidar_doppler=True))
    assert cfg.lidar_rings == 2 and make_config().lidar_rings == 1
    net = KDPPolicy(cfg).model.denoiser.eval()
    assert (net.n_rays, net.n_rings, net.lidar_emb.convs[0].in_channels) == (ENV_DIM, 2, 2)
    obs = torch.rand(3, 2, STATE_DIM + 2 * ENV_DIM)
    with torch.no_grad():
        tok = net.encode_obs(obs)
        rings = torch.stack([obs[..., STATE_DIM:STATE_DIM + ENV_DIM], obs[..., STATE_DIM + ENV_DIM:]], dim=-2)
        direct = net.lidar_emb(rings) + net.obs_emb(obs[..., :STATE_DIM])
        torch.testing.assert_close(tok, net.cond_encoder(direct + net.cond_pos_emb[:, 1:]))
        speeds = obs.clone()
        speeds[..., STATE_DIM + ENV_DIM:] = 0.0  # the radial speeds reach the tokens
        assert not torch.allclose(net.encode_obs(speeds), tok)
    motion = KDPPolicy(KDPConfig(device="cpu", lidar_encoder="ring", lidar_motion=True,
                                 **driving_features(lidar_doppler=True))).model.denoiser
    assert motion.lidar_emb.convs[0].in_channels == 3
    assert motion.encode_obs(obs).shape == (3, 2, cfg.n_emb)
    linear = KDPPolicy(KDPConfig(device="cpu", lidar_encoder="linear", **driving_features(lidar_doppler=True)))
    assert linear.model.denoiser.obs_emb.in_features == STATE_DIM + 2 * ENV_DIM


@pytest.mark.parametrize("lidar_encoder", ["linear", "ring"])
def test_each_lidar_encoder_overfits_a_tiny_batch(lidar_encoder):
    """Both encoders train (the ring's convolution weights get gradients and decay like matrices)."""
    torch.manual_seed(0)
    policy = KDPPolicy(make_config(lidar_encoder=lidar_encoder, p_drop_attn=0.0, use_moe=False))
    batch = training_batch(policy.config, b=8)
    groups = policy.get_optim_params()
    if lidar_encoder == "ring":
        conv_weights = {id(m.weight) for m in policy.modules() if isinstance(m, torch.nn.Conv1d)}
        assert len(conv_weights) == 2 and conv_weights <= {id(p) for p in groups[0]["params"]}
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    losses = []
    for step in range(60):
        torch.manual_seed(step % 4)  # a few fixed noise draws, so the loss can fall
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5, losses[::10]


# -------------------------------------------------------------------------------------------------
# Shapes and parameter counts.
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset", ["small", "medium", "large"])
def test_preset_shapes(preset):
    torch.manual_seed(0)
    cfg = make_config(preset=preset, num_inference_steps=2)
    policy = KDPPolicy(cfg)
    batch = training_batch(cfg, b=2)
    loss, metrics = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert metrics["denoise_loss"] > 0
    policy.eval()
    actions = policy.predict_action_chunk({k: batch[k] for k in ("observation.state", "observation.environment_state")})
    assert actions.shape == (2, cfg.n_action_steps, ACTION_DIM)


def test_shared_expert_config_and_counts():
    """A shared expert (every token runs it) counts as activated; validation names the problem."""
    plain = parameter_counts(make_config(shared_expert_hidden_dim=0))  # the paper's MoE
    shared = parameter_counts(make_config(expert_hidden_dim=128, shared_expert_hidden_dim=256))
    assert parameter_counts(make_config()) == shared  # the default since 2026-12-18
    d, layers = 128, 4
    ffn = 2 * d * 256 + 256 + d  # the shared expert: as wide as one routed expert of the default size
    narrow_expert = 2 * d * 128 + 128 + d
    assert shared["total"] - shared["activated"] == layers * 6 * narrow_expert  # 6 unused routed experts
    # Shared + 2 narrow experts activate Baseline-T's dense block, plus the router and two more output biases.
    dense = parameter_counts(make_config(use_moe=False))
    assert shared["activated"] - dense["total"] == layers * (d * 8 + 2 * d)
    assert plain["total"] - shared["total"] == layers * (8 * (2 * d * 256 + 256 + d) - 8 * narrow_expert - ffn)
    for value, message in [(-1, "shared_expert_hidden_dim must be an integer >= 0"),
                           (True, "shared_expert_hidden_dim must be an integer >= 0")]:
        with pytest.raises(ValueError, match=message):
            make_config(shared_expert_hidden_dim=value)
    with pytest.raises(ValueError, match="shared_expert_hidden_dim > 0 needs use_moe=True"):
        make_config(use_moe=False, shared_expert_hidden_dim=64)


def test_parameter_counts():
    # The paper's counts: diffusion_policy's linear observation map (the ring encoder adds ~0.2 M).
    counts = {p: parameter_counts(make_config(preset=p, lidar_encoder="linear", shared_expert_hidden_dim=0)) for p in PRESETS}
    dense = {p: parameter_counts(make_config(preset=p, use_moe=False, lidar_encoder="linear")) for p in PRESETS}
    for p, c in counts.items():
        cfg = make_config(preset=p, lidar_encoder="linear", shared_expert_hidden_dim=0)
        expert = 2 * cfg.n_emb * cfg.expert_hidden_dim + cfg.expert_hidden_dim + cfg.n_emb
        assert c["total"] - c["activated"] == cfg.n_layer * (cfg.n_experts - cfg.top_k) * expert
        # Dense twin (FFN width top_k * expert hidden) activates as many parameters, except the router
        # and the k - 1 extra output biases of the k active experts.
        per_layer = cfg.n_emb * cfg.n_experts + (cfg.top_k - 1) * cfg.n_emb
        assert c["activated"] - dense[p]["total"] == cfg.n_layer * per_layer
        assert dense[p]["total"] == dense[p]["activated"]
    # Giant's dense twin is the paper's Baseline-T (52.69 M).
    assert dense["giant"]["total"] / 1e6 == pytest.approx(52.69, abs=0.05)
    assert counts["small"]["total"] < counts["medium"]["total"] < counts["large"]["total"] < counts["giant"]["total"]


# -------------------------------------------------------------------------------------------------
# MoE.
# -------------------------------------------------------------------------------------------------
def _moe(seed: int = 0, d: int = 32, n: int = 8, k: int = 2) -> SparseMoE:
    torch.manual_seed(seed)
    moe = SparseMoE(d, 2 * d, n, k)
    with torch.no_grad():  # larger weights than the 0.02 init so that errors would show
        for p in moe.parameters():
            p.normal_(0, 0.3)
    return moe


def test_moe_training_path_matches_reference():
    moe = _moe()
    x = torch.randn(3, 8, 32, requires_grad=True)
    y, routing = moe(x)
    ref = moe.forward_reference(x)
    torch.testing.assert_close(y, ref, atol=1e-5, rtol=1e-5)
    assert routing.probs.shape == (3, 8, 8) and routing.topk_idx.shape == (3, 8, 2)
    torch.testing.assert_close(routing.topk_weight.sum(-1), torch.ones(3, 8))
    # Same gradients as the reference loop, for inputs and every parameter (router included).
    g = torch.randn_like(y)
    grads = torch.autograd.grad((y * g).sum(), [x, *moe.parameters()])
    ref_grads = torch.autograd.grad((ref * g).sum(), [x, *moe.parameters()])
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_sparse_training_moe_is_cheaper_than_all_experts():
    """Top-2 of 8 runs each expert on its own tokens only: far fewer FLOPs than all 8 (timing is the
    benchmark's job; here the work is counted via the rows each expert processes)."""
    moe = _moe(d=16)
    x = torch.randn(64 * 8, 16)
    rows = []
    original = torch.Tensor.index_select

    def counting(self, dim, index):
        rows.append(index.numel())
        return original(self, dim, index)

    torch.Tensor.index_select = counting
    try:
        moe(x)
    finally:
        torch.Tensor.index_select = original
    assert sum(rows) == x.shape[0] * moe.top_k  # each token processed by exactly k experts


def test_router_gradients_from_balance_and_mi():
    torch.manual_seed(0)
    cfg = make_config(p_drop_attn=0.0)
    net = KDPDenoiser(cfg, cfg.observation_dim, ACTION_DIM)
    batch = training_batch(cfg, b=6)
    obs = torch.cat([batch["observation.state"], batch["observation.environment_state"]], -1)
    _, routing = net(batch["action"], torch.randint(0, 100, (6,)), obs)
    assert len(routing) == cfg.n_layer
    routers = [layer.ffn.router.weight for layer in net.layers]
    for term in ("balance_loss", "mi"):
        terms = routing_terms(routing, batch["task_index"])
        grads = torch.autograd.grad(terms[term], routers, retain_graph=True)
        for g in grads:
            assert torch.isfinite(g).all() and g.abs().sum() > 0, term


def test_mutual_information_values():
    n = 4
    # Category j always routes to expert j: I = log(J) = H(K).
    probs = torch.eye(n)[torch.tensor([0, 1, 2, 0, 1, 2])].unsqueeze(1).repeat(1, 8, 1)
    routing = RouterOutput(probs=probs, topk_idx=probs.argmax(-1, keepdim=True), topk_weight=torch.ones(6, 8, 1))
    k = torch.tensor([0, 1, 2, 0, 1, 2])
    assert float(mutual_information(routing, k)) == pytest.approx(math.log(3), abs=1e-6)
    # Routing independent of the category: I = 0.
    flat = RouterOutput(probs=torch.full((6, 8, n), 1 / n), topk_idx=torch.zeros(6, 8, 1, dtype=torch.long),
                        topk_weight=torch.ones(6, 8, 1))
    assert float(mutual_information(flat, k)) == pytest.approx(0.0, abs=1e-6)
    # Unequal counts (3 samples of category 0, 1 of category 1), 2 experts, 2 tokens per sample.
    # Tokens are averaged per sample, then samples per category (each sample weighs the same):
    #   P(e|0) = mean[(.9, .1), (.6, .4), (.6, .4)] = (.7, .3);  P(e|1) = (.2, .8).
    # mutual_information takes P(k) uniform over the categories present (1/2 each, not 3/4 and 1/4):
    #   P(e) = (P(e|0) + P(e|1)) / 2 = (.45, .55);  p(k, e) = P(e|k) / 2, so
    #   I = sum_{k,e} p(k,e) log(p(k,e) / (p(k) p(e))) = 1/2 sum_k sum_e P(e|k) log(P(e|k) / P(e))
    #     = 1/2 [.7 ln(.7/.45) + .3 ln(.3/.55) + .2 ln(.2/.45) + .8 ln(.8/.55)]
    #     = 1/2 [.309283 - .181841 - .162186 + .299755] = 0.132505.
    # (Count-weighted P(k) = (3/4, 1/4) would give P(e) = (.575, .425) and I = 0.098606.)
    tokens = torch.tensor([[[0.95, 0.05], [0.85, 0.15]], [[0.6, 0.4], [0.6, 0.4]],
                           [[0.7, 0.3], [0.5, 0.5]], [[0.3, 0.7], [0.1, 0.9]]])
    unequal = RouterOutput(probs=tokens, topk_idx=tokens.argmax(-1, keepdim=True), topk_weight=torch.ones(4, 2, 1))
    assert float(mutual_information(unequal, torch.tensor([0, 0, 0, 1]))) == pytest.approx(0.132505, abs=1e-6)
    # Labels are matched to samples, not sorted: the lone category-1 sample first gives the same I.
    assert float(mutual_information(RouterOutput(tokens.flip(0), unequal.topk_idx, unequal.topk_weight),
                                    torch.tensor([1, 0, 0, 0]))) == pytest.approx(0.132505, abs=1e-6)
    # Skipped without labels or with one category.
    assert float(mutual_information(routing, None)) == 0.0
    assert float(mutual_information(routing, torch.zeros(6, dtype=torch.long))) == 0.0
    # Balance loss: 1 when uniform, N * max when collapsed onto one expert.
    uniform_idx = torch.arange(6 * 8).remainder(n).view(6, 8, 1)
    uniform = RouterOutput(probs=torch.full((6, 8, n), 1 / n), topk_idx=uniform_idx, topk_weight=torch.ones(6, 8, 1))
    assert float(balance_loss(uniform)) == pytest.approx(1.0)
    collapsed = RouterOutput(probs=torch.eye(n)[torch.zeros(6, 8, dtype=torch.long)],
                             topk_idx=torch.zeros(6, 8, 1, dtype=torch.long), topk_weight=torch.ones(6, 8, 1))
    assert float(balance_loss(collapsed)) == pytest.approx(n)


def test_forward_metrics():
    torch.manual_seed(0)
    policy = KDPPolicy(make_config())
    cfg = policy.config
    loss, metrics = policy.forward(training_batch(cfg))
    for key in ("denoise_loss", "balance_loss", "mi", "selection_entropy", "expert_frac_max", "expert_frac_min"):
        assert isinstance(metrics[key], float), key
    assert sum(metrics[f"expert_frac_{i}"] for i in range(cfg.n_experts)) == pytest.approx(1.0)
    assert 0 < metrics["selection_entropy"] <= math.log(cfg.n_experts) + 1e-6
    expected = metrics["denoise_loss"] + cfg.lambda_balance * metrics["balance_loss"] - cfg.gamma_mi * metrics["mi"]
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    _, no_task = policy.forward(training_batch(cfg, with_task=False))
    assert no_task["mi"] == 0.0
    per_sample, _ = policy.forward(training_batch(cfg), reduction="none")
    assert per_sample.shape == (6,)


def test_overfit_tiny_batch():
    torch.manual_seed(0)
    cfg = make_config(p_drop_attn=0.0)
    policy = KDPPolicy(cfg)
    batch = training_batch(cfg, b=8)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    losses = []
    for _ in range(200):
        loss, metrics = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["denoise_loss"])
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.6 * first, (first, last)


def test_optim_param_groups_cover_all_parameters():
    policy = KDPPolicy(make_config())
    groups = policy.get_optim_params()
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(policy.parameters()))
    assert groups[1]["weight_decay"] == 0.0


# -------------------------------------------------------------------------------------------------
# Sampler and fast inference.
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("scheduler_type", "steps", "prediction_type"),
    [("DDPM", 100, "epsilon"), ("DDPM", 10, "epsilon"), ("DDIM", 10, "epsilon"), ("DDPM", 20, "sample"),
     ("DDIM", 10, "sample")],
)
def test_sampler_matches_diffusers(scheduler_type, steps, prediction_type):
    cfg = make_config(noise_scheduler_type=scheduler_type, num_inference_steps=steps, prediction_type=prediction_type)

    def model(sample, t):  # any deterministic function of (sample, t)
        return torch.tanh(1.7 * sample + 0.01 * t) * 1.3

    sched = make_noise_scheduler(cfg)
    coef = schedule_coefficients(make_noise_scheduler(cfg), steps)
    noise = torch.randn(3, 8, 2, generator=torch.Generator().manual_seed(3))
    # Single steps.
    sched.set_timesteps(steps)
    for i, t in enumerate(sched.timesteps):
        x = torch.randn(3, 8, 2)
        ours = scheduler_step(coef, i, model(x, int(t)), x, torch.Generator().manual_seed(i))
        theirs = sched.step(model(x, int(t)), t, x, generator=torch.Generator().manual_seed(i)).prev_sample
        torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)
    # Whole loop, same generator, same draws.
    g = torch.Generator().manual_seed(7)
    x = noise
    for t in sched.timesteps:
        x = sched.step(model(x, int(t)), t, x, generator=g).prev_sample
    ours = sample_loop(lambda s, i: model(s, coef.timesteps[i]), coef, noise, torch.Generator().manual_seed(7))
    torch.testing.assert_close(ours, x, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("use_moe", [True, False])
def test_module_backend_matches_training_path(use_moe):
    """The observation encoded once per decision, the module's layers per step: forward's function."""
    torch.manual_seed(0)
    cfg = make_config(use_moe=use_moe)
    net = KDPDenoiser(cfg, cfg.observation_dim, ACTION_DIM)
    with torch.no_grad():  # non-trivial weights everywhere (biases and LN affine included)
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    net.train()  # the decision runs in eval mode anyway (no dropout), and leaves the mode as it was
    b = 3
    obs = torch.randn(b, cfg.n_obs_steps, cfg.observation_dim)
    coef = schedule_coefficients(make_noise_scheduler(cfg), 4)
    decision = ModuleBackend(net).prepare(obs, coef, capture=use_moe)
    assert net.training
    net.eval()
    for i, t in enumerate(coef.timesteps):
        x = torch.randn(b, cfg.horizon, ACTION_DIM)
        with torch.no_grad():
            ref, routing = net(x, torch.full((b,), t), obs)
        torch.testing.assert_close(decision.denoise(x, i), ref, atol=1e-5, rtol=1e-4)
    if use_moe:  # every (token, step) pair adds its top-k weights (sum 1) and k selections
        sums = decision.routing_sums
        torch.testing.assert_close(sums[0].sum(-1), torch.full(sums.shape[1:3], 4.0))
        torch.testing.assert_close(sums[1].sum(-1), torch.full(sums.shape[1:3], 4.0 * cfg.top_k))


def test_fast_weights_follow_parameter_updates(small_policy):
    policy = KDPPolicy(make_config(num_inference_steps=5, noise_scheduler_type="DDIM")).eval()
    obs = torch.randn(2, 2, STATE_DIM + ENV_DIM)
    noise = torch.randn(2, 8, 2)
    before = policy.model.sample_actions(obs, noise=noise)
    with torch.no_grad():
        policy.model.denoiser.head.bias.add_(0.5)  # in-place, as an optimizer step does
    after = policy.model.sample_actions(obs, noise=noise)
    reference = policy.model.sample_actions_reference(obs, noise)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, reference, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize(("scheduler_type", "steps", "eta"),
                         [("DDPM", None, 0.0), ("DDIM", 10, 0.0), ("DDIM", 25, 0.0), ("DDIM", 10, 0.5),
                          ("DDIM", 10, 1.0)])
def test_fast_sampling_matches_reference_sampling(scheduler_type, steps, eta):
    torch.manual_seed(0)
    policy = KDPPolicy(make_config(noise_scheduler_type=scheduler_type, num_inference_steps=steps,
                                   ddim_eta=eta)).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    obs = torch.randn(2, 2, STATE_DIM + ENV_DIM)
    noise = torch.randn(2, 8, 2)
    fast = policy.model.sample_actions(obs, noise=noise, generator=torch.Generator().manual_seed(5))
    ref = policy.model.sample_actions_reference(obs, noise, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(fast, ref, atol=1e-4, rtol=1e-4)


def test_ddim_eta_draws_noise_between_ode_and_ancestral_sampling():
    """ddim_eta = 0 is deterministic given x_T; eta > 0 draws at every step (the generators decide),
    and eta = 1 uses the DDPM posterior's variance on the strided steps."""
    torch.manual_seed(0)
    policy = KDPPolicy(make_config(noise_scheduler_type="DDIM", num_inference_steps=10)).eval()
    obs = torch.randn(2, 2, STATE_DIM + ENV_DIM)
    noise = torch.randn(2, 8, 2)

    def run(eta: float, seed: int) -> torch.Tensor:
        policy.model.config.ddim_eta = eta  # the coefficient tables are kept per (steps, eta)
        return policy.model.sample_actions(obs, noise=noise.clone(), generator=torch.Generator().manual_seed(seed))

    torch.testing.assert_close(run(0.0, 1), run(0.0, 2))
    assert not torch.allclose(run(0.5, 1), run(0.5, 2))
    torch.testing.assert_close(run(0.5, 1), run(0.5, 1))
    coef = KDPPolicy(make_config(noise_scheduler_type="DDIM", num_inference_steps=10, ddim_eta=1.0)).model.coefficients()
    assert all(coef.draws_noise) and coef.sigma[-1] == 0.0 and min(coef.sigma[:-1]) > 0
    ddpm = KDPPolicy(make_config(noise_scheduler_type="DDPM", num_inference_steps=10)).model.coefficients()
    assert coef.sigma[:-1] == pytest.approx(ddpm.sigma[:-1], rel=1e-5)  # the same variance, strided
    with pytest.raises(ValueError, match="ddim_eta must be between 0 and 1"):
        make_config(noise_scheduler_type="DDIM", ddim_eta=1.5)
    with pytest.raises(ValueError, match="use noise_scheduler_type=DDIM"):
        make_config(noise_scheduler_type="DDPM", ddim_eta=0.5)


def test_batched_decisions_equal_single_decisions(small_policy):
    obs = torch.randn(5, 2, STATE_DIM + ENV_DIM)
    noise = torch.randn(5, 8, 2)
    batched = small_policy.model.sample_actions(obs, noise=noise)  # DDIM: deterministic given noise
    for i in range(5):
        single = small_policy.model.sample_actions(obs[i : i + 1], noise=noise[i : i + 1])
        torch.testing.assert_close(batched[i : i + 1], single, atol=1e-5, rtol=1e-4)


# -------------------------------------------------------------------------------------------------
# Policy API, processors, I/O.
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scheduler_type", ["DDPM", "DDIM"])
def test_select_action_through_processors_clips_and_unnormalizes(scheduler_type):
    """Actions after the post-processor equal hand values, at and inside the bounds.

    The head is set to predict a fixed clean sample x0 (prediction_type="sample", zero weights, x0 as
    its bias), so the last denoising step returns clip(x0, -1, 1) exactly (its x0 coefficient is 1).
    A random-init policy could not show a broken pipeline: its predictions sit near 0 anyway.
    """
    cfg = make_config(noise_scheduler_type=scheduler_type, num_inference_steps=10, prediction_type="sample")
    torch.manual_seed(0)
    policy = KDPPolicy(cfg).eval()
    pre, post = make_kdp_pre_post_processors(cfg, dataset_stats())

    def act(x0: list[float], b: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            policy.model.denoiser.head.weight.zero_()
            policy.model.denoiser.head.bias.copy_(torch.tensor(x0))
        policy.reset()
        normalized = policy.select_action(pre(raw_observation(b=b)))
        return normalized, post(normalized)

    # Beyond the bounds, both signs: held at +-1 in normalized units, i.e. at the action min/max
    # (ACTION_MIN = (-0.5, -1), ACTION_MAX = (0.5, 1)): exactly -1 and +1 for the second dimension.
    for x0, clipped, expected in [([3.0, -2.5], [1.0, -1.0], [0.5, -1.0]), ([-4.0, 1.7], [-1.0, 1.0], [-0.5, 1.0])]:
        normalized, action = act(x0)
        torch.testing.assert_close(normalized, torch.tensor([clipped]), rtol=0, atol=1e-6)
        torch.testing.assert_close(action, torch.tensor([expected]), rtol=0, atol=1e-6)
    # Inside the bounds: untouched by the clip, then min-max unnormalized, a = min + (x + 1) / 2 * (max - min):
    #   dim 0: -0.5 + (0.6 + 1) / 2 * 1.0 = 0.3;   dim 1: -1 + (-0.3 + 1) / 2 * 2.0 = -0.3.
    normalized, action = act([0.6, -0.3], b=16)  # batched observations (vectorized envs): one action each
    assert action.shape == (16, ACTION_DIM)
    torch.testing.assert_close(normalized, torch.tensor([[0.6, -0.3]]).expand(16, -1), rtol=0, atol=1e-6)
    torch.testing.assert_close(action, torch.tensor([[0.3, -0.3]]).expand(16, -1), rtol=0, atol=1e-6)


def test_task_index_passes_through_preprocessor():
    cfg = make_config()
    pre, _ = make_kdp_pre_post_processors(cfg, dataset_stats())
    batch = training_batch(cfg, b=4)
    out = pre(batch)
    assert torch.equal(out["task_index"], batch["task_index"])
    # The normalized env state is no longer in [0, 1] units: it was min-max scaled.
    torch.testing.assert_close(
        out["observation.environment_state"], batch["observation.environment_state"] * 2 - 1
    )


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = make_config(preset="custom", n_emb=64, n_head=2, n_layer=2, num_inference_steps=10)
    policy = KDPPolicy(cfg)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    policy.eval()
    pre, post = make_kdp_pre_post_processors(cfg, dataset_stats())
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)

    loaded = KDPPolicy.from_pretrained(tmp_path)
    assert loaded.config.n_emb == 64 and loaded.config.preset == "custom"
    pre2 = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    post2 = PolicyProcessorPipeline.from_pretrained(
        tmp_path, config_filename="policy_postprocessor.json",
        to_transition=post.to_transition, to_output=post.to_output,
    )

    def act(p, pre_, post_):
        p.reset()
        torch.manual_seed(11)
        return torch.cat([post_(p.select_action(pre_(raw_observation(seed=s)))) for s in range(3)])

    torch.testing.assert_close(act(loaded, pre2, post2), act(policy, pre, post))


def test_lerobot_factory_finds_the_policy():
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    assert get_policy_class("kdp") is KDPPolicy
    pre, post = make_pre_post_processors(make_config(), dataset_stats=dataset_stats())
    assert pre(raw_observation())["observation.state"].shape == (1, STATE_DIM)


def test_capture_routing(small_policy):
    policy = small_policy
    cfg = policy.config
    policy.reset()
    obs = {k: v for k, v in raw_observation(b=2).items()}
    policy.select_action(obs)  # outside: nothing recorded
    with policy.capture_routing() as rec:
        for _ in range(3):
            policy.select_action(obs)
    policy.select_action(obs)
    assert len(rec) == 3
    weights, selection = rec.stack(), rec.stack("selection")
    assert weights.shape == selection.shape == (3, 2, cfg.n_layer, cfg.n_experts)
    torch.testing.assert_close(weights.sum(-1), torch.ones(3, 2, cfg.n_layer))
    torch.testing.assert_close(selection.sum(-1), torch.full((3, 2, cfg.n_layer), float(cfg.top_k)))
    assert (weights >= 0).all() and (weights <= selection + 1e-6).all()
    assert policy._recorder is None


def test_dense_variant():
    torch.manual_seed(0)
    cfg = make_config(use_moe=False, num_inference_steps=5, noise_scheduler_type="DDIM")
    policy = KDPPolicy(cfg)
    assert not any(isinstance(m, SparseMoE) for m in policy.modules())
    loss, metrics = policy.forward(training_batch(cfg))
    assert torch.isfinite(loss) and set(metrics) == {"denoise_loss"}
    policy.eval()
    assert policy.select_action(raw_observation(b=3)).shape == (3, ACTION_DIM)
    with pytest.raises(ValueError, match="capture_routing needs a MoE policy"):
        with policy.capture_routing():
            pass


@pytest.mark.parametrize("backend", ["module", "native"])
def test_one_generator_per_sample_makes_samples_independent_of_the_batch(backend):
    """With a generator per sample, a sample's actions depend only on its own generator (DDPM draws
    noise at every step): equal to the sample decided alone with a generator of the same seed."""
    from kdp_lerobot.policy import native

    if backend == "native" and not native.available():
        pytest.skip("no C compiler")
    torch.manual_seed(0)
    model = KDPPolicy(make_config(noise_scheduler_type="DDPM")).eval().model
    previous = model.inference.preference
    model.inference.preference = backend
    try:
        obs = torch.randn(3, model.config.n_obs_steps, model.config.observation_dim)
        together = model.sample_actions(obs, generator=[torch.Generator().manual_seed(s) for s in (5, 6, 7)])
        alone = [model.sample_actions(obs[i:i + 1], generator=[torch.Generator().manual_seed(s)])
                 for i, s in enumerate((5, 6, 7))]
        torch.testing.assert_close(together, torch.cat(alone), rtol=0, atol=1e-6)
        with pytest.raises(ValueError, match="one per sample"):
            model.sample_actions(obs, generator=[torch.Generator()])
        # diffusers' own scheduler.step, given the same per-sample generators, draws the same numbers
        init = torch.randn(3, model.config.horizon, model.action_dim)
        ours = model.sample_actions(obs, noise=init, generator=[torch.Generator().manual_seed(s) for s in (5, 6, 7)])
        ref = model.sample_actions_reference(obs, init, generator=[torch.Generator().manual_seed(s) for s in (5, 6, 7)])
        torch.testing.assert_close(ours, ref, rtol=0, atol=1e-4)
    finally:
        model.inference.preference = previous


@pytest.mark.parametrize("backend", ["module", "native"])
def test_episode_noise_replays_the_first_decisions_draws(backend):
    """sampler_noise="episode": every decision until reset() replays the first one's draws (DDPM
    draws at every step, so all of them are replayed), per sample; the caller's generators are not
    advanced; reset() lets the next episode draw again; "fresh" draws anew at each decision."""
    from kdp_lerobot.policy import native

    if backend == "native" and not native.available():
        pytest.skip("no C compiler")
    torch.manual_seed(0)
    policy = KDPPolicy(make_config(noise_scheduler_type="DDPM", num_inference_steps=5, sampler_noise="episode")).eval()
    policy.model.inference.preference = backend
    obs, other = raw_observation(b=3), raw_observation(b=3, seed=1)

    def gens(*seeds):
        return [torch.Generator().manual_seed(s) for s in seeds]

    policy.reset()
    g = gens(5, 6, 7)
    first = policy.select_action(obs, generator=g)
    # the same history ([obs, obs] after either call) gets the same plan, whatever generator comes
    torch.testing.assert_close(policy.select_action(obs, generator=gens(8, 9, 10)), first, rtol=0, atol=0)
    assert torch.equal(torch.randn(4, generator=g[0]), torch.randn(4, generator=torch.Generator().manual_seed(5)))
    assert not torch.allclose(policy.select_action(other, generator=g), first)  # it still sees the scene
    policy.reset()
    assert not torch.allclose(policy.select_action(obs, generator=gens(8, 9, 10)), first)
    policy.reset()
    torch.testing.assert_close(policy.select_action(obs, generator=gens(5, 6, 7)), first, rtol=0, atol=0)
    policy.reset()  # per sample: sample 1 alone with its generator decides as in the batch
    torch.testing.assert_close(policy.select_action({k: v[1:2] for k, v in obs.items()}, generator=gens(6)),
                               first[1:2], rtol=0, atol=1e-6)
    # no generator (lerobot-eval): the episode's noise comes from torch's global generator
    policy.reset()
    torch.manual_seed(1)
    unseeded = policy.select_action(obs)
    torch.testing.assert_close(policy.select_action(obs), unseeded, rtol=0, atol=0)
    policy.reset()
    torch.manual_seed(1)
    torch.testing.assert_close(policy.select_action(obs), unseeded, rtol=0, atol=0)
    # "fresh" (the default) draws anew: the same history, the same generators, another plan
    policy.config.sampler_noise = "fresh"
    policy.reset()
    g = gens(5, 6, 7)
    torch.testing.assert_close(policy.select_action(obs, generator=g), first, rtol=0, atol=1e-6)
    assert not torch.allclose(policy.select_action(obs, generator=g), first)
    with pytest.raises(ValueError, match="sampler_noise must be one of"):
        make_config(sampler_noise="per_step")


def test_sampler_temperature_scales_ddims_initial_noise():
    """sampler_temperature scales the drawn x_T (DDIM's only randomness) after the draw: 0 is one
    action per observation whatever the generator, 0.5 is the decision from half the same draw."""
    torch.manual_seed(0)
    policy = KDPPolicy(make_config(noise_scheduler_type="DDIM", num_inference_steps=4)).eval()
    model, cfg = policy.model, policy.config
    obs = torch.randn(3, cfg.n_obs_steps, cfg.observation_dim)

    def gens(*seeds):
        return [torch.Generator().manual_seed(s) for s in seeds]

    draw = torch.cat([torch.randn((1, cfg.horizon, model.action_dim), generator=g) for g in gens(5, 6, 7)])
    default = model.sample_actions(obs, generator=gens(5, 6, 7))
    torch.testing.assert_close(default, model.sample_actions(obs, noise=draw.clone()), rtol=0, atol=1e-6)
    cfg.sampler_temperature = 0.5
    torch.testing.assert_close(model.sample_actions(obs, generator=gens(5, 6, 7)),
                               model.sample_actions(obs, noise=0.5 * draw), rtol=0, atol=1e-6)
    assert not torch.allclose(model.sample_actions(obs, generator=gens(5, 6, 7)), default)
    cfg.sampler_temperature = 0.0
    zero = model.sample_actions(obs, generator=gens(5, 6, 7))
    torch.testing.assert_close(model.sample_actions(obs, generator=gens(8, 9, 10)), zero, rtol=0, atol=0)
    torch.testing.assert_close(model.sample_actions(obs, noise=torch.zeros_like(draw)), zero, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="sampler_temperature must be >= 0"):
        make_config(noise_scheduler_type="DDIM", sampler_temperature=-0.1)
    with pytest.raises(ValueError, match="DDPM draws noise at every step: use noise_scheduler_type=DDIM"):
        make_config(noise_scheduler_type="DDPM", sampler_temperature=0.0)


def test_temporal_ensembling_executes_the_weighted_mean_of_the_running_plans():
    """temporal_ensemble_coeff: the action for step k is sum_j w_j plan_j[k - j] / sum_j w_j over the
    plans made at steps j <= k, w_j = exp(-coeff * j) (the oldest plan first); reset() starts over."""
    torch.manual_seed(0)
    coeff = 0.5
    ens = KDPPolicy(make_config(noise_scheduler_type="DDIM", num_inference_steps=4,
                                temporal_ensemble_coeff=coeff)).eval()
    plain = KDPPolicy(make_config(noise_scheduler_type="DDIM", num_inference_steps=4)).eval()
    plain.load_state_dict(ens.state_dict())
    cfg = ens.config
    assert ens.model.plan_length == cfg.horizon - cfg.n_obs_steps + 1 == 7
    observations = [raw_observation(b=2, seed=k) for k in range(3)]
    noises = [torch.randn(2, cfg.horizon, ACTION_DIM, generator=torch.Generator().manual_seed(k)) for k in range(3)]

    def run():
        ens.reset()
        plain.reset()
        executed, plans = [], []
        for obs, noise in zip(observations, noises):
            executed.append(ens.select_action(obs, noise=noise.clone()))
            first = plain.select_action(obs, noise=noise.clone())  # the same history in its queues
            plans.append(plain.predict_action_chunk(obs, noise=noise.clone(), n_actions=7))
            torch.testing.assert_close(plans[-1][:, 0], first, rtol=0, atol=1e-6)
        return executed, plans

    executed, plans = run()
    assert plans[0].shape == (2, 7, ACTION_DIM)
    for k, action in enumerate(executed):
        w = [math.exp(-coeff * j) for j in range(k + 1)]
        expected = sum(w[j] * plans[j][:, k - j] for j in range(k + 1)) / sum(w)
        torch.testing.assert_close(action, expected, rtol=0, atol=1e-5)
    assert not torch.allclose(executed[1], plans[1][:, 0])  # the older plan pulls the action
    again, _ = run()  # reset() forgets the previous episode's plans
    torch.testing.assert_close(again[0], plans[0][:, 0], rtol=0, atol=1e-6)


def test_ensemble_brake_dim_executes_the_newest_plans_lower_command():
    """temporal_ensemble_brake_dim: that action dimension is min(ensemble, newest plan's first action);
    the others stay the ensemble's, and the ensemble itself (what later steps average) is unchanged."""
    torch.manual_seed(0)
    cfg = dict(noise_scheduler_type="DDIM", num_inference_steps=4, temporal_ensemble_coeff=0.01)
    ens = KDPPolicy(make_config(**cfg)).eval()
    brake = KDPPolicy(make_config(**cfg, temporal_ensemble_brake_dim=1)).eval()
    plain = KDPPolicy(make_config(noise_scheduler_type="DDIM", num_inference_steps=4)).eval()
    brake.load_state_dict(ens.state_dict())
    plain.load_state_dict(ens.state_dict())
    lower = 0
    for k in range(6):
        obs = raw_observation(b=3, seed=k)
        noise = torch.randn(3, 8, ACTION_DIM, generator=torch.Generator().manual_seed(k))
        mean = ens.select_action(obs, noise=noise.clone())
        got = brake.select_action(obs, noise=noise.clone())
        plain.select_action(obs, noise=noise.clone())  # keeps the same observation history
        newest = plain.predict_action_chunk(obs, noise=noise.clone())[:, 0]
        torch.testing.assert_close(got[:, 0], mean[:, 0], rtol=0, atol=1e-6)
        torch.testing.assert_close(got[:, 1], torch.minimum(mean[:, 1], newest[:, 1]), rtol=0, atol=1e-5)
        lower += int((newest[:, 1] < mean[:, 1] - 1e-4).sum())
    assert lower > 0  # the newest plan did brake harder somewhere, so the rule was exercised
    features_cfg = make_config(**cfg, temporal_ensemble_brake_dim=ACTION_DIM)
    with pytest.raises(ValueError, match=f"temporal_ensemble_brake_dim={ACTION_DIM} is outside the action"):
        features_cfg.validate_features()


def test_decision_loss_reads_only_labelled_samples_and_needs_kdp_trains_labels():
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="decision_loss_weight must be a finite weight >= 0"):
            make_config(decision_loss_weight=bad)
    assert KDPPolicy(make_config()).model.denoiser.decision_head is None, "off by default: no head, older checkpoints load"
    torch.manual_seed(0)
    policy = KDPPolicy(make_config(decision_loss_weight=0.5))
    batch = training_batch(policy.config)
    with pytest.raises(ValueError, match="needs the go-or-wait labels of the batch key 'decision', which kdp-train adds"):
        policy.forward(batch)
    n = batch["action"].shape[0]

    def loss_of(label):
        torch.manual_seed(1)  # the same diffusion noise and timesteps for every label
        return policy.forward({**batch, "decision": torch.tensor(label, dtype=torch.float32)})

    none = [-1.0] * n
    loss, metrics = loss_of(none)
    assert metrics["decision_loss"] == 0.0, "samples without a decision (-1) add nothing"
    base = loss.item()
    go = [1.0] + none[1:]
    loss, metrics = loss_of(go)
    assert metrics["decision_loss"] > 0 and loss.item() == pytest.approx(base + 0.5 * metrics["decision_loss"], rel=1e-5)
    policy.zero_grad()
    loss.backward()
    assert policy.model.denoiser.decision_head.weight.grad.abs().sum() > 0
    assert policy.model.denoiser.cond_encoder[0].weight.grad.abs().sum() > 0, "the head shapes the observation tokens"
    wait = [0.0] + none[1:]
    assert loss_of(wait)[1]["decision_loss"] != pytest.approx(metrics["decision_loss"]), "the label enters the loss"


def test_decision_conditioning_tells_the_denoiser_the_teachers_start_in_training_and_the_heads_at_inference():
    with pytest.raises(ValueError, match="decision_conditioning needs decision_loss_weight > 0"):
        make_config(decision_conditioning=True)
    torch.manual_seed(0)
    policy = KDPPolicy(make_config(decision_loss_weight=0.5, decision_conditioning=True,
                                   num_inference_steps=4, noise_scheduler_type="DDIM"))
    batch = training_batch(policy.config)
    n = batch["action"].shape[0]

    def metrics_of(label):
        torch.manual_seed(1)
        return policy.forward({**batch, "decision": torch.tensor(label, dtype=torch.float32)})[1]

    none, hold = metrics_of([-1.0] * n), metrics_of([0.0] * n)
    start = metrics_of([1.0] + [-1.0] * (n - 1))
    assert none["denoise_loss"] == hold["denoise_loss"] != start["denoise_loss"], \
        "only a start label changes what the denoiser reads"
    assert none["decision_loss"] > 0 and none["decision_loss"] == pytest.approx(hold["decision_loss"]), \
        "with conditioning the head learns start against every other frame, the unlabelled ones too"
    policy.eval()
    obs = policy.model.build_obs(batch)
    head = policy.model.denoiser.decision_head
    plans = {}
    for bias in (-10.0, 10.0):  # the head says wait, then start, for every sample
        with torch.no_grad():
            head.weight.zero_()
            head.bias.fill_(bias)
        plans[bias] = policy.model.generate_actions(
            {k: batch[k] for k in ("observation.state", "observation.environment_state")},
            generator=torch.Generator().manual_seed(2))
        tokens = policy.model.denoiser.encode_obs(obs)
        expected = tokens + float(bias > 0) * policy.model.denoiser.start_emb
        torch.testing.assert_close(policy.model.denoiser.condition(tokens), expected)
    assert not torch.allclose(plans[-10.0], plans[10.0]), "the head's decision reaches the plan"
