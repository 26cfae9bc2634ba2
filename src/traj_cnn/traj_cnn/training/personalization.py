"""Personalise a trained embedding model: a new word from a few takes, or new trajectories.

Why this is cheap: the front end (Google's speech_embedding) is frozen, so a take costs
its embedding maps once (the evaluation placement plus ``variants`` augmented ones:
:func:`traj_cnn.runtime.embedding_feature.place_clip`), and training touches only the
small trajectory head. Ten takes are few, so every batch mixes them with a *replay* set
(:class:`ReplaySet`: stored embedding maps of the words the model knows, of relaxed words
and silence, labelled with the *new* vocabulary; ``model.replay.npz`` beside
``model.pt``, rewritten with the takes so personalisations chain). A new word widens the
head (:func:`expand_head`: every old weight kept, new channels only new output columns
read), because fine-tuning every weight moved the old words' answers for voices the
replay lacks (docs/cards/personalization.md#how-the-command-trains). No ROS here;
:mod:`traj_cnn.cli.personalize_command` is the command line.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import math
import pathlib
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np
import torch
from torch.nn import functional

from traj_cnn.datasets.augmentation import ChannelAugment, random_channel
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import Checkpoint, atomic_savez
from traj_cnn.runtime.embedding_feature import DEFAULT_AUGMENT, WaveAugment, place_clip
from traj_cnn.runtime.heads import TemporalConvHead
from traj_cnn.runtime.utterance_detector import DetectorConfig
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.training.metrics import OTHER
from traj_cnn.training.voice_conversion import Voice, convert, make_voice

REPLAY_SUFFIX = ".replay.npz"
QUIET_PEAK_DBFS = -30.0  # a take whose loudest sample is below this is too quiet
EMPTY_PEAK = 64  # int16 units: nothing but the last bits
CLIPPED_LEVEL = 32000
CLIPPED_FRACTION = 0.002  # share of samples at full scale that means clipping
_Replay = TypeVar("_Replay")  # a ReplaySet or a posterior head's CodeReplay


# --------------------------------------------------------------------------------------
# Replay sets


@dataclasses.dataclass
class ReplaySet:
    """Embedding maps (clips, 96, frames) float16 with each map's word."""

    maps: np.ndarray
    words: list[str]

    def __post_init__(self) -> None:
        if self.maps.ndim != 3 or len(self.words) != self.maps.shape[0]:
            raise TrajCnnError("a replay set is (clips, 96, frames) maps with one word each")

    @property
    def size_bytes(self) -> int:
        """Bytes of the maps."""
        return int(self.maps.astype(np.float16).nbytes)

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write as a compressed ``.npz`` (float16 maps, words)."""
        return atomic_savez(path, maps=self.maps.astype(np.float16),
                            words=np.array(self.words, dtype=str))

    @classmethod
    def load(cls, path: str | pathlib.Path) -> ReplaySet:
        """Read a replay written by ``save``; TrajCnnError when missing or broken."""
        return load_replay_npz(path, "a replay set", lambda data: cls(
            np.asarray(data["maps"], np.float16), [str(w) for w in data["words"]]))

    @staticmethod
    def join(sets: Sequence[ReplaySet]) -> ReplaySet:
        """Concatenate sets of the same map shape."""
        sets = nonempty_replays(sets)
        return ReplaySet(np.concatenate([s.maps for s in sets]).astype(np.float16),
                         [w for s in sets for w in s.words])


def load_replay_npz(path: str | pathlib.Path, what: str, read: Callable[[Any], _Replay]
                    ) -> _Replay:
    """``read`` of the opened ``.npz``; both replay kinds (maps here, a posterior head's
    codes) share it so a missing or broken file is refused with the same fix either way."""
    source = pathlib.Path(path)
    if not source.is_file():
        raise TrajCnnError(
            f"replay set {source} does not exist; pass --replay FILE, or --data DIR (a "
            "Speech Commands-layout folder of the old words) to build one")
    try:
        with np.load(source, allow_pickle=False) as data:
            return read(data)
    except (OSError, KeyError, ValueError) as error:
        raise TrajCnnError(f"{source} is not {what} ({error}); rebuild it with "
                           "--data DIR") from None


def nonempty_replays(sets: Sequence[_Replay]) -> list[_Replay]:
    """The sets that hold clips, which a join concatenates; TrajCnnError when none does."""
    sets = [s for s in sets if s.words]
    if not sets:
        raise TrajCnnError("nothing to replay")
    return sets


def draw_replay_clips(rng: np.random.Generator, words: Sequence[str], vocabulary: Vocabulary,
                      per_word: int, relaxed: int | None) -> np.ndarray:
    """Sorted indices of up to ``per_word`` clips of each vocabulary word and ``relaxed``
    of the rest (None: every one, with no draw), shared by both replay kinds so they pick
    clips by one rule."""
    chosen: list[int] = []
    for word in vocabulary.words:
        index = np.flatnonzero([w == word for w in words])
        chosen += list(rng.permutation(index)[:per_word])
    others = np.flatnonzero([w not in vocabulary for w in words])
    chosen += list(rng.permutation(others)[:relaxed] if relaxed is not None else others)
    return np.array(sorted(chosen), dtype=np.int64)


def replay_path_for(model_path: str | pathlib.Path) -> pathlib.Path:
    """``model.replay.npz`` beside ``model.pt``."""
    path = pathlib.Path(model_path)
    return path.with_name(path.stem + REPLAY_SUFFIX)


def select_replay(maps: np.ndarray, words: Sequence[str], vocabulary: Vocabulary,
                  per_word: int = 64, relaxed: int = 400, seed: int = 0,
                  placements: int = 1) -> ReplaySet:
    """A compact replay from (variants, clips, 96, frames) maps: up to ``per_word`` clips
    of each vocabulary word and ``relaxed`` of everything else (unknown words, silence),
    each clip under ``placements`` distinct variants drawn at random (clean and augmented
    placements), so the set holds (up to) ``placements`` maps per chosen clip."""
    rows, variants = replay_rows(maps.shape[0], words, vocabulary, per_word, relaxed, seed,
                                 placements)
    return ReplaySet(np.asarray(maps[variants, rows], np.float16),
                     [list(words)[i] for i in rows])


def replay_rows(n_variants: int, words: Sequence[str], vocabulary: Vocabulary,
                per_word: int = 64, relaxed: int = 400, seed: int = 0, placements: int = 1
                ) -> tuple[np.ndarray, np.ndarray]:
    """The clip and variant index of each map :func:`select_replay` picks (so a bench can
    tell the clips the replay holds from those it does not)."""
    rng = np.random.default_rng([seed, 7])
    chosen_index = draw_replay_clips(rng, list(words), vocabulary, per_word, relaxed)
    count = max(1, min(int(placements), n_variants))
    variants = np.stack([rng.permutation(n_variants)[:count] for _ in chosen_index])
    return np.repeat(chosen_index, count), variants.reshape(-1)


# --------------------------------------------------------------------------------------
# Vocabulary changes


@dataclasses.dataclass
class VocabularyChange:
    """What a new vocabulary does to the model's."""

    added: list[str]
    changed: list[str]
    removed: list[str]

    @property
    def empty(self) -> bool:
        """Nothing to learn."""
        return not (self.added or self.changed or self.removed)

    def describe(self, new: Vocabulary) -> str:
        """One line per change."""
        lines = [f"  + {w}: {np.round(new.trajectory(w), 2).tolist()}" for w in self.added]
        lines += [f"  ~ {w}: now {np.round(new.trajectory(w), 2).tolist()}"
                  for w in self.changed]
        lines += [f"  - {w}: now relaxed (unknown)" for w in self.removed]
        return "\n".join(lines) if lines else "  (no change)"


