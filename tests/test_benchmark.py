"""kdp-benchmark on the expert, and its errors. (Policy checkpoints: tests/test_cli_smoke.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kdp_lerobot.evaluation import benchmark as bm
from kdp_lerobot.evaluation.metrics import EpisodeResult, markdown_table, summarize

REPO_ROOT = Path(__file__).resolve().parents[1]


def test_expert_benchmark_writes_json_and_markdown(tmp_path):
    rc = bm.main(["--policy", "expert", "--episodes", "2", "--scenarios", "Intersection", "--no-progress",
                  "--out", str(tmp_path)])
    assert rc == 0
    result = json.loads((tmp_path / "results.json").read_text())
    m = result["summary"]["Intersection"]
    assert m["episodes"] == 2 and m["success_rate"] == 1.0 and m["collision_rate"] == 0.0
    assert m["avg_completion_steps"] > 50 and 0 < m["avg_velocity"] < 80 / 3.6
    assert [e["seed"] for e in result["episodes"]] == [100000, 100001]
    assert "| expert | Intersection | 2 | 1.000 [0.34, 1.00] | 0.000 [0.00, 0.66] |" in (tmp_path / "results.md").read_text()


def test_results_do_not_depend_on_batching():
    """Waves of envs give the same per-seed episodes as one env at a time."""

    class Batched(bm.ExpertActor):
        batched = True

    one = bm.benchmark(bm.ExpertActor(), ["InRamp"], 3, progress=False, max_episode_steps=40)
    many = bm.benchmark(Batched(), ["InRamp"], 3, batch_envs=2, progress=False, max_episode_steps=40)
    assert one["episodes"] == many["episodes"]
    assert many["summary"]["InRamp"]["batch_envs"] == 2


def test_a_wave_holds_no_more_envs_than_episodes(monkeypatch):
    """--batch-envs larger than --episodes builds only the envs that drive (each costs a road
    build and a reset), with the same episodes as a wave of one."""
    import gymnasium as gym

    class Batched(bm.ExpertActor):
        batched = True

    made = []
    real_make = gym.make
    monkeypatch.setattr(gym, "make", lambda *a, **k: made.append(a[0]) or real_make(*a, **k))
    wide = bm.benchmark(Batched(), ["InRamp", "Intersection"], 2, batch_envs=10, progress=False, max_episode_steps=20)
    assert len(made) == 4 and wide["summary"]["InRamp"]["batch_envs"] == 2
    one = bm.benchmark(bm.ExpertActor(), ["InRamp", "Intersection"], 2, progress=False, max_episode_steps=20)
    assert one["episodes"] == wide["episodes"]


def test_completion_steps_count_successes_only():
    from kdp_lerobot.evaluation.metrics import EpisodeResult

    def ep(success, steps):
        return EpisodeResult("InRamp", 0, success, not success, False, False, 1.0, steps, 5.0, 0.5)

    s = summarize([ep(True, 100), ep(False, 20), ep(True, 200)])["InRamp"]
    assert s["avg_completion_steps"] == 150 and s["success_rate"] == pytest.approx(2 / 3)
    assert s["collision_rate"] == pytest.approx(1 / 3)
    none_ok = summarize([ep(False, 20)])
    assert none_ok["InRamp"]["avg_completion_steps"] is None  # JSON null, not NaN
    assert markdown_table(none_ok).rstrip().endswith("| n/a |")


def test_bad_arguments(tmp_path, capsys):
    assert bm.main(["--policy", str(tmp_path), "--episodes", "1"]) == 2
    assert "config.json" in capsys.readouterr().err
    assert bm.main(["--policy", "expert", "--episodes", "0"]) == 2
    assert "episodes and batch_envs must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # argparse's usage error, as for every scenario flag
        bm.main(["--policy", "expert", "--scenarios", "Highway"])
    assert exit_.value.code == 2 and "unknown scenario 'Highway'" in capsys.readouterr().err


def test_episode_records_match_the_envs_own_info():
    """Each record is what the env reported for that seed: steps, return, outcome flags."""
    import gymnasium as gym

    import kdp_lerobot  # noqa: F401
    from kdp_lerobot.expert import RuleExpert

    result = bm.benchmark(bm.ExpertActor(), ["Roundabout"], 2, progress=False, max_episode_steps=120)
    expert = RuleExpert()
    for rec in result["episodes"]:
        env = gym.make("kdp_lerobot/Roundabout-v0", max_episode_steps=120)
        env.reset(seed=rec["seed"])
        steps, total, speeds = 0, 0.0, []
        while True:
            _, r, term, trunc, info = env.step(expert.act(env))
            steps, total = steps + 1, total + r
            speeds.append(info["speed"])
            if term or trunc:
                break
        assert rec["steps"] == steps and rec["reward"] == pytest.approx(total)
        assert rec["success"] == info["is_success"] and rec["crashed"] == info["crashed"]
        assert rec["time_limit"] == (trunc and not term)
        assert rec["mean_speed"] == pytest.approx(float(sum(speeds) / len(speeds)))
        if rec["time_limit"]:
            assert steps == 120


def test_wilson_interval_hand_values():
    from kdp_lerobot.evaluation.metrics import wilson_interval

    # 26 of 30: p = 0.8667, z = 1.96: centre (p + z^2/60) / (1 + z^2/30) = 0.8250,
    # half-width z sqrt(p(1-p)/30 + z^2/3600) / (1 + z^2/30) = 0.1219
    lo, hi = wilson_interval(26, 30)
    assert lo == pytest.approx(0.7032, abs=1e-4) and hi == pytest.approx(0.9469, abs=1e-4)
    assert wilson_interval(30, 30) == (pytest.approx(0.8865, abs=1e-4), 1.0)  # a perfect score is not certainty
    assert wilson_interval(0, 2)[0] == 0.0
    with pytest.raises(ValueError, match="at least one episode"):
        wilson_interval(0, 0)
    s = summarize([EpisodeResult("InRamp", i, i < 26, i >= 26, False, False, 1.0, 10, 5.0, 0.5)
                   for i in range(30)])["InRamp"]
    assert s["success_ci95"] == pytest.approx((0.7032, 0.9469), abs=1e-4)
    assert s["collision_ci95"] == pytest.approx(wilson_interval(4, 30))


def test_paired_successes_match_episodes_by_scenario_and_seed():
    from kdp_lerobot.evaluation.metrics import paired_successes

    def eps(scenario, wins, seeds):
        return [{"scenario": scenario, "seed": s, "success": s in wins} for s in seeds]

    a = eps("InRamp", {1}, [1, 2]) + eps("Roundabout", {1}, [1])
    b = eps("Roundabout", set(), [1]) + eps("InRamp", {1, 2}, [2, 1])  # order does not matter
    assert paired_successes(a, b) == {("InRamp", 1): (True, True), ("InRamp", 2): (False, True),
                                      ("Roundabout", 1): (True, False)}
    with pytest.raises(ValueError, match=r"the second lacks episodes \[\('Roundabout', 1\)\]"):
        paired_successes(a, b[1:])
    with pytest.raises(ValueError, match=r"the first lacks episodes \[\('Roundabout', 1\)\]"):
        paired_successes(a[:2], b)
    assert paired_successes(a[:2], b, subset=True) == {("InRamp", 1): (True, True), ("InRamp", 2): (False, True)}


def test_noise_outcomes_pairs_the_replayed_run_with_the_fresh_one(tmp_path, capsys):
    mod = _script_module("noise_outcomes")

    def write(name, wins, seeds):
        episodes = [{"scenario": "InRamp", "seed": s, "success": s in wins, "crashed": s not in wins,
                     "time_limit": False} for s in seeds]
        (tmp_path / name).write_text(json.dumps({"episodes": episodes}))
        return str(tmp_path / name)

    replayed = write("episode.json", {0, 1}, [0, 1, 2])
    fresh = write("fresh.json", {1, 2}, [0, 1, 2, 3])  # the fresh run may hold more episodes
    assert mod.main([replayed, fresh]) == 0
    assert "success with both noises 1, fresh only 1, episode only 1, neither 0" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="lacks episodes .*use the same seeds"):
        mod.main([replayed, write("short.json", {1}, [0, 1])])


def test_sampling_policy_episodes_do_not_depend_on_batching(shipped_checkpoint):
    """Every episode gets its own sampler generator from its seed: a stochastic DDPM policy gives
    the same episode for a seed alone in its wave, or third in a wave of three."""
    actor = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDPM", 10)
    assert actor.per_episode_noise
    one = bm.benchmark(actor, ["Intersection"], 3, batch_envs=1, progress=False, max_episode_steps=12)
    three = bm.benchmark(actor, ["Intersection"], 3, batch_envs=3, progress=False, max_episode_steps=12)
    # the same episodes up to the float rounding of batched matmuls (1e-8 to 2e-6 by CPU; an action that
    # sat exactly on a decision boundary could still tip, which is why seeds and not waves are the unit)
    for a, b in zip(one["episodes"], three["episodes"], strict=True):
        assert {k: v for k, v in a.items() if isinstance(v, (bool, int, str))} == \
            {k: v for k, v in b.items() if isinstance(v, (bool, int, str))}
        for key in ("reward", "mean_speed", "acc_variance"):
            assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-9), key
    # and the noise is really there: another seed set gives other episodes
    other = bm.benchmark(actor, ["Intersection"], 3, seed=200_000, batch_envs=3, progress=False,
                         max_episode_steps=12)
    assert [e["reward"] for e in other["episodes"]] != [e["reward"] for e in three["episodes"]]


def test_sampler_settings_from_the_command_line(shipped_checkpoint, tmp_path, capsys):
    """kdp-benchmark's sampler flags: --sampler-noise episode replays each episode's first draws,
    --sampler-temperature and --ddim-eta need DDIM; with episode noise or eta > 0 the episodes still
    depend only on their seeds."""
    actor = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDPM", 5, sampler_noise="episode")
    assert actor.config.sampler_noise == "episode" and actor.policy.config.sampler_noise == "episode"
    one = bm.benchmark(actor, ["Roundabout"], 2, batch_envs=1, progress=False, max_episode_steps=8)
    two = bm.benchmark(actor, ["Roundabout"], 2, batch_envs=2, progress=False, max_episode_steps=8)
    assert [e["reward"] for e in one["episodes"]] == pytest.approx([e["reward"] for e in two["episodes"]], rel=1e-5)
    assert bm.main(["--policy", str(shipped_checkpoint), "--scenarios", "InRamp", "--episodes", "1",
                    "--max-episode-steps", "3", "--sampler-noise", "episode", "--no-progress",
                    "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "results.json").read_text())["summary"]["InRamp"]["episodes"] == 1
    # a deterministic DDIM policy (temperature 0)
    zero = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDIM", 3, sampler_temperature=0.0)
    assert zero.policy.config.sampler_temperature == 0.0
    assert bm.main(["--policy", str(shipped_checkpoint), "--scenarios", "InRamp", "--episodes", "1",
                    "--max-episode-steps", "3", "--noise-scheduler", "DDIM", "--sampler-temperature", "0",
                    "--no-progress"]) == 0
    assert bm.main(["--policy", str(shipped_checkpoint), "--episodes", "1", "--noise-scheduler", "DDPM",
                    "--sampler-temperature", "0", "--no-progress"]) == 2
    assert "use noise_scheduler_type=DDIM" in capsys.readouterr().err
    # DDIM with fresh noise at every step (eta 0.5): per-episode generators, so batch-independent too
    eta = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDIM", 5, ddim_eta=0.5)
    assert eta.policy.config.ddim_eta == 0.5 and all(eta.policy.model.coefficients().draws_noise)
    one = bm.benchmark(eta, ["Roundabout"], 2, batch_envs=1, progress=False, max_episode_steps=8)
    two = bm.benchmark(eta, ["Roundabout"], 2, batch_envs=2, progress=False, max_episode_steps=8)
    assert [e["reward"] for e in one["episodes"]] == pytest.approx([e["reward"] for e in two["episodes"]], rel=1e-5)
    assert bm.main(["--policy", str(shipped_checkpoint), "--scenarios", "InRamp", "--episodes", "1",
                    "--max-episode-steps", "3", "--ddim-eta", "0.5", "--no-progress"]) == 0
    assert bm.main(["--policy", str(shipped_checkpoint), "--episodes", "1", "--noise-scheduler", "DDPM",
                    "--ddim-eta", "0.5", "--no-progress"]) == 2
    assert "ddim_eta=0.5 is DDIM's noise share" in capsys.readouterr().err


def test_temporal_ensembling_from_the_command_line(shipped_checkpoint, tmp_path):
    """kdp-benchmark --temporal-ensemble-coeff: the checkpoint ensembles its plans; its episodes still
    depend only on their seeds (each env's plans are averaged apart from the others')."""
    actor = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDIM", 3, temporal_ensemble_coeff=0.01)
    assert actor.policy.config.temporal_ensemble_coeff == 0.01 and actor.policy._ensembler is not None
    one = bm.benchmark(actor, ["Intersection"], 2, batch_envs=1, progress=False, max_episode_steps=8)
    two = bm.benchmark(actor, ["Intersection"], 2, batch_envs=2, progress=False, max_episode_steps=8)
    assert [e["reward"] for e in one["episodes"]] == pytest.approx([e["reward"] for e in two["episodes"]], rel=1e-5)
    assert bm.main(["--policy", str(shipped_checkpoint), "--scenarios", "InRamp", "--episodes", "1",
                    "--max-episode-steps", "3", "--noise-scheduler", "DDIM", "--num-inference-steps", "3",
                    "--temporal-ensemble-coeff", "0.01", "--no-progress", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "results.json").read_text())["summary"]["InRamp"]["episodes"] == 1


def test_shipped_checkpoint_ensembles_unless_told_off(shipped_checkpoint, tmp_path):
    """The shipped config.json sets temporal_ensemble_coeff 0.01, so every tool ensembles by default;
    ``--temporal-ensemble-coeff off`` runs it without (a number would only change the weights)."""
    import argparse

    on = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDIM", 3)
    assert on.policy.config.temporal_ensemble_coeff == 0.01 and on.policy._ensembler is not None
    off = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDIM", 3, temporal_ensemble_coeff=bm.ENSEMBLE_OFF)
    assert off.policy.config.temporal_ensemble_coeff is None and off.policy._ensembler is None
    assert (bm.ensemble_coeff_arg(" OFF"), bm.ensemble_coeff_arg("none"), bm.ensemble_coeff_arg("0")) == ("off", "off", 0.0)
    with pytest.raises(argparse.ArgumentTypeError, match="expected a number or 'off', got 'maybe'"):
        bm.ensemble_coeff_arg("maybe")
    assert bm.main(["--policy", str(shipped_checkpoint), "--scenarios", "InRamp", "--episodes", "1",
                    "--max-episode-steps", "3", "--noise-scheduler", "DDIM", "--num-inference-steps", "3",
                    "--temporal-ensemble-coeff", "off", "--no-progress", "--out", str(tmp_path)]) == 0


def test_ensemble_brake_dim_from_the_command_line(shipped_checkpoint, tmp_path, capsys):
    """kdp-benchmark --ensemble-brake-dim: set on a kdp checkpoint, dropped with ensembling off,
    refused for a policy without it and for a bad index, with the flag named."""
    import argparse

    actor = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDIM", 3, temporal_ensemble_brake_dim=1)
    assert actor.policy.config.temporal_ensemble_brake_dim == 1
    off = bm.load_policy_actor(str(shipped_checkpoint), "cpu", "DDIM", 3, temporal_ensemble_coeff=bm.ENSEMBLE_OFF)
    assert off.policy.config.temporal_ensemble_brake_dim is None
    assert (bm.brake_dim_arg("1"), bm.brake_dim_arg("off")) == (1, "off")
    for bad in ("-1", "accel"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected an action index"):
            bm.brake_dim_arg(bad)
    assert bm.main(["--policy", str(shipped_checkpoint), "--scenarios", "Roundabout", "--episodes", "1",
                    "--max-episode-steps", "3", "--noise-scheduler", "DDIM", "--num-inference-steps", "3",
                    "--ensemble-brake-dim", "1", "--no-progress", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "results.json").read_text())["summary"]["Roundabout"]["episodes"] == 1
    assert bm.main(["--policy", str(shipped_checkpoint), "--scenarios", "InRamp", "--episodes", "1",
                    "--temporal-ensemble-coeff", "off", "--ensemble-brake-dim", "1", "--no-progress"]) == 2
    assert "set temporal_ensemble_coeff too" in capsys.readouterr().err
    assert bm.main(["--policy", str(shipped_checkpoint), "--scenarios", "InRamp", "--episodes", "1",
                    "--ensemble-brake-dim", "2", "--no-progress"]) == 2
    assert "temporal_ensemble_brake_dim=2 is outside the action" in capsys.readouterr().err


def test_policy_actor_passes_each_envs_task_string(shipped_checkpoint, tmp_path):
    """The task routing design reads the task string at inference; kdp-benchmark (and kdp-analyze,
    DAgger recording) pass each env's, as lerobot-eval does. Without it such a checkpoint failed."""
    import shutil

    import torch
    from lerobot.configs.policies import PreTrainedConfig

    from kdp_lerobot.policy.modeling_kdp import KDPPolicy
    from kdp_lerobot.spec import TASKS

    cfg = PreTrainedConfig.from_pretrained(str(shipped_checkpoint))
    cfg.router_input = "task"
    cfg.start_gate = False  # random weights: an untrained start gate refuses to drive
    cfg.__post_init__()
    torch.manual_seed(0)  # random weights: only the plumbing is under test
    KDPPolicy(cfg).save_pretrained(tmp_path)
    for f in shipped_checkpoint.glob("policy_*"):  # the shipped processors (normalization stats)
        shutil.copy(f, tmp_path)
    actor = bm.load_policy_actor(str(tmp_path), "cpu", "DDIM", 3)
    seen = []
    select_action = actor.policy.select_action

    def spy(batch, **kwargs):
        seen.append(list(batch["task"]))
        return select_action(batch, **kwargs)

    actor.policy.select_action = spy
    result = bm.benchmark(actor, ["InRamp", "Roundabout"], 2, batch_envs=2, progress=False, max_episode_steps=3)
    assert set(result["summary"]) == {"InRamp", "Roundabout"}
    assert seen[0] == [TASKS["InRamp"]] * 2 and seen[-1] == [TASKS["Roundabout"]] * 2


