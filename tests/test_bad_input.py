"""Bad input, wherever a user types it, gets one clear error that names the problem.

Scenario names (every CLI and the LeRobot env config accept the same spellings and reject the
same way), checkpoint folders that are not a usable pretrained_model, and datasets whose features
do not fit the env.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from kdp_lerobot import spec

SPELLINGS = ["InRamp", "in_ramp", "inramp", "InRamp-v0", "INRAMP", "in-ramp", "kdp_lerobot/InRamp-v0", " inRamp "]


@pytest.mark.parametrize("text", SPELLINGS)
def test_scenario_spellings_users_type(text):
    assert spec.scenario_name(text) == "InRamp"
    assert spec.env_id(text) == "kdp_lerobot/InRamp-v0"


@pytest.mark.parametrize("text", ["Highway", "InRamp-v1", "ramp", "", "   "])
def test_unknown_scenarios_name_the_valid_ones(text):
    with pytest.raises(ValueError) as err:
        spec.scenario_name(text)
    assert all(s in str(err.value) for s in spec.SCENARIOS)


def test_scenario_lists():
    assert spec.parse_scenarios("round_about, Intersection-v0 ,roundabout") == ["Roundabout", "Intersection"]
    assert spec.parse_scenarios("ALL") == list(spec.SCENARIOS)
    with pytest.raises(ValueError, match="choose from"):
        spec.parse_scenarios(" , ")


def _cli_mains():
    from kdp_lerobot.dataset.record import main as record_main
    from kdp_lerobot.evaluation.analysis import main as analyze_main
    from kdp_lerobot.evaluation.benchmark import main as benchmark_main

    return {
        "kdp-benchmark": lambda sc: benchmark_main(["--policy", "expert", "--scenarios", sc, "--episodes", "1"]),
        "kdp-analyze": lambda sc: analyze_main(["--policy", "nowhere", "--scenarios", sc]),
        "kdp-record": lambda sc: record_main(["--root", "nowhere", "--scenarios", sc]),
    }


@pytest.mark.parametrize("cli", ["kdp-benchmark", "kdp-analyze", "kdp-record"])
def test_every_cli_rejects_a_bad_scenario_the_same_way(cli, capsys):
    with pytest.raises(SystemExit) as exit_:
        code = _cli_mains()[cli]("Highway")
        raise SystemExit(code)  # a CLI that reports instead of raising
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'Highway'" in err and all(s in err for s in spec.SCENARIOS), err


def test_benchmark_cli_accepts_a_user_spelling(tmp_path, capsys):
    from kdp_lerobot.evaluation.benchmark import main

    assert main(["--policy", "expert", "--scenarios", "round_about", "--episodes", "1", "--max-episode-steps", "3",
                 "--no-progress", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "results.json").read_text())
    assert list(result["summary"]) == ["Roundabout"] and result["episodes"][0]["steps"] == 3


THREADS_CLIS = {
    "kdp-benchmark": ("kdp_lerobot.evaluation.benchmark", ["--policy", "expert"]),
    "kdp-analyze": ("kdp_lerobot.evaluation.analysis", ["--policy", "nowhere"]),
    "kdp-demo": ("kdp_lerobot.evaluation.demo", []),
    "kdp-record": ("kdp_lerobot.dataset.record", ["--root", "nowhere", "--policy", "nowhere"]),
    "kdp-train": ("kdp_lerobot.training.inmemory", ["--dataset-root", "nowhere", "--output-dir", "nowhere"]),
    "kdp-select": ("kdp_lerobot.evaluation.select", ["--run", "nowhere"]),
    "kdp-gate": ("kdp_lerobot.training.gate", ["--policy", "nowhere", "--dataset-root", "nowhere",
                                               "--output-dir", "nowhere"]),
}


@pytest.mark.parametrize("value", ["0", "-2", "two"])
@pytest.mark.parametrize("cli", sorted(THREADS_CLIS))
def test_every_cli_rejects_a_thread_count_below_one_the_same_way(cli, value, tmp_path, monkeypatch, capsys):
    """``--threads 0`` is refused, not silently read as torch's default."""
    import importlib

    monkeypatch.chdir(tmp_path)
    module, args = THREADS_CLIS[cli]
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(module).main([*args, "--threads", value])
    assert exit_.value.code == 2
    assert "argument --threads: must be" in capsys.readouterr().err and not any(tmp_path.iterdir())


@pytest.mark.parametrize("task", ["roundabout", "Roundabout", "ROUNDABOUT-v0", "kdp_lerobot/Roundabout-v0"])
def test_lerobot_env_config_accepts_user_spellings(task):
    import lerobot_policy_kdp  # noqa: F401
    from lerobot.envs.configs import EnvConfig

    cfg = EnvConfig.get_choice_class("kdp_driving")(task=task)
    assert cfg.task == "Roundabout-v0" and cfg.gym_id == "kdp_lerobot/Roundabout-v0"


def test_lerobot_env_config_rejects_bad_task_naming_the_valid_ones():
    import lerobot_policy_kdp  # noqa: F401
    from lerobot.envs.configs import EnvConfig

    with pytest.raises(ValueError, match="env.task: unknown scenario 'Highway-v0'; choose from InRamp"):
        EnvConfig.get_choice_class("kdp_driving")(task="Highway-v0")


# -- checkpoints ---------------------------------------------------------------------------------
@pytest.fixture
def checkpoint_copy(tmp_path, shipped_checkpoint):
    dst = tmp_path / "pretrained_model"
    shutil.copytree(shipped_checkpoint, dst)
    return dst


