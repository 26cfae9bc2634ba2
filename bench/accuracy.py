"""Accuracy of the regressor and its peers on the held-out real and synthetic sets.

    .venv/bin/python bench/accuracy.py [--skip-sphinx]

Rows: the all-zero output; the shipped default regressor, raw (what `speech-hand eval`
scores) and after the node's safety rule (nearest gesture within 0.4, else relaxed);
the bench-trained regressors at second-conv widths 32/128/256; the CNN-trunk and DS-CNN
classifiers -> vocabulary table, plain argmax and with a softmax-confidence rejection
threshold tuned on the real validation split; PocketSphinx keyword spotting (threshold tuned on the
real validation split) and free dictation -> vocabulary table. Every figure is
``traj_cnn.training.metrics.trajectory_metrics``, the definitions of `speech-hand eval`.
Writes bench/results/accuracy.json and accuracy.md. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import pathlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from benchmark_inputs import (
    CLASSIFIER_ARCHITECTURES,
    REGRESSOR_WIDTHS,
    RESULTS_DIR,
    TABLE1_MODEL,
    HeldOutSet,
    default_recipe,
    fmt,
    heldout_sets,
    machine_notes,
    peer_checkpoint,
    real_validation_set,
    write_json,
)
from peers.keyword_classifier import (
    KeywordClassifier,
    load_classifier,
    trajectories_from_probabilities,
)
from peers.sphinx_recognizer import SphinxWordRecognizer
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.trajectory_decision import decide
from traj_cnn.training.metrics import PAPER_RMSE, trajectory_metrics

KWS_THRESHOLDS = (1e-10, 1e-5, 1e-2, 1e0, 1e2, 1e3, 1e5, 1e7, 1e10, 1e15)
CONFIDENCE_THRESHOLDS = (0.0, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)
NODE_MAX_DISTANCE = 0.4  # traj_cnn_node's default safety rule
TABLE_KEYS = ("rmse", "max_abs_error", "gesture_accuracy", "command_accuracy",
              "false_activation_rate", "paper_weighted_rmse")


def score(predictions: np.ndarray, data: HeldOutSet) -> dict[str, Any]:
    """`speech-hand eval`'s metrics for predictions on a held-out set."""
    metrics = trajectory_metrics(predictions, data.targets, data.words, data.vocabulary)
    metrics["n_clips"] = len(data.clips)
    return metrics


def with_safety_rule(predictions: np.ndarray, data: HeldOutSet) -> np.ndarray:
    """What the node publishes in utterance mode (relaxed when not confidently a gesture)."""
    return np.stack([decide(row, data.vocabulary, NODE_MAX_DISTANCE, "relax").published
                     for row in predictions])


def tune_keyword_threshold(validation: HeldOutSet, log: Callable[[str], None]) -> tuple[
        float, list[dict[str, Any]]]:
    """The KWS threshold with the lowest paper-weighted RMSE on the real validation split."""
    trials = []
    for threshold in KWS_THRESHOLDS:
        recognizer = SphinxWordRecognizer(validation.vocabulary, "keywords", threshold)
        metrics = score(recognizer.trajectories(validation.waveforms), validation)
        trials.append({"kws_threshold": threshold, **{k: metrics[k] for k in TABLE_KEYS}})
        log(f"  kws threshold {threshold:.0e}: validation paper-weighted RMSE "
            f"{metrics['paper_weighted_rmse']:.4f}, command acc "
            f"{fmt(metrics['command_accuracy'])}, false act "
            f"{fmt(metrics['false_activation_rate'])}")
    best = min(trials, key=lambda t: t["paper_weighted_rmse"])
    return float(best["kws_threshold"]), trials


def tune_min_confidence(classifier: KeywordClassifier, validation: HeldOutSet) -> tuple[
        float, list[dict[str, Any]]]:
    """The rejection threshold with the lowest validation paper-weighted RMSE (ties: higher)."""
    probabilities = classifier.probabilities_from_waveforms(validation.waveforms)
    trials = []
    for threshold in CONFIDENCE_THRESHOLDS:
        predictions = trajectories_from_probabilities(probabilities, classifier.class_names,
                                                      classifier.vocabulary, threshold)
        metrics = score(predictions, validation)
        trials.append({"min_confidence": threshold, **{k: metrics[k] for k in TABLE_KEYS}})
    best = min(trials, key=lambda t: (round(t["paper_weighted_rmse"], 6), -t["min_confidence"]))
    return float(best["min_confidence"]), trials


