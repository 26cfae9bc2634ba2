"""Fit a word gate from a user's takes, and decide from the takes alone whether to use it.

Why this method: of the gates tried it found most of a hard word ("stop") on unseen
speakers at no cost to the old commands (docs/cards/personalization.md#gate-or-head).
:func:`fit_word_gate` fits a class-balanced logistic regression on the takes' gate rows
against the gate features of the clips the model learnt from (:class:`GateNegatives`,
shipped beside the model as ``MODEL.gate.npz``), its threshold set on cross-fitted scores
so it is not set on rows the gate has learnt. :func:`take_recall` leaves each take out in
turn: a user's takes are all a product has of the new word, so this is its one estimate of
how well the gate knows the word in a voice it has not heard. At a take recall of at
least ``CHOICE_TAKE_RECALL`` the gate is used on the base head, not widened; below it the
widened head alone. No ROS here; scikit-learn does the fitting.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence

import numpy as np

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.word_gate import GATE_FEATURE_DIM, WordGate

GATE_C = 0.01
GATE_PASS_RATE = 0.0025
GATE_SPLITS = 5
CHOICE_TAKE_RECALL = 0.9
GATE_SUFFIX = ".gate.npz"
MIN_GATE_NEGATIVES = 50


def gate_path_for(model_path: str | pathlib.Path) -> pathlib.Path:
    """``model.gate.npz`` beside ``model.pt``."""
    path = pathlib.Path(model_path)
    return path.with_name(path.stem + GATE_SUFFIX)


@dataclasses.dataclass
class GateNegatives:
    """Gate rows (clips, 2240) of clips a model knows, each with its word and speaker."""

    features: np.ndarray
    words: list[str]
    speakers: list[str]

    def __post_init__(self) -> None:
        self.features = np.asarray(self.features, np.float32)
        if self.features.ndim != 2 or self.features.shape[1] != GATE_FEATURE_DIM \
                or not len(self.words) == len(self.speakers) == len(self.features):
            raise TrajCnnError(f"gate negatives are (clips, {GATE_FEATURE_DIM}) rows with one "
                               "word and one speaker each")
        if not np.all(np.isfinite(self.features)):
            raise TrajCnnError("gate negatives hold non-finite values; rebuild them")

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """A compressed ``.npz`` (float16 rows: the word network's unit vectors lose
        nothing that moves a threshold at 0.25 %)."""
        from traj_cnn.runtime.checkpoint import atomic_savez

        return atomic_savez(path, features=self.features.astype(np.float16),
                            words=np.array(self.words, dtype=str),
                            speakers=np.array(self.speakers, dtype=str))

    @classmethod
    def load(cls, path: str | pathlib.Path) -> GateNegatives:
        """Read one ``save`` wrote; TrajCnnError when missing or broken."""
        source = pathlib.Path(path)
        if not source.is_file():
            raise TrajCnnError(f"gate negatives {source} do not exist; build them with "
                               "`speech-hand personalize --write-gate-negatives NPZ --data DIR`")
        try:
            with np.load(source, allow_pickle=False) as data:
                return cls(np.asarray(data["features"], np.float32),
                           [str(w) for w in data["words"]], [str(s) for s in data["speakers"]])
        except (OSError, KeyError, ValueError) as error:
            raise TrajCnnError(f"{source} is not a gate negatives file ({error}); rebuild it "
                               "with --write-gate-negatives") from None

    @staticmethod
    def join(sets: Sequence[GateNegatives]) -> GateNegatives:
        """Concatenate."""
        return GateNegatives(np.concatenate([s.features for s in sets]),
                             [w for s in sets for w in s.words],
                             [p for s in sets for p in s.speakers])

    def without(self, words: Sequence[str]) -> GateNegatives:
        """The rows of every other word."""
        keep = [i for i, w in enumerate(self.words) if w not in set(words)]
        return GateNegatives(self.features[keep], [self.words[i] for i in keep],
                             [self.speakers[i] for i in keep])


NOISE_WORD = "_noise_"
NOISE_GAINS = (0.25, 1.0, 4.0)  # each recorded noise segment at these gains (clipped)
NOISE_LEVELS = (10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)  # generated noise, int16 RMS


def noise_clips(bank: Sequence[np.ndarray], seed: int = 0, every_s: float = 2.0,
                per_level: int = 4) -> tuple[list[np.ndarray], list[str]]:
    """1 s clips of noise and silence with their source: each recording of ``bank``
    cut every ``every_s`` seconds, each cut at ``NOISE_GAINS``; white, pink and brown
    noise, ``per_level`` clips at each of ``NOISE_LEVELS``; digital silence.

    Why: the Speech Commands clips hold only words, so a gate fitted on them alone never
    saw a hiss, a fan or a running tap, and fired on about 1 % of such clips where the
    head fires on none. The gate's negatives hold these too."""
    rng = np.random.default_rng([seed, 43])
    clips, sources = [], []
    step = int(every_s * 16000)
    for n, recording in enumerate(bank):
        recording = np.asarray(recording, np.float64)
        for start in range(0, recording.size - 16000 + 1, step):
            for gain in NOISE_GAINS:
                clips.append(np.clip(recording[start:start + 16000] * gain, -32768, 32767))
                sources.append(f"noise:recording{n}")
    for colour, exponent in (("white", 0.0), ("pink", 1.0), ("brown", 2.0)):
        for level in NOISE_LEVELS:
            for _ in range(per_level):
                spectrum = np.fft.rfft(rng.standard_normal(16000))
                spectrum /= np.maximum(np.arange(spectrum.size), 1) ** (exponent / 2)
                wave = np.fft.irfft(spectrum, 16000)
                clips.append(np.clip(wave / max(float(np.std(wave)), 1e-12) * level,
                                     -32768, 32767))
                sources.append(f"noise:{colour}")
    clips.append(np.zeros(16000))
    sources.append("noise:silence")
    return clips, sources


