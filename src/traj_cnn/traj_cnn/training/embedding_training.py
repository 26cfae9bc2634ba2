"""Train and cross-validate trajectory heads on the pretrained speech_embedding map.

Why it is fast: the front end is frozen here, so each clip's embedding map is computed
once per placement and cached (:class:`EmbeddingCache`): variant 0 is the deterministic
evaluation placement, variants 1.. are augmented training placements
(:mod:`traj_cnn.runtime.embedding_feature`). An epoch draws, per sampled clip, one of its
cached variants, so training a head takes seconds per epoch. :func:`load_data` reads the
folders and splits (speaker-grouped folds for cross-validation), :func:`train_head`
trains one head, and :func:`report_for` keeps real and synthetic figures apart.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch.nn import functional

from traj_cnn.datasets.feature_cache import atomic_save_npy
from traj_cnn.datasets.speech_commands import (
    Clip,
    SpeechCommandsFolder,
    clip_fingerprint,
    load_waveforms,
)
from traj_cnn.datasets.synth import SILENCE_FOLDER, SPEECH_COMMANDS_OTHER_WORDS
from traj_cnn.datasets.word_lists import resembles_command
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import save_checkpoint
from traj_cnn.runtime.embedding_feature import DEFAULT_AUGMENT, WaveAugment, place_clip
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.heads import (
    MAX_RELAXED_OFFSET,
    RELAXED_CLASS,
    PosteriorHead,
    TemporalConvHead,
)
from traj_cnn.runtime.model import TrajCNN
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.speech_embedding import SpeechEmbedding, load_wheel_front_end
from traj_cnn.runtime.utterance_detector import DetectorConfig
from traj_cnn.runtime.vocabulary import Vocabulary, load_vocabulary
from traj_cnn.training.metrics import OTHER, trajectory_metrics

CACHE_FRAMES = 16  # embeddings cached per placement; a model reads the newest K <= 16
PLACEMENT_VERSION = 2  # bump when embedding_feature's placement changes
HEADS = ("temporal_conv", "table1", "posterior")


def is_synthetic(folder: pathlib.Path) -> bool:
    """A TTS corpus written by ``speech-hand synth`` (it leaves synth_info.json)."""
    return (pathlib.Path(folder) / "synth_info.json").is_file()


@dataclasses.dataclass
class EmbeddingTrainConfig:
    """One training (or cross-validation) run on the embedding map."""

    data_dirs: Sequence[pathlib.Path]
    out_dir: pathlib.Path
    heldout_dirs: Sequence[pathlib.Path] = ()
    vocabulary_path: pathlib.Path | None = None
    embedding_frames: int = 16
    head: str = "temporal_conv"
    channels: int = 128
    dropout: float = 0.2
    aux_weight: float = 0.0
    aux_classes: str = "vocabulary"  # the auxiliary classifier's classes: "vocabulary"
    # (each vocabulary word, then "other") or "words" (every word of the training clips its
    # own class: the first layer then has to tell the unknown words apart too)
    objective: str = "trajectory"  # or "classifier": softmax + table (bench peer only)
    ce_weight: float = 1.0  # posterior head: cross-entropy beside the trajectory MSE
    word_network: bool = False  # posterior head: also read EfficientWord-Net's embedding
    word_crop: str = "central"  # of which 1.5 s of the span: "central" or "end"
    relaxed_offset: float = 0.0  # posterior head: taken off the relaxed logit when deciding
    decision_grids: int = 1  # grids, 40 ms apart, one decision averages (in the checkpoint)
    real_variants: int = 2
    synth_variants: int = 0
    augment: WaveAugment = DEFAULT_AUGMENT
    epochs: int = 20
    clips_per_epoch: int = 4000
    batch_size: int = 128
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    other_share: float = 0.45
    real_weight: float = 3.0
    use_synth_commands: bool = True
    # at most this many real clips of one speaker saying one word (0 = all): one voice
    # with hundreds of takes must not outweigh the other speakers
    max_clips_per_speaker_word: int = 0
    cv_folds: int = 0
    real_splits: tuple[str, ...] = ("training", "validation")
    validation_percent: float = 10.0
    testing_percent: float = 10.0
    seed: int = 0
    cache_dir: pathlib.Path | None = None
    num_threads: int | None = None
    progress: bool = True

    def validate(self) -> None:
        """Raise TrajCnnError for values that cannot work."""
        if self.head not in HEADS:
            raise TrajCnnError(f"unknown --head {self.head!r}; choose {', '.join(HEADS)}")
        if not 3 <= self.embedding_frames <= CACHE_FRAMES:
            raise TrajCnnError(f"--embedding-frames must be in 3..{CACHE_FRAMES}")
        if self.epochs < 1 or self.batch_size < 2 or self.clips_per_epoch < self.batch_size:
            raise TrajCnnError("need epochs >= 1, batch size >= 2 and clips per epoch >= batch")
        if self.learning_rate <= 0 or self.aux_weight < 0 or self.weight_decay < 0:
            raise TrajCnnError("learning rate must be positive, aux weight and decay >= 0")
        if self.real_variants < 0 or self.synth_variants < 0:
            raise TrajCnnError("variant counts cannot be negative")
        if not 0 < self.other_share < 1 or self.real_weight <= 0:
            raise TrajCnnError("--other-share must be in (0, 1) and --real-weight positive")
        if self.cv_folds == 1 or self.cv_folds < 0:
            raise TrajCnnError("--cv-folds is 0 (no cross-validation) or at least 2")
        if self.aux_classes not in ("vocabulary", "words"):
            raise TrajCnnError("aux classes are 'vocabulary' or 'words'")
        if self.aux_weight and self.head != "temporal_conv":
            raise TrajCnnError("--aux-weight needs --head temporal_conv")
        if self.objective not in ("trajectory", "classifier"):
            raise TrajCnnError("objective is 'trajectory' or 'classifier'")
        if self.objective == "classifier" and self.head != "temporal_conv":
            raise TrajCnnError("the classifier peer uses the temporal_conv trunk")
        if self.max_clips_per_speaker_word < 0:
            raise TrajCnnError("--max-clips-per-speaker-word is 0 (no cap) or positive")
        if self.ce_weight < 0:
            raise TrajCnnError("--ce-weight cannot be negative")
        if self.word_network and self.head != "posterior":
            raise TrajCnnError("--word-network needs --head posterior")
        if self.word_crop not in ("central", "end"):
            raise TrajCnnError("--word-crop is 'central' or 'end'")
        if not 0.0 <= self.relaxed_offset <= MAX_RELAXED_OFFSET:
            raise TrajCnnError(f"--relaxed-offset must be in [0, {MAX_RELAXED_OFFSET:g}]")
        if self.relaxed_offset and self.head != "posterior":
            raise TrajCnnError("--relaxed-offset needs --head posterior")
        if self.decision_grids not in (1, 2):
            raise TrajCnnError("--decision-grids is 1 or 2")


# --------------------------------------------------------------------------------------
# Cached embedding maps


def _front_end_digest(front_end: SpeechEmbedding) -> str:
    digest = hashlib.sha256(json.dumps(front_end.mel.config.to_dict()).encode())
    for key, value in sorted(front_end.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().numpy().tobytes())
    return digest.hexdigest()[:16]


def default_cache_dir() -> pathlib.Path:
    """``$XDG_CACHE_HOME/speech-hand/embeddings`` (``~/.cache/...`` when unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "speech-hand" / "embeddings"


class EmbeddingCache:
    """Embedding maps (clips, 96, 16) per placement variant, computed once, kept on disk."""

    def __init__(self, front_end: SpeechEmbedding, cache_dir: pathlib.Path | None,
                 noise_bank: Sequence[np.ndarray], seed: int = 0, progress: bool = True,
                 log: Callable[[str], None] | None = None,
                 detector: DetectorConfig | None = None) -> None:
        self.front_end = front_end.eval()
        self.cache_dir = cache_dir
        self.bank = list(noise_bank)
        self.seed = seed
        self.progress = progress
        self.log = log or _log
        # the detector places every span, so another one's maps are other maps
        self.detector = detector or DetectorConfig()
        self._digest = _front_end_digest(front_end)
        # augmented placements mix in background noise from the bank, so their maps
        # depend on it: another bank must not be served this one's cached maps
        bank_digest = hashlib.sha256()
        for noise in self.bank:
            bank_digest.update(np.ascontiguousarray(noise, np.float64).tobytes())
        self._bank_digest = bank_digest.hexdigest()[:16]

    def _key(self, clips: Sequence[Clip], variant: int) -> str:
        digest = hashlib.sha256(json.dumps(
            [PLACEMENT_VERSION, CACHE_FRAMES, variant, self.seed, self._digest,
             dataclasses.asdict(DEFAULT_AUGMENT) if variant else None]
            + ([self._bank_digest] if variant else [])
            + ([] if self.detector == DetectorConfig() else [dataclasses.asdict(self.detector)])
        ).encode())
        for clip in clips:
            digest.update(f"\n{clip_fingerprint(clip)}".encode())
        return digest.hexdigest()[:24]

    def maps(self, clips: Sequence[Clip], variant: int, what: str) -> np.ndarray:
        """Maps of ``clips`` under placement ``variant`` (0 = evaluation), float16."""
        path = None
        if self.cache_dir is not None and clips:
            path = pathlib.Path(self.cache_dir) / f"emb-{self._key(clips, variant)}.npy"
            if path.is_file():
                try:
                    cached = np.load(path)
                    if cached.shape == (len(clips), 96, CACHE_FRAMES):
                        return cached
                except (OSError, ValueError):
                    pass
        maps = self._compute(clips, variant, what)
        if path is not None:
            atomic_save_npy(path, maps)
        return maps

    def spans(self, clips: Sequence[Clip], variant: int,
              grid_offset: int | None = None) -> list[np.ndarray]:
        """The audio spans of ``clips`` under placement ``variant`` (seeded per clip);
        ``grid_offset`` fixes where the grid falls (the stream is the same either way)."""
        waves = load_waveforms(list(clips)).astype(np.float64)
        spans = []
        for clip, wave in zip(clips, waves, strict=True):
            if variant == 0:
                span, _ = place_clip(wave, CACHE_FRAMES, self.detector,
                                     grid_offset=grid_offset)
            else:
                key = hashlib.sha256(f"{clip.path.name}|{clip.word}".encode()).digest()
                rng = np.random.default_rng([self.seed, variant,
                                             int.from_bytes(key[:8], "big")])
                span, _ = place_clip(wave, CACHE_FRAMES, self.detector, rng,
                                     DEFAULT_AUGMENT, self.bank, grid_offset=grid_offset)
            spans.append(span)
        return spans

    def _compute(self, clips: Sequence[Clip], variant: int, what: str,
                 embed: Callable[[np.ndarray], np.ndarray] | None = None,
                 width: int = 96) -> np.ndarray:
        from tqdm import tqdm

        shape = (len(clips), 96, CACHE_FRAMES) if embed is None else (len(clips), width)
        out = np.zeros(shape, dtype=np.float16)
        embed = embed or self.front_end.embed_numpy
        block = 64
        started = time.monotonic()
        kind = "embedding maps" if len(shape) == 3 else "word embeddings"
        bar = tqdm(total=len(clips), desc=f"{kind} {what} v{variant}", unit="clip",
                   disable=not self.progress, leave=False, file=sys.stderr)
        for start in range(0, len(clips), block):
            chunk = list(clips[start:start + block])
            out[start:start + len(chunk)] = embed(np.stack(self.spans(chunk, variant)))
            bar.update(len(chunk))
        bar.close()
        self.log(f"computed {len(clips)} {kind} ({what}, variant {variant}) in "
                 f"{time.monotonic() - started:.0f} s")
        return out

    def word_vectors(self, clips: Sequence[Clip], variant: int, what: str,
                     network: Any, crop: str = "central") -> np.ndarray:
        """The word network's embeddings (clips, 2048) of the same spans, float16, cached."""
        from traj_cnn.runtime.word_gate import WORD_NETWORK_DIM

        path = None
        if self.cache_dir is not None and clips:
            tag = "" if crop == "central" else f"{crop}-"
            path = pathlib.Path(self.cache_dir) / (
                f"word-{tag}{self._key(clips, variant)}-{network.sha256[:16]}.npy")
            if path.is_file():
                try:
                    cached = np.load(path)
                    if cached.shape == (len(clips), WORD_NETWORK_DIM):
                        return cached
                except (OSError, ValueError):
                    pass
        vectors = self._compute(clips, variant, what,
                                lambda spans: network.embed(spans, crop), WORD_NETWORK_DIM)
        if path is not None:
            atomic_save_npy(path, vectors)
        return vectors


# --------------------------------------------------------------------------------------
# Data sets


@dataclasses.dataclass
class ClipSet:
    """Clips with their cached maps (variants, clips, 96, 16) and provenance."""

    clips: list[Clip]
    maps: np.ndarray
    synthetic: np.ndarray  # bool per clip
    # the word network's embeddings of the same spans (variants, clips, 2048), or None
    word_vectors: np.ndarray | None = None

    @property
    def words(self) -> list[str]:
        """Each clip's word."""
        return [clip.word for clip in self.clips]

    def subset(self, index: np.ndarray) -> ClipSet:
        """The clips at ``index``."""
        return ClipSet([self.clips[i] for i in index], self.maps[:, index],
                       self.synthetic[index],
                       None if self.word_vectors is None else self.word_vectors[:, index])

    @staticmethod
    def join(sets: Sequence[ClipSet]) -> ClipSet:
        """Concatenate sets with the same number of variants."""
        sets = [s for s in sets if s.clips]
        if not sets:
            return ClipSet([], np.zeros((1, 0, 96, CACHE_FRAMES), np.float16),
                           np.zeros(0, bool))
        # Sets with fewer cached placements repeat their evaluation placement up to the
        # largest count; train_head draws each clip only among its own set's variants.
        variants = max(s.maps.shape[0] for s in sets)

        def pad(arrays: list[np.ndarray]) -> np.ndarray:
            return np.concatenate([a if a.shape[0] == variants else np.concatenate(
                [a, np.repeat(a[:1], variants - a.shape[0], axis=0)]) for a in arrays], axis=1)

        with_words = all(s.word_vectors is not None for s in sets)
        return ClipSet([c for s in sets for c in s.clips], pad([s.maps for s in sets]),
                       np.concatenate([s.synthetic for s in sets]),
                       pad([s.word_vectors for s in sets]) if with_words else None)


def load_set(cache: EmbeddingCache, clips: list[Clip], variants: int, synthetic: bool,
             what: str, word_network: Any = None, word_crop: str = "central") -> ClipSet:
    """Clips with ``variants`` augmented placements besides the evaluation one (and the
    word network's embeddings of the same spans when ``word_network`` is given)."""
    maps = np.stack([cache.maps(clips, v, what) for v in range(variants + 1)])
    vectors = None if word_network is None else np.stack(
        [cache.word_vectors(clips, v, what, word_network, word_crop)
         for v in range(variants + 1)])
    return ClipSet(clips, maps, np.full(len(clips), synthetic), vectors)


def cap_per_speaker_word(clips: Sequence[Clip], cap: int) -> list[Clip]:
    """At most ``cap`` clips per (speaker, word), chosen by a hash of the file name
    (stable when files are added); ``cap`` 0 keeps every clip. Order is kept."""
    if cap <= 0:
        return list(clips)
    groups: dict[tuple[str, str], list[Clip]] = {}
    for clip in clips:
        groups.setdefault((clip.speaker, clip.word), []).append(clip)
    kept: set[pathlib.Path] = set()
    for members in groups.values():
        members = sorted(members, key=lambda c: hashlib.sha256(c.path.name.encode()).hexdigest())
        kept.update(c.path for c in members[:cap])
    return [c for c in clips if c.path in kept]


def speaker_folds(clips: Sequence[Clip], folds: int, seed: int) -> np.ndarray:
    """Fold index per clip: speakers dealt to folds so that clip counts balance."""
    speakers: dict[str, int] = {}
    for clip in clips:
        speakers[clip.speaker] = speakers.get(clip.speaker, 0) + 1
    order = sorted(speakers, key=lambda s: hashlib.sha256(f"{seed}:{s}".encode()).hexdigest())
    order.sort(key=lambda s: -speakers[s])  # stable: big speakers first, then hash order
    load = [0] * folds
    fold_of: dict[str, int] = {}
    for speaker in order:
        target = int(np.argmin(load))
        fold_of[speaker] = target
        load[target] += speakers[speaker]
    return np.array([fold_of[clip.speaker] for clip in clips], dtype=np.int64)


# --------------------------------------------------------------------------------------
# Training


class ClassifierTable(torch.nn.Module):
    """The bench's classifier peer: the head's word logits, argmax, then the vocabulary
    trajectory of the word (the relaxed hand for "other"). Not a regressor: it never
    outputs a trajectory between gestures."""

    def __init__(self, head: TemporalConvHead, vocabulary: Vocabulary) -> None:
        super().__init__()
        self.head = head
        table = [vocabulary.trajectory(w) for w in vocabulary.words]
        table.append(np.zeros(5, np.float32))
        self.register_buffer("table", torch.from_numpy(np.stack(table).astype(np.float32)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Trajectories of the most likely words."""
        _, logits = self.head.forward_with_aux(features)
        return self.table[logits.argmax(dim=1)]


def posterior_table(vocabulary: Vocabulary) -> tuple[list[str], np.ndarray]:
    """The posterior head's classes (the words, then the relaxed class) and trajectories."""
    classes = [*vocabulary.words, RELAXED_CLASS]
    table = np.stack([vocabulary.trajectory(w) for w in vocabulary.words]
                     + [np.zeros(5, np.float32)]).astype(np.float32)
    return classes, table


def build_head(config: EmbeddingTrainConfig, classes: int,
               vocabulary: Vocabulary | None = None) -> torch.nn.Module:
    """The head the configuration names, for a (96, K) map."""
    shape = (96, config.embedding_frames)
    if config.head == "posterior":
        if vocabulary is None:
            raise TrajCnnError("the posterior head is built for a vocabulary")
        from traj_cnn.runtime.word_gate import WORD_NETWORK_DIM

        names, table = posterior_table(vocabulary)
        return PosteriorHead(shape, names, table, config.channels, config.dropout,
                             WORD_NETWORK_DIM if config.word_network else 0,
                             word_crop=config.word_crop,
                             relaxed_offset=config.relaxed_offset)
    if config.objective == "classifier":
        return TemporalConvHead(shape, config.channels, config.dropout, classes)
    if config.head == "temporal_conv":
        return TemporalConvHead(shape, config.channels, config.dropout,
                                classes if config.aux_weight else 0)
    return TrajCNN(shape, conv2_channels=256, dropout=0.5, final_leak_slope=0.3)


def crop(maps: np.ndarray, frames: int) -> np.ndarray:
    """The newest ``frames`` embeddings of cached maps (..., 96, 16), float32."""
    return np.asarray(maps[..., CACHE_FRAMES - frames:], dtype=np.float32)


def sampling_weights(train: ClipSet, vocabulary: Vocabulary, config: EmbeddingTrainConfig
                     ) -> np.ndarray:
    """Per-clip probability of being drawn (see the module docstring)."""
    words = train.words
    groups = np.array([w if w in vocabulary else OTHER for w in words])
    source = np.where(train.synthetic, 1.0, config.real_weight)
    weights = np.zeros(len(words))
    present = [w for w in vocabulary.words if np.any(groups == w)]
    for group in [*present, OTHER]:
        member = groups == group
        if not member.any():
            continue
        share = config.other_share if group == OTHER else (1 - config.other_share) / len(
            present)
        weights[member] = share * source[member] / source[member].sum()
    return weights / weights.sum()


def class_index(words: Sequence[str], vocabulary: Vocabulary) -> np.ndarray:
    """Auxiliary classes: each vocabulary word, then "other"."""
    lookup = {w: i for i, w in enumerate(vocabulary.words)}
    return np.array([lookup.get(w, len(lookup)) for w in words], dtype=np.int64)


def predict_maps(model: torch.nn.Module, normaliser: FeatureNormaliser, maps: np.ndarray,
                 batch_size: int = 512, word_vectors: np.ndarray | None = None) -> np.ndarray:
    """Eval-mode, clamped trajectories of un-normalised maps (clips, 96, K); a head that
    reads the word network also gets each map's ``word_vectors`` (clips, 2048)."""
    model.eval()
    uses_words = bool(getattr(model, "uses_word_network", False))
    if uses_words and (word_vectors is None or len(word_vectors) != len(maps)):
        raise TrajCnnError("this head reads the word network: give each map's word vector")
    outputs = []
    with torch.inference_mode():
        for start in range(0, len(maps), batch_size):
            block = normaliser.apply(np.asarray(maps[start:start + batch_size], np.float32))
            arguments = [torch.from_numpy(block)]
            if uses_words:
                arguments.append(torch.from_numpy(np.asarray(
                    word_vectors[start:start + batch_size], np.float32)))
            outputs.append(model(*arguments).clamp_(0.0, 1.0).numpy())
    return np.concatenate(outputs) if outputs else np.zeros((0, 5), np.float32)


def predict_set(model: torch.nn.Module, normaliser: FeatureNormaliser, clip_set: ClipSet,
                frames: int) -> np.ndarray:
    """Trajectories of a set's evaluation placements (variant 0)."""
    vectors = None if clip_set.word_vectors is None else clip_set.word_vectors[0]
    return predict_maps(model, normaliser, crop(clip_set.maps[0], frames),
                        word_vectors=vectors)


def _new_head(train: ClipSet, vocabulary: Vocabulary, config: EmbeddingTrainConfig
              ) -> tuple[torch.nn.Module, np.ndarray]:
    """A freshly initialised head and each training clip's class index."""
    if config.aux_classes == "words":
        lookup = {w: i for i, w in enumerate(sorted(set(train.words)))}
        classes = np.array([lookup[w] for w in train.words], dtype=np.int64)
        model = build_head(config, len(lookup))
    else:
        classes = class_index(train.words, vocabulary)
        model = build_head(config, len(vocabulary) + 1, vocabulary)
    if isinstance(model, PosteriorHead) and model.uses_word_network:
        if train.word_vectors is None:
            raise TrajCnnError("--word-network: the training set has no word vectors")
        rows = np.asarray(train.word_vectors[0], np.float32)
        model.set_word_statistics(rows.mean(axis=0), rows.std(axis=0))
    return model, classes


def _losses(model: torch.nn.Module, config: EmbeddingTrainConfig, inputs: torch.Tensor,
            word: torch.Tensor | None, target: torch.Tensor, classes: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """One batch's trajectory MSE and the loss that is minimised (MSE plus the head's
    cross-entropy term, or the cross-entropy alone for a classifier)."""
    if isinstance(model, PosteriorHead):
        output, logits = model.forward_with_logits(inputs, word)
    elif isinstance(model, TemporalConvHead):
        output, logits = model.forward_with_aux(inputs)
    else:
        output, logits = model(inputs), None
    loss = functional.mse_loss(output, target)
    total = loss
    if isinstance(model, PosteriorHead):
        if config.ce_weight:
            total = loss + config.ce_weight * functional.cross_entropy(logits, classes)
    elif config.objective == "classifier":
        total = functional.cross_entropy(logits, classes)
    elif logits is not None:
        total = loss + config.aux_weight * functional.cross_entropy(logits, classes)
    return loss, total


def train_head(train: ClipSet, vocabulary: Vocabulary, config: EmbeddingTrainConfig,
               seed: int, log: Callable[[str], None]) -> tuple[torch.nn.Module,
                                                                FeatureNormaliser,
                                                                list[dict[str, float]]]:
    """Train one head on ``train``; returns it, its normaliser and the per-epoch history.

    Sampling: vocabulary words are balanced (each word the same share), the relaxed class
    ("other": unknown words, silence) gets ``other_share`` of the epoch, and within a group a
    real clip is drawn ``real_weight`` times as often as a synthetic one. The loss is the MSE
    of the five positions (eq. 3), plus ``aux_weight`` x the cross-entropy of an auxiliary
    word classifier on the head's pooled code while training only (temporal_conv).
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    frames = config.embedding_frames
    normaliser = FeatureNormaliser.fit(crop(train.maps[0], frames))
    targets = np.stack([vocabulary.trajectory(w) for w in train.words]).astype(np.float32)
    model, classes = _new_head(train, vocabulary, config)
    uses_words = isinstance(model, PosteriorHead) and model.uses_word_network
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    probability = sampling_weights(train, vocabulary, config)
    variants = train.maps.shape[0]
    per_clip_variants = np.where(train.synthetic, min(variants, config.synth_variants + 1),
                                 min(variants, config.real_variants + 1))
    history = []
    steps_per_epoch = config.clips_per_epoch // config.batch_size
    total_steps = config.epochs * steps_per_epoch
    step = 0
    for epoch in range(config.epochs):
        model.train()
        started = time.monotonic()
        picks = rng.choice(len(train.clips), size=steps_per_epoch * config.batch_size,
                           p=probability)
        # variant 0 (clean) or an augmented one; with augmentation every variant is drawn
        chosen = (rng.integers(0, per_clip_variants[picks]) if variants > 1
                  else np.zeros(picks.size, dtype=np.int64))
        squared, seen = 0.0, 0
        for batch in range(steps_per_epoch):
            rows = slice(batch * config.batch_size, (batch + 1) * config.batch_size)
            index, variant = picks[rows], chosen[rows]
            inputs = normaliser.apply(crop(train.maps[variant, index], frames))
            lr = config.learning_rate * 0.5 * (1 + math.cos(math.pi * step / total_steps))
            for group in optimiser.param_groups:
                group["lr"] = lr
            word = (torch.from_numpy(np.asarray(train.word_vectors[variant, index], np.float32))
                    if uses_words else None)
            loss, total = _losses(model, config, torch.from_numpy(inputs), word,
                                  torch.from_numpy(targets[index]),
                                  torch.from_numpy(classes[index]))
            optimiser.zero_grad(set_to_none=True)
            total.backward()
            optimiser.step()
            squared += loss.item() * len(index)
            seen += len(index)
            step += 1
        history.append({"epoch": epoch + 1, "train_rmse": math.sqrt(squared / seen),
                        "epoch_seconds": time.monotonic() - started})
    log(f"trained {config.head} ({config.objective}) for {config.epochs} epochs: train "
        f"RMSE {history[-1]['train_rmse']:.4f}")
    if config.objective == "classifier":
        model = ClassifierTable(model, vocabulary)
    return model.eval(), normaliser, history


# --------------------------------------------------------------------------------------
# Reports


def relaxed_breakdown(predictions: np.ndarray, words: Sequence[str], synthetic: np.ndarray,
                      vocabulary: Vocabulary) -> dict[str, Any]:
    """False-activation rates of the relaxed class, by kind of word."""
    active = np.any(predictions > 0.5, axis=1)
    others = np.array([w not in vocabulary for w in words])
    speech_commands = np.array([w in SPEECH_COMMANDS_OTHER_WORDS for w in words])
    silence = np.array([w == SILENCE_FOLDER for w in words])
    resembling = np.array([resembles_command(w) for w in words])
    kinds = {
        "speech_commands_unknown": others & speech_commands,
        "everyday_words": others & ~speech_commands & ~silence & ~resembling,
        "resembling_a_command": others & ~speech_commands & ~silence & resembling,
        "silence": others & silence,
    }
    out = {}
    for name, member in kinds.items():
        out[name] = {"clips": int(member.sum()),
                     "false_activation_rate": float(active[member].mean()) if member.any()
                     else None}
    out["fired_words"] = sorted({w for w, a, o in zip(words, active, others, strict=True)
                                 if a and o})[:50]
    return out


def report_for(predictions: np.ndarray, clip_set: ClipSet, vocabulary: Vocabulary
               ) -> dict[str, Any]:
    """Trajectory metrics plus the relaxed-class breakdown and per-word accuracy.

    Reports (``fold_metrics``) keep real and synthetic figures apart, and split the relaxed
    class into Speech Commands' 27 unknown words, the broad dictionary words, the words that
    resemble a command (``word_lists.resembles_command``) and silence.
    """
    words = clip_set.words
    targets = np.stack([vocabulary.trajectory(w) for w in words]) if words else np.zeros(
        (0, 5), np.float32)
    report = trajectory_metrics(predictions, targets, words, vocabulary)
    report["n_clips"] = len(words)
    report["relaxed"] = relaxed_breakdown(predictions, words, clip_set.synthetic, vocabulary)
    ok = np.all(np.abs(predictions - targets) <= 0.25, axis=1)
    report["per_word_accuracy"] = {
        w: {"clips": int(sum(1 for x in words if x == w)),
            "accuracy": float(ok[[x == w for x in words]].mean())}
        for w in vocabulary.words if w in words}
    return report


SUMMARY_KEYS = ("paper_weighted_rmse", "rmse", "command_accuracy", "false_activation_rate",
                "gesture_accuracy")


def summarise_folds(reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean and standard deviation over folds of the headline figures."""
    out: dict[str, Any] = {}
    for key in SUMMARY_KEYS:
        values = [r[key] for r in reports if r.get(key) is not None]
        out[key] = {"mean": float(np.mean(values)) if values else None,
                    "std": float(np.std(values)) if values else None,
                    "folds": values}
    for kind in ("speech_commands_unknown", "everyday_words", "resembling_a_command",
                 "silence"):
        values = [r["relaxed"][kind]["false_activation_rate"] for r in reports
                  if r["relaxed"][kind]["false_activation_rate"] is not None]
        out[f"false_activation_{kind}"] = {
            "mean": float(np.mean(values)) if values else None,
            "std": float(np.std(values)) if values else None}
    return out


# --------------------------------------------------------------------------------------
# Runs


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@dataclasses.dataclass
class LoadedData:
    """Everything a run trains and scores on."""

    real: ClipSet
    real_folders: list[SpeechCommandsFolder]
    synth: ClipSet
    heldout: ClipSet
    vocabulary: Vocabulary
    front_end: SpeechEmbedding
    noise: str


def load_data(config: EmbeddingTrainConfig, log: Callable[[str], None]) -> LoadedData:
    """Read the folders, build the front end and every cached map the run needs.

    Data: Speech Commands-layout folders. A folder with ``synth_info.json`` is a TTS corpus
    (always trained on, every split); the others are real recordings. Real clips are split
    by speaker: for ``cv_folds`` > 1 into that many speaker-grouped folds (no speaker in two
    folds), each fold scored once by a model trained on the rest; otherwise the loader's
    salted speaker-hash split, training on ``real_splits`` (training + validation for the
    shipped model) and scoring the testing split. ``heldout_dirs`` (held-out TTS voices and
    words) are only ever scored.
    """
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    vocabulary = load_vocabulary(config.vocabulary_path)
    folders = [SpeechCommandsFolder(d, config.validation_percent, config.testing_percent)
               for d in config.data_dirs]
    real_folders = [f for f in folders if not is_synthetic(f.root)]
    synth_folders = [f for f in folders if is_synthetic(f.root)]
    if not real_folders:
        raise TrajCnnError("give at least one folder of real recordings with --data (a folder "
                           "without synth_info.json)")
    bank = [noise for folder in folders for noise in folder.background_noise()]
    front_end = load_wheel_front_end()
    cache = EmbeddingCache(front_end, config.cache_dir, bank, config.seed, config.progress,
                           log)
    real_clips = cap_per_speaker_word([c for f in real_folders for c in f.split("all")],
                                      config.max_clips_per_speaker_word)
    synth_clips = [c for f in synth_folders for c in f.split("all")
                   if config.use_synth_commands or c.word not in vocabulary]
    heldout_clips = [c for d in config.heldout_dirs
                     for c in SpeechCommandsFolder(d).split("all")]
    network = None
    if config.word_network:
        from traj_cnn.runtime.word_gate import WordNetwork

        network = WordNetwork()
    crop = config.word_crop
    real = load_set(cache, real_clips, config.real_variants, False, "real", network, crop)
    synth = load_set(cache, synth_clips, config.synth_variants, True, "synthetic", network,
                     crop)
    heldout = load_set(cache, heldout_clips, 0, True, "held-out synthetic", network, crop)
    return LoadedData(real, real_folders, synth, heldout, vocabulary, front_end,
                      f"{len(bank)} _background_noise_ recordings")


def cross_validate(config: EmbeddingTrainConfig, data: LoadedData,
                   log: Callable[[str], None] = _log,
                   folds_to_run: int | None = None) -> dict[str, Any]:
    """``cv_folds`` speaker-grouped folds over the real clips; reports per fold and summary.

    ``folds_to_run`` scores only the first folds of the same split (for costly levers on
    a small machine; the report says how many ran)."""
    folds = speaker_folds(data.real.clips, config.cv_folds, config.seed)
    real_reports, heldout_reports = [], []
    started = time.monotonic()
    run = config.cv_folds if folds_to_run is None else min(folds_to_run, config.cv_folds)
    for fold in range(run):
        train_set = ClipSet.join([data.real.subset(np.flatnonzero(folds != fold)), data.synth])
        test_set = data.real.subset(np.flatnonzero(folds == fold))
        model, normaliser, _ = train_head(train_set, data.vocabulary, config,
                                          config.seed + fold, log)
        predictions = predict_set(model, normaliser, test_set, config.embedding_frames)
        real_reports.append(report_for(predictions, test_set, data.vocabulary))
        if data.heldout.clips:
            heldout_predictions = predict_set(model, normaliser, data.heldout,
                                              config.embedding_frames)
            heldout_reports.append(report_for(heldout_predictions, data.heldout,
                                              data.vocabulary))
        r = real_reports[-1]
        log(f"fold {fold + 1}/{config.cv_folds}: {len(test_set.clips)} real clips, "
            f"paper-weighted RMSE {r['paper_weighted_rmse']:.4f}, command accuracy "
            f"{r['command_accuracy']:.3f}, false activations {r['false_activation_rate']:.3f}")
    return {
        "folds": config.cv_folds,
        "folds_run": run,
        "speakers": len({c.speaker for c in data.real.clips}),
        "real": {"summary": summarise_folds(real_reports), "per_fold": real_reports},
        "heldout_synthetic": ({"summary": summarise_folds(heldout_reports),
                               "per_fold": heldout_reports} if heldout_reports else None),
        "seconds": time.monotonic() - started,
        "grids_scored": 1,  # `speech-hand eval` scores a model on its decision_grids
    }


def train_final(config: EmbeddingTrainConfig, data: LoadedData,
                log: Callable[[str], None] = _log,
                extra_metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train on ``real_splits`` of the real folders plus the TTS corpora; score the real
    testing split and the held-out corpora; write OUT/model.pt and OUT/train_summary.json."""
    started = time.monotonic()
    splits = np.array([c.split for c in data.real.clips])
    train_index = np.flatnonzero(np.isin(splits, list(config.real_splits)))
    test_index = np.flatnonzero(splits == "testing")
    train_set = ClipSet.join([data.real.subset(train_index), data.synth])
    model, normaliser, history = train_head(train_set, data.vocabulary, config, config.seed,
                                            log)
    seconds = time.monotonic() - started
    reports: dict[str, Any] = {}
    if "testing" not in config.real_splits and test_index.size:
        test_set = data.real.subset(test_index)
        reports["real_testing"] = report_for(predict_set(
            model, normaliser, test_set, config.embedding_frames), test_set, data.vocabulary)
    if data.heldout.clips:
        reports["heldout_synthetic"] = report_for(predict_set(
            model, normaliser, data.heldout, config.embedding_frames), data.heldout,
            data.vocabulary)
    options = {k: (str(v) if isinstance(v, pathlib.Path) else v)
               for k, v in dataclasses.asdict(config).items()}
    options["data_dirs"] = [str(d) for d in config.data_dirs]
    options["heldout_dirs"] = [str(d) for d in config.heldout_dirs]
    trained_words: dict[str, int] = {}
    for word in train_set.words:
        trained_words[word if word in data.vocabulary else OTHER] = trained_words.get(
            word if word in data.vocabulary else OTHER, 0) + 1
    metrics = {
        "trainer": "embedding_training",
        "history": history,
        "training_seconds": seconds,
        "torch_threads": torch.get_num_threads(),
        "options": options,
        "data": {
            "real_folders": [str(f.root) for f in data.real_folders],
            "split_percent": {"validation": config.validation_percent,
                              "testing": config.testing_percent},
            "real_training_clips": int(train_index.size),
            "real_training_speakers": len({data.real.clips[i].speaker for i in train_index}),
            "synthetic_training_clips": len(data.synth.clips),
            "training_groups": dict(sorted(trained_words.items())),
            "noise": data.noise,
        },
        "evaluation": reports,
        "evaluation_grids": 1,  # `speech-hand eval` scores the model on its decision_grids
        **(extra_metadata or {}),
    }
    feature = FeatureConfig(name="speech_embedding", embedding_frames=config.embedding_frames,
                            decision_grids=config.decision_grids)
    out_dir = pathlib.Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    network_sha256 = None
    if isinstance(model, PosteriorHead) and model.uses_word_network:
        from traj_cnn.runtime.word_gate import file_sha256, find_word_network

        network_sha256 = file_sha256(find_word_network())
    path = save_checkpoint(out_dir / "model.pt", model, feature, normaliser, data.vocabulary,
                           metrics, front_end=data.front_end,
                           word_network_sha256=network_sha256)
    summary = {"checkpoint": str(path), **metrics}
    (out_dir / "train_summary.json").write_text(json.dumps(summary, indent=2, default=str)
                                                + "\n")
    log(f"trained in {seconds:.0f} s; wrote {path}")
    return summary


# --------------------------------------------------------------------------------------
# End to end: the front end fine-tuned with the head


class EndToEnd(torch.nn.Module):
    """Audio span -> mel -> embedding -> normalisation -> head: one differentiable model."""

    def __init__(self, front_end: SpeechEmbedding, normaliser: FeatureNormaliser,
                 head: torch.nn.Module) -> None:
        super().__init__()
        self.front_end = front_end
        self.head = head
        self.register_buffer("mean", torch.from_numpy(normaliser.mean[:, None].copy()))
        self.register_buffer("inverse_std", torch.from_numpy(
            (1.0 / normaliser.std)[:, None].copy()))

    def forward(self, spans: torch.Tensor) -> torch.Tensor:
        """(batch, samples) int16-scale spans -> (batch, 5)."""
        maps = self.front_end(spans)
        return self.head((maps - self.mean) * self.inverse_std)


def finetune_end_to_end(front_end: SpeechEmbedding, head: torch.nn.Module,
                        normaliser: FeatureNormaliser, clips: Sequence[Clip],
                        synthetic: np.ndarray, vocabulary: Vocabulary,
                        config: EmbeddingTrainConfig, bank: Sequence[np.ndarray],
                        epochs: int, clips_per_epoch: int, learning_rate: float,
                        log: Callable[[str], None] = _log) -> dict[str, Any]:
    """Fine-tune every layer (front end included; its batch norm keeps its statistics)
    on freshly augmented placements; a small learning rate, cosine decay. Modifies
    ``front_end`` and ``head`` in place; returns timing and the training RMSE."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng([config.seed, 99])
    clip_set = ClipSet(list(clips), np.zeros((1, len(clips), 1, 1), np.float16),
                       np.asarray(synthetic))
    probability = sampling_weights(clip_set, vocabulary, config)
    targets = np.stack([vocabulary.trajectory(c.word) for c in clips]).astype(np.float32)
    model = EndToEnd(front_end, normaliser, head)
    optimiser = torch.optim.Adam(
        [p for p in model.parameters() if p.requires_grad], lr=learning_rate)
    detector = DetectorConfig()
    steps = max(1, clips_per_epoch // config.batch_size)
    total = epochs * steps
    started = time.monotonic()
    history = []
    step = 0
    for _ in range(epochs):
        model.train()
        front_end.embedding.stem_norm.eval()
        squared, seen = 0.0, 0
        for _ in range(steps):
            index = rng.choice(len(clips), size=config.batch_size, p=probability)
            waves = load_waveforms([clips[i] for i in index]).astype(np.float64)
            spans = np.stack([place_clip(w, config.embedding_frames, detector, rng,
                                         DEFAULT_AUGMENT, bank)[0] for w in waves])
            for group in optimiser.param_groups:
                group["lr"] = learning_rate * 0.5 * (1 + math.cos(math.pi * step / total))
            loss = functional.mse_loss(model(torch.from_numpy(spans)),
                                       torch.from_numpy(targets[index]))
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            squared += loss.item() * len(index)
            seen += len(index)
            step += 1
        history.append(math.sqrt(squared / seen))
        log(f"end-to-end epoch {len(history)}/{epochs}: train RMSE {history[-1]:.4f}, "
            f"{time.monotonic() - started:.0f} s")
    front_end.eval()
    head.eval()
    return {"train_rmse": history, "seconds": time.monotonic() - started}
