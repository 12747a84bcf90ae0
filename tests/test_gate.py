"""The start gate (``start_gate``, ``kdp-gate``): a go-or-wait classifier that caps a standing ego's
accelerator until it has said "start" for several decisions in a row."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from kdp_lerobot import spec
from kdp_lerobot.policy import KDPConfig
from kdp_lerobot.policy.configuration_kdp import driving_features
from kdp_lerobot.policy.gate import HOLD_ACCEL
from kdp_lerobot.policy.modeling_kdp import KDPPolicy

SAMPLE = Path(__file__).resolve().parent.parent / "datasets" / "kdp_driving_sample"
TINY = {"preset": "custom", "n_emb": 32, "n_head": 2, "n_layer": 1, "num_inference_steps": 2,
        "noise_scheduler_type": "DDIM"}
SPEED, ACCEL = spec.STATE_NAMES.index("speed"), spec.ACTION_NAMES.index("accel")


def gated_policy(**kwargs) -> KDPPolicy:
    torch.manual_seed(0)
    policy = KDPPolicy(KDPConfig(device="cpu", **driving_features(), **TINY, start_gate=True, **kwargs)).eval()
    # normalized accelerator = raw + 0.1: the cap (raw 0) is 0.1, a forced start of raw 0.3 is 0.4
    policy.model.gate.set_normalization(standing_speed=-0.9, accel_scale=1.0, accel_shift=0.1)
    return policy


def normalized_obs(speeds: list[float]) -> dict:
    """Normalized observations of len(speeds) envs, each env's speed (normalized) as given."""
    state = torch.zeros(len(speeds), spec.STATE_DIM)
    state[:, SPEED] = torch.tensor(speeds)
    return {"observation.state": state, "observation.environment_state": torch.zeros(len(speeds), spec.LIDAR_RAYS)}


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"start_gate_threshold": 1.0}, "start_gate_threshold must be a probability"),
    ({"start_gate_frames": 0}, "start_gate_frames must be >= 1"),
    ({"start_gate_start": 0.0}, "start_gate_start must be an accelerator"),
    ({"start_gate_veto": False}, "start_gate_veto=False needs start_gate_start"),
    ({"brake_gate_threshold": 0.0}, "brake_gate_threshold must be a probability"),
    ({"brake_gate_frames": 0}, "brake_gate_frames must be >= 1"),
    ({"brake_gate_brake": 0.0}, "brake_gate_brake must be a brake"),
])
def test_gate_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        KDPConfig(device="cpu", **driving_features(), start_gate=True, **kwargs)


@pytest.mark.parametrize("kind", ["start", "brake"])
def test_gate_does_not_read_its_masked_state_indices(kind):
    field = f"{kind}_gate_masked_state_indices"
    # the accelerator history, hidden from the one gate and read by the other
    policy = gated_policy(brake_gate=True, **{field: [8, 10, 12]})
    gate, other = ((policy.model.gate, policy.model.brake_gate) if kind == "start" else
                   (policy.model.brake_gate, policy.model.gate))
    obs = policy.model.build_obs({k: v.unsqueeze(1).expand(-1, policy.config.n_obs_steps, -1)
                                  for k, v in normalized_obs([-1.0, -1.0]).items()})
    history, speed = obs.clone(), obs.clone()
    history[1, :, [8, 10, 12]] = -1.0  # env 1 was braking
    speed[1, :, SPEED] = 0.5
    with torch.no_grad():
        base, other_history, other_speed = gate.logit(obs), gate.logit(history), gate.logit(speed)
        assert other.logit(obs)[1] != other.logit(history)[1], "the other gate reads the history"
    assert torch.equal(base, other_history), "the masked accelerator history changes nothing"
    assert base[1] != other_speed[1], "an unmasked state feature does"
    with pytest.raises(ValueError, match=f"{field} .* outside"):
        gated_policy(brake_gate=True, **{field: [spec.STATE_DIM]})
    with pytest.raises(ValueError, match=f"{field} must be distinct"):
        KDPConfig(device="cpu", **driving_features(), start_gate=True, **{field: [8, 8]})


def test_no_gate_by_default_and_no_gate_weights():
    policy = KDPPolicy(KDPConfig(device="cpu", **driving_features(), **TINY))
    assert policy.model.gate is None and not any(".gate." in k for k in policy.state_dict())
    assert policy.model.brake_gate is None and not any("brake_gate" in k for k in policy.state_dict())


