"""Train a keyword classifier (``keyword_classifier``) exactly as the regressor is trained.

Same ``TrainConfig``, same data folders and speaker-hash splits, same per-epoch plan
(repeats, word balance, unknown and silence shares), same augmentation and feature cache,
same normalisation, same optimiser and learning-rate schedule as
:func:`traj_cnn.training.table1_training.train`; only the network, the loss (cross-entropy over the
vocabulary words + unknown + silence instead of the MSE to a trajectory) and the
checkpoint differ. The kept epoch is chosen by the same validation figure (``select_by``),
computed on the trajectories the vocabulary table gives for the predicted words, so the
two approaches are selected by one rule.

With ``init_checkpoint`` a trained classifier is fine-tuned (all layers), keeping its
feature, normalisation (unless ``renormalise``) and classes, as `speech-hand train
--init` does for the regressor. Writes OUT/classifier.pt, OUT/history.csv and
OUT/train_summary.json.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch.nn import functional
from traj_cnn.datasets.feature_cache import cached_features
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.metrics import trajectory_metrics
from traj_cnn.training.table1_training import (
    TrainConfig,
    _BatchMaker,
    _log,
    _noise_bank,
    load_training_splits,
    run_options,
    silence_pool_features,
    start_epoch,
    stop_reason,
    validation_columns,
    write_history,
)

from peers.keyword_classifier import (
    ARCHITECTURES,
    DSCNN,
    KeywordClassifier,
    KeywordCNN,
    class_names,
    labels_from_targets,
    load_classifier,
    one_hot_targets,
    probabilities_from_normalised,
    save_classifier,
    trajectories_from_probabilities,
)

HISTORY_COLUMNS = ("epoch", "learning_rate", "train_loss", "train_accuracy", "val_word_accuracy",
                   "val_rmse", "val_paper_weighted_rmse", "val_gesture_accuracy",
                   "val_command_accuracy", "val_false_activation_rate", "epoch_seconds", "best")


@dataclasses.dataclass
class ClassifierTrainResult:
    """Where the run wrote its files and how it went."""

    checkpoint_path: pathlib.Path
    best_epoch: int
    best_value: float
    history: list[dict[str, Any]]
    summary: dict[str, Any]


def build_classifier(architecture: str, in_shape: tuple[int, int], n_classes: int,
                     config: TrainConfig) -> torch.nn.Module:
    """The network for ``architecture`` with the run's width and dropout."""
    if architecture == "cnn":
        return KeywordCNN(in_shape, n_classes, conv2_channels=config.conv2_channels,
                          dropout=config.dropout)
    if architecture == "dscnn":
        return DSCNN(in_shape, n_classes, dropout=config.dropout)
    raise TrajCnnError(f"unknown classifier architecture {architecture!r}; choose "
                       f"{', '.join(ARCHITECTURES)}")