def vocabulary_change(old: Vocabulary, new: Vocabulary) -> VocabularyChange:
    """Words added, words whose trajectory changed, words removed."""
    added = [w for w in new.words if w not in old]
    changed = [w for w in new.words if w in old
               and not np.allclose(old.trajectory(w), new.trajectory(w))]
    removed = [w for w in old.words if w not in new]
    return VocabularyChange(added, changed, removed)


# --------------------------------------------------------------------------------------
# Takes


@dataclasses.dataclass
class TakeProblem:
    """A take refused before training, and why (a sentence that names the fix)."""

    path: pathlib.Path
    word: str
    reason: str


def level_problem(wave: np.ndarray) -> str | None:
    """Empty, too quiet or clipped, judged on the raw 1 s take (int16 scale)."""
    wave = np.asarray(wave, dtype=np.float64)
    peak = float(np.max(np.abs(wave))) if wave.size else 0.0
    if peak < EMPTY_PEAK:
        return "empty: no sound in it (a muted or unplugged microphone?); record it again"
    peak_dbfs = 20.0 * math.log10(peak / 32768.0)
    if peak_dbfs < QUIET_PEAK_DBFS:
        return (f"too quiet: its loudest sample is {peak_dbfs:.0f} dBFS (need above "
                f"{QUIET_PEAK_DBFS:.0f}); speak closer or raise the input gain and record "
                "it again")
    clipped = float(np.mean(np.abs(wave) >= CLIPPED_LEVEL))
    if clipped > CLIPPED_FRACTION:
        return (f"clipped: {100 * clipped:.1f} % of its samples are at full scale; lower the "
                "input gain or speak further away and record it again")
    return None


def outlier_takes(maps: np.ndarray, threshold: float = 3.5) -> list[tuple[int, float]]:
    """Takes of one word that sound unlike the others: (index, robust z) of takes whose
    cosine distance (``maps``: normalised evaluation maps) to the others' mean is ``threshold``
    robust standard deviations above the median distance, and at least twice it.
    Needs 4 takes or more (fewer cannot say which one is odd)."""
    if len(maps) < 4:
        return []
    flat = np.asarray(maps, np.float64).reshape(len(maps), -1)
    distances = []
    for i in range(len(flat)):
        rest = np.delete(flat, i, axis=0).mean(axis=0)
        cosine = flat[i] @ rest / max(np.linalg.norm(flat[i]) * np.linalg.norm(rest), 1e-12)
        distances.append(1.0 - cosine)
    d = np.array(distances)
    median = float(np.median(d))
    # a few takes give a tiny MAD: floor the spread at a fifth of the median distance
    spread = max(1.4826 * float(np.median(np.abs(d - median))), 0.2 * median, 1e-6)
    found = []
    for i, value in enumerate(d):
        z = (value - median) / spread
        if z > threshold and value > 2.0 * median:
            found.append((i, float(z)))
    return found


