"""On-disk cache of clean (unaugmented) features, so reruns do not recompute them.

One ``.npy`` file per (feature configuration, exact list of clips). The key hashes the
configuration, a code version and each clip's name and file bytes, so editing, adding or
removing a WAV file, or changing a feature parameter, makes a new entry rather than
reusing a stale one, while a copied data folder still hits. Files are written atomically and
read memory-mapped.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import tempfile
from collections.abc import Sequence

import numpy as np

from traj_cnn.datasets.speech_commands import Clip, clip_fingerprint
from traj_cnn.runtime.features import FeatureConfig, compute_features_batch

FEATURE_CODE_VERSION = 1  # bump when features.py changes what it computes
_CHUNK = 256


def default_cache_dir() -> pathlib.Path:
    """``$XDG_CACHE_HOME/speech-hand/features`` (``~/.cache/...`` when unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "speech-hand" / "features"


def cache_key(clips: Sequence[Clip], config: FeatureConfig) -> str:
    """Hex digest identifying the features of these clips under this configuration."""
    digest = hashlib.sha256()
    # how many grids a decision averages does not change the features themselves
    computed = {k: v for k, v in config.to_dict().items() if k != "decision_grids"}
    digest.update(json.dumps([FEATURE_CODE_VERSION, computed], sort_keys=True).encode())
    for clip in clips:
        digest.update(f"\n{clip_fingerprint(clip)}".encode())
    return digest.hexdigest()


def compute_all(waveforms: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Clean features of prepared waveforms (clips x 16000), in chunks to bound memory."""
    rows, frames = config.shape
    features = np.empty((len(waveforms), rows, frames), dtype=np.float32)
    for start in range(0, len(waveforms), _CHUNK):
        chunk = np.asarray(waveforms[start:start + _CHUNK], dtype=np.float64)
        features[start:start + _CHUNK] = compute_features_batch(chunk, config)
    return features


def cached_features(clips: Sequence[Clip], waveforms: np.ndarray, config: FeatureConfig,
                    cache_dir: pathlib.Path | None) -> np.ndarray:
    """Features of ``clips`` (whose prepared waveforms are given), from the cache if there."""
    if cache_dir is None or not clips:
        return compute_all(waveforms, config)
    path = pathlib.Path(cache_dir) / f"{config.name}-{cache_key(clips, config)[:24]}.npy"
    if path.is_file():
        try:
            features = np.load(path, mmap_mode="r")
            if features.shape == (len(clips), *config.shape):
                return features
        except (OSError, ValueError):
            pass  # unreadable entry: recompute and overwrite it
    features = compute_all(waveforms, config)
    atomic_save_npy(path, features)
    return features


def atomic_save_npy(path: pathlib.Path, array: np.ndarray) -> None:
    """``np.save`` to a temporary file beside ``path``, then rename: a reader (another run
    sharing the cache) never sees half an entry."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=path.stem, suffix=".npy.tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            np.save(stream, array)
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
