"""Personalise a posterior-head model: new words as new classes, new gestures as table edits.

Why it keeps the old words: a :class:`~traj_cnn.runtime.heads.PosteriorHead` turns its
code (the speech_embedding trunk's and, optionally, the word network's) into class
logits, and the trajectory is the posterior times a table of the classes' trajectories.
So a new trajectory is a table edit, a removed word a relaxed alias, and a new word a new
logit row trained while every old row stays frozen (:func:`personalize_posterior`): the
old words' logits are bit-for-bit what they were. Because only the last layer learns,
the replay holds codes (:class:`CodeReplay`). No ROS here;
:mod:`traj_cnn.cli.personalize_command` is the command line.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import pathlib
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch.nn import functional

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import atomic_savez
from traj_cnn.runtime.heads import RELAXED_CLASS, PosteriorHead
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.training.personalization import (
    draw_replay_clips,
    load_replay_npz,
    nonempty_replays,
    shift_takes,
    vocabulary_change,
    word_deviations,
)

ALIAS_PREFIX = "<relaxed:"
MIN_REPLAY_CODES = 5  # a new word may come from the replay alone with this many codes


def relaxed_alias(word: str) -> str:
    """The class name a removed word keeps (its row is the relaxed hand)."""
    return f"{ALIAS_PREFIX}{word}>"


def alias_word(name: str) -> str | None:
    """The word behind a relaxed alias, None for any other class."""
    if name.startswith(ALIAS_PREFIX) and name.endswith(">"):
        return name[len(ALIAS_PREFIX):-1]
    return None


def trunk_fingerprint(model: PosteriorHead) -> str:
    """SHA-256 of everything before the logits (what a code depends on)."""
    digest = hashlib.sha256()
    for name, value in sorted(model.state_dict().items()):
        if name.startswith("logits_layer.") or name == "table":
            continue
        digest.update(name.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def head_codes(model: PosteriorHead, normaliser: FeatureNormaliser, maps: np.ndarray,
               word_vectors: np.ndarray | None = None, batch: int = 512) -> np.ndarray:
    """Eval-mode codes (clips, width) of raw maps (clips, 96, frames): the logits' input."""
    frames = model.in_shape[1]
    if model.uses_word_network and (word_vectors is None or len(word_vectors) != len(maps)):
        raise TrajCnnError("this head also reads the word network: give one word vector "
                           "per map")
    was_training = model.training
    model.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(maps), batch):
            chunk = normaliser.apply(np.asarray(maps[start:start + batch][..., -frames:],
                                                np.float32))
            parts = [model.temporal_code(torch.from_numpy(chunk))]
            if model.uses_word_network:
                word = torch.from_numpy(np.asarray(word_vectors[start:start + batch],
                                                   np.float32))
                parts.append(functional.relu(model.word((word - model.word_mean)
                                                        / model.word_std)))
            out.append(torch.cat(parts, dim=1).numpy())
    model.train(was_training)
    width = model.logits_layer.in_features
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, width), np.float32)


