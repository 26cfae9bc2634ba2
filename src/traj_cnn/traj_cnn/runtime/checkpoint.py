"""One-file checkpoints: weights plus everything needed to use them the same way.

A checkpoint holds the network's constructor arguments and weights, the feature
configuration, the normalisation statistics, the vocabulary it was trained for and
the training metrics (history, data composition, split settings, options); a model on
the ``speech_embedding`` feature also carries its front end's weights (version 2), so the
node needs neither the ONNX files nor onnx to run it. It is a
``torch.save`` of plain data and tensors only, read back with ``weights_only=True`` so a
checkpoint from elsewhere cannot run code when loaded. A personalised model may carry
word gates (``traj_cnn.runtime.word_gate``, version 3): their weights, and the SHA-256 of
the word network file they read, which stays in its wheel (a checkpoint names it; it
does not copy 90 MB of someone else's network).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import os
import pathlib
import tempfile
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.heads import build_model
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.vocabulary import Vocabulary

CHECKPOINT_FORMAT = "speech-hand/traj_cnn checkpoint"
CHECKPOINT_VERSION = 2
GATED_CHECKPOINT_VERSION = 3  # a model with word gates (older code must refuse it, not
# run its head without them)
READABLE_VERSIONS = (1, 2, 3)  # 1: no front end (the log-spectrogram / log-mel models)
TRAIN_HINT = (
    "train one with `speech-hand train --data DIR --out RUN_DIR` (it writes RUN_DIR/model.pt)"
)


@dataclasses.dataclass
class Checkpoint:
    """A loaded checkpoint; ``model`` is in eval mode."""

    model: torch.nn.Module
    feature_config: FeatureConfig
    normaliser: FeatureNormaliser
    vocabulary: Vocabulary
    metrics: dict[str, Any]
    path: pathlib.Path | None = None
    front_end: Any = None  # SpeechEmbedding for the speech_embedding feature, else None
    word_gates: list = dataclasses.field(default_factory=list)  # runtime.word_gate.WordGate
    word_network_sha256: str | None = None  # the network file the gates were fitted on


def default_model_path() -> pathlib.Path:
    """Where the shipped default model lives: ``traj_cnn/data/default_model.pt``.

    The file may not exist yet (it is trained and committed separately);
    ``load_checkpoint`` on a missing default says how to make one.
    """
    return pathlib.Path(str(importlib.resources.files("traj_cnn") / "data" / "default_model.pt"))


def _plain(data: Any) -> Any:
    """Round-trip through JSON so the metrics hold only types weights_only can load."""
    return json.loads(json.dumps(data, default=float))


def save_checkpoint(
    path: str | os.PathLike[str],
    model: torch.nn.Module,
    feature_config: FeatureConfig,
    normaliser: FeatureNormaliser,
    vocabulary: Vocabulary,
    metrics: Mapping[str, Any] | None = None,
    front_end: Any = None,
    word_gates: Sequence[Any] = (),
    word_network_sha256: str | None = None,
) -> pathlib.Path:
    """Write a checkpoint atomically (a reader never sees half a file); return its path.

    ``word_gates`` (``runtime.word_gate.WordGate``, each for a word of ``vocabulary``
    with its trajectory) make it a version-3 checkpoint naming the word network file by
    its SHA-256 (the file stays in its wheel)."""
    if tuple(model.in_shape) != feature_config.shape:
        raise TrajCnnError(
            f"model input {model.in_shape} does not match feature shape {feature_config.shape}"
        )
    if (feature_config.name == "speech_embedding") != (front_end is not None):
        raise TrajCnnError("a speech_embedding model is saved with its front end, and only it")
    _check_gates(word_gates, vocabulary, word_network_sha256, front_end)
    _check_posterior(model, vocabulary, word_network_sha256, front_end)
    target = pathlib.Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": GATED_CHECKPOINT_VERSION if word_gates else CHECKPOINT_VERSION,
        "model_config": _plain(model.config()),
        "state_dict": {k: v.detach().clone().cpu() for k, v in model.state_dict().items()},
        "feature_config": feature_config.to_dict(),
        "normalisation": normaliser.to_dict(),
        "vocabulary": vocabulary.to_dict(),
        "metrics": _plain(dict(metrics or {})),
    }
    if front_end is not None:
        payload["front_end"] = {
            "mel_config": front_end.mel.config.to_dict(),
            "state_dict": {k: v.detach().clone().cpu()
                           for k, v in front_end.state_dict().items()},
        }
    if word_gates:
        payload["word_gates"] = {"network_sha256": word_network_sha256,
                                 "gates": [_plain(g.to_dict()) for g in word_gates]}
    if getattr(model, "uses_word_network", False):
        payload["word_network"] = {"sha256": word_network_sha256}
    return atomic_torch_save(payload, target)


def _check_posterior(model: torch.nn.Module, vocabulary: Vocabulary, sha256: str | None,
                     front_end: Any) -> None:
    """A posterior head's classes and table are the vocabulary's words and trajectories,
    then relaxed aliases of removed words and the relaxed class (rows all zero), and a head
    that reads the word network names it."""
    from traj_cnn.runtime.heads import RELAXED_CLASS, PosteriorHead

    if not isinstance(model, PosteriorHead):
        return
    if front_end is None:
        raise TrajCnnError("the posterior head sits on a speech_embedding model only")
    words = list(vocabulary.words)
    rest = model.classes[len(words):]
    if (model.classes[:len(words)] != words or not rest or rest[-1] != RELAXED_CLASS
            or not all(c.startswith("<relaxed:") and c.endswith(">") for c in rest[:-1])):
        raise TrajCnnError(f"the head's classes {model.classes[:-1]} are not the "
                           f"vocabulary's words {words} (then relaxed aliases)")
    table = model.table.numpy()
    expected = np.stack([vocabulary.trajectory(w) for w in words])
    if not np.allclose(table[:len(words)], expected, atol=1e-6) \
            or np.any(table[len(words):] != 0):
        raise TrajCnnError("the head's trajectory table does not match the vocabulary")
    if model.uses_word_network and (not isinstance(sha256, str) or len(sha256) != 64):
        raise TrajCnnError("a head that reads the word network needs the SHA-256 of the "
                           "network file it was trained on")


def _check_gates(gates: Sequence[Any], vocabulary: Vocabulary, sha256: str | None,
                 front_end: Any) -> None:
    """Word gates belong to a speech_embedding model, one per vocabulary word, each
    with that word's trajectory, and name their network by its SHA-256."""
    if not gates:
        return
    if front_end is None:
        raise TrajCnnError("word gates sit on a speech_embedding model only")
    if not isinstance(sha256, str) or len(sha256) != 64:
        raise TrajCnnError("word gates need the SHA-256 of the word network they were fit on")
    words = [g.word for g in gates]
    if len(set(words)) != len(words):
        raise TrajCnnError(f"two word gates for one word: {words}")
    from traj_cnn.runtime.word_gate import GATE_FEATURE_DIM

    for gate in gates:
        if gate.coef.size != GATE_FEATURE_DIM:
            raise TrajCnnError(f"word gate {gate.word!r} reads {gate.coef.size} features, "
                               f"not the {GATE_FEATURE_DIM} this code computes")
        if gate.word not in vocabulary or not np.allclose(
                vocabulary.trajectory(gate.word), gate.trajectory, atol=1e-6):
            raise TrajCnnError(f"word gate {gate.word!r} does not match the vocabulary "
                               "(its word or trajectory)")


