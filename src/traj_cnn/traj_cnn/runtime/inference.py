"""Audio -> trajectory with a trained checkpoint: what the node and `eval` both call.

Why one class for both: the figures `speech-hand eval` reports are then the node's.
:class:`TrajectoryPredictor` runs exactly the training-time path for a clean clip, and
for a ``speech_embedding`` checkpoint places it as the node sees it. Non-finite audio, or
a non-finite network output (only possible with corrupt weights), raises
``TrajCnnError`` rather than returning a guess: the caller decides what the hand does
then, and the node's choice is the relaxed hand.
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
    """A checkpoint ready to turn clips into 5-finger trajectories.

    ``predict`` runs exactly the training-time path for a clean clip: ``prepare_waveform``,
    the checkpoint's feature, its normalisation, the network in eval mode, then a clamp to
    [0, 1] (the last ReLU already keeps outputs >= 0; the clamp also bounds them above,
    since a finger cannot close more than fully).

    For a ``speech_embedding`` checkpoint a clip is first placed in a quiet stream the way
    the node sees it (:func:`traj_cnn.runtime.embedding_feature.place_clip`, deterministic), the
    checkpoint's front end computes the embedding map of that span, and the head reads it;
    the node computes the map itself, incrementally, and calls ``predict_features``.

    A checkpoint with word gates (``traj_cnn.runtime.word_gate``, added by `speech-hand
    personalize`) also runs the word network on the same audio span, and where a gate
    fires the hand takes its word's trajectory; that needs the span, so the node calls
    ``predict_features`` with ``spans``.
    """

    def __init__(self, checkpoint: Checkpoint, num_threads: int | None = None) -> None:
        """Wrap a loaded checkpoint; ``num_threads`` sets torch's (process-wide) thread count."""
        if num_threads is not None:
            torch.set_num_threads(max(1, int(num_threads)))
        self.checkpoint = checkpoint
        self.model = checkpoint.model.eval()
        self.word_gates = list(checkpoint.word_gates)
        self.word_network = None
        self.last_gate_words: list[str | None] = []  # per row of the last prediction
        self.last_posteriors: np.ndarray | None = None  # rows x classes, posterior heads
        self.head_reads_words = bool(getattr(self.model, "uses_word_network", False))
        if self.word_gates or self.head_reads_words:
            from traj_cnn.runtime.word_gate import WordNetwork, file_sha256, find_word_network

            path = find_word_network()  # TrajCnnError naming the install when missing
            if file_sha256(path) != checkpoint.word_network_sha256:
                raise TrajCnnError(
                    f"{checkpoint.path}: it was fitted on another word network file than "
                    f"{path}; reinstall EfficientWord-Net==1.0.5, or train (or personalise) "
                    "it again")
            self.word_network = WordNetwork(path)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str] | None = None,
                        num_threads: int | None = None) -> TrajectoryPredictor:
        """Load ``path`` (None = the packaged default model)."""
        source = default_model_path() if path is None else pathlib.Path(path)
        return cls(load_checkpoint(source), num_threads=num_threads)

    @property
    def has_posterior(self) -> bool:
        """Whether the trajectory comes through a word posterior (the posterior head), so
        a decision has a confidence: ``last_posteriors``, ``confident_word``."""
        return hasattr(self.model, "posterior")

    def confident_word(self, row: int = 0) -> tuple[str | None, float]:
        """The last prediction's most probable class on decision ``row`` and its
        posterior (mean over the grids); (None, nan) without a posterior, or where a word
        gate replaced the head's trajectory."""
        if self.last_posteriors is None or self.last_gate_words[row] is not None:
            return None, float("nan")
        best = int(np.argmax(self.last_posteriors[row]))
        return self.model.classes[best], float(self.last_posteriors[row, best])

    @property
    def needs_audio(self) -> bool:
        """Whether a decision needs the audio span besides the embedding map (the word
        network reads it, for word gates or for the head itself)."""
        return self.word_network is not None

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

    @property
    def decision_grids(self) -> int:
        """How many 80 ms grids, 40 ms apart, one decision averages (1 or 2)."""
        return self.feature_config.decision_grids

    def placed_spans(self, waveforms: np.ndarray, grids: int = 1) -> np.ndarray:
        """The audio spans the front end reads for 1 s clips, each placed in a quiet
        stream as for evaluation: (clips x grids) x samples, a clip's grids adjacent."""
        from traj_cnn.runtime.embedding_feature import decision_grid_offsets, place_clip
        from traj_cnn.runtime.utterance_detector import DetectorConfig

        detector = DetectorConfig()
        frames = self.feature_config.embedding_frames
        offsets = decision_grid_offsets(grids)
        return np.stack([place_clip(w, frames, detector, grid_offset=offset)[0]
                         for w in np.asarray(waveforms, dtype=np.float64)
                         for offset in offsets])

    def embedding_maps(self, waveforms: np.ndarray) -> np.ndarray:
        """Embedding maps (clips x 96 x frames) of 1 s clips, placed as for evaluation
        (on the first grid)."""
        return self.front_end.embed_numpy(self.placed_spans(waveforms))

    def predict_waveforms(self, waveforms: np.ndarray) -> np.ndarray:
        """Prepared waveforms (clips x 16000, int16 scale) -> trajectories (clips x 5),
        decided on the model's grids as the node decides."""
        if self.front_end is not None:
            spans = self.placed_spans(waveforms, self.decision_grids)
            return self.predict_features(self.front_end.embed_numpy(spans),
                                         spans if self.needs_audio else None,
                                         grids=self.decision_grids)
        return self.predict_features(compute_features_batch(waveforms, self.feature_config))

    def predict_features(self, features: np.ndarray, spans: np.ndarray | None = None,
                         grids: int = 1) -> np.ndarray:
        """Un-normalised features (rows x 96 x frames) -> trajectories (rows / grids x 5);
        a model with word gates also needs each map's audio ``spans`` (int16 scale), and
        ``last_gate_words`` then says which gate fired on each decision. With ``grids``
        > 1, each run of ``grids`` adjacent rows is one decision on that many grids: its
        trajectory is their mean, and a gate fires on the mean of its margins."""
        if self.needs_audio and (spans is None or len(spans) != len(features)):
            raise TrajCnnError("this model reads the word network: each embedding map "
                               "needs its audio span too")
        if grids < 1 or len(features) % grids:
            raise TrajCnnError(f"{len(features)} maps do not make decisions of {grids} grids")
        normalised = self.checkpoint.normaliser.apply(features)
        arguments = [torch.from_numpy(normalised)]
        if self.head_reads_words:
            vectors = self.word_network.embed(list(spans), self.model.word_crop)
            if not np.all(np.isfinite(vectors)):
                raise TrajCnnError("the word network's embedding is not finite "
                                   "(non-finite audio?)")
            arguments.append(torch.from_numpy(vectors.astype(np.float32)))
        posterior = None
        with torch.inference_mode():
            if self.has_posterior:
                trajectory, logits = self.model.forward_with_logits(*arguments)
                posterior = self.model.posterior(logits).numpy().astype(np.float64)
            else:
                trajectory = self.model(*arguments)
            output = trajectory.clamp_(0.0, 1.0).numpy()
        if not np.all(np.isfinite(output)):
            raise TrajCnnError(
                "the model produced a non-finite trajectory; the checkpoint is corrupt, "
                "retrain it or reinstall the default model"
            )
        output = output.astype(np.float32, copy=False)
        if grids > 1:  # the mean of trajectories in [0, 1] stays in [0, 1]
            output = output.reshape(-1, grids, output.shape[1]).mean(axis=1)
        self.last_gate_words = [None] * len(output)
        self.last_posteriors = (None if posterior is None else
                                posterior.reshape(len(output), grids, -1).mean(axis=1))
        if self.word_gates:
            from traj_cnn.runtime.word_gate import apply_word_gates, gate_features

            rows = gate_features(features, list(spans), self.word_network)
            if not np.all(np.isfinite(rows)):
                raise TrajCnnError("the word gate's features are not finite (non-finite "
                                   "audio?)")
            output, self.last_gate_words = apply_word_gates(output, rows, self.word_gates,
                                                            grids)
        return output
