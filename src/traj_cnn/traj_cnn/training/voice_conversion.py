"""Nearest-neighbour voice conversion of log-mel frames: a take said in another voice.

Why: ten takes of a new word are ten voices, and the words a user's hand must hear come
from a voice the head has not heard in them (docs/cards/personalization.md: "stop" needs
about 40 voices to reach 85 %). The replay holds many more speakers' clips of *other*
words. kNN-VC (Baas, van Niekerk and Kamper 2023) says a clip in speaker B's voice is
its frames each replaced by the mean of the k frames of B's own speech nearest to it:
the timing and the sequence of sounds stay the take's, the spectra become B's. Here the
frames are the front end's 32-band log-mel frames (the paper matches on WavLM
features; none ships here), matched after each side's per-band mean is removed, so a
louder microphone or another spectral tilt does not decide the match; the converted
frames keep the take's overall level. The result is embedded by the same front end.

No ROS, no torch: plain numpy on (frames, 32) arrays.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from traj_cnn.errors import TrajCnnError


@dataclasses.dataclass(frozen=True)
class Voice:
    """One speaker's log-mel frames (frames, bands): as heard, and with the speaker's
    per-band mean removed (what a take's frames are matched against)."""

    frames: np.ndarray
    centred: np.ndarray
    level: float


def make_voice(mels: Sequence[np.ndarray]) -> Voice:
    """A voice from one speaker's clips' log-mel frames (each (frames, bands))."""
    if not mels:
        raise TrajCnnError("a voice needs at least one clip")
    frames = np.concatenate([np.asarray(m, np.float32) for m in mels])
    if frames.ndim != 2 or not len(frames):
        raise TrajCnnError("a voice's clips must be (frames, bands) arrays with frames")
    return Voice(frames, frames - frames.mean(axis=0), float(frames.mean()))


def convert(mel: np.ndarray, voice: Voice, neighbours: int = 4) -> np.ndarray:
    """``mel`` (frames, bands) said in ``voice``: each frame replaced by the mean of the
    ``neighbours`` frames of the voice nearest to it (after each side's per-band mean
    is removed), then shifted to ``mel``'s overall level."""
    mel = np.asarray(mel, np.float32)
    if mel.ndim != 2 or mel.shape[1] != voice.frames.shape[1]:
        raise TrajCnnError(f"cannot convert a {mel.shape} mel with a voice of "
                           f"{voice.frames.shape[1]} bands")
    if not 1 <= neighbours <= len(voice.frames):
        raise TrajCnnError(f"neighbours must be in [1, {len(voice.frames)}], got {neighbours}")
    query = mel - mel.mean(axis=0)
    distance = (np.square(query).sum(axis=1)[:, None]
                - 2.0 * query @ voice.centred.T
                + np.square(voice.centred).sum(axis=1)[None, :])
    nearest = np.argpartition(distance, neighbours - 1, axis=1)[:, :neighbours]
    converted = voice.frames[nearest].mean(axis=1)
    return converted + (float(mel.mean()) - voice.level)
