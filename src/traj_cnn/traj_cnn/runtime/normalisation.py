"""Feature normalisation, fitted on the training set and stored with the model.

Two steps, in this order:

1. optional per-utterance normalisation, which needs no statistics: ``gain`` subtracts
   the clip's mean log value (a loudness change is an additive constant in the log
   domain, so this makes the feature independent of microphone gain), ``cmvn``
   subtracts each row's mean over time and divides by its standard deviation (cepstral
   mean and variance normalisation, which also removes a fixed channel colour);
2. per-row (per frequency, mel band or coefficient) mean and standard deviation
   measured on the training set, so every input row has zero mean and unit variance.

Inference applies exactly the stored steps, so the network sees what it was trained on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from traj_cnn.errors import TrajCnnError

PER_UTTERANCE_MODES = ("none", "gain", "cmvn")
_STD_FLOOR = 1e-3


def normalise_per_utterance(features: np.ndarray, mode: str) -> np.ndarray:
    """Step 1 on features (..., rows, frames); returns float32."""
    if mode == "none":
        return np.asarray(features, dtype=np.float32)
    values = np.asarray(features, dtype=np.float64)
    if mode == "gain":
        return (values - values.mean(axis=(-2, -1), keepdims=True)).astype(np.float32)
    if mode == "cmvn":
        centred = values - values.mean(axis=-1, keepdims=True)
        spread = np.maximum(centred.std(axis=-1, keepdims=True), _STD_FLOOR)
        return (centred / spread).astype(np.float32)
    raise TrajCnnError(
        f"unknown per-utterance normalisation {mode!r}; choose {', '.join(PER_UTTERANCE_MODES)}"
    )


@dataclasses.dataclass
class FeatureNormaliser:
    """Per-utterance mode plus per-row training-set mean and std (arrays of length rows)."""

    mean: np.ndarray
    std: np.ndarray
    per_utterance: str = "none"

    def __post_init__(self) -> None:
        self.mean = np.asarray(self.mean, dtype=np.float32).reshape(-1)
        self.std = np.asarray(self.std, dtype=np.float32).reshape(-1)
        if self.mean.shape != self.std.shape or np.any(self.std <= 0):
            raise TrajCnnError("normalisation needs one positive std per mean; retrain the model")
        if self.per_utterance not in PER_UTTERANCE_MODES:
            raise TrajCnnError(
                f"unknown per-utterance normalisation {self.per_utterance!r}; choose "
                f"{', '.join(PER_UTTERANCE_MODES)}"
            )
        self._mean_column = self.mean[:, None]
        self._inverse_std_column = (1.0 / self.std)[:, None]

    @classmethod
    def fit(cls, features: np.ndarray, per_utterance: str = "none",
            chunk: int = 2048) -> FeatureNormaliser:
        """Measure the per-row statistics of training features (clips, rows, frames)."""
        if len(features) == 0:
            raise TrajCnnError("cannot fit the normalisation on an empty training set")
        rows = features.shape[1]
        total = np.zeros(rows)
        total_square = np.zeros(rows)
        count = 0
        for start in range(0, len(features), chunk):
            block = normalise_per_utterance(features[start:start + chunk], per_utterance)
            block = block.astype(np.float64)
            total += block.sum(axis=(0, 2))
            total_square += np.square(block).sum(axis=(0, 2))
            count += block.shape[0] * block.shape[2]
        mean = total / count
        variance = np.maximum(total_square / count - mean**2, 0.0)
        return cls(mean, np.maximum(np.sqrt(variance), _STD_FLOOR), per_utterance)

    def apply(self, features: np.ndarray) -> np.ndarray:
        """Normalise features (..., rows, frames) into float32."""
        if features.shape[-2] != self.mean.size:
            raise TrajCnnError(
                f"features have {features.shape[-2]} rows but the normalisation has "
                f"{self.mean.size}; the checkpoint was trained on another feature"
            )
        steady = normalise_per_utterance(features, self.per_utterance)
        return ((steady - self._mean_column) * self._inverse_std_column).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form for checkpoints."""
        return {"per_utterance": self.per_utterance, "mean": self.mean.tolist(),
                "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FeatureNormaliser:
        """Inverse of ``to_dict``."""
        return cls(np.asarray(data["mean"]), np.asarray(data["std"]),
                   str(data.get("per_utterance", "none")))
