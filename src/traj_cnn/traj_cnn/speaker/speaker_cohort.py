"""Speaker-score normalisation against a cohort of impostor voices (no ROS).

Why: the cosine between a one-second word and a five-word profile depends on the
speaker as much as on who is talking. Some profiles sit close to many voices (every
impostor scores high against them), some utterances sit close to every profile. One raw
threshold is then too loose for the first kind and too strict for the second. Adaptive
symmetric normalisation (AS-norm; Matejka et al., Interspeech 2017, :class:`ScoreNormaliser`)
measures both sides against a fixed set of other people's embeddings, the *cohort*
(:class:`Cohort`), shipped in the package and built by ``bench/speaker_cohort.py``. Cost
per utterance: one (cohort x 256) matrix-vector product and a partial sort, ~0.1 ms for
800 embeddings.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import pathlib

import numpy as np

from traj_cnn.errors import TrajCnnError

COHORT_FORMAT = "speech_hand_speaker_cohort"
COHORT_FORMAT_VERSION = 1
# On evaluation set A (bench/results/speaker_gate.json, "as_norm_top_k_on_set_A") top_k
# 25-400 of the 796 tie (EER 4.0-4.1 %, FA at 10 % FR 1.0-1.4 %); plain s-norm (all) was
# worse with the clean-only cohort (2.29 % against 1.76-1.81 %), so 100 stays.
DEFAULT_TOP_K = 100
MIN_STD = 1e-3  # a cohort of near-identical scores must not divide by ~0


@dataclasses.dataclass(frozen=True)
class CohortStats:
    """Mean and standard deviation of one embedding's top_k cohort scores."""

    mean: float
    std: float


@dataclasses.dataclass
class Cohort:
    """Other people's unit embeddings, and the encoder that made them.

    The cohort is built by ``bench/speaker_cohort.py`` from Speech Commands speakers that the
    evaluation (bench/speaker_gate_eval.py) never enrolls or tunes on, and ships in the
    package as ``data/speaker_cohort_<window scheme>.npz``: unit embeddings (float16) and the
    encoder that made them. Each cohort clip is in it twice, as recorded and once through a
    simulated room, microphone and noise: crowd-sourced clips each come from their own
    device, and a cohort of those alone made every voice heard through one room look unlike
    the cohort, so impostors in the user's room scored high (21 % false accepts in the
    evaluation's simulated room, 4.4 % with the room copies; bench/results/speaker_gate.json,
    "cohort_variants").
    """

    embeddings: np.ndarray  # n x EMBEDDING_SIZE, float32, unit rows
    window_scheme: str
    encoder_version: str
    precision: str
    n_speakers: int
    source: str = ""

    def __post_init__(self) -> None:
        matrix = np.asarray(self.embeddings, dtype=np.float32)
        if matrix.ndim != 2 or len(matrix) < 2 or not np.all(np.isfinite(matrix)):
            raise ValueError("a cohort needs at least two finite embeddings (rows)")
        self.embeddings = matrix

    @property
    def digest(self) -> str:
        """First 16 hex digits of the embeddings' sha256: which cohort a profile met."""
        return hashlib.sha256(self.embeddings.astype(np.float16).tobytes()).hexdigest()[:16]

    def save(self, path: str | pathlib.Path, speakers: list[str] | None = None) -> None:
        """Write the cohort as .npz (embeddings as float16: half the size, cosine 1e-4 off)."""
        np.savez_compressed(
            path, format=np.array(COHORT_FORMAT), format_version=np.array(COHORT_FORMAT_VERSION),
            embeddings=self.embeddings.astype(np.float16),
            window_scheme=np.array(self.window_scheme),
            encoder_version=np.array(self.encoder_version), precision=np.array(self.precision),
            n_speakers=np.array(self.n_speakers), source=np.array(self.source),
            speakers=np.array(sorted(speakers or [])))

    @classmethod
    def load(cls, path: str | pathlib.Path) -> Cohort:
        """Read a cohort file; a missing or foreign one raises TrajCnnError naming the fix."""
        source = pathlib.Path(path)
        try:
            with np.load(source, allow_pickle=False) as data:
                if str(data["format"]) != COHORT_FORMAT:
                    raise ValueError(f"not a {COHORT_FORMAT} file")
                if int(data["format_version"]) != COHORT_FORMAT_VERSION:
                    raise ValueError(f"format version {int(data['format_version'])}, this "
                                     f"build reads {COHORT_FORMAT_VERSION}")
                embeddings = data["embeddings"].astype(np.float32)
                norms = np.linalg.norm(embeddings, axis=1, keepdims=True)
                return cls(embeddings / norms, str(data["window_scheme"]),
                           str(data["encoder_version"]), str(data["precision"]),
                           int(data["n_speakers"]), str(data["source"]))
        except (OSError, EOFError, KeyError, ValueError) as error:
            raise TrajCnnError(
                f"speaker cohort {source} is missing or corrupt ({error}); reinstall traj_cnn "
                "or rebuild it with bench/speaker_cohort.py"
            ) from None

