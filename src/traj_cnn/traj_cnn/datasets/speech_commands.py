"""Read any folder in the Google Speech Commands layout (v0.01/v0.02).

Layout: ``<word>/<speaker>_nohash_<n>.wav``, optional ``validation_list.txt`` and
``testing_list.txt`` (paths relative to the folder, one per line), optional
``_background_noise_/*.wav`` (long noise recordings). Every other sub-folder holding WAV
files is a word, including the test sets' ``_silence_`` and ``_unknown_``; a user's own
recordings in this layout read the same way.

Splits: when the folder has a list file, the files it names are in that split and the
rest are training (the full v0.01/v0.02 releases ship both lists). Otherwise a hash of
the speaker part of the name picks the split (:func:`which_split`), so it is
deterministic, stable when files are added, and no speaker is ever in two splits. A file
name without ``_nohash_`` is its own speaker.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import pathlib
import re

import numpy as np
from node_common.wav_file import WavFileError
from node_common.wav_file import read_wav as read_wav_frames

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import (
    CLIP_SAMPLES,
    SAMPLE_RATE_HZ,
    prepare_waveform,
    to_mono_16k,
)

SPLITS = ("training", "validation", "testing")
BACKGROUND_NOISE_FOLDER = "_background_noise_"
VALIDATION_LIST = "validation_list.txt"
TESTING_LIST = "testing_list.txt"
_MAX_NUM_WAVS_PER_CLASS = 2**27 - 1  # the constant of the release's which_set
_SPLIT_SALT = "speech-hand split v1:"


@dataclasses.dataclass(frozen=True)
class Clip:
    """One utterance: its file, word (folder name), speaker and split."""

    path: pathlib.Path
    word: str
    speaker: str
    split: str

    @property
    def relative_name(self) -> str:
        """``<word>/<file>.wav``, as in the split lists."""
        return f"{self.word}/{self.path.name}"


_FINGERPRINTS: dict[tuple[str, int, int], str] = {}


def clip_fingerprint(clip: Clip) -> str:
    """``<word>/<file>`` and a digest of the file's bytes, for cache keys.

    The bytes, not the path and modification time, so a copied or re-mounted data folder
    still finds its cached embeddings; memoised per (path, size, mtime) in the process.
    """
    stat = clip.path.stat()
    memo = (str(clip.path.resolve()), stat.st_size, stat.st_mtime_ns)
    if memo not in _FINGERPRINTS:
        _FINGERPRINTS[memo] = hashlib.sha256(clip.path.read_bytes()).hexdigest()[:32]
    return f"{clip.relative_name}|{_FINGERPRINTS[memo]}"


def speaker_of(file_name: str) -> str:
    """The speaker part of ``<speaker>_nohash_<n>.wav`` (the whole stem without _nohash_)."""
    base = pathlib.PurePosixPath(file_name).name
    return re.sub(r"_nohash_.*$", "", base) if "_nohash_" in base else pathlib.Path(base).stem


def which_split(file_name: str, validation_percent: float = 10.0,
                testing_percent: float = 10.0) -> str:
    """The split of a file without list files, from a salted hash of its speaker.

    The hash is the release's ``which_set`` rule with a salt added to the speaker id. The
    unsalted rule would reproduce the official split, but a subset drawn from one official
    split (as ``../shared/data/speech_commands_real`` is: 2,060 of its 2,307 clips fall in
    the official 10 % testing band) would then land almost wholly in one split; salting
    makes the percentages hold for any folder.
    """
    digest = hashlib.sha1((_SPLIT_SALT + speaker_of(file_name)).encode("utf-8")).hexdigest()
    percentage = (int(digest, 16) % (_MAX_NUM_WAVS_PER_CLASS + 1)) * (
        100.0 / _MAX_NUM_WAVS_PER_CLASS)
    if percentage < validation_percent:
        return "validation"
    if percentage < validation_percent + testing_percent:
        return "testing"
    return "training"


def read_wav(path: str | pathlib.Path,
             max_seconds: float | None = None) -> tuple[np.ndarray, int]:
    """(samples, sample rate) of a WAV file; samples are 1D or frames x channels."""
    try:
        samples, sample_rate = read_wav_frames(path, max_seconds)
    except WavFileError as error:
        raise TrajCnnError(str(error)) from None
    return (samples[:, 0] if samples.shape[1] == 1 else samples), sample_rate


# Past one second, plus room for the resampler's filter to see what follows it.
_CLIP_READ_S = CLIP_SAMPLES / SAMPLE_RATE_HZ + 0.5


def load_clip(path: str | pathlib.Path) -> np.ndarray:
    """A WAV file as the model's input waveform (16000 samples, 16 kHz, int16 scale)."""
    samples, sample_rate = read_wav(path, _CLIP_READ_S)
    return prepare_waveform(samples, sample_rate)