def main() -> int:
    """Score every approach that is available; write the JSON and markdown."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-sphinx", action="store_true", help="leave PocketSphinx out")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR / "accuracy")
    args = parser.parse_args()

    def log(message: str) -> None:
        print(message, flush=True)

    recipe = default_recipe()
    sets = heldout_sets(recipe)
    log(f"recipe: {recipe.source}; sets: " + ", ".join(f"{s.name} {len(s.clips)} clips"
                                                       for s in sets))
    validation = real_validation_set(recipe)
    rows: list[dict[str, Any]] = []

    def add(name: str, approach: str, predict: Callable[[HeldOutSet], np.ndarray],
            **extra: Any) -> None:
        started = time.monotonic()
        results = {data.name: score(predict(data), data) for data in sets}
        rows.append({"name": name, "approach": approach, "results": results,
                     "scoring_seconds": time.monotonic() - started, **extra})
        log(f"{name}: " + "; ".join(
            f"{set_name} paper-weighted RMSE {fmt(r['paper_weighted_rmse'])} command acc "
            f"{fmt(r['command_accuracy'])} false act {fmt(r['false_activation_rate'])}"
            for set_name, r in results.items()))

    add("all-zero output", "baseline", lambda data: np.zeros((len(data.clips), 5)))
    if TABLE1_MODEL.is_file():
        shipped = TrajectoryPredictor.from_checkpoint(TABLE1_MODEL, num_threads=1)
        add("shipped default regressor", "regressor (results/table1_logmel_model.pt)",
            lambda data: shipped.predict_waveforms(data.waveforms),
            conv2_channels=shipped.model.conv2_channels,
            parameters=shipped.model.trainable_parameter_count())
        add("shipped default regressor + node safety rule",
            f"regressor, nearest gesture within {NODE_MAX_DISTANCE} else relaxed",
            lambda data: with_safety_rule(shipped.predict_waveforms(data.waveforms), data),
            conv2_channels=shipped.model.conv2_channels)
    for width in REGRESSOR_WIDTHS:
        path = peer_checkpoint(f"regressor-c{width}")
        if path is None:
            log(f"skipping regressor c{width}: not trained (run bench/train_peers.py)")
            continue
        predictor = TrajectoryPredictor.from_checkpoint(path, num_threads=1)
        add(f"regressor conv2={width}", "regressor (bench-trained, the default model's two stages)",
            lambda data, p=predictor: p.predict_waveforms(data.waveforms),
            conv2_channels=width, parameters=predictor.model.trainable_parameter_count(),
            best_epoch=predictor.checkpoint.metrics.get("best_epoch"), checkpoint=str(path))
    for architecture in CLASSIFIER_ARCHITECTURES:
        path = peer_checkpoint(f"classifier-{architecture}")
        if path is None:
            log(f"skipping classifier {architecture}: not trained (run train_peers.py)")
            continue
        classifier = load_classifier(path)
        label = {"cnn": "CNN-trunk classifier -> table",
                 "dscnn": "DS-CNN classifier -> table"}[architecture]
        parameters = sum(p.numel() for p in classifier.model.parameters())
        add(label, "keyword classifier (bench-trained, the same two stages) + vocabulary table",
            lambda data, c=classifier: c.trajectories_from_waveforms(data.waveforms),
            parameters=parameters, best_epoch=classifier.metrics.get("best_epoch"),
            checkpoint=str(path))
        confidence, trials = tune_min_confidence(classifier, validation)
        add(f"{label}, confidence >= {confidence:g}",
            "top softmax probability below the threshold (tuned on real validation) relaxes",
            lambda data, c=classifier, t=confidence: c.trajectories_from_waveforms(
                data.waveforms, t), parameters=parameters, confidence_tuning=trials)
    sphinx: dict[str, Any] = {}
    if not args.skip_sphinx:
        log(f"tuning the PocketSphinx keyword threshold on {len(validation.clips)} real "
            "validation clips")
        threshold, trials = tune_keyword_threshold(validation, log)
        sphinx = {"kws_threshold": threshold, "tuning": trials,
                  "tuned_on": validation.description}
        keywords = SphinxWordRecognizer(validation.vocabulary, "keywords", threshold)
        add("PocketSphinx keyword spotting -> table",
            f"vocabulary keyphrases, threshold {threshold:.0e} (tuned on real validation)",
            lambda data: keywords.trajectories(data.waveforms))
        dictation = SphinxWordRecognizer(validation.vocabulary, "dictation")
        add("PocketSphinx free dictation -> table",
            "en-us trigram LM; first vocabulary word in the hypothesis",
            lambda data: dictation.trajectories(data.waveforms))

    report = {"recipe_source": recipe.source, "recipe": recipe.describe(),
              "sets": {s.name: {"description": s.description, "n_clips": len(s.clips)}
                       for s in sets},
              "paper_rmse": PAPER_RMSE, "rows": rows, "pocketsphinx": sphinx,
              "machine": machine_notes()}
    write_json(args.out.with_suffix(".json"), report)
    args.out.with_suffix(".md").write_text(markdown(report))
    log(f"wrote {args.out.with_suffix('.json')} and .md")
    return 0


def markdown(report: dict[str, Any]) -> str:
    """One table per held-out set."""
    lines = ["# Accuracy: regressor vs. peers", "",
             f"Recipe: {report['recipe_source']}. Metrics as `speech-hand eval` "
             "(traj_cnn.training.metrics); the paper reports RMSE "
             f"{report['paper_rmse']} on its own validation set.", ""]
    for set_name, about in report["sets"].items():
        lines += [f"## Held-out {set_name}: {about['description']}, {about['n_clips']} clips",
                  "", "| approach | params | RMSE | max abs err | gesture acc | command acc | "
                      "false act. | paper-weighted RMSE |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for row in report["rows"]:
            result = row["results"][set_name]
            cells = [fmt(result[key]) for key in TABLE_KEYS]
            params = f"{row['parameters']:,}" if row.get("parameters") else "-"
            lines.append(f"| {row['name']} | {params} | " + " | ".join(cells) + " |")
        lines.append("")
    if report["pocketsphinx"]:
        lines.append(f"PocketSphinx keyword threshold {report['pocketsphinx']['kws_threshold']:.0e}"
                     f", tuned on {report['pocketsphinx']['tuned_on']}.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