@dataclasses.dataclass
class CodeReplay:
    """Stored codes (clips, width) float16 with each code's word, for one trunk.

    Because only the last layer learns, the replay holds codes (a few hundred floats per map)
    rather than embedding maps and word-network vectors (2,144 per map); a code depends on the
    frozen part of the head, so a replay names it by :func:`trunk_fingerprint` and is refused
    by a head it was not computed with.
    """

    codes: np.ndarray
    words: list[str]
    trunk: str

    def __post_init__(self) -> None:
        if self.codes.ndim != 2 or len(self.words) != self.codes.shape[0]:
            raise TrajCnnError("a code replay is (clips, width) codes with one word each")

    @property
    def size_bytes(self) -> int:
        """Bytes of the codes."""
        return int(self.codes.astype(np.float16).nbytes)

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write as a compressed ``.npz`` (float16 codes, words, trunk fingerprint)."""
        return atomic_savez(path, codes=self.codes.astype(np.float16),
                            words=np.array(self.words, dtype=str), trunk=np.array(self.trunk))

    @classmethod
    def load(cls, path: str | pathlib.Path) -> CodeReplay:
        """Read a replay written by ``save``; TrajCnnError when missing or not a code replay."""
        return load_replay_npz(path, "a posterior head's code replay", lambda data: cls(
            np.asarray(data["codes"], np.float16), [str(w) for w in data["words"]],
            str(data["trunk"])))

    def check(self, model: PosteriorHead) -> None:
        """Refuse codes another trunk computed (they would mean something else)."""
        width = model.logits_layer.in_features
        if self.codes.shape[1] != width or self.trunk != trunk_fingerprint(model):
            raise TrajCnnError("the replay's codes were computed by another model's head "
                               f"({self.codes.shape[1]} values, trunk {self.trunk[:12]}; this "
                               f"head reads {width}, trunk {trunk_fingerprint(model)[:12]}); "
                               "rebuild it with --data DIR")

    @staticmethod
    def join(sets: Sequence[CodeReplay]) -> CodeReplay:
        """Concatenate replays of one trunk."""
        sets = nonempty_replays(sets)
        if len({s.trunk for s in sets}) != 1:
            raise TrajCnnError("code replays of different trunks cannot be joined")
        return CodeReplay(np.concatenate([s.codes for s in sets]).astype(np.float16),
                          [w for s in sets for w in s.words], sets[0].trunk)


def posterior_classes(old_classes: Sequence[str], vocabulary: Vocabulary) -> list[str]:
    """The new head's classes: the vocabulary's words, the aliases of every word the model
    knew and the vocabulary leaves out (earlier removals included), then the relaxed class."""
    known = [alias_word(c) or c for c in old_classes if c != RELAXED_CLASS]
    aliases = [relaxed_alias(w) for w in dict.fromkeys(known) if w not in vocabulary]
    return [*vocabulary.words, *aliases, RELAXED_CLASS]


def _source_row(name: str, old_index: Mapping[str, int]) -> int | None:
    """The old row a new class starts from: itself, or the same word aliased or restored."""
    if name in old_index:
        return old_index[name]
    word = alias_word(name)
    if word is not None:
        return old_index.get(word)
    return old_index.get(relaxed_alias(name))


def class_targets(words: Sequence[str], classes: Sequence[str]) -> np.ndarray:
    """Each word's class index: its own, its alias, else the relaxed class."""
    index = {c: i for i, c in enumerate(classes)}
    relaxed = index[RELAXED_CLASS]
    return np.array([index.get(w, index.get(relaxed_alias(w), relaxed)) for w in words],
                    dtype=np.int64)


@dataclasses.dataclass
class PosteriorPersonalizeConfig:
    """How a posterior head learns new classes."""

    steps: int = 300
    batch_size: int = 256
    learning_rate: float = 1e-2
    take_share: float = 0.2  # of each batch, drawn from the takes
    ce_weight: float = 1.0  # cross-entropy beside the trajectory MSE, as in training
    anchor_weight: float = 1e-2  # keeps a known word's row near its old one (voice fitting)
    # share of take rows given a replay code's deviation from its own word's mean (times
    # take_shift_scale): how another voice departs, standing in for voices ten takes lack
    take_shift: float = 0.0
    take_shift_scale: float = 0.5
    relaxed_weight: float = 1.0  # loss weight of the replay's relaxed rows against the rest
    # "given": only new words' and the takes' words' rows learn; "all": every row learns,
    # each anchored to its old one (a voice whose word the base hears as another word)
    rows: str = "given"
    seed: int = 0

    def validate(self) -> None:
        """TrajCnnError naming the first setting out of range."""
        if self.steps < 1 or self.batch_size < 2:
            raise TrajCnnError("--steps must be >= 1 (and the batch >= 2)")
        if not 0.0 < self.learning_rate <= 1.0:
            raise TrajCnnError("--learning-rate must be in (0, 1]")
        if not 0.0 < self.take_share < 1.0:
            raise TrajCnnError("--take-share must be in (0, 1)")
        if self.ce_weight < 0 or self.anchor_weight < 0:
            raise TrajCnnError("the cross-entropy and anchor weights must be >= 0")
        if not 0.0 <= self.take_shift <= 1.0 or not 0.0 < self.take_shift_scale <= 2.0:
            raise TrajCnnError("--take-shift must be in [0, 1] and --take-shift-scale in (0, 2]")
        if not 0.0 < self.relaxed_weight <= 10.0:
            raise TrajCnnError("--relaxed-weight must be in (0, 10]")
        if self.rows not in ("given", "all"):
            raise TrajCnnError(f"rows must be 'given' or 'all', not {self.rows!r}")


