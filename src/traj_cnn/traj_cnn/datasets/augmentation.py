"""Training-time augmentation and silence clips.

Waveform level, per clip and in this order: speed perturbation (resampling, which moves
pitch with tempo as a faster or slower talker does), a random time shift (zero fill),
a random gain, and background noise mixed at a random SNR; the result is clipped to
the int16 range as a microphone would. Spectrum level: vocal-tract-length perturbation
(``features.warp_frequency``). Feature level, after normalisation: SpecAugment
frequency and time masks (Park et al. 2019), set to 0, the training-set mean.

Noise comes from the data folders' ``_background_noise_`` recordings, or, when none is
given, from generated white, pink and brown noise. Everything draws from the
``numpy.random.Generator`` passed in, so a seed fixes it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import scipy.signal

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import CLIP_SAMPLES, SAMPLE_RATE_HZ

INT16_MIN, INT16_MAX = -32768.0, 32767.0


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths; zero switches a step off.

    ``speed_range`` r draws a speed factor in [1 - r, 1 + r]; ``vtlp_range`` likewise a
    warp factor; ``gain_db`` a gain in [-gain_db, +gain_db] dB; ``time_shift_ms`` a shift
    in [-time_shift_ms, +time_shift_ms]; noise is added with ``noise_probability`` at an
    SNR in [snr_db_min, snr_db_max]; ``freq_masks`` masks of up to ``freq_mask_rows``
    rows and ``time_masks`` masks of up to ``time_mask_frames`` frames per clip.
    """

    time_shift_ms: float = 100.0
    gain_db: float = 6.0
    noise_probability: float = 0.5
    snr_db_min: float = 5.0
    snr_db_max: float = 25.0
    speed_range: float = 0.0
    vtlp_range: float = 0.0
    freq_masks: int = 0
    freq_mask_rows: int = 0
    time_masks: int = 0
    time_mask_frames: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.noise_probability <= 1:
            raise TrajCnnError("noise probability must be in [0, 1]")
        if self.snr_db_min > self.snr_db_max:
            raise TrajCnnError("the SNR range is empty: give --snr-db MIN MAX with MIN <= MAX")
        if not (0 <= self.speed_range < 0.5 and 0 <= self.vtlp_range < 0.5):
            raise TrajCnnError("speed and VTLP ranges must be in [0, 0.5)")
        if min(self.time_shift_ms, self.gain_db, self.freq_masks, self.freq_mask_rows,
               self.time_masks, self.time_mask_frames) < 0:
            raise TrajCnnError("augmentation strengths cannot be negative")

    @property
    def changes_waveforms(self) -> bool:
        """True when clips differ from epoch to epoch before the feature is computed."""
        return bool(self.time_shift_ms or self.gain_db or self.noise_probability
                    or self.speed_range or self.vtlp_range)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form for checkpoints."""
        return dataclasses.asdict(self)


NO_AUGMENTATION = AugmentConfig(time_shift_ms=0.0, gain_db=0.0, noise_probability=0.0)


def generated_noise_bank(rng: np.random.Generator, seconds: float = 10.0) -> list[np.ndarray]:
    """White, pink (1/f) and brown (1/f^2) noise at a moderate int16 level."""
    length = int(seconds * SAMPLE_RATE_HZ)
    white = rng.standard_normal(length)
    spectrum = np.fft.rfft(rng.standard_normal(length))
    frequency = np.fft.rfftfreq(length, d=1.0 / SAMPLE_RATE_HZ)
    frequency[0] = frequency[1]
    bank = [white]
    for exponent in (0.5, 1.0):  # amplitude ~ f^-0.5 is pink power, f^-1 brown
        coloured = np.fft.irfft(spectrum / frequency**exponent, n=length)
        bank.append(coloured)
    return [noise / np.std(noise) * 1000.0 for noise in bank]


def _noise_segment(bank: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    noise = bank[int(rng.integers(len(bank)))]
    start = int(rng.integers(0, noise.size - CLIP_SAMPLES + 1))
    return noise[start:start + CLIP_SAMPLES]


def make_silence(count: int, bank: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """``count`` one-second "nothing said" clips: background noise at a random level.

    One in ten is digital silence (what a zero-padded, unfinished buffer looks like);
    the rest are noise segments scaled by a factor drawn log-uniformly in [0.01, 1].
    """
    clips = np.zeros((count, CLIP_SAMPLES), dtype=np.float64)
    for row in range(count):
        if rng.random() < 0.1:
            continue
        clips[row] = _noise_segment(bank, rng) * 10.0 ** rng.uniform(-2.0, 0.0)
    return np.clip(clips, INT16_MIN, INT16_MAX)


def _change_speed(waveform: np.ndarray, factor: float) -> np.ndarray:
    up, down = 100, max(1, int(round(100 * factor)))
    faster = scipy.signal.resample_poly(waveform, up, down)
    clip = np.zeros(CLIP_SAMPLES, dtype=np.float64)
    kept = min(CLIP_SAMPLES, faster.size)
    clip[:kept] = faster[:kept]
    return clip


def _shift(waveform: np.ndarray, samples: int) -> np.ndarray:
    if samples == 0:
        return waveform
    shifted = np.zeros_like(waveform)
    if samples > 0:
        shifted[samples:] = waveform[:-samples]
    else:
        shifted[:samples] = waveform[-samples:]
    return shifted


def augment_waveforms(waveforms: np.ndarray, config: AugmentConfig, bank: list[np.ndarray],
                      rng: np.random.Generator) -> np.ndarray:
    """Augmented copies of prepared waveforms (clips x 16000), float64, int16 scale."""
    output = np.array(waveforms, dtype=np.float64)
    max_shift = int(config.time_shift_ms * SAMPLE_RATE_HZ / 1000)
    for row in range(len(output)):
        clip = output[row]
        if config.speed_range:
            clip = _change_speed(clip, rng.uniform(1 - config.speed_range, 1 + config.speed_range))
        if max_shift:
            clip = _shift(clip, int(rng.integers(-max_shift, max_shift + 1)))
        if config.gain_db:
            clip = clip * 10.0 ** (rng.uniform(-config.gain_db, config.gain_db) / 20.0)
        if bank and config.noise_probability and rng.random() < config.noise_probability:
            signal_power = float(np.mean(np.square(clip)))
            noise = _noise_segment(bank, rng)
            noise_power = float(np.mean(np.square(noise)))
            if signal_power > 0 and noise_power > 0:
                snr_db = rng.uniform(config.snr_db_min, config.snr_db_max)
                clip = clip + noise * np.sqrt(signal_power / (noise_power * 10 ** (snr_db / 10)))
        output[row] = clip
    return np.clip(output, INT16_MIN, INT16_MAX)


def vtlp_factors(count: int, config: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """One warp factor per clip (all 1 when VTLP is off)."""
    if not config.vtlp_range:
        return np.ones(count)
    return rng.uniform(1 - config.vtlp_range, 1 + config.vtlp_range, size=count)


def spec_augment(features: np.ndarray, config: AugmentConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """Mask random row and frame bands of normalised features (clips x rows x frames)."""
    masked = np.array(features, copy=True)
    _, rows, frames = masked.shape
    for clip in masked:
        for _ in range(config.freq_masks):
            width = int(rng.integers(0, min(config.freq_mask_rows, rows) + 1))
            start = int(rng.integers(0, rows - width + 1))
            clip[start:start + width, :] = 0.0
        for _ in range(config.time_masks):
            width = int(rng.integers(0, min(config.time_mask_frames, frames) + 1))
            start = int(rng.integers(0, frames - width + 1))
            clip[:, start:start + width] = 0.0
    return masked


EQ_KNOTS = 6  # random gains at this many points evenly spaced on the mel scale, 0-8 kHz
REVERB_ONSET_S = 0.005  # the room's reflections start this long after the direct sound


@dataclasses.dataclass(frozen=True)
class ChannelAugment:
    """A random microphone and room for a training waveform (both off by default).

    Why: Speech Commands was recorded on its speakers' own phones and laptops, in their
    own rooms, so ten takes of a new word are also ten microphones and ten rooms. Speed,
    vocal tract and noise augmentation do not vary those. ``eq_db`` gives each waveform
    a smooth random frequency response (EQ_KNOTS gains uniform in +-``eq_db`` dB,
    interpolated on the mel scale), as a different microphone would; ``reverb_prob`` is
    the chance of a synthetic room: an exponentially decaying noise tail with a
    reverberation time drawn in ``rt60_s`` and a direct-to-reverberant energy ratio drawn
    in ``drr_db`` (the usual stand-in for measured room responses). The level (RMS) of
    the waveform is kept, so the gain augmentation still sets it.
    """

    eq_db: float = 0.0
    reverb_prob: float = 0.0
    rt60_s: tuple[float, float] = (0.15, 0.6)
    drr_db: tuple[float, float] = (0.0, 12.0)

    def __post_init__(self) -> None:
        if not 0 <= self.eq_db <= 20:
            raise TrajCnnError(f"the EQ range must be in [0, 20] dB, got {self.eq_db}")
        if not 0 <= self.reverb_prob <= 1:
            raise TrajCnnError(f"the reverb probability must be in [0, 1], got "
                               f"{self.reverb_prob}")
        if not 0.05 <= self.rt60_s[0] <= self.rt60_s[1] <= 2.0:
            raise TrajCnnError("reverberation times must satisfy 0.05 <= low <= high <= 2 s")
        if not self.drr_db[0] <= self.drr_db[1]:
            raise TrajCnnError("the direct-to-reverberant range is empty")

    @property
    def active(self) -> bool:
        """True when it changes waveforms at all."""
        return bool(self.eq_db or self.reverb_prob)


def _mel(hz: np.ndarray) -> np.ndarray:
    return 2595.0 * np.log10(1.0 + hz / 700.0)


def random_channel(waveform: np.ndarray, config: ChannelAugment,
                   rng: np.random.Generator) -> np.ndarray:
    """``waveform`` (int16 scale) as heard through a random microphone and room
    (:class:`ChannelAugment`), same length and RMS, clipped to the int16 range."""
    clip = np.asarray(waveform, np.float64)
    if not config.active or clip.size == 0:
        return clip.copy()
    level = float(np.sqrt(np.mean(np.square(clip))))
    out = clip
    if config.eq_db:
        knots_db = rng.uniform(-config.eq_db, config.eq_db, size=EQ_KNOTS)
        frequency = np.fft.rfftfreq(clip.size, d=1.0 / SAMPLE_RATE_HZ)
        position = _mel(frequency) / _mel(np.array(SAMPLE_RATE_HZ / 2.0))
        gain_db = np.interp(position, np.linspace(0.0, 1.0, EQ_KNOTS), knots_db)
        out = np.fft.irfft(np.fft.rfft(out) * 10.0 ** (gain_db / 20.0), n=clip.size)
    if config.reverb_prob and rng.random() < config.reverb_prob:
        rt60 = rng.uniform(*config.rt60_s)
        drr_db = rng.uniform(*config.drr_db)
        length = int(rt60 * SAMPLE_RATE_HZ)
        t = np.arange(length) / SAMPLE_RATE_HZ
        tail = rng.standard_normal(length) * np.exp(-6.908 * t / rt60)  # -60 dB at rt60
        tail[:int(REVERB_ONSET_S * SAMPLE_RATE_HZ)] = 0.0
        tail *= np.sqrt(10.0 ** (-drr_db / 10.0) / max(float(np.sum(np.square(tail))), 1e-12))
        tail[0] = 1.0  # the direct sound
        size = 1 << int(np.ceil(np.log2(clip.size + length - 1)))
        out = np.fft.irfft(np.fft.rfft(out, size) * np.fft.rfft(tail, size), size)[:clip.size]
    now = float(np.sqrt(np.mean(np.square(out))))
    if now > 0:
        out = out * (level / now)
    return np.clip(out, INT16_MIN, INT16_MAX)
