"""Evaluate a checkpoint on a split of Speech Commands-layout folders.

The predictions go through ``TrajectoryPredictor`` (the node's own path), in batches;
the report is ``metrics.evaluation_report``'s. By default the split percentages are the
ones the checkpoint was trained with, so ``testing`` is the speakers its training held
out; a folder of speakers never seen at all is evaluated with split ``all``.

Each clip is also judged as the node judges it: its output goes through the node's
``decide`` against the model's own vocabulary (the node's), with the node's defaults
unless told otherwise, and the report's ``decision_*`` figures score what that publishes.
"""

from __future__ import annotations

import csv
import dataclasses
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from node_common.hand_graph import FINGER_NAMES

from traj_cnn.datasets.speech_commands import Clip, SpeechCommandsFolder, load_waveforms
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.trajectory_decision import (
    DEFAULT_MAX_DISTANCE,
    DEFAULT_ON_UNCERTAIN,
    Decision,
)
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.training.metrics import (
    decided_word,
    evaluation_report,
    group_of,
    missing_paper_groups,
    node_decisions,
)


@dataclasses.dataclass
class Evaluation:
    """The report plus what it was computed on."""

    report: dict[str, Any]
    clips: list[Clip]
    predictions: np.ndarray
    targets: np.ndarray
    vocabulary: Vocabulary
    missing_groups: list[str]
    decisions: list[Decision] = dataclasses.field(default_factory=list)  # the node's, per clip


def split_percentages(predictor: TrajectoryPredictor) -> tuple[float, float]:
    """(validation, testing) percentages the checkpoint was trained with (10, 10 if unknown)."""
    recorded = predictor.checkpoint.metrics.get("data", {}).get("split_percent", {})
    return float(recorded.get("validation", 10.0)), float(recorded.get("testing", 10.0))


def evaluate(predictor: TrajectoryPredictor, data_dirs: Sequence[pathlib.Path], split: str,
             vocabulary: Vocabulary | None = None, validation_percent: float | None = None,
             testing_percent: float | None = None, batch_size: int = 256,
             max_distance: float = DEFAULT_MAX_DISTANCE,
             on_uncertain: str = DEFAULT_ON_UNCERTAIN) -> Evaluation:
    """Predict every clip of ``split`` and score it against ``vocabulary``'s trajectories.

    The node decides with the model's vocabulary whatever ``vocabulary`` scores against,
    so the decisions do too; ``max_distance`` and ``on_uncertain`` are the node's rule.
    """
    vocabulary = vocabulary or predictor.vocabulary
    trained_validation, trained_testing = split_percentages(predictor)
    folders = [SpeechCommandsFolder(
        d, trained_validation if validation_percent is None else validation_percent,
        trained_testing if testing_percent is None else testing_percent) for d in data_dirs]
    clips = [clip for folder in folders for clip in folder.split(split)]
    predictions = np.zeros((len(clips), 5), dtype=np.float32)
    for start in range(0, len(clips), batch_size):
        chunk = clips[start:start + batch_size]
        waveforms = load_waveforms(chunk).astype(np.float64)
        predictions[start:start + len(chunk)] = predictor.predict_waveforms(waveforms)
    words = [clip.word for clip in clips]
    targets = (np.stack([vocabulary.trajectory(word) for word in words]) if clips
               else np.zeros((0, 5), dtype=np.float32))
    report = evaluation_report(predictions, targets, words, vocabulary, max_distance,
                               on_uncertain, predictor.vocabulary)
    report["decision_grids"] = predictor.decision_grids
    decisions = node_decisions(predictions, predictor.vocabulary, max_distance, on_uncertain)
    return Evaluation(report, clips, predictions, targets, vocabulary,
                      missing_paper_groups(words, vocabulary), decisions)


PER_CLIP_COLUMNS = ("file", "word", "group", *(f"target_{f}" for f in FINGER_NAMES),
                    *(f"predicted_{f}" for f in FINGER_NAMES), "decided_word",
                    *(f"published_{f}" for f in FINGER_NAMES), "nearest_word",
                    "nearest_distance", "decision")


def write_per_clip_csv(evaluation: Evaluation, path: pathlib.Path) -> None:
    """One row per clip: file, word, group, the five targets and predictions, then the node's
    decision: decided word (or relaxed/ignored), published trajectory (empty when nothing is
    published), nearest word, its distance and the decision. The decision columns come last
    so readers of the older 13-column file still find theirs by position."""
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(PER_CLIP_COLUMNS)
        for clip, target, predicted, decision in zip(
                evaluation.clips, evaluation.targets, evaluation.predictions,
                evaluation.decisions, strict=True):
            published = ([""] * len(FINGER_NAMES) if decision.published is None
                         else [f"{v:.4f}" for v in decision.published])
            writer.writerow([str(clip.path), clip.word, group_of(clip.word, evaluation.vocabulary),
                             *(f"{v:.3f}" for v in target), *(f"{v:.4f}" for v in predicted),
                             decided_word(decision), *published, decision.nearest_word,
                             f"{decision.distance:.4f}", decision.decision])


def format_report(report: dict[str, Any]) -> str:
    """A human-readable table of the model's figures beside the all-zero baseline's."""

    def show(value: Any) -> str:
        return "n/a" if value is None else f"{value:.4f}"

    lines = [f"{'metric':<24}{'model':>10}{'all-zero':>10}"]
    for key in ("rmse", "paper_weighted_rmse", "mae", "max_abs_error", "gesture_accuracy",
                "command_accuracy", "false_activation_rate"):
        lines.append(f"{key:<24}{show(report[key]):>10}{show(report['baseline_' + key]):>10}")
    lines.append("per-word RMSE (model / all-zero):")
    for word, value in report["per_word_rmse"].items():
        lines.append(f"  {word:<22}{show(value):>10}"
                     f"{show(report['baseline_per_word_rmse'].get(word)):>10}")
    lines.append(f"clips: {report['n_clips']}")
    lines.extend(_format_decisions(report, show))
    return "\n".join(lines)


def _format_decisions(report: dict[str, Any], show: Callable[[Any], str]) -> list[str]:
    """The decision section: what the node would publish, judged like the table above."""
    rule = report["decision_rule"]
    counts = report["decision_counts"]
    lines = [f"node decision (max_distance {rule['max_distance']:g}, on_uncertain "
             f"{rule['on_uncertain']}):",
             f"{'metric':<24}{'model':>10}{'all-zero':>10}"]
    for key, label in (("decision_accuracy", "decision_accuracy"),
                       ("decision_relaxed_accuracy", "relaxed_words_accuracy"),
                       ("decision_false_activation_rate", "false_activation_rate")):
        lines.append(f"{label:<24}{show(report[key]):>10}{show(report['baseline_' + key]):>10}")
    for key, title in (("decision_per_word_accuracy", "moving words"),
                       ("decision_relaxed_per_word_accuracy", "relaxed-hand words")):
        lines.append(f"decision accuracy per word, {title} (model / all-zero):")
        for word, value in report[key].items():
            lines.append(f"  {word:<22}{show(value):>10}"
                         f"{show(report['baseline_' + key].get(word)):>10}")
    lines.append("decisions: " + ", ".join(f"{kind} {n}" for kind, n in counts.items()))
    return lines