def personalize_posterior(model: PosteriorHead, old_vocabulary: Vocabulary,
                          vocabulary: Vocabulary, take_codes: Mapping[str, np.ndarray],
                          replay: CodeReplay, config: PosteriorPersonalizeConfig | None = None,
                          progress: Callable[[int], None] | None = None
                          ) -> tuple[PosteriorHead, dict[str, Any]]:
    """A copy of ``model`` for ``vocabulary``; ``take_codes`` maps a word to its takes'
    codes (rows, width), every placement of every take:

    - a new trajectory for a known word is an edit of its table row: no takes, no training,
      every decision the same as before but for where that word's gesture goes;
    - a removed word keeps its class under an alias (``<relaxed:WORD>``) whose row is the
      relaxed hand, so the model still *recognises* it and leaves the hand alone, where
      dropping the class would hand its probability to the nearest remaining word;
    - a new word is a new class: its logit row (weights and bias) is trained on the takes'
      codes mixed with a replay of stored codes of the words the model knows and of relaxed
      words, while every old row, the trunk and the word branch stay frozen. The old words'
      logits are then bit-for-bit what they were; only the new class can take probability
      from them, and the replay teaches it where not to. Takes of a known word train that
      word's row too, anchored to its old weights (fitting the user's voice).
    """
    config = config or PosteriorPersonalizeConfig()
    config.validate()
    replay.check(model)
    change = vocabulary_change(old_vocabulary, vocabulary)
    classes = posterior_classes(model.classes, vocabulary)
    old_index = {c: i for i, c in enumerate(model.classes)}
    sources = [_source_row(c, old_index) for c in classes]
    take_words = [w for w, c in take_codes.items() if len(c) and w in vocabulary]
    _check_every_new_word_has_codes(classes, sources, take_words, replay, vocabulary)
    new = _head_for_classes(model, classes, sources, vocabulary, config.seed)
    trained_rows = np.array([s is None or c in take_words for c, s in
                             zip(classes, sources, strict=True)])
    if config.rows == "all" and take_words:
        trained_rows[:] = True
    summary: dict[str, Any] = {
        "added": change.added, "changed": change.changed, "removed": change.removed,
        "classes": {"before": list(model.classes), "after": list(classes)},
        "takes": {w: int(len(take_codes[w])) for w in take_words},
        "replay_clips": len(replay.words)}
    if not trained_rows.any():
        summary.update(trained="table (no class learns)", steps=0, fine_tune_seconds=0.0)
        return new, summary
    started = time.monotonic()
    anchored = np.array([s is not None for s in sources]) & trained_rows
    losses = _train_rows(new, model.dropout_rate, trained_rows, anchored, take_words,
                         take_codes, replay, config, progress)
    new.eval()
    learnt = [c for c, t in zip(classes, trained_rows, strict=True) if t]
    summary.update(
        trained=f"class rows ({', '.join(learnt)})",
        steps=config.steps, learning_rate=config.learning_rate,
        final_train_rmse=math.sqrt(float(np.mean(losses[-20:]))),
        fine_tune_seconds=time.monotonic() - started, config=dataclasses.asdict(config))
    return new, summary


def _train_rows(new: PosteriorHead, dropout_rate: float, trained_rows: np.ndarray,
                anchored_rows: np.ndarray, take_words: Sequence[str],
                take_codes: Mapping[str, np.ndarray], replay: CodeReplay,
                config: PosteriorPersonalizeConfig,
                progress: Callable[[int], None] | None) -> list[float]:
    """Train ``new``'s ``trained_rows`` logit rows (the others are put back after every
    step) on the replay and the takes; ``anchored_rows`` are pulled to their old weights.
    Returns the trajectory MSE of every step."""
    classes, layer, table_t = new.classes, new.logits_layer, new.table
    rng = np.random.default_rng([config.seed, 41])
    replay_codes = np.asarray(replay.codes, np.float32)
    replay_labels = class_targets(replay.words, classes)
    frozen = torch.from_numpy(~trained_rows)
    start_weight = layer.weight.detach().clone()
    start_bias = layer.bias.detach().clone()
    anchored = torch.from_numpy(anchored_rows)
    optimiser = torch.optim.Adam(layer.parameters(), lr=config.learning_rate)
    n_takes = int(round(config.batch_size * config.take_share)) if take_words else 0
    take_labels = {w: class_targets([w], classes)[0] for w in take_words}
    relaxed_index = classes.index(RELAXED_CLASS)
    row_weight = np.where(replay_labels == relaxed_index, config.relaxed_weight,
                          1.0).astype(np.float32)
    deviations = (config.take_shift_scale * word_deviations(replay_codes, replay.words)
                  if config.take_shift > 0 else np.zeros((0, replay_codes.shape[1])))
    losses = []
    for step in range(config.steps):
        index = rng.choice(len(replay.words), size=config.batch_size - n_takes)
        inputs, labels = [replay_codes[index]], [replay_labels[index]]
        weights = [row_weight[index]]
        if n_takes:
            _draw_takes(rng, n_takes, take_words, take_codes, take_labels, deviations, config,
                        inputs, labels, weights)
        codes = functional.dropout(torch.from_numpy(np.concatenate(inputs)),
                                   p=dropout_rate, training=True)
        label_t = torch.from_numpy(np.concatenate(labels))
        weight_t = torch.from_numpy(np.concatenate(weights))
        logits = layer(codes)
        output = torch.softmax(logits, dim=1) @ table_t
        row_mse = torch.mean((output - table_t[label_t]) ** 2, dim=1)
        row_ce = functional.cross_entropy(logits, label_t, reduction="none")
        loss = torch.sum(weight_t * row_mse) / torch.sum(weight_t)
        total = loss + config.ce_weight * torch.sum(weight_t * row_ce) / torch.sum(weight_t)
        if config.anchor_weight and bool(anchored.any()):
            total = total + config.anchor_weight * (
                torch.sum((layer.weight[anchored] - start_weight[anchored]) ** 2)
                + torch.sum((layer.bias[anchored] - start_bias[anchored]) ** 2))
        lr = config.learning_rate * 0.5 * (1 + math.cos(math.pi * step / config.steps))
        for group in optimiser.param_groups:
            group["lr"] = lr
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        optimiser.step()
        with torch.no_grad():  # the old rows are the model's; only the learning rows move
            layer.weight[frozen] = start_weight[frozen]
            layer.bias[frozen] = start_bias[frozen]
        losses.append(float(loss.item()))
        if progress:
            progress(1)
    return losses


