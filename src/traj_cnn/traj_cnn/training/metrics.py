"""The project's accuracy metrics for predicted 5-finger trajectories.

All errors are over every finger of every clip. ``other`` groups every word the
vocabulary does not list (and silence): their target is the relaxed hand.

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

A figure with no clips to measure it on (e.g. command accuracy on a set of unknown
words only) is ``None``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from traj_cnn.runtime.vocabulary import Vocabulary

OTHER = "other"
GESTURE_TOLERANCE = 0.25
ACTIVATION_THRESHOLD = 0.5
PAPER_VALIDATION_COUNTS = {"zero": 384, "one": 351, "two": 345, "three": 356, "four": 373,
                           "five": 367, "on": 363, "off": 373, OTHER: 7069}
PAPER_RMSE = 0.119
METRIC_KEYS = ("rmse", "mae", "max_abs_error", "per_word_rmse", "gesture_accuracy",
               "command_accuracy", "false_activation_rate", "paper_weighted_rmse")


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
    """The metrics above for predictions and targets (clips x 5) of clips saying ``words``."""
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


def evaluation_report(predictions: np.ndarray, targets: np.ndarray, words: Sequence[str],
                      vocabulary: Vocabulary) -> dict[str, Any]:
    """``eval``'s JSON: the metrics, ``n_clips``, and ``baseline_*`` for the all-zero output.

    On real held-out speech the all-zero output already scores RMSE ~0.29 and gesture
    accuracy ~0.87 (most clips want the relaxed hand): quote a figure beside it.
    """
    report = trajectory_metrics(predictions, targets, words, vocabulary)
    report["n_clips"] = len(words)
    baseline = trajectory_metrics(np.zeros_like(np.asarray(targets, dtype=np.float64)),
                                  targets, words, vocabulary)
    for key in METRIC_KEYS:
        report[f"baseline_{key}"] = baseline[key]
    return report
