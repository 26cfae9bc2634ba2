"""The usual alternative to the paper's regressor: a keyword classifier plus a look-up table.

speech -> feature -> classifier -> one of {vocabulary words, unknown, silence} -> the
vocabulary's trajectory for that word (unknown and silence: the relaxed hand). It is what
the paper's authors did before the end-to-end regressor, and what most keyword-spotting
products do. Two networks, on exactly the regressor's features and normalisation:

- ``KeywordCNN``: the Table I trunk of :class:`traj_cnn.runtime.model.TrajCNN` (same layers,
  same geometry for any input size), with a softmax head over the classes in place of
  the 5-unit ReLU regression head;
- ``DSCNN``: the depthwise-separable CNN of "Hello Edge" (Zhang et al. 2017, DS-CNN-S:
  a 64-channel strided convolution, then four depthwise 3x3 + pointwise 1x1 blocks, each
  with batch norm and ReLU, global average pooling and one dense layer), the small
  keyword-spotting network the microcontroller literature benchmarks against.

Both output logits; ``trajectories_from_probabilities`` is the table step. A checkpoint
(``save_classifier`` / ``load_classifier``) holds the architecture and its arguments,
the weights, the feature configuration, the normaliser, the vocabulary and the class
names, read back with ``weights_only=True`` like the regressor's.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import atomic_torch_save
from traj_cnn.runtime.features import FeatureConfig, compute_features_batch
from traj_cnn.runtime.model import add_table1_trunk, geometry_for, glorot_uniform, table1_trunk
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.vocabulary import Vocabulary

UNKNOWN_CLASS = "_unknown_"
SILENCE_CLASS = "_silence_"
ARCHITECTURES = ("cnn", "dscnn")
CLASSIFIER_FORMAT = "speech-hand/keyword_classifier checkpoint"
CLASSIFIER_VERSION = 1


def class_names(vocabulary: Vocabulary) -> tuple[str, ...]:
    """The classifier's classes: the vocabulary words in order, then unknown and silence."""
    return (*vocabulary.words, UNKNOWN_CLASS, SILENCE_CLASS)


def class_of(word: str, names: Sequence[str]) -> str:
    """The class of a clip's word (a folder name): itself, silence, or unknown."""
    if word in names:
        return word
    return SILENCE_CLASS if word.strip("_") == SILENCE_CLASS.strip("_") else UNKNOWN_CLASS


def one_hot_targets(words: Sequence[str], names: Sequence[str]) -> np.ndarray:
    """One row per clip, one column per class (float32).

    The training batches fill generated silence clips with all-zero rows (the regressor's
    relaxed hand); ``labels_from_targets`` reads such a row as the silence class.
    """
    index = {name: column for column, name in enumerate(names)}
    targets = np.zeros((len(words), len(names)), dtype=np.float32)
    for row, word in enumerate(words):
        targets[row, index[class_of(word, names)]] = 1.0
    return targets


