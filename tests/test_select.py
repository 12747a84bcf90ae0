"""``kdp-select``: every checkpoint of a run drives the validation episodes, the best is linked."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from kdp_lerobot.evaluation import select
from kdp_lerobot.evaluation.metrics import EVAL_SEED_BASE, VAL_SEED_BASE

SHIPPED = Path(__file__).resolve().parent.parent / "checkpoints"
FAST = ["--scenarios", "InRamp", "--episodes", "2", "--batch-envs", "2", "--max-episode-steps", "20",
        "--noise-scheduler", "DDIM", "--num-inference-steps", "2", "--threads", "1", "--no-progress"]


def _run(tmp_path: Path, sources: dict[int, str]) -> Path:
    """A training run's layout (``checkpoints/<step>/pretrained_model`` and a ``last`` link)."""
    run = tmp_path / "run"
    for step, name in sources.items():
        shutil.copytree(SHIPPED / name, run / "checkpoints" / f"{step:06d}" / "pretrained_model")
    (run / "checkpoints" / "last").symlink_to(f"{max(sources):06d}")
    return run


def _summary(*pairs):
    return {sc: {"success_rate": s, "collision_rate": c} for sc, (s, c) in zip("ABC", pairs)}


def test_choice_rule_mean_then_worst_then_collisions_then_earlier_step():
    rows = [{"step": 1, "summary": _summary((0.9, 0.1), (0.5, 0.5), (1.0, 0.0))},   # mean 0.8, worst 0.5
            {"step": 2, "summary": _summary((0.8, 0.1), (0.8, 0.2), (0.8, 0.2))},   # mean 0.8, worst 0.8
            {"step": 3, "summary": _summary((0.7, 0.0), (0.7, 0.0), (0.7, 0.0))}]
    assert select.choose(rows)["step"] == 2
    rows.append({"step": 4, "summary": _summary((0.8, 0.0), (0.8, 0.1), (0.8, 0.1))})  # same, fewer collisions
    assert select.choose(rows)["step"] == 4
    rows.append({"step": 5, "summary": _summary((0.8, 0.0), (0.8, 0.1), (0.8, 0.1))})  # a full tie
    assert select.choose(rows)["step"] == 4


def test_select_benchmarks_every_checkpoint_and_links_the_best(tmp_path, capsys):
    # two identical checkpoints drive identically (an episode depends only on its seed): the tie
    # goes to the earlier step; a third, other checkpoint is scored on the same episodes
    run = _run(tmp_path, {2000: "kdp_small", 4000: "kdp_small", 6000: "kdp_small_v2"})
    assert select.main(["--run", str(run), *FAST]) == 0
    record = json.loads((run / "selection" / "selection.json").read_text())
    rows = record["checkpoints"]
    assert [r["step"] for r in rows] == [2000, 4000, 6000]
    assert all(len(r["episodes"]) == 2 and r["summary"]["InRamp"]["episodes"] == 2 for r in rows)
    assert [e["seed"] for e in rows[0]["episodes"]] == [VAL_SEED_BASE, VAL_SEED_BASE + 1]
    assert rows[0]["episodes"] == rows[1]["episodes"]
    best = select.choose(rows)
    assert record["best_step"] == best["step"] != 4000
    assert os.readlink(run / "checkpoints" / "best") == f"{best['step']:06d}"
    assert os.readlink(run / "checkpoints" / "last") == "006000"  # LeRobot's link is left alone
    table = (run / "selection" / "selection.md").read_text()
    assert f"| {best['step']} **best** |" in table and table.count("**best**") == 1
    # again into another folder without the link: the earlier selection stays
    (run / "checkpoints" / "best").unlink()
    assert select.main(["--run", str(run), *FAST, "--no-link", "--out", str(tmp_path / "sel2")]) == 0
    assert not (run / "checkpoints" / "best").exists() and (run / "selection" / "selection.json").exists()
    assert json.loads((tmp_path / "sel2" / "selection.json").read_text())["best_step"] == best["step"]


def test_select_refuses_test_and_recording_seeds(tmp_path, capsys):
    run = _run(tmp_path, {2000: "kdp_small"})
    assert select.main(["--run", str(run), *FAST, "--seed", str(EVAL_SEED_BASE)]) == 2
    err = capsys.readouterr().err
    assert f"validation seeds start at {VAL_SEED_BASE}" in err and "test seeds" in err
    assert not (run / "selection").exists() and not (run / "checkpoints" / "best").exists()


@pytest.mark.parametrize("case", ["missing", "no_checkpoints", "pretrained_model"])
def test_select_names_a_folder_that_is_not_a_run(tmp_path, case, capsys):
    if case == "missing":
        path, expected = tmp_path / "nope", "is not a folder"
    elif case == "no_checkpoints":
        (tmp_path / "run" / "checkpoints" / "last").mkdir(parents=True)
        path, expected = tmp_path / "run", "holds no numbered checkpoint"
    else:
        path = _run(tmp_path, {2000: "kdp_small"}) / "checkpoints" / "002000" / "pretrained_model"
        expected = "pass the run folder"
    assert select.main(["--run", str(path), *FAST]) == 2
    assert expected in capsys.readouterr().err
