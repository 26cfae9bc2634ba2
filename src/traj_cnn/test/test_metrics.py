import math

import numpy as np
import pytest
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.metrics import evaluation_report, missing_paper_groups, trajectory_metrics

WORDS = ["zero", "on", "cat", "_silence_", "off"]
PREDICTIONS = np.array([
    [0.9, 1.0, 1.0, 1.0, 0.6],   # zero: errors 0.1 and 0.4 -> gesture wrong
    [0.9, 0.8, 0.8, 0.8, 0.8],   # on: thumb 0.2 off -> gesture right
    [0.0, 0.0, 0.6, 0.0, 0.0],   # cat (other): middle 0.6 -> false activation
    [0.1, 0.0, 0.0, 0.0, 0.0],   # silence (other): fine
    [0.3, 0.0, 0.0, 0.0, 0.0],   # off: 0.3 -> gesture wrong, not a command
])


def _targets(vocabulary):
    return np.stack([vocabulary.trajectory(w) for w in WORDS])


def test_metrics_equal_a_hand_computation():
    vocabulary = load_vocabulary()
    report = evaluation_report(PREDICTIONS, _targets(vocabulary), WORDS, vocabulary)
    # squared errors per clip: 0.17, 0.04, 0.36, 0.01, 0.09 over 25 finger values
    assert report["rmse"] == pytest.approx(math.sqrt(0.67 / 25))
    assert report["mae"] == pytest.approx(1.7 / 25)
    assert report["max_abs_error"] == pytest.approx(0.6)
    assert report["per_word_rmse"] == pytest.approx({
        "zero": math.sqrt(0.17 / 5), "on": math.sqrt(0.04 / 5), "off": math.sqrt(0.09 / 5),
        "other": math.sqrt(0.37 / 10)})
    assert report["gesture_accuracy"] == pytest.approx(2 / 5)
    assert report["command_accuracy"] == pytest.approx(1 / 2)      # zero wrong, on right
    assert report["false_activation_rate"] == pytest.approx(1 / 2)  # cat yes, silence no
    weighted = (384 * 0.034 + 363 * 0.008 + 373 * 0.018 + 7069 * 0.037) / (384 + 363 + 373 + 7069)
    assert report["paper_weighted_rmse"] == pytest.approx(math.sqrt(weighted))
    assert report["n_clips"] == 5


def test_baseline_is_the_all_zero_output():
    vocabulary = load_vocabulary()
    report = evaluation_report(PREDICTIONS, _targets(vocabulary), WORDS, vocabulary)
    # all-zero: zero misses 1 on five fingers, on misses 0.7 + 4 x 0.8, the rest are exact
    assert report["baseline_rmse"] == pytest.approx(math.sqrt((5 + 0.49 + 4 * 0.64) / 25))
    assert report["baseline_mae"] == pytest.approx((5 + 0.7 + 3.2) / 25)
    assert report["baseline_max_abs_error"] == pytest.approx(1.0)
    assert report["baseline_gesture_accuracy"] == pytest.approx(3 / 5)
    assert report["baseline_command_accuracy"] == 0.0
    assert report["baseline_false_activation_rate"] == 0.0
    assert report["baseline_per_word_rmse"]["other"] == 0.0


def test_report_has_exactly_the_issues_keys():
    vocabulary = load_vocabulary()
    report = evaluation_report(PREDICTIONS, _targets(vocabulary), WORDS, vocabulary)
    metrics = ["rmse", "mae", "max_abs_error", "per_word_rmse", "gesture_accuracy",
               "command_accuracy", "false_activation_rate", "paper_weighted_rmse"]
    assert set(report) == {*metrics, "n_clips", *(f"baseline_{k}" for k in metrics)}


def test_figures_without_clips_are_none_and_missing_groups_are_named():
    vocabulary = load_vocabulary()
    words = ["cat", "dog"]
    metrics = trajectory_metrics(np.zeros((2, 5)), np.zeros((2, 5)), words, vocabulary)
    assert metrics["command_accuracy"] is None
    assert metrics["false_activation_rate"] == 0.0
    assert metrics["paper_weighted_rmse"] == 0.0
    assert "zero" in missing_paper_groups(words, vocabulary)
    assert "other" not in missing_paper_groups(words, vocabulary)