@dataclasses.dataclass
class Takes:
    """Accepted takes: per word, maps (variants + 1, takes, 96, frames)."""

    maps: dict[str, np.ndarray]
    paths: dict[str, list[pathlib.Path]]
    problems: list[TakeProblem]
    seconds: float
    # per word with ``keep_spans``: the audio spans of the maps, evaluation placements
    # of every kept take first, then each augmented placement's (the maps' order)
    spans: dict[str, list[np.ndarray]] = dataclasses.field(default_factory=dict)


def take_rng(seed: int, variant: int, path: pathlib.Path, word: str) -> np.random.Generator:
    """The generator of one take's augmented placement ``variant``: keyed by the take's
    file name and word, not its position, so a take keeps its placements when others are
    refused (and a bench can redraw exactly the placements ``embed_takes`` used)."""
    key = hashlib.sha256(f"{pathlib.Path(path).name}|{word}".encode()).digest()
    return np.random.default_rng([seed, variant, int.from_bytes(key[:8], "big")])


def embed_takes(front_end: Any, waves: Mapping[str, Sequence[np.ndarray]],
                paths: Mapping[str, Sequence[pathlib.Path]], frames: int, variants: int,
                normaliser: Any, bank: Sequence[np.ndarray] = (), seed: int = 0,
                progress: Callable[[int], None] | None = None,
                check_outliers: bool = True,
                augment: WaveAugment = DEFAULT_AUGMENT,
                vtlp: tuple[float, float] | None = None,
                channel: ChannelAugment | None = None,
                voices: Sequence[Voice] = (), voice_share: float = 0.0,
                voice_neighbours: int = 4, keep_spans: bool = False) -> Takes:
    """Check every take, then embed the accepted ones under the evaluation placement and
    ``variants`` augmented placements (gain, noise, speed, grid offset, background, as
    ``augment`` says; ``vtlp`` (low, high): each augmented placement's spectrum also
    warped by a vocal tract length factor drawn in that range, see
    ``speech_embedding.warp_frequencies``; ``channel``: each augmented placement also
    heard through a random microphone and room, ``augmentation.random_channel``;
    ``voice_share`` of the augmented placements said in one of ``voices``, drawn at
    random, by ``voice_conversion.convert`` with ``voice_neighbours``). ``keep_spans``
    also keeps the audio span of every map (the word gate reads them)."""
    if not 0.0 <= voice_share <= 1.0:
        raise TrajCnnError(f"the voice share must be in [0, 1], got {voice_share}")
    if voice_share and not voices:
        raise TrajCnnError("a voice share needs voices to convert the takes to")
    if vtlp is not None and not 0.5 <= vtlp[0] <= vtlp[1] <= 2.0:
        raise TrajCnnError("vocal tract length factors must satisfy 0.5 <= low <= high <= 2")
    started = time.monotonic()
    recipe = _Placements(front_end, frames, DetectorConfig(), seed, augment, bank, vtlp,
                         channel, voices, voice_share, voice_neighbours)
    problems: list[TakeProblem] = []
    out_maps: dict[str, np.ndarray] = {}
    out_paths: dict[str, list[pathlib.Path]] = {}
    out_spans: dict[str, list[np.ndarray]] = {}
    for word, word_waves in waves.items():
        kept_waves, kept_paths, spans0 = _audible_takes(word, word_waves, paths[word], frames,
                                                        recipe.detector, problems)
        if not kept_waves:
            out_maps[word] = np.zeros((variants + 1, 0, 96, frames), np.float16)
            out_paths[word] = []
            continue
        clean = front_end.embed_numpy(np.stack(spans0))
        if progress:
            progress(len(kept_waves))
        odd = (outlier_takes(normaliser.apply(np.asarray(clean, np.float32)))
               if check_outliers else [])
        drop = {i for i, _ in odd}
        for i, z in odd:
            problems.append(TakeProblem(kept_paths[i], word, (
                f"unlike the other takes of {word!r} (robust z {z:.1f}): another word, a "
                "cough or a cut-off take? listen to it and record it again")))
        keep = [i for i in range(len(kept_waves)) if i not in drop]
        maps = np.zeros((variants + 1, len(keep), 96, frames), np.float16)
        maps[0] = clean[keep]
        if keep_spans:
            out_spans[word] = [np.asarray(spans0[i], np.float32) for i in keep]
        placed = [recipe.place_variant(v, word, [kept_waves[i] for i in keep],
                                       [kept_paths[i] for i in keep])
                  for v in range(1, variants + 1)]
        if placed:  # one batched pass: small batches leave most of the CPU idle
            spans = [span for p in placed for span in p.spans]
            warps = (np.concatenate([p.warps for p in placed]) if placed[0].warps is not None
                     else None)
            maps[1:] = recipe.embed(spans, warps, [t for p in placed for t in p.targets]
                                    ).reshape(variants, len(keep), 96, frames)
            if keep_spans:
                out_spans[word] += [np.asarray(span, np.float32) for span in spans]
            if progress:
                progress(len(keep) * variants)
        out_maps[word] = maps
        out_paths[word] = [kept_paths[i] for i in keep]
    return Takes(out_maps, out_paths, problems, time.monotonic() - started, out_spans)


