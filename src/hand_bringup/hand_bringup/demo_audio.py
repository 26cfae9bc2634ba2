"""A spoken command sequence for the demo and the graph tests, made offline with TTS.

Words are said by one synthetic voice (an engine+voice+variant of traj_cnn.datasets.synth), trimmed,
and laid on a timeline with ``gap_s`` of quiet room noise between them, so the simulated
hand has time to reach each gesture. The onsets are returned so what the graph did can be
matched to what was said.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from traj_cnn.datasets.synth import Speaker, TtsRequest, synthesize_tts, trim_silence, write_wav

RATE_HZ = 16000
DEFAULT_VOICE = ("flite", "rms", "t0", "rms")  # held out of training


@dataclass
class SpokenWord:
    """One word of the sequence and where it lies in the file."""

    word: str
    onset_s: float
    duration_s: float


def speaker_from_name(name: str) -> Speaker:
    """``engine:voice[:variant]`` -> Speaker, e.g. ``espeak:en-us:m3`` or ``flite:slt``."""
    parts = name.split(":")
    if len(parts) < 2 or parts[0] not in ("espeak", "flite", "festival"):
        raise ValueError(f"voice {name!r} is not of the form engine:voice[:variant], "
                         "e.g. flite:slt or espeak:en-us:m3")
    engine, voice = parts[0], parts[1]
    variant = parts[2] if len(parts) > 2 else ("" if engine == "espeak" else "t0")
    return Speaker(engine, voice, variant, voice)


def say(word: str, speaker: Speaker, work_dir: Path) -> np.ndarray:
    """One trimmed utterance at 16 kHz, float in [-1, 1]."""
    from scipy.signal import resample_poly

    (raw, rate), = synthesize_tts(speaker, [TtsRequest(word, 1.0, None, 1.0)], work_dir)
    if rate != RATE_HZ:
        raw = resample_poly(raw, RATE_HZ, rate)
    return trim_silence(raw, RATE_HZ)


def command_sequence(
    words: list[str],
    voice: str = ":".join(DEFAULT_VOICE[:3]),
    gap_s: float = 3.0,
    lead_s: float = 1.0,
    noise_dbfs: float = -60.0,
    peak_dbfs: float = -6.0,
    seed: int = 0,
) -> tuple[np.ndarray, list[SpokenWord]]:
    """The whole sequence as int16 samples and the words' positions."""
    speaker = speaker_from_name(voice)
    rng = np.random.default_rng(seed)
    pieces: list[np.ndarray] = [np.zeros(int(lead_s * RATE_HZ))]
    spoken: list[SpokenWord] = []
    t = lead_s
    with tempfile.TemporaryDirectory(prefix="speech_hand_demo_") as tmp:
        for word in words:
            audio = say(word, speaker, Path(tmp))
            audio = audio / max(1e-9, float(np.max(np.abs(audio)))) * 10 ** (peak_dbfs / 20)
            spoken.append(SpokenWord(word, t, len(audio) / RATE_HZ))
            pieces += [audio, np.zeros(int(gap_s * RATE_HZ))]
            t += len(audio) / RATE_HZ + gap_s
    signal = np.concatenate(pieces)
    signal = signal + rng.normal(0.0, 10 ** (noise_dbfs / 20), signal.size)
    return np.clip(np.round(signal * 32767), -32768, 32767).astype(np.int16), spoken


def write_sequence(path: Path, samples: np.ndarray) -> Path:
    """Write a 16 kHz mono int16 WAV."""
    write_wav(path, samples)
    return path
