"""Speaker gate: only the enrolled user's voice may move the hand (no ROS).

The paper's open problem: anyone in the room who says "five" opens the hand. The gate
compares each detected utterance with a voice profile made at enrollment and lets the
trajectory through only when the two are close enough. The encoder is resemblyzer's GE2E
network, its weights shipped in the wheel (:class:`SpeakerEncoder`); the score is AS-norm
against a shipped cohort of other voices, so one threshold means the same for every
profile (:class:`SpeakerGate`); an enrollment whose clips are spread is warned about or
refused (:class:`EnrollmentQuality`); a profile names its encoder, and a mismatch, a
missing or a corrupt profile is an error, never a silent pass (:class:`VoiceProfile`).
Figures: docs/speaker_gate.md.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import importlib.metadata
import json
import math
import os
import pathlib
import tempfile
import warnings
from typing import Any

import numpy as np

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import SAMPLE_RATE_HZ, to_int16_scale
from traj_cnn.speaker.speaker_cohort import (
    DEFAULT_TOP_K,
    Cohort,
    ScoreNormaliser,
    default_cohort_path,
)

EMBEDDING_SIZE = 256
WINDOW_SCHEMES = ("utterance", "partials")
DEFAULT_WINDOW_SCHEME = "utterance"
PRECISIONS = ("auto", "float32", "bfloat16")
# Normalised-score thresholds per encoder setting and number of enrollment clips, chosen
# by bench/speaker_gate_eval.py on its set A of Speech Commands speakers (AS-norm against
# the shipped cohort), and the false accept / false reject they gave on set B, speakers
# never used for the cohort or the threshold (bench/results/speaker_gate.json, "shipped";
# test_speaker_gate keeps the two equal). Other clip counts interpolate in log(k).
DEFAULT_THRESHOLDS: dict[str, dict[int, float]] = {
    "utterance/bfloat16": {3: 2.0168, 5: 2.3874, 10: 2.8105},
    "utterance/float32": {3: 2.0265, 5: 2.3946, 10: 2.8301},
    "partials/bfloat16": {3: 1.4819, 5: 1.8309, 10: 2.1683},
    "partials/float32": {3: 1.5954, 5: 1.9364, 10: 2.1971},
}
EXPECTED_RATES: dict[str, dict[int, tuple[float, float]]] = {
    "utterance/bfloat16": {3: (0.0338, 0.091), 5: (0.0268, 0.0618), 10: (0.0268, 0.0461)},
    "utterance/float32": {3: (0.0339, 0.0906), 5: (0.0268, 0.0623), 10: (0.0263, 0.0485)},
    "partials/bfloat16": {3: (0.0288, 0.0948), 5: (0.023, 0.0683), 10: (0.0227, 0.0533)},
    "partials/float32": {3: (0.0281, 0.0929), 5: (0.0224, 0.0721), 10: (0.0245, 0.0493)},
}
DEFAULT_THRESHOLD = DEFAULT_THRESHOLDS["utterance/float32"][5]
# The table before the cohort held room copies (cohorts 0700a91a7774ad98 partials,
# 3aa24f8d6910ae11 utterance): a profile holding one of these was given the default then,
# so the gate gives it today's default (VoiceProfile.cohort, SpeakerGate).
PREVIOUS_DEFAULT_THRESHOLDS: dict[str, dict[int, float]] = {
    "partials/bfloat16": {3: 1.9985, 5: 2.2766, 10: 2.5368},
    "partials/float32": {3: 2.1088, 5: 2.3505, 10: 2.6107},
    "utterance/bfloat16": {3: 2.2331, 5: 2.5311, 10: 2.8874},
    "utterance/float32": {3: 2.2432, 5: 2.5413, 10: 2.892},
}
# Normalised thresholds are cohort standard deviations above the closest impostors. At 1
# the gate passes 4.5-7 % of impostors (set A, k = 5); the floor also refuses a cosine
# threshold (0-1] carried over from before normalisation, which would open the gate.
MIN_THRESHOLD = 1.0
MAX_THRESHOLD = 20.0
NO_VOICE_SCORE = float("-inf")
# Enrollment quality levels on the mean mutual cosine of the enrollment clips, from the
# FR of profiles in each bin on set A (bench/results/speaker_gate.json).
# k = 5, set A: mean mutual cosine < 0.65 -> 57 % FR, 0.65-0.75 -> 17 %, >= 0.75 -> <= 8 %.
SPREAD_WARN_MUTUAL = 0.75
SPREAD_REFUSE_MUTUAL = 0.65
DEFAULT_PROFILE_PATH = pathlib.Path("~/.config/speech_hand/voice_profile.json")
PROFILE_FORMAT = "speech_hand_voice_profile"
PROFILE_FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
MIN_ENROLL_UTTERANCES = 3
# Below this the VAD-trimmed audio is too little to describe a voice (a whisper, a click):
# the untrimmed utterance is embedded instead.
MIN_VOICED_SAMPLES = SAMPLE_RATE_HZ // 4
MIN_UTTERANCE_SAMPLES = SAMPLE_RATE_HZ // 10
_NORMALISE_TO_DBFS = -30.0  # resemblyzer's hparams.audio_norm_target_dBFS
_PARTIALS_N_FRAMES = 160  # resemblyzer's hparams.partials_n_frames (1.6 s)
_PARTIALS_PER_S = 1.3  # embed_utterance's defaults: windows per second, last window's
_PARTIALS_MIN_COVERAGE = 0.75  # least share of real audio
_FIX_PROFILE = "create one with `speech-hand enroll` or turn the speaker gate off"


class NoVoiceError(ValueError):
    """The audio holds nothing to embed (empty, too short or digital silence)."""


def _import_resemblyzer() -> tuple[Any, Any]:
    try:
        with warnings.catch_warnings():
            # resemblyzer imports scipy.ndimage.morphology, webrtcvad pkg_resources: both
            # deprecated, both still there in the pinned scipy and setuptools.
            warnings.simplefilter("ignore", DeprecationWarning)
            from resemblyzer import audio, voice_encoder
    except ImportError as error:
        raise TrajCnnError(
            f"the speaker gate needs the resemblyzer package ({error}); install the pinned "
            "requirements with scripts/setup.sh (pip install -r requirements.txt)"
        ) from None
    return audio, voice_encoder


def _weights_path() -> pathlib.Path:
    """resemblyzer's shipped ``pretrained.pt``, found without importing the package."""
    try:
        distribution = importlib.metadata.distribution("resemblyzer")
    except importlib.metadata.PackageNotFoundError:
        raise TrajCnnError(
            "the speaker gate needs the resemblyzer package; install the pinned requirements "
            "with scripts/setup.sh (pip install -r requirements.txt)"
        ) from None
    path = pathlib.Path(str(distribution.locate_file("resemblyzer/pretrained.pt")))
    if not path.is_file():
        raise TrajCnnError(
            f"resemblyzer is installed but its weights {path} are missing; reinstall it "
            "(pip install --force-reinstall --no-deps resemblyzer==0.1.4)"
        )
    return path