def _check_every_new_word_has_codes(classes: Sequence[str], sources: Sequence[int | None],
                                    take_words: Sequence[str], replay: CodeReplay,
                                    vocabulary: Vocabulary) -> None:
    """A class with no old row must have takes, or enough replay codes to learn from."""
    replay_counts = {w: sum(1 for r in replay.words if r == w) for w in vocabulary.words}
    missing = [c for c, s in zip(classes, sources, strict=True) if s is None
               and c not in take_words and replay_counts.get(c, 0) < MIN_REPLAY_CODES]
    if missing:
        raise TrajCnnError(
            f"new word(s) {', '.join(missing)} have no takes; record some with `speech-hand "
            f"record --words {','.join(missing)} --takes 10 --out DIR` and pass --takes DIR")


def _head_for_classes(model: PosteriorHead, classes: Sequence[str],
                      sources: Sequence[int | None], vocabulary: Vocabulary,
                      seed: int) -> PosteriorHead:
    """A copy of ``model`` with one logit row and one table row per class: an old class
    keeps its row, a new one starts small (seeded) at the old rows' median bias."""
    table = np.zeros((len(classes), 5), np.float32)
    for i, name in enumerate(classes):
        if name in vocabulary:
            table[i] = vocabulary.trajectory(name)
    new = copy.deepcopy(model).eval()
    new.classes = list(classes)
    new.table = torch.from_numpy(table)
    old_weight = model.logits_layer.weight.detach()
    old_bias = model.logits_layer.bias.detach()
    layer = torch.nn.Linear(old_weight.shape[1], len(classes))
    with torch.no_grad():
        torch.manual_seed(seed)
        layer.weight.normal_(0.0, 0.01)
        layer.bias.fill_(float(old_bias.median()))
        for i, source in enumerate(sources):
            if source is not None:
                layer.weight[i] = old_weight[source]
                layer.bias[i] = old_bias[source]
    new.logits_layer = layer
    return new


def _draw_takes(rng: np.random.Generator, n_takes: int, take_words: Sequence[str],
                take_codes: Mapping[str, np.ndarray], take_labels: Mapping[str, int],
                deviations: np.ndarray, config: PosteriorPersonalizeConfig,
                inputs: list, labels: list, weights: list) -> None:
    """Append a batch's ``n_takes`` take rows (words drawn evenly, each maybe shifted
    towards another voice) to ``inputs``, ``labels`` and ``weights``."""
    pick = rng.integers(0, len(take_words), size=n_takes)
    for k, word in enumerate(take_words):
        count = int(np.sum(pick == k))
        if count:
            rows = rng.integers(0, len(take_codes[word]), size=count)
            drawn = np.asarray(take_codes[word][rows], np.float32)
            if config.take_shift > 0:  # codes are ReLU outputs: keep them >= 0
                drawn = np.maximum(shift_takes(drawn, deviations, config.take_shift, rng),
                                   0.0)
            inputs.append(drawn)
            labels.append(np.full(count, take_labels[word], np.int64))
            weights.append(np.ones(count, np.float32))


def select_code_replay(codes: np.ndarray, words: Sequence[str], trunk: str,
                       vocabulary: Vocabulary, per_word: int = 256, relaxed: int | None = None,
                       seed: int = 0) -> CodeReplay:
    """Up to ``per_word`` codes of each vocabulary word and ``relaxed`` of the rest
    (None: every one), a seeded draw; codes are small, so the default keeps many."""
    rng = np.random.default_rng([seed, 43])
    words = list(words)
    rows = draw_replay_clips(rng, words, vocabulary, per_word, relaxed)
    return CodeReplay(np.asarray(codes[rows], np.float16), [words[i] for i in rows], trunk)