def train_classifier(config: TrainConfig, architecture: str,
                     log: Callable[[str], None] = _log) -> ClassifierTrainResult:
    """Train and keep the best epoch; see the module docstring."""
    config.validate()
    if config.freeze_all_but_last:
        raise TrajCnnError("classifier fine-tuning trains every layer; drop "
                           "--freeze-all-but-last")
    init = load_classifier(config.init_checkpoint) if config.init_checkpoint else None
    if init is not None and init.architecture != architecture:
        raise TrajCnnError(f"--init {config.init_checkpoint} is a {init.architecture} "
                           f"classifier, not {architecture}")
    started = time.monotonic()
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    out_dir = pathlib.Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vocabulary = (load_vocabulary(config.vocabulary_path) if init is None
                  or config.vocabulary_path else init.vocabulary)
    names = class_names(vocabulary)
    if init is not None and tuple(init.class_names) != names:
        raise TrajCnnError("the --init classifier has other classes than this vocabulary; "
                           "train it from scratch")
    feature = config.feature if init is None else init.feature_config

    folders, _, repeats, train_data, val_data = load_training_splits(config)
    bank, bank_source = _noise_bank(folders, config.seed)
    train_clean = cached_features(train_data.clips, train_data.waveforms, feature,
                                  config.cache_dir)
    val_clean = cached_features(val_data.clips, val_data.waveforms, feature, config.cache_dir)
    normaliser = (init.normaliser if init is not None and not config.renormalise
                  else FeatureNormaliser.fit(train_clean, config.per_utterance
                                             if init is None else init.normaliser.per_utterance))
    val_inputs = normaliser.apply(val_clean)
    val_targets = np.stack([vocabulary.trajectory(w) for w in val_data.words])
    val_labels = labels_from_targets(one_hot_targets(val_data.words, names), names)
    train_onehot = one_hot_targets(train_data.words, names)

    model = (build_classifier(architecture, feature.shape, len(names), config) if init is None
             else init.model)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate,
                                 weight_decay=config.weight_decay)
    composition, silence_features = silence_pool_features(
        config, feature, train_data, vocabulary, repeats, bank, rng)
    make_batch = _BatchMaker(config, feature, normaliser, train_data, train_clean, train_onehot,
                             bank, silence_features)
    log(f"{architecture}: {sum(p.numel() for p in model.parameters())} parameters, "
        f"{len(names)} classes; training on {len(train_data.clips)} clips, validating on "
        f"{len(val_data.clips)}; noise: {bank_source}")

    history: list[dict[str, Any]] = []
    best_value, best_epoch, without_gain = math.inf, 0, 0
    checkpoint_path = out_dir / "classifier.pt"
    options = run_options(config)
    classifier = KeywordClassifier(model, architecture, feature, normaliser, vocabulary, names)
    for epoch in range(config.epochs):
        epoch_started = time.monotonic()
        learning_rate, epoch_rng, batches = start_epoch(epoch, config, optimiser, train_data,
                                                        vocabulary, repeats)
        model.train()
        loss_sum, correct, seen = 0.0, 0, 0
        for batch in batches:
            inputs, targets = make_batch(batch, epoch_rng)
            labels = torch.from_numpy(labels_from_targets(targets.numpy(), names))
            logits = model(inputs)
            loss = functional.cross_entropy(logits, labels)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            loss_sum += loss.item() * len(batch)
            correct += int((logits.argmax(dim=1) == labels).sum())
            seen += len(batch)
        probabilities = probabilities_from_normalised(model, val_inputs)
        predictions = trajectories_from_probabilities(probabilities, names, vocabulary)
        metrics = trajectory_metrics(predictions, val_targets, val_data.words, vocabulary)
        row: dict[str, Any] = {
            "epoch": epoch + 1, "learning_rate": learning_rate,
            "train_loss": loss_sum / seen, "train_accuracy": correct / seen,
            "val_word_accuracy": float(np.mean(probabilities.argmax(axis=1) == val_labels)),
            **validation_columns(metrics),
            "epoch_seconds": time.monotonic() - epoch_started, "best": 0,
        }
        value = row[config.select_by]
        if value is not None and value < best_value:
            best_value, best_epoch, without_gain = value, epoch + 1, 0
            row["best"] = 1
            classifier.metrics = {"best_epoch": best_epoch, "selected_by": config.select_by,
                                  "validation": metrics, "options": options,
                                  "epoch_composition": composition}
            save_classifier(checkpoint_path, classifier)
        else:
            without_gain += 1
        history.append(row)
        write_history(out_dir / "history.csv", history, HISTORY_COLUMNS)
        log(f"{architecture} epoch {epoch + 1}/{config.epochs}: loss {row['train_loss']:.4f} "
            f"train acc {row['train_accuracy']:.3f} val word acc {row['val_word_accuracy']:.3f} "
            f"val RMSE {row['val_rmse']:.4f} paper-weighted "
            f"{row['val_paper_weighted_rmse']:.4f} {row['epoch_seconds']:.1f} s"
            + ("  *kept*" if row["best"] else ""))
        reason = stop_reason(config, without_gain, started)
        if reason:
            log(f"stopping: {reason}")
            break
    summary = {"checkpoint": str(checkpoint_path), "architecture": architecture,
               "best_epoch": best_epoch, "selected_by": config.select_by,
               "best_value": best_value, "epochs_run": len(history),
               "training_seconds": time.monotonic() - started,
               "torch_threads": torch.get_num_threads(), "epoch_composition": composition,
               "options": options}
    (out_dir / "train_summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return ClassifierTrainResult(checkpoint_path, best_epoch, best_value, history, summary)
