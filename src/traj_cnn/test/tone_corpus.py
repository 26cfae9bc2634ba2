"""A tiny generated corpus in the Speech Commands layout, for fast learning tests.

Each word is a tone (or two) at its own frequency, so a small network separates them in
a few epochs; each "speaker" shifts the pitch and loudness a little. Unknown words get
their own tones, and a ``_background_noise_`` file holds pink-ish noise.
"""

from __future__ import annotations

import argparse
import pathlib
from collections.abc import Mapping, Sequence
from types import ModuleType

import numpy as np
import pytest
import scipy.io.wavfile
from traj_cnn.datasets.speech_commands import load_clip
from traj_cnn.runtime.inference import TrajectoryPredictor

WORD_TONES_HZ = {"zero": 400.0, "one": 900.0, "on": 1600.0, "off": 2500.0,
                 "cat": 3300.0, "dog": 5000.0}
NEW_HZ = 1200.0  # between "one" (900) and "on" (1600); the front end separates it
NEW_WORD_YAML = 'words:\n  "yes": [0, 1, 1, 1, 1]\n'  # the vocabulary that adds it


def tone_clip(frequency_hz: float, rng: np.random.Generator, sample_rate: int = 16000,
              seconds: float = 1.0) -> np.ndarray:
    """A tone burst with a random onset inside a one-second clip, int16."""
    length = int(sample_rate * seconds)
    clip = np.zeros(length)
    burst = int(0.4 * sample_rate)
    start = int(rng.integers(0, length - burst))
    t = np.arange(burst) / sample_rate
    envelope = np.hanning(burst)
    clip[start:start + burst] = envelope * np.sin(2 * np.pi * frequency_hz * t)
    clip += 0.01 * rng.standard_normal(length)
    return np.clip(clip * rng.uniform(3000, 9000), -32768, 32767).astype(np.int16)


def write_tone_corpus(root: pathlib.Path, speakers: int = 8, clips_per_speaker: int = 2,
                      seed: int = 0, with_lists: bool = True) -> pathlib.Path:
    """Write the corpus under ``root``; speakers 0-5 train, 6 validate, 7 test (lists)."""
    rng = np.random.default_rng(seed)
    validation, testing = [], []
    for word, frequency in WORD_TONES_HZ.items():
        (root / word).mkdir(parents=True, exist_ok=True)
        for speaker in range(speakers):
            pitch = 1.0 + 0.03 * (speaker - speakers / 2) / speakers
            for n in range(clips_per_speaker):
                name = f"spk{speaker:02d}ab_nohash_{n}.wav"
                scipy.io.wavfile.write(root / word / name, 16000,
                                       tone_clip(frequency * pitch, rng))
                if speaker == speakers - 2:
                    validation.append(f"{word}/{name}")
                elif speaker == speakers - 1:
                    testing.append(f"{word}/{name}")
    if with_lists:
        (root / "validation_list.txt").write_text("\n".join(validation) + "\n")
        (root / "testing_list.txt").write_text("\n".join(testing) + "\n")
    noise_dir = root / "_background_noise_"
    noise_dir.mkdir(exist_ok=True)
    noise = np.cumsum(rng.standard_normal(3 * 16000)) * 0.02 + rng.standard_normal(3 * 16000)
    noise = noise / np.abs(noise).max() * 2000
    scipy.io.wavfile.write(noise_dir / "noise.wav", 16000, noise.astype(np.int16))
    return root


def write_clips(folder: pathlib.Path, word: str, clips, stem: str = "user0001") -> None:
    """``clips`` (int16-scale arrays) as ``folder/word/STEM_nohash_N.wav``, the layout of
    a user's takes (`speech-hand record`)."""
    (folder / word).mkdir(parents=True, exist_ok=True)
    for n, clip in enumerate(clips):
        scipy.io.wavfile.write(folder / word / f"{stem}_nohash_{n}.wav", 16000,
                               np.asarray(clip, np.int16))