def _script_module(name: str):
    """scripts/<name>.py as a module (scripts/ is not a package)."""
    import importlib.util

    spec_ = importlib.util.spec_from_file_location(name, REPO_ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(mod)
    return mod


def test_seed_summary_means_spread_and_pooled_interval():
    """scripts/seed_summary.py: mean and sample sd over seeds, and the pooled Wilson interval, by hand."""
    from kdp_lerobot.evaluation.metrics import wilson_interval

    mod = _script_module("seed_summary")

    def result(success, collision, **extra):
        return {"summary": {"InRamp": {"episodes": 10, "success_rate": success, "collision_rate": collision,
                                       **extra}}}

    table = mod.summarize([("M", [result(0.9, 0.1, time_limit_rate=0.0, avg_velocity=4.0),
                                  result(1.0, 0.0, time_limit_rate=0.1, avg_velocity=5.5)])]).splitlines()
    assert len(table) == 3
    cells = [c.strip() for c in table[2].split("|")[1:-1]]
    lo, hi = wilson_interval(19, 20)
    assert cells == ["M", "InRamp", "2", "10", "0.950 +- 0.071", "0.90 / 1.00", f"0.950 [{lo:.2f}, {hi:.2f}]",
                     "0.050 +- 0.071", "0.10 / 0.00", "0.050", "0.00 / 0.10", "4.75"]
    # a results file without the time-limit or velocity fields (older benchmarks): "-", not a partial mean
    cells = [c.strip() for c in mod.summarize([("M", [result(0.9, 0.1, time_limit_rate=0.0, avg_velocity=4.0),
                                                      result(1.0, 0.0)])]).splitlines()[2].split("|")[1:-1]]
    assert cells[-3:] == ["-", "-", "-"]


def test_seed_summary_reads_folders_and_results_files(tmp_path):
    """A seed is a kdp-benchmark --out folder or its results.json (docs/results keeps copies); a
    missing one is named."""
    mod = _script_module("seed_summary")
    result = {"summary": {"InRamp": {"episodes": 10, "success_rate": 0.9, "collision_rate": 0.1}}}
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "results.json").write_text(json.dumps(result))
    (tmp_path / "copy.json").write_text(json.dumps(result))
    assert mod._load(str(tmp_path / "run")) == mod._load(str(tmp_path / "copy.json")) == result
    with pytest.raises(SystemExit, match="gone.json does not exist"):
        mod._load(str(tmp_path / "gone.json"))
    with pytest.raises(SystemExit, match="run kdp-benchmark --out"):
        mod._load(str(tmp_path / "gone"))