def cohort_speakers(path: str | pathlib.Path) -> list[str]:
    """The speaker ids a cohort file was built from (the evaluation checks them)."""
    with np.load(pathlib.Path(path), allow_pickle=False) as data:
        return [str(s) for s in data["speakers"]]


def default_cohort_path(window_scheme: str) -> pathlib.Path:
    """The cohort shipped in the package for this encoder window scheme."""
    resource = importlib.resources.files("traj_cnn") / "data" / (
        f"speaker_cohort_{window_scheme}.npz")
    return pathlib.Path(str(resource))


def top_k_stats(scores: np.ndarray, top_k: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over the last axis of the top_k largest scores (all when fewer)."""
    values = np.asarray(scores, dtype=np.float64)
    k = min(int(top_k), values.shape[-1])
    if k < 2:
        raise ValueError("top_k must be at least 2 (a standard deviation needs two scores)")
    if k < values.shape[-1]:
        values = np.partition(values, values.shape[-1] - k, axis=-1)[..., -k:]
    return values.mean(axis=-1), np.maximum(values.std(axis=-1), MIN_STD)


def as_norm(raw: np.ndarray | float, enrol_mean: np.ndarray | float,
            enrol_std: np.ndarray | float, test_mean: np.ndarray | float,
            test_std: np.ndarray | float) -> np.ndarray:
    """Symmetric normalisation of raw scores from both sides' cohort statistics."""
    raw = np.asarray(raw, dtype=np.float64)
    return 0.5 * ((raw - enrol_mean) / enrol_std + (raw - test_mean) / test_std)


class ScoreNormaliser:
    """AS-norm of a raw cosine against one cohort (the profile side computed once)::

        mu_e, sd_e = mean, std of the top_k cohort scores of the profile's centroid
        mu_t, sd_t = mean, std of the top_k cohort scores of the utterance's embedding
        normalised = 0.5 * ((raw - mu_e) / sd_e + (raw - mu_t) / sd_t)

    so the normalised score is in units of "standard deviations above the voices most like
    this one", the same for every profile; taking only the top_k closest cohort voices
    (adaptive) keeps the scale set by the impostors that matter, the similar-sounding ones.
    With top_k >= the cohort size it is plain s-norm.
    """

    def __init__(self, cohort: Cohort, top_k: int = DEFAULT_TOP_K) -> None:
        if top_k < 2:
            raise TrajCnnError(f"score normalisation top_k must be >= 2, got {top_k}")
        self.cohort = cohort
        self.top_k = int(top_k)
        self._matrix = cohort.embeddings.astype(np.float32)

    def stats(self, embedding: np.ndarray) -> CohortStats:
        """Top-k cohort statistics of one unit embedding."""
        scores = self._matrix @ np.asarray(embedding, dtype=np.float32)
        mean, std = top_k_stats(scores, self.top_k)
        return CohortStats(float(mean), float(std))

    def normalise(self, raw: float, profile: CohortStats, embedding: np.ndarray) -> float:
        """The normalised score of a trial with raw cosine ``raw`` of ``embedding``."""
        test = self.stats(embedding)
        return float(as_norm(raw, profile.mean, profile.std, test.mean, test.std))
