"""kdp-benchmark on the expert, and its errors. (Policy checkpoints: tests/test_cli_smoke.py.)"""

from __future__ import annotations

import json

import pytest

from kdp_lerobot.evaluation import benchmark as bm
from kdp_lerobot.evaluation.metrics import markdown_table, summarize


def test_expert_benchmark_writes_json_and_markdown(tmp_path):
    rc = bm.main(["--policy", "expert", "--episodes", "2", "--scenarios", "Intersection", "--no-progress",
                  "--out", str(tmp_path)])
    assert rc == 0
    result = json.loads((tmp_path / "results.json").read_text())
    m = result["summary"]["Intersection"]
    assert m["episodes"] == 2 and m["success_rate"] == 1.0 and m["collision_rate"] == 0.0
    assert m["avg_completion_steps"] > 50 and 0 < m["avg_velocity"] < 80 / 3.6
    assert [e["seed"] for e in result["episodes"]] == [100000, 100001]
    assert "| expert | Intersection | 2 | 1.000 |" in (tmp_path / "results.md").read_text()


def test_results_do_not_depend_on_batching():
    """Waves of envs give the same per-seed episodes as one env at a time."""

    class Batched(bm.ExpertActor):
        batched = True

    one = bm.benchmark(bm.ExpertActor(), ["InRamp"], 3, progress=False, max_episode_steps=40)
    many = bm.benchmark(Batched(), ["InRamp"], 3, batch_envs=2, progress=False, max_episode_steps=40)
    assert one["episodes"] == many["episodes"]
    assert many["summary"]["InRamp"]["batch_envs"] == 2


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
    assert bm.main(["--policy", "expert", "--scenarios", "Highway"]) == 2