def test_brake_gate_caps_a_moving_ego_after_brakes_in_a_row(monkeypatch):
    torch.manual_seed(0)
    policy = KDPPolicy(KDPConfig(device="cpu", **driving_features(), **TINY, brake_gate=True,
                                 brake_gate_frames=2, brake_gate_brake=-0.6)).eval()
    policy.model.brake_gate.set_normalization(standing_speed=-0.9, accel_scale=1.0, accel_shift=0.1)
    # env 0 moves, env 1 stands; the gate says "brake" for both at every decision but the third
    p_brake = iter([0.9, 0.9, 0.2, 0.9, 0.9])
    monkeypatch.setattr(policy.model.brake_gate, "logit",
                        lambda obs: torch.logit(torch.full((len(obs),), next(p_brake))))
    own = torch.tensor([[0.3, 0.8], [0.3, 0.8]])
    monkeypatch.setattr(policy, "_policy_action", lambda batch, noise, generator: own.clone())
    policy.reset()
    executed = [policy.select_action(normalized_obs([0.5, -1.0])) for _ in range(5)]
    assert [float(a[0, ACCEL]) for a in executed] == pytest.approx([0.8, -0.5, 0.8, 0.8, -0.5]), \
        "capped at raw -0.6 (normalized -0.5) from the second 'brake' in a row (the run restarts after the 0.2)"
    assert all(float(a[1, ACCEL]) == pytest.approx(0.8) for a in executed), "a standing ego is never braked"
    assert all(float(a[0, 0]) == pytest.approx(0.3) for a in executed), "the steering stays the policy's"
    monkeypatch.setattr(policy.model.brake_gate, "logit", lambda obs: torch.full((len(obs),), 5.0))
    monkeypatch.setattr(policy, "_policy_action", lambda batch, noise, generator: torch.tensor([[0.0, -0.9]]))
    policy.reset()
    policy.select_action(normalized_obs([0.5]))
    assert float(policy.select_action(normalized_obs([0.5]))[0, ACCEL]) == pytest.approx(-0.9), \
        "a harder brake of the policy's own stays"


def test_untrained_brake_gate_refuses_to_drive():
    torch.manual_seed(0)
    policy = KDPPolicy(KDPConfig(device="cpu", **driving_features(), **TINY, brake_gate=True)).eval()
    with pytest.raises(ValueError, match="brake gate was never trained"):
        policy.select_action(normalized_obs([0.5]))


def test_gate_caps_a_standing_ego_until_starts_in_a_row(monkeypatch):
    policy = gated_policy(start_gate_frames=3)
    # env 0 stands, env 1 moves; the gate says "start" for both at every decision but the third
    p_start = iter([0.9, 0.9, 0.2, 0.9, 0.9, 0.9, 0.9, 0.9])
    monkeypatch.setattr(policy.model.gate, "logit", lambda obs: torch.logit(torch.full((len(obs),), next(p_start))))
    own = torch.tensor([[0.0, 0.8], [0.0, 0.8]])
    monkeypatch.setattr(policy, "_policy_action", lambda batch, noise, generator: own.clone())
    policy.reset()
    executed = [policy.select_action(normalized_obs([-1.0, 0.5])) for _ in range(7)]
    a2 = [float(a[0, ACCEL]) for a in executed]
    assert a2 == pytest.approx([0.1, 0.1, 0.1, 0.1, 0.1, 0.8, 0.8]), \
        "capped until the third 'start' in a row (the run restarts after the 0.2)"
    assert all(float(a[1, ACCEL]) == pytest.approx(0.8) for a in executed), "a moving ego is never gated"
    assert all(float(a[0, 0]) == 0.0 for a in executed), "the steering stays the policy's"
    policy.reset()
    assert float(policy.select_action(normalized_obs([-1.0]))[0, ACCEL]) == pytest.approx(0.1), \
        "reset() starts the count again"


def test_gate_start_accel_forces_a_permitted_start(monkeypatch):
    policy = gated_policy(start_gate_frames=1, start_gate_start=0.3)
    monkeypatch.setattr(policy.model.gate, "logit", lambda obs: torch.full((len(obs),), 5.0))
    monkeypatch.setattr(policy, "_policy_action", lambda batch, noise, generator: torch.tensor([[0.0, -0.5]]))
    policy.reset()
    assert float(policy.select_action(normalized_obs([-1.0]))[0, ACCEL]) == pytest.approx(0.4)
    policy.config.start_gate_start = 0.5  # the config's raw value is read at each decision
    assert float(policy.select_action(normalized_obs([-1.0]))[0, ACCEL]) == pytest.approx(0.6)