def test_seed_summary_compares_two_models_over_seeds():
    """The two-model table: difference of seed means, pairings won, exact permutation p by hand."""
    mod = _script_module("seed_summary")
    # Three seeds each, every one of A above every one of B: 2 of the 20 splits are as extreme.
    assert mod.permutation_p([0.9, 1.0, 0.95], [0.5, 0.6, 0.55]) == pytest.approx(0.1)
    assert mod.permutation_p([0.8, 0.6], [0.6, 0.8]) == 1.0
    # [0.9, 0.7] against [0.8, 0.6]: the splits {0.9,0.8}|{0.7,0.6} and its mirror are more
    # extreme, {0.9,0.7}|{0.8,0.6} and its mirror as extreme: 4 of 6.
    assert mod.permutation_p([0.9, 0.7], [0.8, 0.6]) == pytest.approx(4 / 6)

    def result(success):
        return {"summary": {"InRamp": {"episodes": 10, "success_rate": success, "collision_rate": 0.0}}}

    table = mod.compare([("A", [result(0.9), result(0.7)]), ("B", [result(0.8), result(0.6)])]).splitlines()
    assert len(table) == 3
    assert [c.strip() for c in table[2].strip("|").split("|")] == ["InRamp", "+0.100", "3 of 4", "0.67"]


