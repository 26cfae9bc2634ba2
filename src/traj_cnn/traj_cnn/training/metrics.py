"""The project's accuracy metrics for predicted 5-finger trajectories.

Two views of the same clips. By trajectory (:func:`trajectory_metrics`): the errors over
every finger of every clip, the paper's eq. 4 among them. By the node's decision
(:func:`decision_metrics`): every output goes through the node's safety rule
(:func:`traj_cnn.runtime.trajectory_decision.decide`, nearest vocabulary gesture within
``max_distance``, else the relaxed hand or nothing), because that, not the raw output, is
what moves the hand. ``other`` groups every word the vocabulary does not list (and
silence): their target is the relaxed hand. A figure with no clips to measure it on (e.g.
command accuracy on a set of unknown words only) is ``None``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from traj_cnn.runtime.trajectory_decision import (
    DEFAULT_MAX_DISTANCE,
    DEFAULT_ON_UNCERTAIN,
    Decision,
    decide,
)
from traj_cnn.runtime.vocabulary import Vocabulary

OTHER = "other"
GESTURE_TOLERANCE = 0.25
ACTIVATION_THRESHOLD = 0.5
PAPER_VALIDATION_COUNTS = {"zero": 384, "one": 351, "two": 345, "three": 356, "four": 373,
                           "five": 367, "on": 363, "off": 373, OTHER: 7069}
PAPER_RMSE = 0.119
METRIC_KEYS = ("rmse", "mae", "max_abs_error", "per_word_rmse", "gesture_accuracy",
               "command_accuracy", "false_activation_rate", "paper_weighted_rmse")
DECISION_KEYS = ("decision_accuracy", "decision_per_word_accuracy", "decision_relaxed_accuracy",
                 "decision_relaxed_per_word_accuracy", "decision_false_activation_rate",
                 "decision_counts")
NODE_DECISIONS = ("command", "uncertain_relaxed", "uncertain_ignored")
RELAXED_DECISION = "relaxed"  # decided word of an output the rule replaced by the relaxed hand
IGNORED_DECISION = "ignored"  # decided word of an output the rule dropped (nothing published)


def group_of(word: str, vocabulary: Vocabulary) -> str:
    """The metric group of a clip's word: itself when listed, else ``other``."""
    return word if word in vocabulary else OTHER


def paper_weight(group: str) -> float:
    """The group's weight in the paper-weighted RMSE."""
    if group in PAPER_VALIDATION_COUNTS:
        return float(PAPER_VALIDATION_COUNTS[group])
    commands = [count for word, count in PAPER_VALIDATION_COUNTS.items() if word != OTHER]
    return float(np.mean(commands))


def missing_paper_groups(words: Sequence[str], vocabulary: Vocabulary) -> list[str]:
    """Groups (vocabulary words and other) with no clip in ``words``."""
    present = {group_of(word, vocabulary) for word in words}
    return [group for group in [*vocabulary.words, OTHER] if group not in present]


def _share(flags: np.ndarray) -> float | None:
    return float(flags.mean()) if flags.size else None