def tiny_tone_model(root: pathlib.Path, head: str = "temporal_conv"
                    ) -> tuple[pathlib.Path, pathlib.Path]:
    """A tone corpus under ``root`` (6 speakers, 2 clips each) and a tiny speech_embedding
    model trained on it (default vocabulary, 32 channels, ``head``): (corpus, model path)."""
    from traj_cnn.training.embedding_training import (
        EmbeddingTrainConfig,
        load_data,
        train_final,
    )

    tones = write_tone_corpus(root / "tones", speakers=6, clips_per_speaker=2)
    config = EmbeddingTrainConfig(
        data_dirs=[tones], out_dir=root / "run", real_variants=1, synth_variants=0,
        epochs=12, clips_per_epoch=512, batch_size=64, learning_rate=3e-3, channels=32,
        cache_dir=None, progress=False, num_threads=1, head=head)
    train_final(config, load_data(config, log=lambda _: None), log=lambda _: None)
    return tones, root / "run" / "model.pt"


def tiny_tone_base(tmp_path_factory: pytest.TempPathFactory, name: str,
                   head: str = "temporal_conv") -> tuple[pathlib.Path, ...]:
    """(folder, corpus, model) of :func:`tiny_tone_model` in a new folder ``name``: what
    each personalisation test module trains once and shares between its tests."""
    root = tmp_path_factory.mktemp(name)
    tones, model = tiny_tone_model(root, head=head)
    return root, tones, model


def write_takes_of_yes(folder: pathlib.Path, rng: np.random.Generator, count: int = 6,
                       jitter: bool = True) -> None:
    """``count`` takes of the new tone word under ``folder/takes`` (each within 1 % of
    NEW_HZ, or exactly at it without ``jitter``) and ``folder/new.yaml`` that adds it: the
    one word every personalisation test teaches a tiny model."""
    write_clips(folder / "takes", "yes", [
        tone_clip(NEW_HZ * rng.uniform(0.99, 1.01) if jitter else NEW_HZ, rng)
        for _ in range(count)])
    (folder / "new.yaml").write_text(NEW_WORD_YAML)


def write_fresh_clips(folder: pathlib.Path, rng: np.random.Generator,
                      words: tuple[str, ...] = ("yes", "zero", "one"),
                      speaker: str = "spk99zz") -> pathlib.Path:
    """Six clips of each of ``words`` ("yes" at NEW_HZ) by a ``speaker`` no model heard,
    under ``folder``: what judges whether a personalisation learnt and kept its words."""
    for word in words:
        hz = NEW_HZ if word == "yes" else WORD_TONES_HZ[word]
        write_clips(folder, word, [tone_clip(hz, rng) for _ in range(6)], speaker)
    return folder


def share_right(model: pathlib.Path, folder: pathlib.Path, word: str) -> float:
    """Share of ``folder/word`` clips whose five fingers are all within 0.25 of the word's
    trajectory in the model's own vocabulary (relaxed when it does not know the word)."""
    predictor = TrajectoryPredictor.from_checkpoint(model)
    vocabulary = predictor.vocabulary
    target = vocabulary.trajectory(word) if word in vocabulary else np.zeros(5)
    waves = np.stack([load_clip(p) for p in sorted((folder / word).glob("*.wav"))])
    error = np.abs(predictor.predict_waveforms(waves) - target)
    return float(np.mean(np.all(error <= 0.25, axis=1)))


def run_command(module: ModuleType, monkeypatch: pytest.MonkeyPatch, tmp_path: pathlib.Path,
                argv: Sequence[object]) -> int:
    """`speech-hand <module> ARGV` in-process, quiet and on one thread, its embedding cache
    under ``tmp_path`` so that no test reads the maps another one cached."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(
        ["--no-progress", "--threads", "1", *[str(a) for a in argv]]))


def option_argv(options: Mapping[str, object], variants: bool) -> list[str]:
    """``take_share=0.2`` as ``--take-share 0.2`` (True: the bare flag), after
    ``--variants 3`` with ``variants`` (fewer placements of each take: faster)."""
    argv = ["--variants", "3"] if variants else []
    for key, value in options.items():
        flag = f"--{key.replace('_', '-')}"
        argv += [flag] if value is True else [flag, str(value)]
    return argv