def test_seed_summary_paired_settings_of_the_same_checkpoints(tmp_path, capsys):
    """--paired: seed k against seed k, and the exact McNemar p of the discordant episodes by hand."""
    mod = _script_module("seed_summary")
    assert mod.mcnemar_p(0, 0) == 1.0
    assert mod.mcnemar_p(3, 0) == pytest.approx(2 / 8)  # 2 * P(X <= 0), X ~ Bin(3, 1/2)
    assert mod.mcnemar_p(1, 4) == pytest.approx(2 * 6 / 32)  # 2 * P(X <= 1), X ~ Bin(5, 1/2)

    def result(wins):
        episodes = [{"scenario": "InRamp", "seed": s, "success": s in wins} for s in range(4)]
        return {"summary": {"InRamp": {"episodes": 4, "success_rate": len(wins) / 4, "collision_rate": 0.0}},
                "episodes": episodes}

    a = [result({0, 1, 2}), result({0, 1, 2, 3})]
    b = [result({0, 3}), result({1, 2, 3})]
    table = mod.compare_paired([("A", a), ("B", b)]).splitlines()
    assert [c.strip() for c in table[2].strip("|").split("|")] == [
        "InRamp", "+0.25 / +0.25", "+0.250", "2 of 2", "3 / 1", f"{mod.mcnemar_p(3, 1):.3f}"]
    with pytest.raises(SystemExit, match="as many folders"):
        mod.compare_paired([("A", a), ("B", b[:1])])
    other = {**b[0], "episodes": [{**e, "seed": e["seed"] + 10} for e in b[0]["episodes"]]}
    with pytest.raises(SystemExit, match="same InRamp episodes"):
        mod.compare_paired([("A", a[:1]), ("B", [other])])
    for k, r in enumerate(a + b):
        (tmp_path / f"{k}.json").write_text(json.dumps(r))
    with pytest.raises(SystemExit):
        mod.main(["--paired", "--model", "A", str(tmp_path / "0.json")])
    assert "exactly two" in capsys.readouterr().err