def trajectory_metrics(predictions: np.ndarray, targets: np.ndarray, words: Sequence[str],
                       vocabulary: Vocabulary) -> dict[str, Any]:
    """The trajectory metrics for predictions and targets (clips x 5) of clips saying
    ``words``:

    - ``rmse``: eq. 4 of the paper, sqrt of the mean squared error; ``mae``; ``max_abs_error``
      (the paper argues the worst finger error matters for a hand).
    - ``per_word_rmse``: word -> RMSE over that word's clips, ``other`` included.
    - ``gesture_accuracy``: share of clips with all five fingers within 0.25 of the target.
    - ``command_accuracy``: gesture accuracy over the clips of vocabulary words whose target
      is not the relaxed hand (the commands that should move it).
    - ``false_activation_rate``: share of ``other`` clips (unknown words, silence) for which
      any finger exceeds 0.5.
    - ``paper_weighted_rmse``: sqrt of the per-word MSEs averaged with the word counts of the
      paper's validation set, so a figure on any test set compares with the paper's 0.119.
      A vocabulary word the paper did not have weighs as its average command word; groups
      absent from the set drop out and the remaining weights are renormalised
      (``missing_paper_groups`` tells which).
    """
    predictions = np.asarray(predictions, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    if predictions.shape != targets.shape or predictions.ndim != 2 or len(words) != len(targets):
        raise ValueError("predictions, targets and words must describe the same clips")
    groups = np.array([group_of(word, vocabulary) for word in words])
    errors = predictions - targets
    squared = np.square(errors)
    per_clip_ok = np.all(np.abs(errors) <= GESTURE_TOLERANCE, axis=1)
    commands = np.array([vocabulary.is_command(word) for word in words], dtype=bool)
    others = groups == OTHER

    per_word_mse = {group: float(squared[groups == group].mean())
                    for group in [*vocabulary.words, OTHER] if np.any(groups == group)}
    weights = {group: paper_weight(group) for group in per_word_mse}
    weighted = (sum(weights[g] * per_word_mse[g] for g in per_word_mse) / sum(weights.values())
                if per_word_mse else None)
    empty = len(words) == 0
    return {
        "rmse": None if empty else float(np.sqrt(squared.mean())),
        "mae": None if empty else float(np.abs(errors).mean()),
        "max_abs_error": None if empty else float(np.abs(errors).max()),
        "per_word_rmse": {group: float(np.sqrt(mse)) for group, mse in per_word_mse.items()},
        "gesture_accuracy": _share(per_clip_ok),
        "command_accuracy": _share(per_clip_ok[commands]),
        "false_activation_rate": _share(np.any(predictions[others] > ACTIVATION_THRESHOLD,
                                               axis=1)),
        "paper_weighted_rmse": None if weighted is None else float(np.sqrt(weighted)),
    }


def node_decisions(predictions: np.ndarray, vocabulary: Vocabulary,
                   max_distance: float = DEFAULT_MAX_DISTANCE,
                   on_uncertain: str = DEFAULT_ON_UNCERTAIN) -> list[Decision]:
    """The node's decision for each output row, by the node's own ``decide``.

    Snapping stays at ``decide``'s default (off, as the node's), so the published
    trajectory is the clamped output itself, as on the hand.
    """
    return [decide(row, vocabulary, max_distance, on_uncertain)
            for row in np.asarray(predictions).reshape(-1, 5)]


def decided_word(decision: Decision) -> str:
    """The word the node acted on, or ``relaxed``/``ignored`` for a rejected output."""
    if decision.decision == "command":
        return decision.nearest_word
    return RELAXED_DECISION if decision.published is not None else IGNORED_DECISION


def commanded_gesture(decision: Decision, vocabulary: Vocabulary) -> np.ndarray | None:
    """The vocabulary gesture the published trajectory stands for (None: nothing published).

    A command stands for its word's trajectory (the raw output only approximates it);
    a relaxed rejection stands for the relaxed hand.
    """
    if decision.decision == "command":
        return vocabulary.trajectory(decision.nearest_word)
    return None if decision.published is None else np.asarray(decision.published)


def decision_metrics(decisions: Sequence[Decision], targets: np.ndarray, words: Sequence[str],
                     vocabulary: Vocabulary,
                     decision_vocabulary: Vocabulary | None = None) -> dict[str, Any]:
    """The ``decision_*`` metrics for the node's decisions on clips saying ``words``:

    - ``decision_accuracy``: share of clips of words that move the hand for which the node
      commands the target's gesture: the decided word's trajectory equals the target word's
      (trajectories, not names, since "five" and "off" are both the relaxed hand).
    - ``decision_per_word_accuracy``: the same per moving word.
    - ``decision_relaxed_accuracy`` / ``decision_relaxed_per_word_accuracy``: the same over
      the vocabulary words whose trajectory is all zero ("five", "off"): right when the
      node publishes the relaxed hand, by a confident "five"/"off" or by the rule relaxing
      an uncertain output. Publishing nothing (``on_uncertain="ignore"``) is wrong for every
      vocabulary word: the hand keeps the previous command instead of the asked one.
    - ``decision_false_activation_rate``: share of ``other`` clips for which the published
      trajectory has a finger above 0.5 (publishing nothing moves no finger).
    - ``decision_counts``: clips per node decision ("command", "uncertain_relaxed",
      "uncertain_ignored"); ``decision_rule``: the ``max_distance`` and ``on_uncertain`` used.

    ``vocabulary`` groups the words and gave ``targets``; ``decision_vocabulary`` (default
    the same) is the one the node decided with, whose trajectories the decided words mean.
    """
    targets = np.asarray(targets, dtype=np.float64)
    if len(decisions) != len(words) or len(targets) != len(words):
        raise ValueError("decisions, targets and words must describe the same clips")
    decided_with = decision_vocabulary or vocabulary
    right = np.zeros(len(words), dtype=bool)
    activated = np.zeros(len(words), dtype=bool)
    for i, (decision, target) in enumerate(zip(decisions, targets, strict=True)):
        gesture = commanded_gesture(decision, decided_with)
        # float32 vocabulary values against float64 targets: equal to well below 1e-6
        right[i] = gesture is not None and bool(np.allclose(gesture, target, rtol=0, atol=1e-6))
        activated[i] = (decision.published is not None
                        and bool(np.any(np.asarray(decision.published) > ACTIVATION_THRESHOLD)))
    listed = np.array([word in vocabulary for word in words], dtype=bool)
    moving = np.array([vocabulary.is_command(word) for word in words], dtype=bool)
    relaxed = listed & ~moving
    word_array = np.array(words, dtype=object)

    def per_word(mask: np.ndarray) -> dict[str, float]:
        return {word: float(right[mask & (word_array == word)].mean())
                for word in vocabulary.words if np.any(mask & (word_array == word))}

    return {
        "decision_accuracy": _share(right[moving]),
        "decision_per_word_accuracy": per_word(moving),
        "decision_relaxed_accuracy": _share(right[relaxed]),
        "decision_relaxed_per_word_accuracy": per_word(relaxed),
        "decision_false_activation_rate": _share(activated[~listed]),
        "decision_counts": {kind: sum(d.decision == kind for d in decisions)
                            for kind in NODE_DECISIONS},
    }


def evaluation_report(predictions: np.ndarray, targets: np.ndarray, words: Sequence[str],
                      vocabulary: Vocabulary, max_distance: float = DEFAULT_MAX_DISTANCE,
                      on_uncertain: str = DEFAULT_ON_UNCERTAIN,
                      decision_vocabulary: Vocabulary | None = None) -> dict[str, Any]:
    """``eval``'s JSON: the metrics, ``n_clips``, and ``baseline_*`` for the all-zero output.

    On real held-out speech the all-zero output already scores RMSE ~0.29 and gesture
    accuracy ~0.87 (most clips want the relaxed hand): quote a figure beside it. The
    ``decision_*`` figures judge the outputs after the node's rule (``max_distance``,
    ``on_uncertain``), decided against ``decision_vocabulary`` (default ``vocabulary``).
    """
    report = trajectory_metrics(predictions, targets, words, vocabulary)
    report["n_clips"] = len(words)
    zeros = np.zeros_like(np.asarray(targets, dtype=np.float64))
    baseline = trajectory_metrics(zeros, targets, words, vocabulary)
    for key in METRIC_KEYS:
        report[f"baseline_{key}"] = baseline[key]
    decided_with = decision_vocabulary or vocabulary
    report["decision_rule"] = {"max_distance": float(max_distance), "on_uncertain": on_uncertain}
    report.update(decision_metrics(
        node_decisions(predictions, decided_with, max_distance, on_uncertain),
        targets, words, vocabulary, decided_with))
    baseline_decisions = decision_metrics(
        node_decisions(zeros, decided_with, max_distance, on_uncertain),
        targets, words, vocabulary, decided_with)
    for key in DECISION_KEYS:
        report[f"baseline_{key}"] = baseline_decisions[key]
    return report