def native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX512-BF16 or AMX), per torch.

    torch exposes the probes only as private helpers of ``torch.cpu``; where they are
    gone the answer is False and the encoder stays in float32.
    """
    import torch

    for probe in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        check = getattr(torch.cpu, probe, None)
        try:
            if check is not None and check():
                return True
        except RuntimeError:
            continue
    return False


class SpeakerEncoder:
    """Utterance -> 256-d unit speaker embedding, with resemblyzer's GE2E network.

    Encoder: the GE2E speaker encoder of the PyPI package ``resemblyzer`` (a 3-layer LSTM
    over 40-band mel frames, 256-d embedding), whose weights ``pretrained.pt`` ship inside
    the wheel, so nothing is fetched at run time. Its own code is used: the volume
    normalisation of ``preprocess_wav`` (without resampling, our audio is 16 kHz already),
    ``compute_partial_slices`` and the ``VoiceEncoder`` network; the eight lines of
    ``embed_utterance`` that join them are repeated in ``SpeakerEncoder`` so that the network
    can run in bfloat16 (the float32 result is identical to resemblyzer's). Its WebRTC-VAD
    silence trimming and mel spectrogram are repeated here too, bit for bit, without the
    per-call set-up that made them 1.7 ms of a 5 ms utterance (see ``_mel_spectrogram``).

    Window schemes (bench/speaker_gate_eval.py, bench/results/speaker_gate.json; latency
    bench/speaker_gate_latency.py, bench/results/speaker_gate_latency.json): ``utterance``
    (default) runs the LSTM once over the utterance's own VAD-trimmed frames (~70 for a
    one-second word); ``partials`` is resemblyzer's own, 1.6 s windows, so a one-second word
    is zero-padded to 160 frames and the LSTM, which is most of the time, takes ~1.5-2
    times as long. With AS-norm and 5 clips both meet FA <= 3 % at FR <= 10 % on speakers the
    gate never met; ``utterance`` is the one that keeps the 10 ms p95 budget with margin on
    this 2-core machine with the other core busy (~4-5 ms p50, ~7 ms p95 in bfloat16 when
    the gate has its core). Longer utterances go through partials in both. bfloat16 halves
    the LSTM's time on a CPU with native bfloat16 and moves embeddings by a cosine of
    0.996-0.999, hence ``precision="auto"``; without it float32 ``utterance`` is the fastest
    setting. The normalisation adds ~0.1 ms.

    The network (17 MB, plus librosa's import and first-call set-up, ~1 s in all) loads
    on the first ``embed`` or ``load`` call, so building a node or parsing a command costs
    nothing; call ``load`` at start-up to keep that second out of the first utterance.
    Not thread-safe; torch's thread count is the caller's (the latency figures are for one
    thread).

    ``precision``: the network in float32, or in bfloat16, which halves its time
    on a CPU with native bfloat16 and moves embeddings by a cosine of 0.996-0.999;
    ``auto`` picks bfloat16 only on such a CPU. The precision is part of the encoder's
    name, so a profile is scored in the precision it was made in.
    """

    def __init__(self, window_scheme: str = DEFAULT_WINDOW_SCHEME,
                 precision: str = "auto") -> None:
        if window_scheme not in WINDOW_SCHEMES:
            raise TrajCnnError(
                f"unknown speaker window scheme {window_scheme!r}; choose "
                f"{' or '.join(WINDOW_SCHEMES)}"
            )
        if precision not in PRECISIONS:
            raise TrajCnnError(
                f"unknown speaker encoder precision {precision!r}; choose "
                f"{', '.join(PRECISIONS)}"
            )
        self.window_scheme = window_scheme
        self.requested_precision = precision
        self._network: Any = None
        self._audio: Any = None
        self._torch: Any = None
        self._blas: Any = None
        self._bfloat16: bool | None = None
        self._version: str | None = None

    @property
    def name(self) -> str:
        """Encoder, window scheme, precision: profiles and scores compare only within one."""
        return f"resemblyzer-ge2e/{self.window_scheme}/{self.precision}"

    @property
    def version(self) -> str:
        """Package version and the first 16 hex digits of the weights' sha256."""
        if self._version is None:
            path = _weights_path()
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            self._version = f"{importlib.metadata.version('resemblyzer')}+{digest[:16]}"
        return self._version

    @property
    def precision(self) -> str:
        """The precision the LSTM runs in, ``auto`` resolved."""
        if self._bfloat16 is None:
            self._bfloat16 = self.requested_precision == "bfloat16" or (
                self.requested_precision == "auto" and native_bfloat16())
        return "bfloat16" if self._bfloat16 else "float32"

    def load(self) -> None:
        """Load the network now (idempotent)."""
        if self._network is not None:
            return
        import torch
        from threadpoolctl import ThreadpoolController

        audio, voice_encoder = _import_resemblyzer()
        network = voice_encoder.VoiceEncoder(
            device="cpu", verbose=False, weights_fpath=_weights_path())
        network.eval()
        if self.precision == "bfloat16":
            # Weights cast once here; under autocast every call re-cast 5 MB of them.
            network.to(torch.bfloat16)
        self._audio, self._network, self._torch = audio, network, torch
        # Made after resemblyzer's imports so it sees every BLAS that numpy/scipy loaded.
        self._blas = ThreadpoolController()
        # The first embedding pays librosa's lazy imports and first-call set-up, ~0.9 s:
        # spend it here, not on the user's first word.
        try:
            self._embed_loaded(np.random.default_rng(0).normal(0.0, 0.1, SAMPLE_RATE_HZ))
        except NoVoiceError:
            pass

    def embed(self, samples: np.ndarray) -> np.ndarray:
        """Embedding of one mono 16 kHz utterance (int16 counts, or float at +-1.0 full scale).

        Returns a float32 unit vector of EMBEDDING_SIZE. Raises NoVoiceError when the audio
        is shorter than 0.1 s or digitally silent: there is no voice to describe.
        """
        self.load()
        return self._embed_loaded(samples)

    def _embed_loaded(self, samples: np.ndarray) -> np.ndarray:
        # The mel projection is a small BLAS product: on a busy 2-core machine OpenBLAS's
        # own threads made it take 10-15 ms instead of 0.8 ms, so BLAS runs on one thread
        # here (restored on return; 15 us).
        with self._blas.limit(limits=1, user_api="blas"):
            return self._embed_windows(self._windows(self._prepared(samples)))

    def _embed_windows(self, mels: np.ndarray) -> np.ndarray:
        """The network on mel windows (windows x frames x 40), then resemblyzer's
        embed_utterance: the normalised mean of the windows' embeddings."""
        torch = self._torch
        with torch.inference_mode():
            dtype = torch.bfloat16 if self.precision == "bfloat16" else torch.float32
            partials = self._network(torch.from_numpy(mels).to(dtype)).float().numpy()
        embedding = partials.astype(np.float64).mean(axis=0)
        norm = float(np.linalg.norm(embedding))
        if not math.isfinite(norm) or norm == 0.0:
            raise NoVoiceError("the encoder found nothing of a voice in this audio")
        return (embedding / norm).astype(np.float32)

    def _windows(self, wav: np.ndarray) -> np.ndarray:
        """Mel windows, windows x frames x 40, for the network (see the module docstring).

        ``partials`` is resemblyzer's embed_utterance cut (its own compute_partial_slices,
        zero padding to the last window's end, one mel spectrogram); the lines are repeated
        here only so that the network call can run in bfloat16.
        """
        if self.window_scheme == "utterance":
            mel = _mel_spectrogram(wav)
            if len(mel) <= _PARTIALS_N_FRAMES:
                return mel[None]
        wav_slices, mel_slices = self._network.compute_partial_slices(
            len(wav), rate=_PARTIALS_PER_S, min_coverage=_PARTIALS_MIN_COVERAGE)
        if wav_slices[-1].stop >= len(wav):
            wav = np.pad(wav, (0, wav_slices[-1].stop - len(wav)), "constant")
        mel = _mel_spectrogram(wav)
        return np.ascontiguousarray(np.stack([mel[cut] for cut in mel_slices]))

    def _prepared(self, samples: np.ndarray) -> np.ndarray:
        """resemblyzer's preprocess_wav at 16 kHz, keeping the audio when VAD drops most."""
        array = np.asarray(samples)
        if array.ndim != 1:
            raise TrajCnnError(
                f"the speaker encoder takes one mono utterance (1D), got shape {array.shape}")
        if array.size < MIN_UTTERANCE_SAMPLES:
            raise NoVoiceError(f"{array.size} samples is too short to embed a voice")
        wav = (to_int16_scale(array) / 32768.0).astype(np.float32)
        if not np.any(wav):
            raise NoVoiceError("the audio is digital silence")
        wav = self._audio.normalize_volume(wav, _NORMALISE_TO_DBFS, increase_only=True)
        wav = np.clip(wav, -1.0, 1.0)  # the VAD packs int16; a clipped peak must not wrap
        voiced = _trim_long_silences(wav)
        return voiced if voiced.size >= MIN_VOICED_SAMPLES else wav


# resemblyzer's audio front end (resemblyzer/audio.py, hparams.py), repeated with the
# same arithmetic minus its per-call set-up: its wav_to_mel_spectrogram rebuilds the mel
# filterbank and the window on every call (0.3 ms) and goes through librosa.stft's checks
# (0.2 ms); its trim_long_silences packs the samples for the VAD with struct.pack(*array)
# (0.6 ms). Both results are bit-identical to resemblyzer's (test_speaker_gate checks it
# on real and synthetic audio), so embeddings, cohort and thresholds are unchanged.
_MEL_N_FFT = SAMPLE_RATE_HZ * 25 // 1000  # hparams.mel_window_length 25 ms: 400 samples
_MEL_HOP = SAMPLE_RATE_HZ * 10 // 1000  # hparams.mel_window_step 10 ms: 160 samples
_MEL_BANDS = 40  # hparams.mel_n_channels
_VAD_WINDOW = SAMPLE_RATE_HZ * 30 // 1000  # hparams.vad_window_length 30 ms
_VAD_AVERAGE_WIDTH = 8  # hparams.vad_moving_average_width
_VAD_MAX_SILENCE = 6  # hparams.vad_max_silence_length
_INT16_MAX = (2**15) - 1  # resemblyzer's int16_max


@functools.cache
def _mel_constants() -> tuple[np.ndarray, np.ndarray]:
    """(mel filterbank 40 x 201, periodic Hann window): librosa's, built once."""
    import librosa

    basis = librosa.filters.mel(sr=SAMPLE_RATE_HZ, n_fft=_MEL_N_FFT, n_mels=_MEL_BANDS)
    window = librosa.filters.get_window("hann", _MEL_N_FFT, fftbins=True)
    return basis, window


def _mel_spectrogram(wav: np.ndarray) -> np.ndarray:
    """resemblyzer's wav_to_mel_spectrogram (librosa's power mel, centred frames), frames x 40.

    ``wav`` must be at least _MEL_N_FFT // 2 + 1 samples (the encoder's inputs are >= 0.1 s).
    """
    basis, window = _mel_constants()
    padded = np.pad(np.asarray(wav, dtype=np.float32), (_MEL_N_FFT // 2, _MEL_N_FFT // 2))
    frames = np.lib.stride_tricks.sliding_window_view(padded, _MEL_N_FFT)[::_MEL_HOP]
    spectrum = np.fft.rfft(frames * window, axis=-1).astype(np.complex64)
    power = np.abs(spectrum) ** 2
    mel = np.einsum("...ft,mf->...mt", power.T, basis, optimize=True)
    return np.ascontiguousarray(mel.astype(np.float32).T)


def _trim_long_silences(wav: np.ndarray) -> np.ndarray:
    """resemblyzer's trim_long_silences: WebRTC VAD (mode 3) on 30 ms windows, smoothed and
    dilated, silences longer than that removed. A fresh Vad per utterance, as there: the VAD
    keeps state from one window to the next."""
    import webrtcvad
    from scipy.ndimage import binary_dilation

    wav = wav[:len(wav) - (len(wav) % _VAD_WINDOW)]
    pcm = np.round(wav * _INT16_MAX).astype(np.int16).astype("<i2").tobytes()
    vad = webrtcvad.Vad(mode=3)
    step = _VAD_WINDOW * 2  # bytes per window
    flags = np.array([vad.is_speech(pcm[start:start + step], sample_rate=SAMPLE_RATE_HZ)
                      for start in range(0, len(pcm), step)])
    width = _VAD_AVERAGE_WIDTH
    padded = np.concatenate((np.zeros((width - 1) // 2), flags, np.zeros(width // 2)))
    running = np.cumsum(padded, dtype=float)
    running[width:] = running[width:] - running[:-width]
    mask = np.round(running[width - 1:] / width).astype(bool)
    mask = binary_dilation(mask, np.ones(_VAD_MAX_SILENCE + 1))
    return wav[np.repeat(mask, _VAD_WINDOW)]


def mean_embedding(embeddings: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """The normalised mean of unit embeddings: GE2E's speaker centroid."""
    matrix = np.asarray(embeddings, dtype=np.float64)
    if matrix.ndim != 2 or len(matrix) == 0:
        raise ValueError("mean_embedding needs a non-empty list of embeddings")
    centroid = matrix.mean(axis=0)
    return (centroid / np.linalg.norm(centroid)).astype(np.float32)


def embed_enrollment(encoder: SpeakerEncoder, utterances: list[np.ndarray]
                     ) -> list[np.ndarray]:
    """Embeddings of enrollment utterances; one with no voice is an error naming it."""
    if len(utterances) < MIN_ENROLL_UTTERANCES:
        raise TrajCnnError(
            f"enrollment needs at least {MIN_ENROLL_UTTERANCES} utterances, got "
            f"{len(utterances)}; record or pass more"
        )
    embeddings = []
    for number, samples in enumerate(utterances, start=1):
        try:
            embeddings.append(encoder.embed(samples))
        except NoVoiceError as error:
            raise TrajCnnError(
                f"enrollment utterance {number} holds no voice ({error}); re-record or "
                "remove it"
            ) from None
    return embeddings


def leave_one_out_scores(embeddings: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """Each enrollment embedding's score against the centroid of the others.

    A low one flags an utterance that is not like the rest (another voice, noise, a
    cough) before it dilutes the profile.
    """
    matrix = np.asarray(embeddings, dtype=np.float64)
    if len(matrix) < 2:
        raise ValueError("leave-one-out needs at least two embeddings")
    return np.array([float(matrix[row] @ mean_embedding(np.delete(matrix, row, axis=0)))
                     for row in range(len(matrix))])


def mutual_scores(embeddings: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """The cosine of every pair of enrollment embeddings (n * (n - 1) / 2 values)."""
    matrix = np.asarray(embeddings, dtype=np.float64)
    if matrix.ndim != 2 or len(matrix) < 2:
        raise ValueError("mutual scores need at least two embeddings")
    rows, columns = np.triu_indices(len(matrix), k=1)
    return np.einsum("ij,ij->i", matrix[rows], matrix[columns])


@dataclasses.dataclass(frozen=True)
class EnrollmentQuality:
    """How alike the enrollment clips are, and what that means for the profile.

    Enrollment quality: the mean of the enrollment clips' mutual cosines says how alike the
    clips are; profiles whose clips are spread (a noisy room, several voices, a cough)
    reject their own user far more often (bench/results/speaker_gate.json,
    "enrollment_quality"), so `speech-hand enroll` warns below SPREAD_WARN_MUTUAL and refuses
    below SPREAD_REFUSE_MUTUAL.
    """

    n_utterances: int
    mutual_mean: float
    mutual_min: float
    mutual_max: float
    leave_one_out: tuple[float, ...]  # each clip against the centroid of the others
    verdict: str  # "good", "spread" (usable, warn) or "too_spread" (refuse)

    def summary(self) -> str:
        """One line for the user."""
        return (f"{self.n_utterances} clips, mutual scores mean {self.mutual_mean:.3f} "
                f"(lowest {self.mutual_min:.3f}, highest {self.mutual_max:.3f}): "
                f"{self.verdict.replace('_', ' ')}")


def enrollment_quality(embeddings: list[np.ndarray] | np.ndarray,
                       warn_below: float = SPREAD_WARN_MUTUAL,
                       refuse_below: float = SPREAD_REFUSE_MUTUAL) -> EnrollmentQuality:
    """The spread of the enrollment clips' mutual scores, judged against the two levels.

    A profile whose clips do not agree with each other (mean mutual cosine low) describes
    no single voice well: on set A such profiles rejected their own user several times as
    often (bench/results/speaker_gate.json, "enrollment_quality").
    """
    pairs = mutual_scores(embeddings)
    mean = float(np.mean(pairs))
    verdict = ("too_spread" if mean < refuse_below else
               "spread" if mean < warn_below else "good")
    return EnrollmentQuality(len(np.asarray(embeddings)), mean, float(np.min(pairs)),
                             float(np.max(pairs)),
                             tuple(float(x) for x in leave_one_out_scores(embeddings)),
                             verdict)


def default_threshold(setting: str, n_utterances: int,
                      table_of: dict[str, dict[int, float]] | None = None) -> float:
    """The evaluated threshold for an encoder setting ("partials/bfloat16") and clip count.

    More enrollment clips make a cleaner centroid, so every score, the impostors' too,
    rises: the threshold rises with k (interpolated in log k, held outside 3-10).
    """
    table = (DEFAULT_THRESHOLDS if table_of is None else table_of).get(setting)
    if table is None:
        raise TrajCnnError(f"no evaluated threshold for encoder setting {setting!r}; choose "
                           f"one of {', '.join(DEFAULT_THRESHOLDS)}")
    ks = sorted(table)
    value = float(np.interp(np.log(max(n_utterances, 1)), np.log(ks), [table[k] for k in ks]))
    return round(value, 4)


def _setting(encoder_name: str) -> str:
    """"resemblyzer-ge2e/partials/float32" -> "partials/float32"."""
    return encoder_name.partition("/")[2]


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).replace(microsecond=0).isoformat()


def check_threshold(threshold: float, origin: str = "speaker gate") -> float:
    """A normalised-score threshold, validated; TrajCnnError naming the range otherwise."""
    value = float(threshold)
    if not (MIN_THRESHOLD <= value <= MAX_THRESHOLD):
        raise TrajCnnError(
            f"{origin}: speaker threshold must be in [{MIN_THRESHOLD:g}, {MAX_THRESHOLD:g}] "
            f"(a normalised score, cohort standard deviations; cosine thresholds in (0, 1] "
            f"from before normalisation no longer apply), got {threshold}; "
            f"{DEFAULT_THRESHOLD} is the evaluated default for 5 clips"
        )
    return value


@dataclasses.dataclass
class VoiceProfile:
    """The enrolled voice: centroid and clip embeddings, the encoder, the threshold.

    Format 2 keeps the enrollment clips' embeddings (for the quality check and for adding
    clips later) and a normalised-score threshold. A format-1 file (centroid and a raw
    cosine threshold only) still loads: its centroid is all the normalisation needs, its
    cosine threshold means nothing on the normalised scale, so it is replaced by the
    default and ``notes`` says so (the node logs it).

    A profile records the encoder (name with window scheme and precision, package version,
    weights hash): scores from another encoder mean nothing against it, so a mismatch is an
    error that says to re-enroll, like a missing or corrupt profile file. The gate never
    passes silently for want of a profile.
    """

    embedding: np.ndarray
    encoder_name: str
    encoder_version: str
    threshold: float
    n_utterances: int
    created: str = dataclasses.field(default_factory=_utc_now)
    source: str = ""  # where the enrollment audio came from, for the user's records
    enrollment: np.ndarray | None = None  # n_utterances x EMBEDDING_SIZE; None: format 1
    format_version: int = PROFILE_FORMAT_VERSION
    notes: list[str] = dataclasses.field(default_factory=list)
    # Digest of the cohort the threshold was chosen against ("" in profiles made before
    # the cohort was recorded): a threshold means nothing against another cohort.
    cohort: str = ""

    @classmethod
    def enroll(cls, encoder: SpeakerEncoder, utterances: list[np.ndarray],
               threshold: float | None = None, source: str = "") -> VoiceProfile:
        """Profile from a handful of the user's utterances (at least MIN_ENROLL_UTTERANCES)."""
        return cls.from_embeddings(encoder, embed_enrollment(encoder, utterances),
                                   threshold, source)

    @classmethod
    def from_embeddings(cls, encoder: SpeakerEncoder, embeddings: list[np.ndarray],
                        threshold: float | None = None, source: str = ""
                        ) -> VoiceProfile:
        """Profile from the encoder's embeddings of the enrollment utterances.

        ``threshold`` None: the evaluated default for the encoder and the clip count.
        """
        if threshold is None:
            threshold = default_threshold(_setting(encoder.name), len(embeddings))
        if len(embeddings) < MIN_ENROLL_UTTERANCES:
            raise TrajCnnError(
                f"enrollment needs at least {MIN_ENROLL_UTTERANCES} utterances, got "
                f"{len(embeddings)}; record or pass more"
            )
        matrix = np.asarray(embeddings, dtype=np.float32)
        cohort = Cohort.load(default_cohort_path(encoder.window_scheme)).digest
        return cls(mean_embedding(matrix), encoder.name, encoder.version,
                   check_threshold(threshold, "enroll"), len(matrix), source=source,
                   enrollment=matrix, cohort=cohort)

    def quality(self) -> EnrollmentQuality | None:
        """The enrollment check, or None for a format-1 profile (no clip embeddings)."""
        return None if self.enrollment is None else enrollment_quality(self.enrollment)

    def to_json(self) -> dict[str, Any]:
        """The profile as a JSON-ready dict (always the current format)."""
        if self.enrollment is None:
            raise TrajCnnError("a format-1 profile has no enrollment embeddings to save; "
                               "re-enroll with `speech-hand enroll --overwrite`")
        return {
            "format": PROFILE_FORMAT,
            "format_version": PROFILE_FORMAT_VERSION,
            "encoder_name": self.encoder_name,
            "encoder_version": self.encoder_version,
            "score": "as_norm",
            "threshold": self.threshold,
            "cohort": self.cohort,
            "n_utterances": self.n_utterances,
            "created": self.created,
            "source": self.source,
            "embedding": [float(x) for x in self.embedding],
            "enrollment": [[round(float(x), 7) for x in row] for row in self.enrollment],
        }

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write the profile as JSON, atomically (a crash leaves the old file or the new)."""
        target = pathlib.Path(path).expanduser()
        target.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(prefix=".voice_profile.", dir=target.parent)
        try:
            with os.fdopen(handle, "w") as stream:
                json.dump(self.to_json(), stream, indent=1)
                stream.write("\n")
            os.replace(temporary, target)
        except BaseException:
            pathlib.Path(temporary).unlink(missing_ok=True)
            raise
        return target

    @classmethod
    def load(cls, path: str | pathlib.Path) -> VoiceProfile:
        """Read a profile; a missing or corrupt file raises TrajCnnError naming the fix."""
        source = pathlib.Path(path).expanduser()
        if not source.is_file():
            raise TrajCnnError(f"voice profile {source} does not exist; {_FIX_PROFILE}")
        try:
            data = json.loads(source.read_text())
            return cls._from_json(data, source)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError,
                ValueError) as error:
            detail = f"missing field {error}" if isinstance(error, KeyError) else str(error)
            raise TrajCnnError(
                f"voice profile {source} is corrupt ({detail}); re-create it with "
                "`speech-hand enroll --overwrite`"
            ) from None

    @classmethod
    def _from_json(cls, data: Any, source: pathlib.Path) -> VoiceProfile:
        if not isinstance(data, dict) or data.get("format") != PROFILE_FORMAT:
            raise ValueError(f"not a {PROFILE_FORMAT} file")
        version = data["format_version"]
        if version not in READABLE_FORMAT_VERSIONS:
            raise ValueError(
                f"format version {version}, this build reads "
                f"{' and '.join(str(v) for v in READABLE_FORMAT_VERSIONS)}")
        embedding = _unit_vector(data["embedding"], "embedding")
        n_utterances = data["n_utterances"]
        if not isinstance(n_utterances, int) or n_utterances < 1:
            raise ValueError(f"n_utterances must be a positive integer, got {n_utterances!r}")
        threshold = data["threshold"]
        if not isinstance(threshold, (int, float)) or isinstance(threshold, bool):
            raise ValueError(f"threshold must be a number, got {threshold!r}")
        notes, enrollment = [], None
        if version == 1:
            if not 0.0 < threshold <= 1.0:
                raise ValueError(f"threshold must be in (0, 1], got {threshold!r}")
            setting = _setting(str(data["encoder_name"]))
            default = (default_threshold(setting, n_utterances) if setting in
                       DEFAULT_THRESHOLDS else DEFAULT_THRESHOLD)  # unknown: refused later
            notes.append(
                f"voice profile {source} is format 1: its cosine threshold {threshold:g} "
                f"does not apply to normalised scores, so the default {default:g} is used, "
                "and it has no enrollment clips to check; re-enroll with `speech-hand "
                "enroll --overwrite` for the quality check")
            threshold = default
        else:
            if data.get("score") != "as_norm":
                raise ValueError(f"score {data.get('score')!r}, this build scores 'as_norm'")
            if not MIN_THRESHOLD <= threshold <= MAX_THRESHOLD:
                raise ValueError(f"threshold must be in [{MIN_THRESHOLD:g}, "
                                 f"{MAX_THRESHOLD:g}], got {threshold!r}")
            rows = data["enrollment"]
            if not isinstance(rows, list) or len(rows) != n_utterances:
                raise ValueError("enrollment must hold one embedding per utterance")
            enrollment = np.array([_unit_vector(row, "enrollment embedding") for row in rows],
                                  dtype=np.float32)
            if float(mean_embedding(enrollment) @ embedding) < 0.999:
                raise ValueError("embedding is not the centroid of the enrollment embeddings")
        cohort = data.get("cohort", "") if version == 2 else ""
        if not isinstance(cohort, str):
            raise ValueError(f"cohort must be a digest string, got {cohort!r}")
        return cls(embedding, str(data["encoder_name"]), str(data["encoder_version"]),
                   float(threshold), n_utterances, str(data["created"]),
                   str(data.get("source", "")), enrollment, int(version), notes, cohort)


def _unit_vector(values: Any, what: str) -> np.ndarray:
    vector = np.asarray(values, dtype=np.float64)
    if vector.shape != (EMBEDDING_SIZE,) or not np.all(np.isfinite(vector)):
        raise ValueError(f"{what} must be {EMBEDDING_SIZE} finite numbers")
    if abs(float(np.linalg.norm(vector)) - 1.0) > 1e-3:
        raise ValueError(f"{what} is not unit length")
    return vector.astype(np.float32)


def _rethreshold_for_cohort(profile: VoiceProfile, digest: str, shipped: bool) -> None:
    """A format-2 profile whose threshold was chosen against another cohort than ``digest``.

    A threshold that is the evaluated default of its time (PREVIOUS_DEFAULT_THRESHOLDS,
    the table before the cohort gained its room copies) is replaced by today's default
    when the gate uses the shipped cohort, for which today's table was evaluated; any
    other threshold is kept, with a note that it may no longer suit (the node logs it).
    """
    setting = _setting(profile.encoder_name)
    old_default = (setting in PREVIOUS_DEFAULT_THRESHOLDS and abs(
        profile.threshold - default_threshold(setting, profile.n_utterances,
                                              PREVIOUS_DEFAULT_THRESHOLDS)) < 5e-5)
    if shipped and old_default and setting in DEFAULT_THRESHOLDS:
        new = default_threshold(setting, profile.n_utterances)
        profile.notes.append(
            f"voice profile threshold {profile.threshold:g} was the default for an earlier "
            f"score-normalisation cohort; the default for the shipped one, {new:g}, is used "
            "(re-enroll with `speech-hand enroll --overwrite` to store it)")
        profile.threshold = new
        return
    profile.notes.append(
        f"voice profile threshold {profile.threshold:g} was chosen against score-"
        f"normalisation cohort {profile.cohort or 'of an earlier build'}, the gate uses "
        f"{digest}: it may pass more or fewer voices than it did; re-enroll with "
        "`speech-hand enroll --overwrite` for an evaluated threshold")


@dataclasses.dataclass(frozen=True)
class GateDecision:
    """One utterance's verdict: accepted, its raw cosine and its normalised score."""

    accepted: bool
    raw_score: float
    score: float  # normalised; what the threshold is compared with


class SpeakerGate:
    """Accept an utterance when its normalised score against the profile reaches the threshold.

    Score: the cosine similarity of the utterance's embedding and the profile's (the
    normalised mean of the enrollment embeddings; GE2E embeddings pass a ReLU, so cosines
    lie in [0, 1]) is the *raw* score. The gate decides on the *normalised* score: AS-norm
    of the raw score against the cohort of other voices shipped in the package
    (traj_cnn.speaker.speaker_cohort), in units of cohort standard deviations, so one
    threshold means the same for every profile. Audio with nothing to embed (under 0.1 s,
    digital silence) scores raw 0.0, normalised -inf, which every threshold rejects.

    ``cohort`` defaults to the one shipped for the profile's window scheme; it must come
    from the same encoder (window scheme and weights; its precision may differ, which
    moves embeddings by a cosine of 0.996-0.999).
    """

    def __init__(self, profile: VoiceProfile, threshold: float | None = None,
                 encoder: SpeakerEncoder | None = None, cohort: Cohort | None = None,
                 top_k: int = DEFAULT_TOP_K) -> None:
        if encoder is None:
            _, scheme, precision = (profile.encoder_name.split("/") + ["", ""])[:3]
            if (not profile.encoder_name.startswith("resemblyzer-ge2e/")
                    or scheme not in WINDOW_SCHEMES or precision not in PRECISIONS[1:]):
                raise TrajCnnError(
                    f"voice profile was made with encoder {profile.encoder_name!r}, which this "
                    "build does not have; re-enroll with `speech-hand enroll --overwrite`"
                )
            encoder = SpeakerEncoder(scheme, precision)
        if (profile.encoder_name, profile.encoder_version) != (encoder.name, encoder.version):
            raise TrajCnnError(
                f"voice profile was made with encoder {profile.encoder_name} "
                f"{profile.encoder_version}, this build uses {encoder.name} "
                f"{encoder.version}; re-enroll with `speech-hand enroll --overwrite`"
            )
        shipped = cohort is None
        if cohort is None:
            cohort = Cohort.load(default_cohort_path(encoder.window_scheme))
        if (cohort.window_scheme, cohort.encoder_version) != (encoder.window_scheme,
                                                              encoder.version):
            raise TrajCnnError(
                f"speaker cohort was made with {cohort.window_scheme} {cohort.encoder_version}"
                f", the encoder is {encoder.window_scheme} {encoder.version}; rebuild it with "
                "bench/speaker_cohort.py"
            )
        self.profile = profile
        self.encoder = encoder
        self.normaliser = ScoreNormaliser(cohort, top_k)
        self.profile_stats = self.normaliser.stats(profile.embedding)
        if profile.format_version >= 2 and profile.cohort != cohort.digest:
            _rethreshold_for_cohort(profile, cohort.digest, shipped)
        self.threshold = check_threshold(
            profile.threshold if threshold is None else threshold, "speaker gate")

    def set_threshold(self, threshold: float) -> None:
        """Change the threshold (validated first: a refused value changes nothing)."""
        self.threshold = check_threshold(threshold, "speaker gate")

    def decide(self, samples: np.ndarray) -> GateDecision:
        """Raw cosine to the enrolled voice, its normalised score and the verdict.

        No voice to embed (too short, digital silence): raw 0.0, normalised -inf.
        """
        try:
            embedding = self.encoder.embed(samples)
        except NoVoiceError:
            return GateDecision(False, 0.0, NO_VOICE_SCORE)
        raw = float(np.dot(embedding.astype(np.float64),
                           self.profile.embedding.astype(np.float64)))
        score = self.normaliser.normalise(raw, self.profile_stats, embedding)
        return GateDecision(score >= self.threshold, raw, score)

    def score(self, samples: np.ndarray) -> float:
        """The normalised score of one utterance (-inf when it holds no voice)."""
        return self.decide(samples).score

    def accept(self, samples: np.ndarray) -> tuple[bool, float]:
        """(whether the enrolled user said it, the normalised score behind that decision)."""
        decision = self.decide(samples)
        return decision.accepted, decision.score