def atomic_torch_save(payload: dict[str, Any], target: pathlib.Path) -> pathlib.Path:
    """``torch.save`` to a temporary file beside ``target``, then rename: a crash never
    leaves a half-written checkpoint where a node would load it."""
    handle, temporary = tempfile.mkstemp(prefix=target.name, suffix=".tmp", dir=target.parent)
    os.close(handle)
    try:
        torch.save(payload, temporary)
        os.replace(temporary, target)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
    return target


def atomic_savez(target: str | os.PathLike[str], **arrays: np.ndarray) -> pathlib.Path:
    """``np.savez_compressed`` to a temporary file beside ``target``, then rename (the
    replay and gate files beside a model, like the model itself, are never half-written)."""
    target = pathlib.Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=target.name, suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            np.savez_compressed(stream, **arrays)
        os.replace(temporary, target)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
    return target


def load_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Read a checkpoint written by ``save_checkpoint``; TrajCnnError if it is not one."""
    source = pathlib.Path(path)
    if not source.is_file():
        if source == default_model_path():
            raise TrajCnnError(
                f"no default model is installed at {source}; {TRAIN_HINT} and pass it with "
                "--model, or copy it there and rebuild"
            )
        raise TrajCnnError(f"checkpoint {source} does not exist; {TRAIN_HINT}")
    try:
        payload = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises pickle, zip and runtime errors alike
        raise TrajCnnError(
            f"{source} is not a readable traj_cnn checkpoint (corrupt, truncated or another "
            f"format: {type(error).__name__}); {TRAIN_HINT}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise TrajCnnError(f"{source} is a torch file but not a traj_cnn checkpoint; {TRAIN_HINT}")
    if payload.get("version") not in READABLE_VERSIONS:
        raise TrajCnnError(
            f"{source} is checkpoint version {payload.get('version')}, this code reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}; retrain it with this version's "
            "`speech-hand train`"
        )
    front_end = None
    gates: list = []
    sha256 = None
    try:
        model = build_model(payload["model_config"])
        model.load_state_dict(payload["state_dict"], strict=True)
        feature_config = FeatureConfig.from_dict(payload["feature_config"])
        normaliser = FeatureNormaliser.from_dict(payload["normalisation"])
        vocabulary = Vocabulary.from_dict(payload["vocabulary"])
        if feature_config.name == "speech_embedding":
            from traj_cnn.runtime.speech_embedding import MelConfig, SpeechEmbedding

            if "front_end" not in payload:
                raise TrajCnnError("a speech_embedding model without its front end weights; "
                                   "retrain it")
            front_end = SpeechEmbedding(MelConfig.from_dict(payload["front_end"]["mel_config"]))
            front_end.load_state_dict(payload["front_end"]["state_dict"], strict=True)
            front_end.eval()
        if payload.get("version") == GATED_CHECKPOINT_VERSION:
            from traj_cnn.runtime.word_gate import WordGate

            stored = payload["word_gates"]
            sha256 = stored["network_sha256"]
            gates = [WordGate.from_dict(g) for g in stored["gates"]]
            if not gates:
                raise TrajCnnError("a version-3 checkpoint without word gates")
            _check_gates(gates, vocabulary, sha256, front_end)
        if getattr(model, "uses_word_network", False):
            network_sha = payload.get("word_network", {}).get("sha256")
            if sha256 is not None and network_sha != sha256:
                raise TrajCnnError("its head and its word gates name different word networks")
            sha256 = network_sha
        _check_posterior(model, vocabulary, sha256, front_end)
    except TrajCnnError as error:
        raise TrajCnnError(f"{source}: {error}") from None
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise TrajCnnError(
            f"{source} is an incomplete or inconsistent traj_cnn checkpoint ({error}); "
            f"{TRAIN_HINT}"
        ) from None
    if feature_config.shape != model.in_shape or normaliser.mean.size != model.in_shape[0]:
        raise TrajCnnError(f"{source}: feature, normalisation and model shapes disagree; retrain")
    tensors = [*model.state_dict().values(),
               *(front_end.state_dict().values() if front_end is not None else ())]
    finite_statistics = bool(np.all(np.isfinite(normaliser.mean))
                             and np.all(np.isfinite(normaliser.std)))
    if not finite_statistics or not all(bool(torch.isfinite(t).all())
                                        for t in tensors if t.is_floating_point()):
        raise TrajCnnError(f"{source} holds NaN or infinite weights (corrupt or a diverged "
                           f"training); {TRAIN_HINT}")
    model.eval()
    return Checkpoint(model, feature_config, normaliser, vocabulary,
                      dict(payload.get("metrics") or {}), source, front_end, gates, sha256)


def describe_adaptations(metrics: dict[str, Any]) -> list[str]:
    """One line per adaptation a checkpoint's metrics record (oldest first)."""
    lines = []
    for entry in metrics.get("adaptations") or []:
        takes = entry.get("takes") or {}
        lines.append(f"adapted to {entry.get('user', '?')} on {entry.get('when', '?')}: "
                     f"{sum(takes.values())} takes of {', '.join(takes) or 'no word'}, "
                     f"{entry.get('others', 0)} of other words")
    return lines