def load_waveforms(clips: list[Clip]) -> np.ndarray:
    """Prepared waveforms of many clips, clips x 16000 int16 (the files' own precision)."""
    waveforms = np.zeros((len(clips), CLIP_SAMPLES), dtype=np.int16)
    for row, clip in enumerate(clips):
        waveforms[row] = np.clip(np.rint(load_clip(clip.path)), -32768, 32767)
    return waveforms


def _read_list(path: pathlib.Path) -> set[str] | None:
    if not path.is_file():
        return None
    return {line.strip().replace("\\", "/") for line in path.read_text().splitlines()
            if line.strip()}


class SpeechCommandsFolder:
    """The clips of one folder, split into training / validation / testing."""

    def __init__(self, root: str | pathlib.Path, validation_percent: float = 10.0,
                 testing_percent: float = 10.0) -> None:
        self.root = pathlib.Path(root)
        if not self.root.is_dir():
            raise TrajCnnError(
                f"data folder {self.root} does not exist; pass a folder in the Speech "
                "Commands layout (<word>/<speaker>_nohash_<n>.wav)"
            )
        if not (0 <= validation_percent and 0 <= testing_percent
                and validation_percent + testing_percent < 100):
            raise TrajCnnError("validation and testing percentages must be >= 0 and sum below 100")
        validation = _read_list(self.root / VALIDATION_LIST)
        testing = _read_list(self.root / TESTING_LIST)
        self.uses_official_lists = validation is not None or testing is not None
        self.validation_percent = validation_percent
        self.testing_percent = testing_percent
        clips = []
        for folder in sorted(p for p in self.root.iterdir() if p.is_dir()):
            if folder.name == BACKGROUND_NOISE_FOLDER or folder.name.startswith("."):
                continue
            for path in sorted(folder.glob("*.wav")):
                name = f"{folder.name}/{path.name}"
                if self.uses_official_lists:
                    split = ("validation" if validation and name in validation
                             else "testing" if testing and name in testing else "training")
                else:
                    split = which_split(path.name, validation_percent, testing_percent)
                clips.append(Clip(path, folder.name, speaker_of(path.name), split))
        if not clips:
            raise TrajCnnError(
                f"{self.root} holds no <word>/*.wav clips; pass a folder in the Speech "
                "Commands layout"
            )
        self.clips: tuple[Clip, ...] = tuple(clips)

    def split(self, name: str) -> list[Clip]:
        """The clips of split ``name`` (training, validation, testing, or all)."""
        if name == "all":
            return list(self.clips)
        if name not in SPLITS:
            raise TrajCnnError(f"unknown split {name!r}; choose {', '.join(SPLITS)} or all")
        return [clip for clip in self.clips if clip.split == name]

    def word_counts(self, split: str = "all") -> dict[str, int]:
        """Clips per word in a split."""
        return dict(collections.Counter(clip.word for clip in self.split(split)))

    def background_noise(self) -> list[np.ndarray]:
        """The ``_background_noise_`` recordings at 16 kHz (float64, int16 scale)."""
        folder = self.root / BACKGROUND_NOISE_FOLDER
        noises = []
        for path in sorted(folder.glob("*.wav")) if folder.is_dir() else []:
            samples, sample_rate = read_wav(path)
            noise = to_mono_16k(samples, sample_rate)
            if noise.size >= CLIP_SAMPLES:
                noises.append(noise)
        return noises
