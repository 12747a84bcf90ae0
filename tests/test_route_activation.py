"""``kdp-analyze --scenarios Route``: expert activation along a continuous route, recorded per
decision with the block the ego is in (evaluation/analysis.py, analyze_routes)."""

from __future__ import annotations

import json
import subprocess

from clitools import cli_environment, console_script
from kdp_lerobot.env.route import BLOCK_TYPES

CHECKPOINT = "checkpoints/kdp_small"  # the shipped KDP-small (MoE) checkpoint
STEPS = 40  # KDP_MAX_EPISODE_STEPS: a few decisions per route, enough to enter the first block
CONFIG = {"blocks": ["SCurve", "TJunction"], "connector_length": 25.0}


def test_route_activation_cli_writes_records_and_figures(tmp_path):
    out, js = tmp_path / "figs", tmp_path / "results" / "route.json"
    proc = subprocess.run(
        [str(console_script("kdp-analyze")), "--policy", CHECKPOINT, "--scenarios", "Route", "--episodes", "2",
         "--route-config", json.dumps(CONFIG), "--noise-scheduler", "DDIM", "--num-inference-steps", "2",
         "--threads", "1", "--no-progress", "--out", str(out), "--route-json", str(js)],
        env=cli_environment(KDP_MAX_EPISODE_STEPS=str(STEPS)), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:]
    assert "Traceback" not in proc.stdout and "Route outcomes:" in proc.stdout
    result = json.loads(js.read_text())
    assert result["env_config"] == CONFIG
    assert [r["seed"] for r in result["routes"]] == [100000, 100001]
    for route in result["routes"]:
        kinds = route["route_blocks"].split(",")
        assert kinds == ["SCurve", "TJunction"] == [b["type"] for b in route["blocks"]]
        assert [b["trained"] for b in route["blocks"]] == [False, False]
        recs = route["decisions"]
        assert len(recs) == STEPS and [r["step"] for r in recs] == list(range(STEPS))  # n_action_steps 1
        for r in recs:
            assert r["block_type"] == kinds[r["block_index"]]
            assert len(r["weights"]) == 8 and abs(sum(r["weights"]) - 1.0) < 1e-3
        assert route["outcome"] == "time_limit"  # a straight connector and a gentle bend
        entered = [r["step"] for r in recs if r["in_block"]]
        assert entered and entered[0] == route["blocks"][0]["enter_decision"]
    for table in (result["block_type_mean"], result["block_type_mean_with_approach"]):
        assert set(table) <= set(BLOCK_TYPES)
        assert all(len(m) == 8 and abs(sum(m) - 1.0) < 1e-3 for m in table.values())
    assert set(result["block_type_mean"]) == set(result["block_type_mean_with_approach"]) == {"SCurve"}
    inside = sum(r["in_block"] for route in result["routes"] for r in route["decisions"])
    assert result["block_type_decisions"]["SCurve"] == inside
    assert set(result["unseen_to_trained_cosine"]) == {"SCurve"} and not result["unseen_to_trained_cosine"]["SCurve"]
    for name in ("route_activation.png", "route_activation_blocks.png"):
        assert (out / name).stat().st_size > 1000
    assert not (out / "activation.json").exists()  # no scenario analysis asked for