def labels_from_targets(targets: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """Class indices of one-hot rows; an all-zero row is silence."""
    values = np.asarray(targets)
    labels = np.argmax(values, axis=1)
    labels[values.sum(axis=1) == 0] = list(names).index(SILENCE_CLASS)
    return labels.astype(np.int64)


def trajectories_from_probabilities(probabilities: np.ndarray, names: Sequence[str],
                                    vocabulary: Vocabulary,
                                    min_confidence: float = 0.0) -> np.ndarray:
    """The table step: the most probable class's trajectory, relaxed for unknown/silence.

    A top probability below ``min_confidence`` also gives the relaxed hand (the usual
    keyword-spotting rejection threshold; 0 = plain argmax).
    """
    values = np.asarray(probabilities, dtype=np.float64)
    best = np.argmax(values, axis=1)
    trajectories = np.zeros((len(values), 5), dtype=np.float32)
    for row, column in enumerate(best):
        if values[row, column] >= min_confidence:
            trajectories[row] = vocabulary.trajectory(names[column])
    return trajectories


def probabilities_from_normalised(model: nn.Module, inputs: np.ndarray,
                                  batch_size: int = 256) -> np.ndarray:
    """Eval-mode softmax of a classifier over normalised features, in batches."""
    model.eval()
    outputs = []
    with torch.inference_mode():
        for start in range(0, len(inputs), batch_size):
            batch = torch.from_numpy(np.ascontiguousarray(inputs[start:start + batch_size]))
            outputs.append(torch.softmax(model(batch), dim=1).numpy())
    return np.concatenate(outputs) if outputs else np.zeros((0, 0), dtype=np.float32)


class KeywordCNN(nn.Module):
    """Table I's trunk (conv-ReLU-pool-BN twice, dense 64, dropout) with a softmax head.

    The layers and their sizes are those of ``TrajCNN`` for the same input and
    ``conv2_channels``; only the last dense layer differs (``n_classes`` logits, no ReLU).
    """

    def __init__(self, in_shape: tuple[int, int], n_classes: int, conv2_channels: int = 256,
                 dropout: float = 0.5, conv1_channels: int = 8, dense_units: int = 64) -> None:
        super().__init__()
        if n_classes < 2:
            raise TrajCnnError("a classifier needs at least two classes")
        self.in_shape = (int(in_shape[0]), int(in_shape[1]))
        self.arguments = {"in_shape": list(self.in_shape), "n_classes": n_classes,
                          "conv2_channels": conv2_channels, "dropout": dropout,
                          "conv1_channels": conv1_channels, "dense_units": dense_units}
        add_table1_trunk(self, geometry_for(self.in_shape), conv1_channels, conv2_channels)
        with torch.no_grad():  # geometry_for makes this Table I's 2 x 3 map
            flat = table1_trunk(self, torch.zeros(1, 1, *self.in_shape)).shape[1]
        self.dense1 = nn.Linear(flat, dense_units)
        self.dropout = nn.Dropout(dropout)
        self.dense2 = nn.Linear(dense_units, n_classes)
        glorot_uniform((self.conv1, self.conv2, self.dense1, self.dense2))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(batch, rows, frames) or (batch, 1, rows, frames) -> (batch, n_classes) logits."""
        x = features.unsqueeze(1) if features.dim() == 3 else features
        x = self.dropout(functional.relu(self.dense1(table1_trunk(self, x))))
        return self.dense2(x)


class DSCNN(nn.Module):
    """Hello Edge's DS-CNN (small: 64 channels, 4 depthwise-separable blocks).

    The first convolution spans 4 rows x 10 frames with stride 2 in both (the paper's
    10 time x 4 frequency kernel on 10 MFCCs; on 40 log-mel bands or 129 spectrogram
    rows it covers proportionally less of the spectrum, as in the paper's larger
    variants), padded by 1 row and 5 frames each side, so its maps are
    floor(rows / 2) x ceil(frames / 2) (20 x 36 for 40 log-mel bands x 71 frames); the
    depthwise 3 x 3 convolutions keep that size.
    """

    def __init__(self, in_shape: tuple[int, int], n_classes: int, channels: int = 64,
                 blocks: int = 4, dropout: float = 0.2) -> None:
        super().__init__()
        if n_classes < 2 or channels < 1 or blocks < 1:
            raise TrajCnnError("DS-CNN needs >= 2 classes, >= 1 channel and >= 1 block")
        self.in_shape = (int(in_shape[0]), int(in_shape[1]))
        self.arguments = {"in_shape": list(self.in_shape), "n_classes": n_classes,
                          "channels": channels, "blocks": blocks, "dropout": dropout}
        self.stem = nn.Conv2d(1, channels, (4, 10), stride=(2, 2), padding=(1, 5))
        self.stem_norm = nn.BatchNorm2d(channels)
        layers: list[nn.Module] = []
        for _ in range(blocks):
            layers += [nn.Conv2d(channels, channels, 3, padding=1, groups=channels),
                       nn.BatchNorm2d(channels), nn.ReLU(),
                       nn.Conv2d(channels, channels, 1), nn.BatchNorm2d(channels), nn.ReLU()]
        self.blocks = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.dropout = nn.Dropout(dropout)
        self.classifier = nn.Linear(channels, n_classes)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(batch, rows, frames) or (batch, 1, rows, frames) -> (batch, n_classes) logits."""
        x = features.unsqueeze(1) if features.dim() == 3 else features
        x = functional.relu(self.stem_norm(self.stem(x)))
        x = self.blocks(x)
        x = self.dropout(torch.flatten(self.pool(x), 1))
        return self.classifier(x)


def build_model(architecture: str, arguments: Mapping[str, Any]) -> nn.Module:
    """A fresh ``KeywordCNN`` ('cnn') or ``DSCNN`` ('dscnn') from its stored arguments."""
    values = dict(arguments)
    values["in_shape"] = tuple(values["in_shape"])
    if architecture == "cnn":
        return KeywordCNN(**values)
    if architecture == "dscnn":
        return DSCNN(**values)
    raise TrajCnnError(f"unknown classifier architecture {architecture!r}; choose "
                       f"{', '.join(ARCHITECTURES)}")


@dataclasses.dataclass
class KeywordClassifier:
    """A trained classifier with what it needs to read clips the way it was trained."""

    model: nn.Module
    architecture: str
    feature_config: FeatureConfig
    normaliser: FeatureNormaliser
    vocabulary: Vocabulary
    class_names: tuple[str, ...]
    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    path: pathlib.Path | None = None

    def probabilities_from_features(self, features: np.ndarray,
                                    batch_size: int = 256) -> np.ndarray:
        """Un-normalised features (clips x rows x frames) -> class probabilities."""
        return probabilities_from_normalised(self.model, self.normaliser.apply(features),
                                             batch_size)

    def probabilities_from_waveforms(self, waveforms: np.ndarray) -> np.ndarray:
        """Prepared waveforms (clips x 16000, int16 scale) -> class probabilities."""
        return self.probabilities_from_features(
            compute_features_batch(np.asarray(waveforms, dtype=np.float64), self.feature_config))

    def trajectories_from_waveforms(self, waveforms: np.ndarray,
                                    min_confidence: float = 0.0) -> np.ndarray:
        """Prepared waveforms -> trajectories through the vocabulary table."""
        return trajectories_from_probabilities(self.probabilities_from_waveforms(waveforms),
                                               self.class_names, self.vocabulary,
                                               min_confidence)


def save_classifier(path: str | os.PathLike[str], classifier: KeywordClassifier) -> pathlib.Path:
    """Write a classifier checkpoint atomically; return its path."""
    target = pathlib.Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CLASSIFIER_FORMAT,
        "version": CLASSIFIER_VERSION,
        "architecture": classifier.architecture,
        "arguments": json.loads(json.dumps(classifier.model.arguments)),
        "state_dict": {k: v.detach().clone().cpu()
                       for k, v in classifier.model.state_dict().items()},
        "feature_config": classifier.feature_config.to_dict(),
        "normalisation": classifier.normaliser.to_dict(),
        "vocabulary": classifier.vocabulary.to_dict(),
        "class_names": list(classifier.class_names),
        "metrics": json.loads(json.dumps(classifier.metrics, default=float)),
    }
    return atomic_torch_save(payload, target)