def _edit_config(folder, **changes):
    path = folder / "config.json"
    cfg = json.loads(path.read_text())
    cfg.update(changes)
    path.write_text(json.dumps(cfg))


def _benchmark_error(path, capsys, *extra) -> str:
    from kdp_lerobot.evaluation.benchmark import main

    assert main(["--policy", str(path), "--episodes", "1", "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kdp-benchmark: error: ") and "Traceback" not in err
    return err


def test_checkpoint_folder_that_does_not_exist(tmp_path, capsys):
    assert "no such folder" in _benchmark_error(tmp_path / "missing", capsys)


def test_training_run_folder_instead_of_its_pretrained_model(tmp_path, checkpoint_copy, capsys):
    run = tmp_path / "run"
    (run / "checkpoints" / "last").mkdir(parents=True)
    err = _benchmark_error(run, capsys)
    assert "is not a LeRobot pretrained_model: missing config.json" in err
    assert "did you mean" in err and "checkpoints/last/pretrained_model" in err


@pytest.mark.parametrize("missing", ["model.safetensors", "policy_preprocessor.json"])
def test_checkpoint_missing_a_file(checkpoint_copy, missing, capsys):
    (checkpoint_copy / missing).unlink()
    assert f"missing {missing}" in _benchmark_error(checkpoint_copy, capsys)


def test_checkpoint_config_that_is_not_json(checkpoint_copy, capsys):
    (checkpoint_copy / "config.json").write_text("{not json")
    assert "config.json is not valid JSON" in _benchmark_error(checkpoint_copy, capsys)


def test_checkpoint_of_an_unknown_policy_type(checkpoint_copy, capsys):
    _edit_config(checkpoint_copy, type="my_policy")
    assert "policy type 'my_policy' is not known" in _benchmark_error(checkpoint_copy, capsys)


def test_checkpoint_of_another_policy_type_where_kdp_is_needed(checkpoint_copy, capsys):
    from kdp_lerobot.evaluation.analysis import main

    _edit_config(checkpoint_copy, type="act")
    assert main(["--policy", str(checkpoint_copy), "--episodes", "1"]) == 2
    assert "holds a 'act' policy; this needs a 'kdp' one" in capsys.readouterr().err


def test_checkpoint_whose_features_do_not_fit_the_env(checkpoint_copy, capsys):
    cfg = json.loads((checkpoint_copy / "config.json").read_text())
    cfg["input_features"]["observation.state"]["shape"] = [30]
    cfg["input_features"]["observation.images.top"] = {"type": "VISUAL", "shape": [3, 96, 96]}
    (checkpoint_copy / "config.json").write_text(json.dumps(cfg))
    err = _benchmark_error(checkpoint_copy, capsys)
    assert "does not fit the driving env" in err
    assert "'observation.state' has shape (30,), the driving env gives (24,)" in err
    assert "'observation.images.top' (3, 96, 96) is not an observation of the driving env" in err


def test_checkpoint_whose_weights_do_not_match_its_config(checkpoint_copy, capsys):
    cfg = json.loads((checkpoint_copy / "config.json").read_text())
    _edit_config(checkpoint_copy, preset="custom", n_emb=2 * cfg["n_emb"])
    err = _benchmark_error(checkpoint_copy, capsys)
    assert "model.safetensors does not match config.json" in err and "size mismatch" in err


def test_checkpoint_config_with_invalid_values(checkpoint_copy, capsys):
    cfg = json.loads((checkpoint_copy / "config.json").read_text())
    _edit_config(checkpoint_copy, n_emb=2 * cfg["n_emb"])  # conflicts with its preset
    err = _benchmark_error(checkpoint_copy, capsys)
    assert "config.json is not a valid 'kdp' config" in err and "conflicts with preset" in err


def test_sampler_flags_on_a_policy_without_a_sampler(checkpoint_copy, capsys):
    cfg = json.loads((checkpoint_copy / "config.json").read_text())
    cfg.pop("noise_scheduler_type")
    (checkpoint_copy / "config.json").write_text(json.dumps(cfg))
    assert "has no diffusion sampler" in _benchmark_error(checkpoint_copy, capsys, "--noise-scheduler", "DDIM")
    _edit_config(checkpoint_copy, type="diffusion")
    err = _benchmark_error(checkpoint_copy, capsys, "--sampler-noise", "episode")
    assert "--sampler-noise: a 'diffusion' policy has no sampler_noise setting (kdp only)" in err
    err = _benchmark_error(checkpoint_copy, capsys, "--temporal-ensemble-coeff", "0.01")
    assert "--temporal-ensemble-coeff: a 'diffusion' policy has no temporal ensembling" in err


# -- datasets ------------------------------------------------------------------------------------
def test_training_refuses_a_dataset_that_does_not_fit_the_env(tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from kdp_lerobot.training.inmemory import main

    root = tmp_path / "other"
    features = {"observation.state": {"dtype": "float32", "shape": (10,), "names": None},
                "action": {"dtype": "float32", "shape": (3,), "names": None}}
    ds = LeRobotDataset.create(repo_id="local/other", fps=10, features=features, root=root, use_videos=False)
    for _ in range(12):
        ds.add_frame({"observation.state": np.zeros(10, np.float32), "action": np.zeros(3, np.float32),
                      "task": "something else"})
    ds.save_episode()
    ds.finalize()
    out = tmp_path / "train"
    assert main(["--dataset-root", str(root), "--policy-type", "kdp", "--steps", "2",
                 "--output-dir", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "does not match the driving env's features" in err
    assert "'observation.state' has shape (10,), the driving env gives (24,)" in err
    assert "'action' has shape (3,), the driving env takes (2,)" in err
    assert not out.exists(), "nothing may be written for a refused dataset"