def test_seed_summary_includes_route_results():
    """Route benchmarks (kdp-benchmark --scenarios Route) are summarized and paired like the trained
    scenarios, after them: McNemar over routes is the comparison the route section needs."""
    mod = _script_module("seed_summary")

    def result(scenario, wins, n=4):
        return {"summary": {scenario: {"episodes": n, "success_rate": len(wins) / n, "collision_rate": 0.0}},
                "episodes": [{"scenario": scenario, "seed": s, "success": s in wins} for s in range(n)]}

    both = [{"summary": {**result("Route", {0})["summary"], **result("InRamp", {0, 1})["summary"]},
             "episodes": result("Route", {0})["episodes"] + result("InRamp", {0, 1})["episodes"]}]
    assert [row.split("|")[2].strip() for row in mod.summarize([("M", both)]).splitlines()[2:]] == ["InRamp", "Route"]
    table = mod.compare_paired([("new", [result("Route", {0, 1, 2})]), ("old", [result("Route", {3})])]).splitlines()
    assert [c.strip() for c in table[2].strip("|").split("|")] == [
        "Route", "+0.50", "+0.500", "1 of 1", "3 / 1", f"{mod.mcnemar_p(3, 1):.3f}"]


def test_go_wait_probe_brake_labels_and_executed_brakes(tmp_path, monkeypatch):
    """scripts/go_wait_probe.py --decision brake: a moving ego's hard brake is 1, no brake 0, a mild
    brake or a standing ego -1; the executed-brake line reads a recorded driver's actions."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from kdp_lerobot import spec

    monkeypatch.syspath_prepend(str(REPO_ROOT / "scripts"))  # go_wait_probe imports braking_probe
    mod = _script_module("go_wait_probe")
    state = np.zeros((5, spec.STATE_DIM), dtype=np.float32)
    state[:, spec.STATE_NAMES.index("speed")] = np.array([5.0, 5.0, 5.0, 0.2, 0.5]) / spec.MAX_SPEED
    a2 = np.array([-0.8, -0.2, 0.3, -1.0, 0.0], dtype=np.float32)
    assert mod.brake_labels(a2, state).tolist() == [1.0, -1.0, 0.0, -1.0, 0.0]

    (tmp_path / "data" / "chunk-000").mkdir(parents=True)
    table = {"observation.state": state.tolist(), "action": np.stack([np.zeros(5), a2], 1).tolist(),
             "episode_index": [0] * 5, "scenario_index": [[spec.SCENARIOS.index("Roundabout")]] * 5}
    pq.write_table(pa.table(table), tmp_path / "data" / "chunk-000" / "file-000.parquet")
    assert mod.executed_brakes([str(tmp_path)], "Roundabout") is None  # no executed_action column
    table["executed_action"] = [[0.0, x] for x in (-0.6, 0.1, 0.0, -1.0, -0.7)]
    pq.write_table(pa.table(table), tmp_path / "data" / "chunk-000" / "file-000.parquet")
    line = mod.executed_brakes([str(tmp_path)], "Roundabout")
    assert line.startswith("the recorded driver executed a2 <= -0.5 in 2 of 4 moving Roundabout frames")
    assert "(1 frames) it executed a2 -0.60" in line and "below 0 in 100%" in line


def test_braking_probe_hard_brakes_after_the_last_command(monkeypatch):
    """scripts/braking_probe.py: the brake labels of moving frames, by the ego's last accelerator command."""
    import numpy as np

    from kdp_lerobot import spec

    mod = _script_module("braking_probe")
    state = np.zeros((6, spec.STATE_DIM), dtype=np.float32)
    state[:, spec.STATE_NAMES.index("speed")] = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 0.2]) / spec.MAX_SPEED
    state[:, spec.STATE_NAMES.index("action_t-1.accel")] = [-0.8, -0.6, -0.2, 0.3, 0.5, -1.0]
    a2 = np.array([-0.9, 0.1, -0.7, 0.2, -0.3, -1.0], dtype=np.float32)  # the mild brake and the standing ego: no label
    rows = mod.brakes_after_last_command({"state": state, "a2": a2})
    assert rows == [("a2 <= -0.5", 2, 0.5), ("-0.5 < a2 < 0", 1, 1.0), ("a2 >= 0", 1, 0.0)]