def speaker_groups(speakers: Sequence[str], seed: int, splits: int = GATE_SPLITS) -> np.ndarray:
    """Each row's speaker group 0..splits-1, the speakers dealt in a seeded random order."""
    order = np.random.default_rng([seed, 41]).permutation(sorted(set(speakers)))
    group_of = {speaker: i % splits for i, speaker in enumerate(order)}
    return np.array([group_of[s] for s in speakers])


def _logistic(positive: np.ndarray, negative: np.ndarray, c: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(mean, scale, coef, intercept) of a class-balanced logistic regression on rows
    standardised by the negatives."""
    from sklearn.linear_model import LogisticRegression

    mean, scale = negative.mean(0), negative.std(0) + 1e-3
    x = (np.concatenate([positive, negative]) - mean) / scale
    y = np.r_[np.ones(len(positive)), np.zeros(len(negative))]
    model = LogisticRegression(C=c, max_iter=3000, class_weight="balanced").fit(x, y)
    return mean, scale, model.coef_[0], float(model.intercept_[0])


def fit_word_gate(positive: np.ndarray, negative: np.ndarray, groups: np.ndarray,
                  word: str = "word", trajectory: Sequence[float] = (0, 0, 0, 0, 0),
                  c: float = GATE_C, pass_rate: float = GATE_PASS_RATE,
                  splits: int = GATE_SPLITS) -> tuple[WordGate, float]:
    """A gate fitted on every row, its threshold at ``pass_rate`` of the negatives'
    cross-fitted scores (each speaker group scored by a fit without it); also the pass
    rate that threshold gives the negatives it was fitted on (how optimistic those are).

    ``positive``: the takes' gate rows (their evaluation placement and augmented
    placements); ``negative``: every negative row (the gate features of the clips the
    model learnt from, other than the new word); ``c`` (0.01) the logistic's inverse
    regularisation, ``pass_rate`` 0.25 %, ``groups`` the speaker groups (``splits``)."""
    positive = np.asarray(positive, np.float64)
    negative = np.asarray(negative, np.float64)
    if not 0 < pass_rate < 1 or c <= 0 or splits < 2:
        raise TrajCnnError("a word gate needs a pass rate in (0, 1), C > 0 and >= 2 splits")
    if len(positive) < 2 or len(negative) < MIN_GATE_NEGATIVES:
        raise TrajCnnError(f"a word gate needs >= 2 take rows and >= {MIN_GATE_NEGATIVES} "
                           f"negatives, got {len(positive)} and {len(negative)}")
    if len(set(np.asarray(groups).tolist())) < splits:
        raise TrajCnnError(f"the negatives hold fewer than {splits} speaker groups")
    held_out = np.empty(len(negative))
    for group in range(splits):
        out = groups == group
        mean, scale, coef, intercept = _logistic(positive, negative[~out], c)
        held_out[out] = ((negative[out] - mean) / scale) @ coef + intercept
    gate = WordGate(word, trajectory, *_logistic(positive, negative, c),
                    threshold=float(np.quantile(held_out, 1.0 - pass_rate)))
    return gate, float(np.mean(gate.scores(negative) > gate.threshold))


def take_recall(takes: np.ndarray, k: int, negative: np.ndarray, groups: np.ndarray,
                c: float = GATE_C, pass_rate: float = GATE_PASS_RATE,
                splits: int = GATE_SPLITS, progress=None) -> float:
    """The share of the k takes a gate fitted without them lets through: take j (its
    evaluation placement, row j, and its augmented ones, rows j + k, j + 2k, ...) left
    out, the gate fitted on the rest as ``fit_word_gate`` fits it, take j's evaluation
    placement scored against that fit's threshold."""
    takes = np.asarray(takes, np.float64)
    if k < 2 or len(takes) % k:
        raise TrajCnnError(f"take rows come in whole placements of k >= 2 takes; got "
                           f"{len(takes)} rows for k = {k}")
    take_of_row = np.arange(len(takes)) % k
    passed = 0
    for j in range(k):
        gate, _ = fit_word_gate(takes[take_of_row != j], negative, groups, c=c,
                                pass_rate=pass_rate, splits=splits)
        passed += int(gate.scores(takes[j:j + 1])[0] > gate.threshold)
        if progress:
            progress(1)
    return passed / k
