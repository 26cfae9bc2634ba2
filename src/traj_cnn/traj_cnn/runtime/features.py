"""Speech 2D features: the paper's log spectrogram, plus log-mel and MFCC.

Every feature starts from the same one-second, 16 kHz clip on the int16 scale and the
same short-time power spectrum, ``scipy.signal.spectrogram(x, fs=16000)`` with scipy's
defaults (256-sample Tukey(0.25) window, 32 samples of overlap, so 129 frequencies x 71
frames). The paper's feature is ``log(S + 1e-10)`` of that; log-mel pools the same power
with a mel filterbank before the log, and MFCC is the DCT of the log-mel. Sharing the
framing means every feature has 71 frames and the model only has to adapt its frequency
axis.

Amplitude convention ("int16 scale"): integer input is used as it is (int16 counts;
int32 and uint8 are converted to int16 counts), floating input is taken as full scale
+-1.0 and multiplied by 32768. The paper's 1e-10 floor was chosen for that scale.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from traj_cnn.errors import TrajCnnError

SAMPLE_RATE_HZ = 16000
CLIP_SAMPLES = 16000
SPECTROGRAM_SHAPE = (129, 71)
LOG_OFFSET = 1e-10
FEATURE_NAMES = ("log_spectrogram", "log_mel", "mfcc", "speech_embedding")
EMBEDDING_VALUES = 96  # speech_embedding: values per embedding (the map's rows)
_FLOAT_PEAK_LIMIT = 2.0  # full-scale float audio, with room for resampling overshoot


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Which 2D feature to compute and its parameters; stored in every checkpoint.

    ``n_mels``, ``fmin_hz`` and ``fmax_hz`` apply to log_mel and mfcc; ``n_mfcc`` (the
    number of cepstral coefficients kept, c0 included) to mfcc only. ``speech_embedding``
    is the pretrained front end's map (:mod:`traj_cnn.runtime.speech_embedding`): 96 values x
    ``embedding_frames`` embeddings (80 ms apart) ending where the detector ends the
    utterance (:mod:`traj_cnn.runtime.embedding_feature`); it is computed by the checkpoint's
    front-end weights, not by the functions of this module. ``decision_grids`` (1 or 2,
    speech_embedding only) is how many 80 ms grids, 40 ms apart, a decision averages: two
    make it depend less on where the grid falls (MODEL_CARD.md, "Two grids").
    """

    name: str = "log_spectrogram"
    n_mels: int = 40
    fmin_hz: float = 20.0
    fmax_hz: float = 8000.0
    n_mfcc: int = 13
    embedding_frames: int = 16
    decision_grids: int = 1

    def __post_init__(self) -> None:
        if self.name not in FEATURE_NAMES:
            raise TrajCnnError(
                f"unknown feature {self.name!r}; choose one of {', '.join(FEATURE_NAMES)}"
            )
        if self.n_mels < 2:
            raise TrajCnnError(f"n_mels must be at least 2, got {self.n_mels}")
        if not 0 <= self.fmin_hz < self.fmax_hz <= SAMPLE_RATE_HZ / 2:
            raise TrajCnnError(
                f"need 0 <= fmin_hz < fmax_hz <= {SAMPLE_RATE_HZ // 2}, got "
                f"{self.fmin_hz} and {self.fmax_hz}"
            )
        if not 1 <= self.n_mfcc <= self.n_mels:
            raise TrajCnnError(f"n_mfcc must be in 1..n_mels ({self.n_mels}), got {self.n_mfcc}")
        if not 3 <= self.embedding_frames <= 64:
            raise TrajCnnError(
                f"embedding_frames must be in 3..64, got {self.embedding_frames}")
        if self.decision_grids not in (1, 2):
            raise TrajCnnError(f"decision_grids must be 1 or 2, got {self.decision_grids}")
        if self.decision_grids != 1 and self.name != "speech_embedding":
            raise TrajCnnError("decision_grids applies to the speech_embedding feature only")

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, frames) of the feature for a one-second clip."""
        if self.name == "speech_embedding":
            return EMBEDDING_VALUES, self.embedding_frames
        rows = {"log_spectrogram": SPECTROGRAM_SHAPE[0], "log_mel": self.n_mels,
                "mfcc": self.n_mfcc}[self.name]
        return rows, SPECTROGRAM_SHAPE[1]

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form for checkpoints and JSON."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FeatureConfig:
        """Inverse of ``to_dict``; unknown keys are an error so typos are caught."""
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise TrajCnnError(
                f"unknown feature parameters {sorted(unknown)}; known: {sorted(known)}"
            )
        return cls(**dict(data))


def to_int16_scale(samples: np.ndarray) -> np.ndarray:
    """Return ``samples`` as float64 on the int16 scale (see the module docstring)."""
    array = np.asarray(samples)
    if array.dtype == np.uint8:  # 8-bit WAV: unsigned, offset 128
        return (array.astype(np.float64) - 128.0) * 256.0
    if array.dtype == np.int32:  # 32-bit WAV: keep the top 16 bits' scale
        return array.astype(np.float64) / 65536.0
    if np.issubdtype(array.dtype, np.integer):
        return array.astype(np.float64)
    if np.issubdtype(array.dtype, np.floating):
        values = array.astype(np.float64)
        if not np.all(np.isfinite(values)):
            raise TrajCnnError("audio contains NaN or infinite samples; check the audio source")
        peak = float(np.max(np.abs(values))) if values.size else 0.0
        if peak > _FLOAT_PEAK_LIMIT:
            raise TrajCnnError(
                f"floating-point audio must be full scale +-1.0, but its peak is {peak:.1f}; "
                "pass int16 counts as an integer array (a prepared waveform goes to "
                "power_spectrogram or compute_features_batch, not back through "
                "prepare_waveform)"
            )
        return values * 32768.0
    raise TrajCnnError(
        f"audio samples of dtype {array.dtype} are not supported; pass int16 or float"
    )


def to_mono_16k(samples: np.ndarray, sample_rate: int, channels: int = 1) -> np.ndarray:
    """Mix down and resample to 16 kHz, keeping the full length; float64, int16 scale.

    ``samples`` is 1D (interleaved when ``channels`` > 1) or 2D (frames x channels);
    channels are averaged and other rates go through ``scipy.signal.resample_poly``.
    """
    array = np.asarray(samples)
    if array.ndim == 2:
        mono = to_int16_scale(array).mean(axis=1)
    elif array.ndim == 1:
        if channels < 1:
            raise TrajCnnError(f"channels must be at least 1, got {channels}")
        if array.size % channels:
            raise TrajCnnError(
                f"{array.size} interleaved samples do not divide into {channels} channels; "
                "send whole frames"
            )
        mono = to_int16_scale(array)
        if channels > 1:
            mono = mono.reshape(-1, channels).mean(axis=1)
    else:
        raise TrajCnnError(f"audio must be 1D or 2D (frames x channels), got shape {array.shape}")
    if not np.all(np.isfinite(mono)):
        raise TrajCnnError("audio contains NaN or infinite samples; check the audio source")
    rate = int(sample_rate)
    if rate <= 0 or rate != sample_rate:
        raise TrajCnnError(f"sample rate must be a positive integer in Hz, got {sample_rate}")
    if rate != SAMPLE_RATE_HZ and mono.size:
        import scipy.signal  # lazy, as below

        divisor = math.gcd(rate, SAMPLE_RATE_HZ)
        mono = scipy.signal.resample_poly(mono, SAMPLE_RATE_HZ // divisor, rate // divisor)
    return mono


def prepare_waveform(samples: np.ndarray, sample_rate: int, channels: int = 1) -> np.ndarray:
    """Turn any clip into the model's input waveform: 16000 float64 samples at 16 kHz.

    Mixed down and resampled by ``to_mono_16k``, then LEFT-ALIGNED: a shorter clip is
    zero-padded at the end and a longer one keeps its first second (as Speech Commands
    clips are stored and the paper's code read them). The result is on the int16 scale
    and goes to ``power_spectrogram`` / ``compute_features_batch``; passing it through
    this function again is refused, since floats are read as full scale +-1.0.
    """
    mono = to_mono_16k(samples, sample_rate, channels)
    clip = np.zeros(CLIP_SAMPLES, dtype=np.float64)
    kept = min(CLIP_SAMPLES, mono.size)
    clip[:kept] = mono[:kept]
    return clip


def power_spectrogram(waveforms: np.ndarray) -> np.ndarray:
    """``scipy.signal.spectrogram(x, fs=16000)`` with its defaults over the last axis.

    Shape (..., 129, frames); 71 frames for a one-second clip.
    """
    import scipy.signal  # lazy: a checkpoint reader needs FeatureConfig, not scipy

    _, _, power = scipy.signal.spectrogram(np.asarray(waveforms, dtype=np.float64),
                                           fs=SAMPLE_RATE_HZ, axis=-1)
    return power


def log_spectrogram(samples: np.ndarray, sample_rate: int = SAMPLE_RATE_HZ) -> np.ndarray:
    """The paper's feature: ``log(S + 1e-10)`` of the default scipy spectrogram, 129 x 71.

    ``samples`` is a mono clip (or frames x channels), prepared by ``prepare_waveform``
    (mixed down, resampled to 16 kHz, left-aligned to one second, int16 scale).
    """
    waveform = prepare_waveform(samples, sample_rate)
    return np.log(power_spectrogram(waveform) + LOG_OFFSET).astype(np.float32)


def _hz_to_mel(hz: np.ndarray | float) -> np.ndarray:
    return 2595.0 * np.log10(1.0 + np.asarray(hz, dtype=np.float64) / 700.0)


def _mel_to_hz(mel: np.ndarray | float) -> np.ndarray:
    return 700.0 * (10.0 ** (np.asarray(mel, dtype=np.float64) / 2595.0) - 1.0)


def mel_filterbank(n_mels: int, fmin_hz: float, fmax_hz: float,
                   n_freqs: int = SPECTROGRAM_SHAPE[0]) -> np.ndarray:
    """Triangular HTK-mel filters over the spectrogram's linear frequency bins.

    Shape (n_mels, n_freqs). The 129 bins are 62.5 Hz apart, narrower than the lowest
    mel bands when n_mels is large; a filter that would catch no bin gets weight 1 on
    the bin nearest its centre, so no band is identically zero (its log would be the
    floor for every clip and carry nothing).
    """
    bin_hz = np.linspace(0.0, SAMPLE_RATE_HZ / 2, n_freqs)
    edges_hz = _mel_to_hz(np.linspace(_hz_to_mel(fmin_hz), _hz_to_mel(fmax_hz), n_mels + 2))
    weights = np.zeros((n_mels, n_freqs), dtype=np.float64)
    for band in range(n_mels):
        low, centre, high = edges_hz[band], edges_hz[band + 1], edges_hz[band + 2]
        rising = (bin_hz - low) / (centre - low)
        falling = (high - bin_hz) / (high - centre)
        weights[band] = np.clip(np.minimum(rising, falling), 0.0, None)
        if not weights[band].any():
            weights[band, int(np.argmin(np.abs(bin_hz - centre)))] = 1.0
    return weights


_FILTERBANKS: dict[tuple[int, float, float], np.ndarray] = {}


def _cached_filterbank(config: FeatureConfig) -> np.ndarray:
    key = (config.n_mels, config.fmin_hz, config.fmax_hz)
    if key not in _FILTERBANKS:
        _FILTERBANKS[key] = mel_filterbank(*key)
    return _FILTERBANKS[key]


def features_from_power(power: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Map power spectrograms (..., 129, frames) to the configured feature, float32."""
    if config.name == "speech_embedding":
        raise TrajCnnError("the speech_embedding feature comes from the checkpoint's front "
                           "end (TrajectoryPredictor), not from a power spectrogram")
    if config.name == "log_spectrogram":
        return np.log(power + LOG_OFFSET).astype(np.float32)
    mel_power = np.einsum("mf,...ft->...mt", _cached_filterbank(config), power)
    log_mel = np.log(mel_power + LOG_OFFSET)
    if config.name == "log_mel":
        return log_mel.astype(np.float32)
    import scipy.fft  # lazy, as above

    cepstra = scipy.fft.dct(log_mel, type=2, norm="ortho", axis=-2)
    return cepstra[..., : config.n_mfcc, :].astype(np.float32)


def compute_features(samples: np.ndarray, sample_rate: int, config: FeatureConfig) -> np.ndarray:
    """One clip's feature (``config.shape``), after ``prepare_waveform``."""
    waveform = prepare_waveform(samples, sample_rate)
    return features_from_power(power_spectrogram(waveform), config)


def compute_features_batch(waveforms: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Features of prepared waveforms (batch x 16000), one scipy call for the batch."""
    return features_from_power(power_spectrogram(waveforms), config)


def warp_frequency(power: np.ndarray, alpha: float, boundary: float = 0.8) -> np.ndarray:
    """Vocal-tract-length perturbation of power spectrograms (..., freqs, frames).

    Output bin f reads the input at w(f) = f / alpha below ``boundary`` x Nyquist and
    joins Nyquist linearly above it, so alpha > 1 moves formants up (a shorter vocal
    tract) and alpha < 1 down, keeping the band edges fixed (Jaitly & Hinton 2013).
    """
    n_freqs = power.shape[-2]
    position = np.arange(n_freqs, dtype=np.float64)
    knee = boundary * (n_freqs - 1)
    last = n_freqs - 1.0
    source = np.where(
        position <= knee,
        position / alpha,
        knee / alpha + (position - knee) * (last - knee / alpha) / (last - knee),
    )
    source = np.clip(source, 0.0, last)
    lower = np.floor(source).astype(np.int64)
    upper = np.minimum(lower + 1, n_freqs - 1)
    fraction = (source - lower)[:, None]
    return power[..., lower, :] * (1.0 - fraction) + power[..., upper, :] * fraction
