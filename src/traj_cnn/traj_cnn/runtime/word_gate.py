"""A word gate: a new word recognised by a second pretrained network, above the head.

Why: a head on speech_embedding learns some new words from ten takes well ("yes") and
others badly ("stop" lies close to "up", "dog" and "down" there: 77 % of it right on
unseen speakers). EfficientWord-Net's ``resnet_50_arc`` (Apache-2.0, shipped in the
``EfficientWord-Net==1.0.5`` wheel, read here through onnxruntime; never copied into a
checkpoint) was trained with an ArcFace loss to give one word in any voice one direction.
A linear gate on its 2048-d embedding beside the pooled speech_embedding (192 values)
told "stop" apart far better (docs/cards/personalization.md#word-gate).

A gate is a standardisation (mean, scale), a logistic's weights and intercept, a
threshold chosen on cross-fitted negatives (``traj_cnn.training.word_gate_fit``) and the
word's trajectory. Where its score passes the threshold the hand takes that trajectory
(:func:`apply_word_gates`); everywhere else the head answers as before. Several gates:
the one furthest above its threshold wins. Plain numpy and onnxruntime; no ROS here.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from traj_cnn.errors import TrajCnnError

WORD_NETWORK_PACKAGE = "eff_word_net"
WORD_NETWORK_FILE = "models/resnet_50_arc/slim_93%_accuracy_72.7390%.onnx"
WORD_NETWORK_INSTALL = "pip install --no-deps EfficientWord-Net==1.0.5 (make setup installs it)"
WORD_NETWORK_DIM = 2048
WORD_NETWORK_WINDOW = 24_000  # the word network reads 1.5 s at 16 kHz
WORD_CROPS = ("central", "end")  # which 1.5 s of a longer span it reads
POOLED_DIM = 2 * 96  # the speech_embedding map's max and mean over time
GATE_FEATURE_DIM = POOLED_DIM + WORD_NETWORK_DIM


def find_word_network() -> pathlib.Path:
    """The installed word network's ONNX file; TrajCnnError naming the fix if absent."""
    spec = importlib.util.find_spec(WORD_NETWORK_PACKAGE)
    if spec is None or spec.origin is None:
        raise TrajCnnError(f"the word network is not installed: {WORD_NETWORK_INSTALL}")
    path = pathlib.Path(spec.origin).parent / WORD_NETWORK_FILE
    if not path.is_file():
        raise TrajCnnError(f"no {WORD_NETWORK_FILE} in {path.parent.parent.parent}; "
                           f"reinstall: {WORD_NETWORK_INSTALL}")
    return path