def _audible_takes(word: str, word_waves: Sequence[np.ndarray],
                   word_paths: Sequence[pathlib.Path], frames: int, detector: DetectorConfig,
                   problems: list[TakeProblem]) -> tuple[list, list, list]:
    """The takes with a usable level and a word in them (waves, paths, evaluation
    placements); the others go to ``problems`` with their reason."""
    kept_waves, kept_paths, spans0 = [], [], []
    for wave, path in zip(word_waves, word_paths, strict=True):
        reason = level_problem(wave)
        span = None
        if reason is None:
            span, fired = place_clip(np.asarray(wave, np.float64), frames, detector)
            if not fired:
                reason = ("no word found: the utterance detector heard nothing above "
                          "the noise; record it again")
        if reason is not None:
            problems.append(TakeProblem(pathlib.Path(path), word, reason))
            continue
        kept_waves.append(np.asarray(wave, np.float64))
        kept_paths.append(pathlib.Path(path))
        spans0.append(span)
    return kept_waves, kept_paths, spans0


@dataclasses.dataclass(frozen=True)
class PlacedVariant:
    """One augmented variant's spans of some takes, and what each one drew."""

    spans: list[np.ndarray]
    warps: np.ndarray | None  # vocal tract length factors, when the recipe warps
    targets: list[Voice | None]  # the voice each span is said in, if any


@dataclasses.dataclass(frozen=True)
class _Placements:
    """How :func:`embed_takes` places, augments and embeds one augmented variant."""

    front_end: Any
    frames: int
    detector: DetectorConfig
    seed: int
    augment: WaveAugment
    bank: Sequence[np.ndarray]
    vtlp: tuple[float, float] | None
    channel: ChannelAugment | None
    voices: Sequence[Voice]
    voice_share: float
    voice_neighbours: int

    def place_variant(self, v: int, word: str, waves: Sequence[np.ndarray],
                      paths: Sequence[pathlib.Path]) -> PlacedVariant:
        """Variant ``v``'s audio spans of the takes, with their draws for :meth:`embed`;
        each take's draws come from its own generator, so the result is order-free."""
        spans, warps, targets = [], [], []
        for wave, path in zip(waves, paths, strict=True):
            rng = take_rng(self.seed, v, path, word)
            span = place_clip(wave, self.frames, self.detector, rng, self.augment, self.bank)[0]
            if self.vtlp is not None:
                warps.append(rng.uniform(*self.vtlp))
            if self.channel is not None and self.channel.active:
                span = random_channel(span, self.channel, rng)
            spans.append(span)
            targets.append(self.voices[int(rng.integers(len(self.voices)))]
                           if self.voice_share and rng.random() < self.voice_share else None)
        return PlacedVariant(spans, np.array(warps) if warps else None, targets)

    def embed(self, spans: Sequence[np.ndarray], warps: np.ndarray | None,
              targets: Sequence[Voice | None]) -> np.ndarray:
        """The maps of placed spans, each warped and said in its target voice if drawn."""
        if any(target is not None for target in targets):
            return _embed_in_voices(self.front_end, np.stack(spans), warps, targets,
                                    self.voice_neighbours)
        return self.front_end.embed_numpy(np.stack(spans), warp=warps)


@contextlib.contextmanager
def _evaluating(front_end: Any) -> Iterator[None]:
    """The front end in eval mode (its batch norm on its stored statistics, as
    ``embed_numpy`` runs it) and without gradients; its mode restored afterwards."""
    was_training = front_end.training
    front_end.eval()
    try:
        with torch.inference_mode():
            yield
    finally:
        front_end.train(was_training)


def _embed_in_voices(front_end: Any, spans: np.ndarray, warps: np.ndarray | None,
                     targets: Sequence[Voice | None], neighbours: int) -> np.ndarray:
    """Embedding maps of ``spans``, each one with a voice in ``targets`` said in it."""
    with _evaluating(front_end):
        block = torch.from_numpy(np.ascontiguousarray(spans, dtype=np.float32))
        factors = None if warps is None else torch.from_numpy(warps.astype(np.float32))
        mel = front_end.mel(block, factors).numpy().copy()
        for row, target in enumerate(targets):
            if target is not None:
                mel[row] = convert(mel[row], target, neighbours)
        return front_end.embed_mel(torch.from_numpy(mel)).numpy()


def voices_of(front_end: Any, waves: Mapping[str, Sequence[np.ndarray]], frames: int
              ) -> list[Voice]:
    """One :class:`voice_conversion.Voice` per speaker of ``waves`` (speaker -> clips),
    from the log-mel frames of each clip's evaluation placement."""
    detector = DetectorConfig()
    voices = []
    for clips in waves.values():
        spans = [place_clip(np.asarray(w, np.float64), frames, detector)[0] for w in clips]
        if not spans:
            continue
        with _evaluating(front_end):
            mel = front_end.mel(torch.from_numpy(np.stack(spans).astype(np.float32))).numpy()
        voices.append(make_voice(list(mel)))
    return voices


# --------------------------------------------------------------------------------------
# Fine-tuning


HARD_EVERY = 50  # steps between re-scoring the relaxed replay for hard negatives
HARD_FRACTION = 0.1  # the hardest tenth of the relaxed replay gets ``hard_negatives``
MASK_DIMS = 12  # at most this many embedding dimensions masked per masked take row
MASK_FRAMES = 2  # at most this many frames in a masked take row's time mask
SHIFT_MIN_ROWS = 8  # a replay word lends its deviations to the takes from this many rows
TRAIN_MODES = ("auto", "head", "upper", "output", "expand")
SYNTHETIC_SHARE = 0.5  # of a word's take draws, when it has synthetic (TTS) takes too
_TRAINED_PREFIXES = {"head": ("conv1.", "conv2.", "output."), "upper": ("conv2.", "output."),
                     "output": ("output.",)}