def load_classifier(path: str | os.PathLike[str]) -> KeywordClassifier:
    """Read a checkpoint written by ``save_classifier``; TrajCnnError if it is not one."""
    source = pathlib.Path(path)
    hint = "train one with bench/train_peers.py (see bench/README.md)"
    if not source.is_file():
        raise TrajCnnError(f"classifier checkpoint {source} does not exist; {hint}")
    try:
        payload = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises pickle, zip and runtime errors alike
        raise TrajCnnError(f"{source} is not a readable classifier checkpoint "
                           f"({type(error).__name__}); {hint}") from None
    if not isinstance(payload, dict) or payload.get("format") != CLASSIFIER_FORMAT:
        raise TrajCnnError(f"{source} is not a keyword classifier checkpoint; {hint}")
    if payload.get("version") != CLASSIFIER_VERSION:
        raise TrajCnnError(f"{source} is classifier version {payload.get('version')}, this "
                           f"code reads {CLASSIFIER_VERSION}; retrain it")
    model = build_model(payload["architecture"], payload["arguments"])
    model.load_state_dict(payload["state_dict"], strict=True)
    model.eval()
    return KeywordClassifier(
        model=model, architecture=payload["architecture"],
        feature_config=FeatureConfig.from_dict(payload["feature_config"]),
        normaliser=FeatureNormaliser.from_dict(payload["normalisation"]),
        vocabulary=Vocabulary.from_dict(payload["vocabulary"]),
        class_names=tuple(payload["class_names"]), metrics=dict(payload.get("metrics") or {}),
        path=source)
