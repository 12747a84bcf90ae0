"""End-to-end smoke tests of the real console scripts: lerobot-train (+ resume), lerobot-eval, kdp-benchmark.

Every command runs as a subprocess of the installed entry point found next to ``sys.executable``, so
LeRobot's plugin discovery (``lerobot_policy_kdp``) is exercised exactly as a user would hit it.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from clitools import cli_environment, console_script

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DATASET = REPO / "datasets" / "kdp_driving_sample"
TRAIN_STEPS = 4
RESUME_STEPS = 6
LOSS_KEYS = ("denoise_loss", "balance_loss", "mi", "selection_entropy", "expert_frac_max")
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
# A guard against hangs only (nothing here is a timing assertion).
HANG_GUARD_S = 300


def _run(script: str, *args: str, cwd: Path) -> str:
    proc = subprocess.run(
        [str(console_script(script)), *args],
        cwd=cwd,
        env=cli_environment(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=HANG_GUARD_S,
    )
    out = proc.stdout
    (cwd / f"{script}.log").open("a").write(out)
    if proc.returncode != 0:
        pytest.fail(f"{script} {' '.join(args)}\nexited {proc.returncode}; last output:\n{out[-6000:]}")
    return out


def _train_args(output_dir: Path) -> list[str]:
    return [
        "--dataset.repo_id=local/kdp_driving_sample",
        f"--dataset.root={SAMPLE_DATASET}",
        "--policy.type=kdp",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--steps={TRAIN_STEPS}",
        "--batch_size=8",
        "--num_workers=0",
        f"--save_freq={TRAIN_STEPS}",
        "--log_freq=2",
        f"--output_dir={output_dir}",
        "--wandb.enable=false",
    ]


def _step_of(checkpoint: Path) -> int:
    return json.loads((checkpoint / "training_state" / "training_step.json").read_text())["step"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict:
    """A kdp policy trained for a few steps by the real lerobot-train (no plugin flag needed)."""
    base = tmp_path_factory.mktemp("cli_smoke")
    out_dir = base / "train"  # must not exist: lerobot-train refuses to overwrite without --resume
    log = _run("lerobot-train", *_train_args(out_dir), cwd=base)
    checkpoint = out_dir / "checkpoints" / f"{TRAIN_STEPS:06d}"
    return {"base": base, "out_dir": out_dir, "log": log, "checkpoint": checkpoint}


def test_train_writes_checkpoint_and_logs_kdp_losses(trained):
    ckpt = trained["out_dir"] / "checkpoints" / "last"
    assert ckpt.resolve() == trained["checkpoint"].resolve()
    model = ckpt / "pretrained_model"
    for name in ("config.json", "model.safetensors", "train_config.json", *PROCESSOR_FILES):
        assert (model / name).is_file(), f"missing {name} in {model}"
    # the normalizer stats the processors load back
    assert list(model.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    assert list(model.glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors"))
    assert json.loads((model / "config.json").read_text())["type"] == "kdp"
    assert _step_of(ckpt) == TRAIN_STEPS

    log = trained["log"]
    step_lines = [line for line in log.splitlines() if re.search(rf"step:{TRAIN_STEPS}\b", line)]
    assert step_lines, f"no log line for step {TRAIN_STEPS}:\n{log[-3000:]}"
    for key in LOSS_KEYS:
        assert re.search(rf"\b{key}:[-0-9.]+", step_lines[-1]), f"{key} not logged in: {step_lines[-1]}"


def test_resume_continues_to_a_later_step(trained):
    # Resume a copy so the fixture's run stays at step 4 for the other tests.
    run_dir = trained["base"] / "resume"
    shutil.copytree(trained["out_dir"], run_dir, symlinks=True)
    config_path = run_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    log = _run(
        "lerobot-train",
        f"--config_path={config_path}",
        "--resume=true",
        f"--steps={RESUME_STEPS}",
        # train_config.json records the original output_dir; point the resumed run at the copy
        f"--output_dir={run_dir}",
        cwd=trained["base"],
    )
    last = run_dir / "checkpoints" / "last"
    assert last.resolve() == (run_dir / "checkpoints" / f"{RESUME_STEPS:06d}").resolve()
    assert _step_of(last) == RESUME_STEPS
    assert (last / "pretrained_model" / "model.safetensors").is_file()
    # it really resumed: only the steps after 4 ran (a fresh start would log step:2 and step:4 again)
    assert re.search(rf"step:{RESUME_STEPS}\b", log)
    assert not re.search(r"step:2\b", log), "resumed run restarted from step 0"
    # and the original run was left alone
    assert not (trained["out_dir"] / "checkpoints" / f"{RESUME_STEPS:06d}").exists()


EVAL_STEPS = 10  # --env.episode_length: every episode of an untrained policy times out there


@pytest.mark.parametrize(
    "batch_size,async_envs",
    [(1, None), (2, None), (2, "false")],
    ids=["one_env", "two_envs_async_default", "two_envs_sync"],
)
def test_lerobot_eval_on_kdp_driving_env(trained, batch_size, async_envs):
    """lerobot-eval the way LeRobot users call it: one env, and several in its default async vector
    env (which asks every env for task_description before the first step) or the sync one."""
    n_episodes = 2 * batch_size
    out_dir = trained["base"] / f"eval_{batch_size}_{async_envs}"
    args = [
        f"--policy.path={trained['checkpoint'] / 'pretrained_model'}",
        "--env.type=kdp_driving",
        "--env.task=roundabout",  # a user spelling: the config normalizes it
        f"--env.episode_length={EVAL_STEPS}",
        f"--eval.n_episodes={n_episodes}",
        f"--eval.batch_size={batch_size}",
        "--policy.device=cpu",
        "--policy.noise_scheduler_type=DDIM",
        "--policy.num_inference_steps=10",
        f"--output_dir={out_dir}",
    ]
    if async_envs is not None:
        args.append(f"--eval.use_async_envs={async_envs}")
    ensembled = async_envs == "false"  # docs/policy.md: temporal ensembling through lerobot-eval
    if ensembled:
        args.append("--policy.temporal_ensemble_coeff=0.01")
    log = _run("lerobot-eval", *args, cwd=trained["base"])
    assert "Traceback" not in log and "XDG_RUNTIME_DIR" not in log, log[-4000:]
    # the policy overrides given alongside --policy.path reached the loaded config
    assert "'noise_scheduler_type': 'DDIM'" in log and "'num_inference_steps': 10" in log
    assert f"'episode_length': {EVAL_STEPS}" in log and "'task': 'Roundabout-v0'" in log
    assert ("'temporal_ensemble_coeff': 0.01" in log) == ensembled

    info = json.loads((out_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == n_episodes
    [task] = info["per_task"]
    metrics = task["metrics"]
    assert task["task_group"] == "kdp_driving"
    assert len(metrics["sum_rewards"]) == len(metrics["successes"]) == n_episodes
    # 10 decisions cannot reach the goal: no success, and each return is 10 steps of progress + speed
    # (at most 2.5 a step). A policy trained for 4 steps may steer against its route (a return a
    # little below 0) or crash (-5), but not all of its episodes go nowhere.
    assert overall["pc_success"] == 0.0 and not any(metrics["successes"])
    assert all(-5.0 - EVAL_STEPS < r < EVAL_STEPS * 2.5 for r in metrics["sum_rewards"]), metrics["sum_rewards"]
    assert max(metrics["sum_rewards"]) > 1.0, metrics["sum_rewards"]
    # lerobot-eval renders up to 10 episodes into <output_dir>/videos when not recording
    assert len(overall["video_paths"]) == n_episodes
    for path in overall["video_paths"]:
        video = Path(path)
        assert video.is_file() and video.stat().st_size > 0, video
        assert video.is_relative_to(out_dir / "videos")
    frames = _video_frames(Path(overall["video_paths"][0]))
    assert frames.shape[0] >= EVAL_STEPS and frames.std() > 5  # real pictures, not black frames


def _video_frames(path: Path):
    import av
    import numpy as np

    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def test_kdp_benchmark_cli(trained):
    out_dir = trained["base"] / "bench"
    _run(
        "kdp-benchmark",
        "--policy", str(trained["checkpoint"] / "pretrained_model"),
        "--episodes", "2",
        "--batch-envs", "2",
        "--scenarios", "InRamp",
        "--max-episode-steps", "10",
        "--noise-scheduler", "DDIM",
        "--num-inference-steps", "10",
        "--out", str(out_dir),
        "--no-progress",
        cwd=trained["base"],
    )
    result = json.loads((out_dir / "results.json").read_text())
    assert set(result["summary"]) == {"InRamp"}
    summary = result["summary"]["InRamp"]
    assert summary["episodes"] == 2
    assert summary["batch_envs"] == 2
    assert [ep["seed"] for ep in result["episodes"]] == [100000, 100001]
    # an untrained policy does not finish in 10 decisions: each episode ends at the time limit
    # (or earlier, by leaving the road), and the rates add up over the outcomes
    for ep in result["episodes"]:
        assert ep["steps"] == 10 if ep["time_limit"] else ep["steps"] < 10
        assert not ep["success"]
    assert summary["success_rate"] == 0.0
    outcomes = ("collision_rate", "out_of_road_rate", "time_limit_rate")
    assert sum(summary[k] for k in outcomes) == pytest.approx(1.0), summary
    assert "| InRamp | 2 | 0.000 [0.00, 0.66] |" in (out_dir / "results.md").read_text()