def test_gate_without_veto_only_starts(monkeypatch):
    policy = gated_policy(start_gate_frames=2, start_gate_start=0.3, start_gate_veto=False)
    monkeypatch.setattr(policy.model.gate, "logit", lambda obs: torch.full((len(obs),), 5.0))
    monkeypatch.setattr(policy, "_policy_action", lambda batch, noise, generator: torch.tensor([[0.0, 0.8], [0.0, -0.5]]))
    policy.reset()
    first, second = (policy.select_action(normalized_obs([-1.0, -1.0])) for _ in range(2))
    assert first[:, ACCEL].tolist() == pytest.approx([0.8, -0.5]), "no cap before the gate permits a start"
    assert second[:, ACCEL].tolist() == pytest.approx([0.8, 0.4]), "then at least the start accelerator"


def test_untrained_gate_refuses_to_drive():
    torch.manual_seed(0)
    policy = KDPPolicy(KDPConfig(device="cpu", **driving_features(), **TINY, start_gate=True)).eval()
    with pytest.raises(ValueError, match="start gate was never trained"):
        policy.select_action(normalized_obs([-1.0]))


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    from kdp_lerobot.training.inmemory import main

    out = tmp_path_factory.mktemp("gate") / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        overrides = [f"{k}={v}" for k, v in TINY.items()]
        assert main(["--dataset-root", str(SAMPLE), "--steps", "2", "--batch-size", "4", "--output-dir", str(out),
                     "--no-progress", "--policy", *overrides]) == 0
    finally:
        torch.set_num_threads(threads)
    return out / "checkpoints" / "last" / "pretrained_model"


def test_kdp_gate_trains_the_gate_and_keeps_the_policy(tiny_checkpoint, tmp_path):
    from safetensors.torch import load_file

    from kdp_lerobot.evaluation.benchmark import PolicyActor
    from kdp_lerobot.training.gate import main
    from kdp_lerobot.training.inmemory import decision_labels, load_columns

    out = tmp_path / "gated"
    assert main(["--policy", str(tiny_checkpoint), "--dataset-root", str(SAMPLE), "--output-dir", str(out),
                 "--steps", "30", "--batch-size", "32", "--policy-option", "start_gate_frames=2"]) == 0
    ckpt = out / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["start_gate"] is True and config["start_gate_frames"] == 2
    before, after = load_file(str(tiny_checkpoint / "model.safetensors")), load_file(str(ckpt / "model.safetensors"))
    assert set(after) - set(before) and all(k.startswith("model.gate.") for k in set(after) - set(before))
    assert all(torch.equal(before[k], after[k]) for k in before), "the policy's own weights are copied unchanged"
    record = json.loads((ckpt / "kdp_gate.json").read_text())
    _, cols = load_columns("local/kdp_driving_sample", SAMPLE)
    label = decision_labels(cols["action"], cols["observation.state"])
    assert record["frames"] == {"start": int((label == 1).sum()), "hold": int((label == 0).sum())}
    assert record["log"][-1]["loss"] < np.log(2), "the loss falls below chance on its own frames"
    assert (ckpt / "kdp_train.json").is_file(), "the policy's training record is kept"

    actor = PolicyActor(str(ckpt))
    gate = actor.policy.model.gate
    # the stored thresholds are the raw 0.5 m/s and "no throttle" in the checkpoint's normalized units
    state = torch.zeros(1, spec.STATE_DIM)
    state[0, SPEED] = 0.5 / spec.MAX_SPEED
    pre = actor.pre({"observation.state": state, "observation.environment_state": torch.zeros(1, spec.LIDAR_RAYS)})
    assert float(gate.standing_speed) == pytest.approx(float(pre["observation.state"][0, SPEED]))
    action = torch.zeros(2, 2)
    action[0, ACCEL], action[1, ACCEL] = gate.normalized_accel(HOLD_ACCEL), gate.normalized_accel(0.25)
    assert actor.post(action)[:, ACCEL].tolist() == pytest.approx([0.0, 0.25], abs=1e-6), \
        "the gate's accelerator map is the inverse of the checkpoint's postprocessor"
    standing = {"agent_pos": np.zeros(spec.STATE_DIM, np.float32), "environment_state": np.ones(spec.LIDAR_RAYS, np.float32)}
    actor.reset([0])
    assert np.all(np.isfinite(actor.act([None], [standing])))


