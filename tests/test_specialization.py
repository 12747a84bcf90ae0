"""Scenario-level specialization (I(K, E), H(E), the most specific expert) of mean expert weights."""

import math

import pytest

from kdp_lerobot.evaluation.analysis import specialization


def test_disjoint_experts_reach_ln_k_and_identical_ones_zero():
    disjoint = specialization({"a": [0.5, 0.5, 0, 0, 0, 0], "b": [0, 0, 1, 0, 0, 0], "c": [0, 0, 0, 0.2, 0.8, 0]})
    assert disjoint["mi"] == pytest.approx(math.log(3))
    # a scenario's weight on experts unused elsewhere: ratio capped at 999; ties go to the heavier expert
    assert disjoint["most_specific"]["c"] == {"expert": 4, "ratio": 999.0, "weight": pytest.approx(0.8), "elsewhere": 0.0}
    same = specialization({"a": [1, 2, 1], "b": [2, 4, 2]})  # unnormalized weights are normalized per scenario
    assert same["mi"] == pytest.approx(0.0, abs=1e-12)
    assert same["entropy"] == pytest.approx(-(0.5 * math.log(0.5) + 2 * 0.25 * math.log(0.25)))
    assert all(b["ratio"] == pytest.approx(1.0) for b in same["most_specific"].values())


def test_most_specific_expert_is_the_largest_ratio_to_any_other_scenario():
    out = specialization({"a": [0.6, 0.4], "b": [0.3, 0.7], "c": [0.5, 0.5]})
    # a: expert 0 at 0.6 against at most 0.5 elsewhere (c), 1.2; expert 1: 0.4 / 0.7
    assert out["most_specific"]["a"]["expert"] == 0
    assert out["most_specific"]["a"]["ratio"] == pytest.approx(1.2)
    assert out["most_specific"]["b"] == {"expert": 1, "ratio": pytest.approx(1.4), "weight": pytest.approx(0.7),
                                         "elsewhere": pytest.approx(0.5)}


def test_one_scenario_has_no_specialization_but_still_gets_its_layer_figure(tmp_path):
    from kdp_lerobot.evaluation.analysis import plot_scenario_layers

    with pytest.raises(ValueError, match="at least two"):
        specialization({"Roundabout": [0.5, 0.5]})
    per_layer = {"Roundabout": [[0.5, 0.5, 0.0], [0.0, 1.0, 0.0]]}  # kdp-analyze --scenarios Roundabout
    plot_scenario_layers(per_layer, tmp_path / "layers.png")
    assert (tmp_path / "layers.png").stat().st_size > 0