@dataclasses.dataclass
class PersonalizeConfig:
    """How the head is fine-tuned."""

    steps: int = 300
    batch_size: int = 128
    take_share: float = 0.2  # share of each batch drawn from the takes
    other_share: float = 0.45  # share of the replay part drawn from relaxed clips
    learning_rate: float | None = None  # peak, cosine decay; None: 3e-3 for new weights
    # or the output layer ("expand", "output"), 1e-3 when old weights are fine-tuned
    weight_decay: float = 1e-4
    distill: float = 0.0  # weight of the base model's own outputs in the replay targets
    # of unchanged words (learning without forgetting); 0: labels only, 1: outputs only
    train: str = "auto"  # "expand": the old head frozen, ``expand_channels`` new channels
    # beside it (:func:`expand_head`); "head" (all head layers), "upper" (conv2 + output,
    # conv1 frozen), "output" (last layer); auto: expand, with takes or without (a
    # trajectory-only change; cross-validated, it kept the other words better than
    # retraining the output layer: docs/cards/personalization.md)
    expand_channels: int = 32
    relaxed_weight: float = 1.0  # loss weight of replay rows of relaxed words (unknown
    # words, silence): >1 makes a false activation cost more than a missed gesture
    hard_negatives: float = 0.0  # share of the relaxed replay draws given to the relaxed
    # clips the head answers most strongly on (re-scored every HARD_EVERY steps from
    # the first third of training on); 0: relaxed clips drawn uniformly
    take_masking: float = 0.0  # share of the take rows in a batch given SpecAugment-style
    # masks in feature space: one time mask (1-2 frames) and up to MASK_DIMS of the 96
    # embedding dimensions set to the training mean (0 after normalisation); 0: none
    take_shift: float = 0.0  # share of the take rows given a replay row's deviation from
    # its own word's mean (feature space; words with >= SHIFT_MIN_ROWS replay rows): how
    # other voices vary a word, moved onto the takes; 0: none
    take_shift_scale: float = 1.0  # with take_shift: the deviations are scaled by this
    seed: int = 0

    def validate(self) -> None:
        """Raise TrajCnnError for values that cannot work."""
        if self.steps < 1 or self.batch_size < 2 or (self.learning_rate is not None
                                                      and self.learning_rate <= 0):
            raise TrajCnnError("need steps >= 1, batch size >= 2 and a positive learning rate")
        if not 0 < self.take_share < 1 or not 0 < self.other_share < 1:
            raise TrajCnnError("take and other shares must be in (0, 1)")
        if not 0.0 <= self.distill <= 1.0:
            raise TrajCnnError("--distill must be in [0, 1]")
        if self.expand_channels < 1:
            raise TrajCnnError("--expand-channels must be >= 1")
        if not self.relaxed_weight > 0:
            raise TrajCnnError("--relaxed-weight must be positive")
        if not 0.0 <= self.hard_negatives < 1.0:
            raise TrajCnnError("--hard-negatives must be in [0, 1)")
        if not 0.0 <= self.take_masking <= 1.0:
            raise TrajCnnError("--take-masking must be in [0, 1]")
        if not 0.0 <= self.take_shift <= 1.0:
            raise TrajCnnError("--take-shift must be in [0, 1]")
        if not 0.0 < self.take_shift_scale <= 2.0:
            raise TrajCnnError("--take-shift-scale must be in (0, 2]")
        if self.train not in TRAIN_MODES:
            raise TrajCnnError(f"--train is one of {', '.join(TRAIN_MODES)}")


def _replay_weights(words: Sequence[str], vocabulary: Vocabulary, other_share: float
                    ) -> np.ndarray:
    groups = np.array([w if w in vocabulary else OTHER for w in words])
    present = [w for w in vocabulary.words if np.any(groups == w)]
    weights = np.zeros(len(words))
    for group in [*present, OTHER]:
        member = groups == group
        if member.any():
            share = other_share if group == OTHER else (1 - other_share) / max(1, len(present))
            weights[member] = share / member.sum()
    return weights / weights.sum()


def _hard_weights(model: torch.nn.Module, replay_maps: np.ndarray, relaxed: np.ndarray,
                  base_p: np.ndarray, share: float) -> np.ndarray:
    """Replay sampling weights that give ``share`` of the relaxed rows' probability to
    the hardest ``HARD_FRACTION`` of them (highest finger output of the current head:
    the clips closest to a false activation), the rest as in ``base_p``."""
    rows = np.flatnonzero(relaxed)
    if share <= 0 or rows.size == 0:
        return base_p
    score = _eval_outputs(model, replay_maps[rows]).max(axis=1)
    hard = rows[np.argsort(-score)[:max(1, int(math.ceil(HARD_FRACTION * rows.size)))]]
    mass = float(base_p[rows].sum())
    weights = base_p.copy()
    weights[rows] *= 1.0 - share
    weights[hard] += share * mass / hard.size
    return weights / weights.sum()