def file_sha256(path: pathlib.Path) -> str:
    """Hex SHA-256 of a file (a checkpoint names the exact network its gates were fit on)."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class WordNetwork:
    """resnet_50_arc through onnxruntime: audio spans -> unit 2048-d word embeddings.

    One onnxruntime thread by default: measured faster than two on this 2-core machine
    (``bench/word_network_latency.py``), and it leaves a core to the rest of the graph."""

    def __init__(self, path: pathlib.Path | None = None, threads: int = 1) -> None:
        import onnxruntime
        from eff_word_net.audio_utils import logfbank

        self.path = path or find_word_network()
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = max(1, int(threads))
        options.inter_op_num_threads = 1
        self._session = onnxruntime.InferenceSession(str(self.path), options,
                                                     providers=["CPUExecutionProvider"])
        self._input = self._session.get_inputs()[0].name
        self._logfbank = logfbank

    @functools.cached_property
    def sha256(self) -> str:
        """The network file's SHA-256 (caches of its embeddings are keyed by it)."""
        return file_sha256(self.path)

    def embed(self, spans: Sequence[np.ndarray], crop: str = "central") -> np.ndarray:
        """(spans, 2048) unit vectors, each of its span's central (or, ``crop="end"``,
        newest) 1.5 s (int16 scale; a shorter span is padded with silence on both sides).
        A decision's span ends a hangover after the word, so "end" holds the word whole."""
        if crop not in WORD_CROPS:
            raise TrajCnnError(f"word crop must be one of {WORD_CROPS}, not {crop!r}")
        out = []
        for span in spans:
            audio = np.asarray(span, dtype=np.float64) / 32768.0
            if audio.size >= WORD_NETWORK_WINDOW:
                start = ((audio.size - WORD_NETWORK_WINDOW) // 2 if crop == "central"
                         else audio.size - WORD_NETWORK_WINDOW)
                audio = audio[start:start + WORD_NETWORK_WINDOW]
            else:
                pad = WORD_NETWORK_WINDOW - audio.size
                audio = np.pad(audio, (pad // 2, pad - pad // 2))
            bank = self._logfbank(audio, samplerate=16000, winlen=0.025, winstep=0.01,
                                  nfilt=64, nfft=512, preemph=0.0)
            vector = self._session.run(None, {self._input: bank[None, None].astype(
                np.float32)})[0][0]
            out.append(vector / max(float(np.linalg.norm(vector)), 1e-9))
        return np.stack(out) if out else np.zeros((0, WORD_NETWORK_DIM), np.float32)


def pooled_maps(maps: np.ndarray) -> np.ndarray:
    """(clips, 192): each (96, frames) embedding map's max, then mean, over time."""
    maps = np.asarray(maps, np.float32)
    return np.concatenate([maps.max(axis=2), maps.mean(axis=2)], axis=1)


def gate_features(maps: np.ndarray, spans: Sequence[np.ndarray],
                  network: WordNetwork) -> np.ndarray:
    """(clips, 2240) gate rows: the pooled embedding maps (un-normalised, as the front
    end gives them) and the word network's embedding of the same audio spans."""
    if len(maps) != len(spans):
        raise TrajCnnError(f"{len(maps)} embedding maps but {len(spans)} audio spans")
    return np.concatenate([pooled_maps(maps), network.embed(spans)], axis=1).astype(np.float32)


@dataclasses.dataclass
class WordGate:
    """One word's gate: ``score = ((x - mean) / scale) @ coef + intercept``; it fires
    where the score is above ``threshold``, and the hand then takes ``trajectory``."""

    word: str
    trajectory: np.ndarray
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    threshold: float
    take_recall: float = float("nan")  # the share of left-out takes it passed at fit time

    def __post_init__(self) -> None:
        self.trajectory = np.asarray(self.trajectory, np.float32).reshape(-1)
        self.mean, self.scale, self.coef = (np.asarray(a, np.float64).reshape(-1)
                                            for a in (self.mean, self.scale, self.coef))
        self.intercept, self.threshold = float(self.intercept), float(self.threshold)
        problems = []
        if not isinstance(self.word, str) or not self.word:
            problems.append("no word")
        if self.trajectory.shape != (5,) or not np.all(np.isfinite(self.trajectory)) \
                or np.any(self.trajectory < 0) or np.any(self.trajectory > 1):
            problems.append("its trajectory is not 5 values in [0, 1]")
        if not self.mean.shape == self.scale.shape == self.coef.shape or not self.coef.size:
            problems.append("its mean, scale and weights differ in length")
        elif not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.coef))
                  and np.all(np.isfinite(self.scale)) and np.all(self.scale > 0)):
            problems.append("its weights are not finite (or a scale is not positive)")
        if not (np.isfinite(self.intercept) and np.isfinite(self.threshold)):
            problems.append("its intercept or threshold is not finite")
        if problems:
            raise TrajCnnError(f"word gate {self.word!r}: {'; '.join(problems)}")

    def scores(self, features: np.ndarray) -> np.ndarray:
        """The gate's score of each (clips, 2240) row."""
        rows = np.asarray(features, np.float64)
        if rows.ndim != 2 or rows.shape[1] != self.coef.size:
            raise TrajCnnError(f"word gate {self.word!r} reads (clips, {self.coef.size}) "
                               f"rows, got {rows.shape}")
        return ((rows - self.mean) / self.scale) @ self.coef + self.intercept

    def to_dict(self) -> dict[str, Any]:
        """Plain lists and floats (a checkpoint loads them with ``weights_only``)."""
        return {"word": self.word, "trajectory": self.trajectory.tolist(),
                "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                "coef": self.coef.tolist(), "intercept": self.intercept,
                "threshold": self.threshold, "take_recall": float(self.take_recall)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> WordGate:
        """Inverse of ``to_dict``; TrajCnnError for anything that is not a sound gate."""
        try:
            return cls(str(data["word"]), data["trajectory"], data["mean"], data["scale"],
                       data["coef"], data["intercept"], data["threshold"],
                       float(data.get("take_recall", float("nan"))))
        except (KeyError, TypeError, ValueError) as error:
            raise TrajCnnError(f"an incomplete word gate ({type(error).__name__}: {error})"
                               ) from None


def apply_word_gates(outputs: np.ndarray, features: np.ndarray, gates: Sequence[WordGate],
                     grids: int = 1) -> tuple[np.ndarray, list[str | None]]:
    """The head's outputs (clips, 5) with each row whose gate fires replaced by that
    gate's trajectory (the furthest above its threshold, if several fire), and per row
    the word whose gate fired (None where none did). ``features`` has ``grids`` adjacent
    rows per clip (one per grid of the decision); a gate's margin is their mean."""
    out = np.array(outputs, np.float32, copy=True)
    fired: list[str | None] = [None] * len(out)
    if not gates or not len(out):
        return out, fired
    margins = np.stack([(gate.scores(features) - gate.threshold).reshape(-1, grids)
                        .mean(axis=1) for gate in gates])
    best = np.argmax(margins, axis=0)
    for row in np.flatnonzero(margins.max(axis=0) > 0):
        gate = gates[int(best[row])]
        out[row] = gate.trajectory
        fired[row] = gate.word
    return out, fired