def test_kdp_gate_refuses_bad_input_and_keeps_what_exists(tiny_checkpoint, tmp_path, capsys):
    from kdp_lerobot.training.gate import main

    def error(*args) -> str:
        with pytest.raises(SystemExit) as exit_:
            main(["--policy", str(tiny_checkpoint), "--dataset-root", str(SAMPLE), "--steps", "1", *args])
        assert exit_.value.code == 2
        return capsys.readouterr().err

    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("mine")
    assert "already exists" in error("--output-dir", str(existing))
    assert (existing / "keep.txt").read_text() == "mine"
    assert "no start-gate field" in error("--output-dir", str(tmp_path / "a"), "--policy-option", "n_layer=3")
    assert "start_gate_frames must be >= 1" in error("--output-dir", str(tmp_path / "b"),
                                                     "--policy-option", "start_gate_frames=0")
    assert f"start_gate_masked_state_indices [{spec.STATE_DIM}] are outside observation.state" in error(
        "--output-dir", str(tmp_path / "d"), "--policy-option", f"start_gate_masked_state_indices=[{spec.STATE_DIM}]")
    gated = tmp_path / "gated"
    assert main(["--policy", str(tiny_checkpoint), "--dataset-root", str(SAMPLE), "--output-dir", str(gated),
                 "--steps", "1", "--batch-size", "4"]) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["--policy", str(gated / "pretrained_model"), "--dataset-root", str(SAMPLE),
              "--output-dir", str(tmp_path / "c"), "--steps", "1"])
    assert "already has a start gate" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in "abcd")


def test_kdp_gate_trains_a_brake_gate_beside_the_start_gate(tiny_checkpoint, tmp_path):
    from safetensors.torch import load_file

    from kdp_lerobot.evaluation.benchmark import PolicyActor
    from kdp_lerobot.training.gate import main
    from kdp_lerobot.training.inmemory import brake_labels, load_columns

    started, braked = tmp_path / "start", tmp_path / "brake"
    assert main(["--policy", str(tiny_checkpoint), "--dataset-root", str(SAMPLE), "--output-dir", str(started),
                 "--steps", "2", "--batch-size", "8"]) == 0
    assert main(["--gate", "brake", "--policy", str(started / "pretrained_model"), "--dataset-root", str(SAMPLE),
                 "--output-dir", str(braked), "--steps", "30", "--batch-size", "32",
                 "--policy-option", "brake_gate_frames=3", "brake_gate_masked_state_indices=[8,10,12]"]) == 0
    ckpt = braked / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["start_gate"] is True and config["brake_gate"] is True and config["brake_gate_frames"] == 3
    assert config["brake_gate_masked_state_indices"] == [8, 10, 12] and config["start_gate_masked_state_indices"] == []
    before = load_file(str(started / "pretrained_model" / "model.safetensors"))
    after = load_file(str(ckpt / "model.safetensors"))
    assert set(after) - set(before) and all(k.startswith("model.brake_gate.") for k in set(after) - set(before))
    assert all(torch.equal(before[k], after[k]) for k in before), "the policy and its start gate are kept"
    record = json.loads((ckpt / "kdp_brake_gate.json").read_text())
    _, cols = load_columns("local/kdp_driving_sample", SAMPLE)
    label = brake_labels(cols["action"], cols["observation.state"])
    assert record["gate"] == "brake"
    assert record["frames"] == {"brake": int((label == 1).sum()), "no_brake": int((label == 0).sum())}
    assert record["log"][-1]["loss"] < np.log(2), "the loss falls below chance on its own frames"
    assert (ckpt / "kdp_gate.json").is_file(), "the start gate's record is kept beside it"
    actor = PolicyActor(str(ckpt))
    assert actor.policy.model.brake_gate.trained and actor.policy.model.gate.trained
    moving = {"agent_pos": np.zeros(spec.STATE_DIM, np.float32), "environment_state": np.ones(spec.LIDAR_RAYS, np.float32)}
    moving["agent_pos"][SPEED] = 5.0 / spec.MAX_SPEED
    actor.reset([0])
    assert np.all(np.isfinite(actor.act([None], [moving])))


def test_kdp_gate_brake_refuses_bad_input(tiny_checkpoint, tmp_path, capsys):
    from kdp_lerobot.training.gate import main

    def error(*args) -> str:
        with pytest.raises(SystemExit) as exit_:
            main(["--gate", "brake", "--policy", str(tiny_checkpoint), "--dataset-root", str(SAMPLE), "--steps", "1",
                  *args])
        assert exit_.value.code == 2
        return capsys.readouterr().err

    assert "start_gate_frames is no brake-gate field" in error("--output-dir", str(tmp_path / "a"),
                                                               "--policy-option", "start_gate_frames=2")
    assert "brake_gate_brake must be a brake in [-1, 0)" in error("--output-dir", str(tmp_path / "b"),
                                                                  "--policy-option", "brake_gate_brake=0.2")
    assert not any((tmp_path / n).exists() for n in "ab")