def mask_maps(maps: np.ndarray, share: float, rng: np.random.Generator) -> np.ndarray:
    """A copy of (rows, 96, frames) normalised maps in which about ``share`` of the rows
    get one time mask (1 to ``MASK_FRAMES`` frames) and 1 to ``MASK_DIMS`` embedding
    dimensions set to 0 (the training mean).

    Why: ten takes are ten voices; masking parts of their code in feature space (as
    SpecAugment does on spectrograms) keeps the new channels from resting on a few
    dimensions or frames of those voices."""
    out = np.array(maps, np.float32, copy=True)
    frames = out.shape[2]
    for row in np.flatnonzero(rng.random(len(out)) < share):
        width = int(rng.integers(1, min(MASK_FRAMES, frames) + 1))
        start = int(rng.integers(0, frames - width + 1))
        out[row, :, start:start + width] = 0.0
        dims = rng.permutation(out.shape[1])[:int(rng.integers(1, MASK_DIMS + 1))]
        out[row, dims, :] = 0.0
    return out


def word_deviations(maps: np.ndarray, words: Sequence[str],
                    min_rows: int = SHIFT_MIN_ROWS) -> np.ndarray:
    """Every row of ``maps`` minus the mean of its word's rows, for words with at least
    ``min_rows`` rows; (rows, ...) float32, empty when no word has that many.

    Why: the replay holds many voices of each old word; how one of them departs from its
    word's average is mostly how that voice (and its placement, level, room) differs.
    Added to a take (:func:`shift_takes`), it stands in for a voice the ten takes lack
    (feature hallucination, Hariharan and Girshick 2017)."""
    words_array = np.asarray(words)
    blocks = {}
    for word in sorted(set(words_array.tolist())):
        rows = np.flatnonzero(words_array == word)
        if rows.size >= min_rows:
            blocks[word] = np.asarray(maps[rows], np.float32)
    out = [block - block.mean(axis=0, keepdims=True) for block in blocks.values()]
    if not out:
        return np.zeros((0, *maps.shape[1:]), np.float32)
    return np.concatenate(out)


def shift_takes(drawn: np.ndarray, deviations: np.ndarray, share: float,
                rng: np.random.Generator) -> np.ndarray:
    """A copy of ``drawn`` in which about ``share`` of the rows get a random row of
    ``deviations`` added (:func:`word_deviations`); unchanged when there are none."""
    out = np.array(drawn, np.float32, copy=True)
    if not len(deviations):
        return out
    rows = np.flatnonzero(rng.random(len(out)) < share)
    if rows.size:
        out[rows] += deviations[rng.integers(0, len(deviations), size=rows.size)]
    return out


def expand_head(model: TemporalConvHead, extra: int, seed: int = 0
                ) -> tuple[TemporalConvHead, dict[str, torch.Tensor]]:
    """A wider copy of ``model`` that computes exactly what it computed, plus ``extra``
    new channels in both convolutions that only the new output weights read.

    Why: fine-tuning the old weights moves the old words' answers for voices the replay
    does not cover (-6.1 points of command accuracy on unseen speakers, 5 folds, 10
    takes, against -0.5 widened: docs/cards/personalization.md); here the old channels,
    their weights and the output's old columns stay as they were (a residual adapter
    inside the same architecture, so the checkpoint is an ordinary, wider temporal_conv
    head). The new channels read the old first-layer code and the input; the old
    channels never read them. The new output columns start at zero, so before training
    the wider head answers exactly as the base. Returns the head and, per parameter
    name, a mask of the entries that must stay fixed (restore them after every optimiser
    step)."""
    old_c = model.channels
    torch.manual_seed(seed)
    wide = TemporalConvHead(model.in_shape, old_c + extra, model.dropout_rate,
                            model.aux_classes)
    fixed: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        wide.conv1.weight[:old_c] = model.conv1.weight
        wide.conv1.bias[:old_c] = model.conv1.bias
        wide.conv2.weight[:old_c, :old_c] = model.conv2.weight
        wide.conv2.weight[:old_c, old_c:] = 0.0  # the old channels never read the new
        wide.conv2.bias[:old_c] = model.conv2.bias
        wide.output.weight[:, :old_c] = model.output.weight
        wide.output.weight[:, old_c:] = 0.0
        wide.output.bias[:] = model.output.bias
        if model.aux is not None and wide.aux is not None:
            wide.aux.weight[:, :old_c] = model.aux.weight
            wide.aux.weight[:, old_c:] = 0.0
            wide.aux.bias[:] = model.aux.bias
    for name, parameter in wide.named_parameters():
        mask = torch.zeros_like(parameter, dtype=torch.bool)
        if name.startswith(("conv1.", "conv2.")):
            mask[:old_c] = True
        elif name == "output.weight":
            mask[:, :old_c] = True
        else:  # output bias, auxiliary classifier
            mask[:] = True
        fixed[name] = mask
    return wide, fixed


def _eval_outputs(model: torch.nn.Module, maps: np.ndarray, batch: int = 512) -> np.ndarray:
    """Eval-mode outputs of already normalised maps."""
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        out = np.concatenate([model(torch.from_numpy(maps[i:i + batch])).numpy()
                              for i in range(0, len(maps), batch)])
    model.train(was_training)
    return out.astype(np.float32)


