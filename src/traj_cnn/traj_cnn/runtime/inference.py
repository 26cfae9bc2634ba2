"""Audio -> trajectory with a trained checkpoint: what the node and `eval` both call.

``predict`` runs exactly the training-time path for a clean clip: ``prepare_waveform``,
the checkpoint's feature, its normalisation, the network in eval mode, then a clamp to
[0, 1] (the last ReLU already keeps outputs >= 0; the clamp also bounds them above,
since a finger cannot close more than fully).

For a ``speech_embedding`` checkpoint a clip is first placed in a quiet stream the way
the node sees it (:func:`traj_cnn.runtime.embedding_feature.place_clip`, deterministic), the
checkpoint's front end computes the embedding map of that span, and the head reads it;
the node computes the map itself, incrementally, and calls ``predict_features``.

Non-finite audio, or a non-finite network output (only possible with corrupt weights),
raises ``TrajCnnError`` rather than returning a guess: the caller decides what the hand
does then, and the node's choice is the relaxed hand.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np
import torch

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import Checkpoint, default_model_path, load_checkpoint
from traj_cnn.runtime.features import (
    FeatureConfig,
    compute_features_batch,
    features_from_power,
    power_spectrogram,
    prepare_waveform,
)
from traj_cnn.runtime.vocabulary import Vocabulary


class TrajectoryPredictor:
    """A checkpoint ready to turn clips into 5-finger trajectories."""

    def __init__(self, checkpoint: Checkpoint, num_threads: int | None = None) -> None:
        """Wrap a loaded checkpoint; ``num_threads`` sets torch's (process-wide) thread count."""
        if num_threads is not None:
            torch.set_num_threads(max(1, int(num_threads)))
        self.checkpoint = checkpoint
        self.model = checkpoint.model.eval()

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str] | None = None,
                        num_threads: int | None = None) -> TrajectoryPredictor:
        """Load ``path`` (None = the packaged default model)."""
        source = default_model_path() if path is None else pathlib.Path(path)
        return cls(load_checkpoint(source), num_threads=num_threads)

    @property
    def vocabulary(self) -> Vocabulary:
        """The vocabulary the model was trained for."""
        return self.checkpoint.vocabulary

    @property
    def feature_config(self) -> FeatureConfig:
        """The feature the model reads."""
        return self.checkpoint.feature_config

    @property
    def front_end(self):
        """The pretrained front end (speech_embedding checkpoints), else None."""
        return self.checkpoint.front_end

    def predict(self, samples: np.ndarray, sample_rate: int, channels: int = 1) -> np.ndarray:
        """One clip (any rate, mono or multi-channel) -> trajectory, shape (5,), float32."""
        waveform = prepare_waveform(samples, sample_rate, channels)
        if self.front_end is not None:
            return self.predict_waveforms(waveform[None])[0]
        features = features_from_power(power_spectrogram(waveform), self.feature_config)
        return self.predict_features(features[None])[0]

    def embedding_maps(self, waveforms: np.ndarray) -> np.ndarray:
        """Embedding maps (clips x 96 x frames) of 1 s clips, placed as for evaluation."""
        from traj_cnn.runtime.embedding_feature import place_clip
        from traj_cnn.runtime.utterance_detector import DetectorConfig

        detector = DetectorConfig()
        spans = np.stack([place_clip(w, self.feature_config.embedding_frames, detector)[0]
                          for w in np.asarray(waveforms, dtype=np.float64)])
        return self.front_end.embed_numpy(spans)

    def predict_waveforms(self, waveforms: np.ndarray) -> np.ndarray:
        """Prepared waveforms (clips x 16000, int16 scale) -> trajectories (clips x 5)."""
        if self.front_end is not None:
            return self.predict_features(self.embedding_maps(waveforms))
        return self.predict_features(compute_features_batch(waveforms, self.feature_config))

    def predict_features(self, features: np.ndarray) -> np.ndarray:
        """Un-normalised features (clips x rows x frames) -> trajectories (clips x 5)."""
        normalised = self.checkpoint.normaliser.apply(features)
        with torch.inference_mode():
            output = self.model(torch.from_numpy(normalised)).clamp_(0.0, 1.0).numpy()
        if not np.all(np.isfinite(output)):
            raise TrajCnnError(
                "the model produced a non-finite trajectory; the checkpoint is corrupt, "
                "retrain it or reinstall the default model"
            )
        return output.astype(np.float32, copy=False)
