import math

import numpy as np
import pytest
from traj_cnn.runtime.trajectory_decision import decide
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.metrics import (
    DECISION_KEYS,
    decided_word,
    decision_metrics,
    evaluation_report,
    missing_paper_groups,
    node_decisions,
    trajectory_metrics,
)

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


def test_report_has_exactly_the_issues_keys_plus_the_decision_ones():
    vocabulary = load_vocabulary()
    report = evaluation_report(PREDICTIONS, _targets(vocabulary), WORDS, vocabulary)
    metrics = ["rmse", "mae", "max_abs_error", "per_word_rmse", "gesture_accuracy",
               "command_accuracy", "false_activation_rate", "paper_weighted_rmse"]
    decisions = ["decision_accuracy", "decision_per_word_accuracy", "decision_relaxed_accuracy",
                 "decision_relaxed_per_word_accuracy", "decision_false_activation_rate",
                 "decision_counts"]
    assert list(DECISION_KEYS) == decisions
    assert set(report) == {*metrics, "n_clips", *(f"baseline_{k}" for k in metrics),
                           "decision_rule", *decisions, *(f"baseline_{k}" for k in decisions)}
    assert report["decision_rule"] == {"max_distance": 0.4, "on_uncertain": "relax"}


def test_figures_without_clips_are_none_and_missing_groups_are_named():
    vocabulary = load_vocabulary()
    words = ["cat", "dog"]
    metrics = trajectory_metrics(np.zeros((2, 5)), np.zeros((2, 5)), words, vocabulary)
    assert metrics["command_accuracy"] is None
    assert metrics["false_activation_rate"] == 0.0
    assert metrics["paper_weighted_rmse"] == 0.0
    assert "zero" in missing_paper_groups(words, vocabulary)
    assert "other" not in missing_paper_groups(words, vocabulary)


# Hand-made outputs for the node's rule (default vocabulary, max_distance 0.4, relax).
DECISION_WORDS = ["zero", "one", "on", "five", "off", "off", "cat", "dog", "_silence_"]
DECISION_OUTPUTS = np.array([
    [1.0, 1.0, 1.0, 1.0, 0.7],       # zero: pinky 0.3 off (<= 0.4) -> commands zero: right
    [1.0, 0.45, 1.0, 1.0, 1.0],      # one: index 0.45 off (> 0.4) -> relaxed: wrong
    [1.0, 0.0, 1.0, 1.0, 1.0],       # on: exactly "one" -> commands one: wrong gesture
    [0.1, 0.1, 0.1, 0.0, 0.0],       # five: near the relaxed hand -> "five": right
    [0.3, 0.3, 0.3, 0.0, 0.3],       # off: 0.6 from everything -> relaxed: right
    [0.05, 0.0, 0.0, 0.0, 0.0],      # off: nearest word "five" (listed first): same gesture
    [0.0, 0.0, 0.45, 0.45, 0.45],    # cat: 0.78 from relaxed -> relaxed, nothing above 0.5
    [1.0, 1.0, 1.0, 1.0, 0.8],       # dog: commands zero, fingers above 0.5: activation
    [0.45, 0.0, 0.0, 0.0, 0.0],      # silence: 0.45 from the relaxed hand -> relaxed
])


def _decision_report(**rule):
    vocabulary = load_vocabulary()
    targets = np.stack([vocabulary.trajectory(w) for w in DECISION_WORDS])
    return evaluation_report(DECISION_OUTPUTS, targets, DECISION_WORDS, vocabulary, **rule)


def test_a_near_gesture_counts_as_that_word_and_one_beyond_the_distance_as_relaxed():
    vocabulary = load_vocabulary()
    decisions = node_decisions(DECISION_OUTPUTS, vocabulary)
    assert [decided_word(d) for d in decisions] == [
        "zero", "relaxed", "one", "five", "relaxed", "five", "relaxed", "zero", "relaxed"]
    report = _decision_report()
    assert report["decision_per_word_accuracy"] == {"zero": 1.0, "one": 0.0, "on": 0.0}
    assert report["decision_accuracy"] == pytest.approx(1 / 3)
    assert report["decision_counts"] == {"command": 5, "uncertain_relaxed": 4,
                                         "uncertain_ignored": 0}


def test_five_and_off_are_right_when_the_hand_is_relaxed_whichever_relaxed_word_decides():
    report = _decision_report()
    assert report["decision_relaxed_per_word_accuracy"] == {"five": 1.0, "off": 1.0}
    assert report["decision_relaxed_accuracy"] == 1.0
    # the all-zero output reads as a confident "five": right for both relaxed words
    assert report["baseline_decision_relaxed_accuracy"] == 1.0
    assert report["baseline_decision_accuracy"] == 0.0


def test_a_decision_false_activation_needs_a_published_finger_above_one_half():
    report = _decision_report()
    # cat's 0.45s are relaxed by the rule and silence's 0.45 too: only dog activates
    assert report["decision_false_activation_rate"] == pytest.approx(1 / 3)
    assert report["baseline_decision_false_activation_rate"] == 0.0
    # the raw-output figure sees nothing either for cat (0.45 <= 0.5): dog alone
    assert report["false_activation_rate"] == pytest.approx(1 / 3)


def test_a_wider_rule_commands_more_and_ignore_publishes_nothing_and_is_never_right():
    wide = _decision_report(max_distance=0.5)
    assert wide["decision_per_word_accuracy"]["one"] == 1.0  # 0.45 now within the rule
    ignore = _decision_report(on_uncertain="ignore")
    assert ignore["decision_rule"] == {"max_distance": 0.4, "on_uncertain": "ignore"}
    assert ignore["decision_relaxed_per_word_accuracy"] == {"five": 1.0, "off": 0.5}
    assert ignore["decision_counts"]["uncertain_ignored"] == 4
    assert ignore["decision_false_activation_rate"] == pytest.approx(1 / 3)


def test_each_decision_is_the_nodes_decide_for_the_same_output():
    vocabulary = load_vocabulary()
    for output, ours in zip(DECISION_OUTPUTS, node_decisions(DECISION_OUTPUTS, vocabulary),
                            strict=True):
        node = decide(output, vocabulary)  # the node's call with its defaults
        assert (ours.decision, ours.nearest_word) == (node.decision, node.nearest_word)
        assert ours.distance == node.distance
        np.testing.assert_array_equal(ours.published, node.published)


def test_decision_figures_without_clips_are_none():
    vocabulary = load_vocabulary()
    metrics = decision_metrics([], np.zeros((0, 5)), [], vocabulary)
    assert metrics["decision_accuracy"] is None
    assert metrics["decision_false_activation_rate"] is None
    assert metrics["decision_per_word_accuracy"] == {}