def personalize_head(checkpoint: Checkpoint, vocabulary: Vocabulary,
                     takes: Mapping[str, np.ndarray], replay: ReplaySet,
                     config: PersonalizeConfig | None = None,
                     progress: Callable[[int], None] | None = None,
                     synthetic: Mapping[str, np.ndarray] | None = None
                     ) -> tuple[torch.nn.Module, dict[str, Any]]:
    """A copy of the checkpoint's head fine-tuned for ``vocabulary``: takes (word ->
    maps (variants, takes, 96, frames)) mixed with the replay relabelled by the new
    vocabulary; ``synthetic`` (same layout, e.g. TTS clips of a new word) gets a
    ``SYNTHETIC_SHARE`` of that word's take draws. The normaliser and front end stay as they are."""
    config = config or PersonalizeConfig()
    config.validate()
    if not isinstance(checkpoint.model, TemporalConvHead):
        raise TrajCnnError("personalisation needs a speech_embedding model with the "
                           "temporal_conv head (train one with embedding_training)")
    frames = checkpoint.model.in_shape[1]
    change = vocabulary_change(checkpoint.vocabulary, vocabulary)
    take_words = [w for w, m in takes.items() if m.shape[1] > 0]
    replay = _replay_for(replay, change, take_words, frames)
    mode = "expand" if config.train == "auto" else config.train
    peak_lr = config.learning_rate or (3e-3 if mode in ("expand", "output") else 1e-3)
    model, restore = _head_to_train(checkpoint.model, mode, config)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng([config.seed, 19])
    normaliser = checkpoint.normaliser
    replay_maps = normaliser.apply(np.asarray(replay.maps, np.float32))
    replay_targets = _replay_targets(checkpoint.model, vocabulary, replay.words, replay_maps,
                                     change, config.distill)
    replay_p = _replay_weights(replay.words, vocabulary, config.other_share)
    replay_relaxed = np.array([w not in vocabulary for w in replay.words])
    row_weight = np.where(replay_relaxed, config.relaxed_weight, 1.0).astype(np.float32)
    sample_p = replay_p
    take_maps, synthetic_maps, deviations = _take_pools(
        normaliser, takes, take_words, synthetic, frames, replay_maps, replay.words, config)
    n_takes = int(round(config.batch_size * config.take_share)) if take_words else 0
    trained = [(p, p.detach().clone()) for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW([p for p, _ in trained],
                                  lr=peak_lr, weight_decay=config.weight_decay)
    started = time.monotonic()
    losses = []
    model.train()
    for step in range(config.steps):
        if config.hard_negatives and step >= config.steps // 3 \
                and (step - config.steps // 3) % HARD_EVERY == 0:
            sample_p = _hard_weights(model, replay_maps, replay_relaxed, replay_p,
                                     config.hard_negatives)
        index = rng.choice(len(replay.words), size=config.batch_size - n_takes, p=sample_p)
        inputs = [replay_maps[index]]
        targets = [replay_targets[index]]
        weights = [row_weight[index]]
        if n_takes:
            _draw_take_maps(rng, n_takes, take_words, take_maps, synthetic_maps, deviations,
                            vocabulary, config, inputs, targets, weights)
        lr = peak_lr * 0.5 * (1 + math.cos(math.pi * step / config.steps))
        for group in optimiser.param_groups:
            group["lr"] = lr
        output = torch.sigmoid(model.output(model.pooled(torch.from_numpy(
            np.concatenate(inputs)))))
        loss = _weighted_mse(output, np.concatenate(targets), np.concatenate(weights),
                             config.relaxed_weight)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        _put_back(restore)
        losses.append(float(loss.item()))
        if progress:
            progress(1)
    model.eval()
    for parameter in model.parameters():
        parameter.requires_grad = True
    return model, {
        "added": change.added, "changed": change.changed, "removed": change.removed,
        "trained": mode, "steps": config.steps, "learning_rate": peak_lr,
        "channels": {"before": checkpoint.model.channels, "after": model.channels},
        **_takes_summary(takes, take_words), "replay_clips": len(replay.words),
        "final_train_rmse": math.sqrt(float(np.mean(losses[-20:]))),
        "fine_tune_seconds": time.monotonic() - started, "config": dataclasses.asdict(config),
    }


def _take_pools(normaliser: Any, takes: Mapping[str, np.ndarray], take_words: Sequence[str],
                synthetic: Mapping[str, np.ndarray] | None, frames: int,
                replay_maps: np.ndarray, replay_words: Sequence[str],
                config: PersonalizeConfig) -> tuple[dict, dict, np.ndarray | None]:
    """The takes' and their TTS clips' normalised maps per word, and the replay's deviations
    from each word's mean (shared by every take word) when takes are shifted."""
    take_maps = {w: normaliser.apply(np.asarray(takes[w][..., -frames:], np.float32))
                 for w in take_words}
    deviations = (config.take_shift_scale * word_deviations(replay_maps, replay_words)
                  if config.take_shift > 0 else None)
    synthetic_maps = {w: normaliser.apply(np.asarray(m[..., -frames:], np.float32))
                      for w, m in (synthetic or {}).items() if w in take_maps and m.shape[1]}
    return take_maps, synthetic_maps, deviations


def _put_back(restore: Sequence[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]) -> None:
    """Reset the masked entries that must keep the base's values after an optimiser step."""
    if restore:
        with torch.no_grad():
            for parameter, mask, start in restore:
                parameter[mask] = start[mask]


def _takes_summary(takes: Mapping[str, np.ndarray], take_words: Sequence[str]) -> dict:
    """Takes and augmented variants per word, for the run's summary."""
    return {"takes": {w: int(takes[w].shape[1]) for w in take_words},
            "take_variants": {w: int(takes[w].shape[0]) for w in take_words}}


def _weighted_mse(output: torch.Tensor, targets: np.ndarray, weights: np.ndarray,
                  relaxed_weight: float) -> torch.Tensor:
    """The batch's trajectory MSE, each row weighted (the replay's relaxed rows by
    ``relaxed_weight``); the plain mean when every weight is 1."""
    target_t = torch.from_numpy(targets)
    if relaxed_weight == 1.0:
        return functional.mse_loss(output, target_t)  # (bit-for-bit as before weights)
    batch_weight = torch.from_numpy(weights)
    row_loss = torch.mean((output - target_t) ** 2, dim=1)
    return torch.sum(batch_weight * row_loss) / torch.sum(batch_weight)


def _replay_for(replay: ReplaySet, change: VocabularyChange, take_words: Sequence[str],
                frames: int) -> ReplaySet:
    """The replay cropped to the model's frames; refuse a new word with no takes or replay."""
    missing = [w for w in change.added if w not in take_words
               and sum(1 for r in replay.words if r == w) < 5]
    if missing:
        raise TrajCnnError(
            f"new word(s) {', '.join(missing)} have no takes; record some with `speech-hand "
            f"record --words {','.join(missing)} --takes 10 --out DIR` and pass --takes DIR")
    if replay.maps.shape[1:] != (96, frames) and replay.maps.shape[1] == 96 \
            and replay.maps.shape[2] >= frames:
        replay = ReplaySet(replay.maps[..., -frames:], replay.words)
    if replay.maps.shape[1:] != (96, frames):
        raise TrajCnnError(f"replay maps are {replay.maps.shape[1:]}, the model reads "
                           f"(96, {frames})")
    return replay


def _head_to_train(base: TemporalConvHead, mode: str, config: PersonalizeConfig
                   ) -> tuple[TemporalConvHead, list]:
    """The head that learns, with only ``mode``'s parameters trainable, and (expand) the
    (parameter, mask, start value) of the entries that must keep the base's values."""
    fixed: dict[str, torch.Tensor] = {}
    if mode == "expand":
        model, fixed = expand_head(base, config.expand_channels, config.seed)
        for name, parameter in model.named_parameters():
            parameter.requires_grad = not bool(fixed[name].all())
    else:
        model = copy.deepcopy(base)
        for name, parameter in model.named_parameters():
            parameter.requires_grad = name.startswith(_TRAINED_PREFIXES[mode])
    if model.aux is not None:
        for parameter in model.aux.parameters():
            parameter.requires_grad = False
    named = dict(model.named_parameters())
    return model, [(named[n], m, named[n].detach().clone()) for n, m in fixed.items()
                   if named[n].requires_grad and bool(m.any())]


def _replay_targets(base: TemporalConvHead, vocabulary: Vocabulary, words: Sequence[str],
                    replay_maps: np.ndarray, change: VocabularyChange,
                    distill: float) -> np.ndarray:
    """Each replay clip's target: its word's trajectory, blended with the base's own answer
    by ``distill`` where the word's meaning is unchanged."""
    replay_targets = np.stack([vocabulary.trajectory(w) for w in words]).astype(np.float32)
    if distill > 0:
        # learning without forgetting: where the word's meaning is unchanged, the target
        # leans on what the base model itself answered (what the user had), not only the
        # label; words added or given a new trajectory keep their labels
        kept = np.array([w not in change.added and w not in change.changed for w in words])
        base_out = _eval_outputs(base, replay_maps)
        replay_targets[kept] = ((1.0 - distill) * replay_targets[kept]
                                + distill * base_out[kept])
    return replay_targets


def _draw_take_maps(rng: np.random.Generator, n_takes: int, take_words: Sequence[str],
                    take_maps: Mapping[str, np.ndarray],
                    synthetic_maps: Mapping[str, np.ndarray], deviations: np.ndarray | None,
                    vocabulary: Vocabulary, config: PersonalizeConfig,
                    inputs: list, targets: list, weights: list) -> None:
    """Append a batch's ``n_takes`` take maps (words drawn evenly; part TTS where given;
    shifted and masked as configured) with their targets and weights."""
    word_pick = rng.integers(0, len(take_words), size=n_takes)
    for k, word in enumerate(take_words):
        count = int(np.sum(word_pick == k))
        if not count:
            continue
        pools = [(take_maps[word], count)]
        if word in synthetic_maps:
            tts = int(rng.binomial(count, SYNTHETIC_SHARE))
            pools = [(take_maps[word], count - tts), (synthetic_maps[word], tts)]
        for maps, drawn in pools:
            variant = rng.integers(0, maps.shape[0], size=drawn)
            take = rng.integers(0, maps.shape[1], size=drawn)
            drawn_maps = maps[variant, take]
            if deviations is not None:
                drawn_maps = shift_takes(drawn_maps, deviations, config.take_shift, rng)
            if config.take_masking > 0:
                drawn_maps = mask_maps(drawn_maps, config.take_masking, rng)
            inputs.append(drawn_maps)
        targets.append(np.repeat(vocabulary.trajectory(word)[None], count, axis=0))
        weights.append(np.ones(count, np.float32))


def takes_replay(takes: Mapping[str, np.ndarray], per_word: int = 24) -> ReplaySet | None:
    """The takes as replay maps (clean and augmented), to chain personalisations."""
    maps, words = [], []
    for word, m in takes.items():
        flat = m.reshape(-1, *m.shape[2:])[:per_word]
        maps.append(flat)
        words += [word] * len(flat)
    return ReplaySet(np.concatenate(maps).astype(np.float16), words) if words else None
