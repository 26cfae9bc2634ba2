"""Add a word to a model, or give words new trajectories: `speech-hand personalize`.

    speech-hand record --words yes --takes 10 --out my_takes
    speech-hand personalize --vocabulary my_words.yaml --takes my_takes --out my_model.pt

The vocabulary YAML (``words: {"yes": [0, 1, 1, 1, 1]}``) lists the words to add or
change; the others stay (``--replace-vocabulary``: the file is the whole vocabulary). A
new word needs takes (``DIR/<word>/*.wav``, as `speech-hand record` writes them), each
checked first and a bad one refused with its reason; new trajectories alone need none. A
posterior head (the default model) is handled by :mod:`traj_cnn.cli.personalize_posterior`;
a temporal_conv head is widened (every old weight kept) and trained on the takes against
the model's replay set, or given a word gate. How each step works and what chose each
default: docs/cards/personalization.md#how-the-command-trains.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import pathlib
import sys
import time
from typing import Any

MIN_GOOD_TAKES = 3
# A new word's training: the hardest relaxed replay clips drawn more often and every take
# row masked in feature space, over a replay of every relaxed clip, for fewer false
# activations (docs/cards/personalization.md#hard-negatives-and-masked-takes)
NEW_WORD_HARD_NEGATIVES = 0.5
NEW_WORD_TAKE_MASKING = 1.0
# and every take row given half of how another voice departs from its word's average,
# relaxed clips weighted twice, for more of a hard word found
# (docs/cards/personalization.md#shifted-takes)
NEW_WORD_TAKE_SHIFT = 1.0
NEW_WORD_TAKE_SHIFT_SCALE = 0.5
NEW_WORD_RELAXED_WEIGHT = 2.0
CHOICE_TAKE_RECALL = 0.9  # as traj_cnn.training.word_gate_fit (kept import-light here)


def _take_row_share(parser: argparse.ArgumentParser, flag: str, given: str,
                    new_word_default: float) -> None:
    """A flag for the share of take rows per batch that get a feature-space change."""
    parser.add_argument(flag, type=float, default=None,
                        help=f"share in [0, 1] of the take rows per batch given {given} "
                             f"(default {new_word_default} when a word is added, 0 with "
                             "--negatives)")


def _add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """`personalize`'s arguments for what it reads and writes."""
    parser.add_argument("--model", type=pathlib.Path, metavar="CKPT",
                        help="checkpoint to start from (default: the packaged default model)")
    parser.add_argument("--vocabulary", type=pathlib.Path, metavar="YAML",
                        help="words to add or change, with their trajectories")
    parser.add_argument("--replace-vocabulary", action="store_true",
                        help="the YAML is the whole new vocabulary (words it omits relax)")
    parser.add_argument("--takes", type=pathlib.Path, metavar="DIR",
                        help="takes, DIR/<word>/*.wav (needed for a new word)")
    parser.add_argument("--out", type=pathlib.Path, metavar="CKPT",
                        help="where to write the new checkpoint")
    parser.add_argument("--write-replay", type=pathlib.Path, metavar="NPZ",
                        help="only build the model's replay set from --data and write it "
                             "here (e.g. beside a model you ship)")
    parser.add_argument("--write-gate-negatives", type=pathlib.Path, metavar="NPZ",
                        help="only compute the word gate's negatives (every --data clip's gate "
                             "features, its word and speaker) and write them here (beside a "
                             "model you ship: MODEL.gate.npz; needs EfficientWord-Net)")
    parser.add_argument("--word-gate", choices=("auto", "off"), default="auto",
                        help="auto (default): for a new word, also fit a word gate on the "
                             "word network and use it, on the head as it was, when it passes "
                             f"at least {CHOICE_TAKE_RECALL * 100:.0f} %% of the takes left "
                             "out in turn; else (or with off) the widened head alone")
    parser.add_argument("--gate-negatives", type=pathlib.Path, metavar="NPZ",
                        help="the word gate's negatives (default: MODEL.gate.npz)")
    parser.add_argument("--replay", type=pathlib.Path, metavar="NPZ",
                        help="replay set of the old words (default: MODEL.replay.npz)")
    parser.add_argument("--data", type=pathlib.Path, action="append", metavar="DIR",
                        help="build the replay set from these Speech Commands-layout folders")
    parser.add_argument("--data-splits", default="all", metavar="SPLITS",
                        help="which of --data's splits the replay is built from: all, or a "
                             "comma list of training, validation, testing (default all; the "
                             "default model's replay uses training,validation, the clips it "
                             "learnt from, so its testing speakers stay unheard)")


def _add_training_arguments(parser: argparse.ArgumentParser) -> None:
    """`personalize`'s arguments for how the head learns the takes."""
    parser.add_argument("--variants", type=int, default=None,
                        help="augmented placements per take (default 16; 8 with "
                             "--negatives, the settings each was measured with)")
    parser.add_argument("--steps", type=int, default=300, help="training steps (default 300)")
    parser.add_argument("--learning-rate", type=float, default=None,
                        help="peak learning rate, cosine decay (default 3e-3 for expand and "
                             "output, 1e-3 when old weights are fine-tuned: head, upper)")
    parser.add_argument("--train", choices=("auto", "expand", "head", "upper", "output"),
                        default="auto",
                        help="what learns: expand (the old head frozen, --expand-channels "
                             "new channels beside it; the old words' answers can only change "
                             "through them), head (fine-tune every layer), upper (conv2 and "
                             "output), output (last layer); auto: expand, with takes or "
                             "without (a trajectory-only change)")
    parser.add_argument("--expand-channels", type=int, default=32,
                        help="new channels per layer for --train expand (default 32)")
    parser.add_argument("--distill", type=float, default=None,
                        help="weight in [0, 1] of the base model's own outputs in the replay "
                             "targets of unchanged words (default 0: labels; 1 with "
                             "--negatives)")
    parser.add_argument("--negatives", type=pathlib.Path, action="append", metavar="DIR",
                        help="words that must leave the hand relaxed, DIR/<word>/*.wav (e.g. "
                             "../synth_broad, 4,000 TTS everyday words that "
                             "scripts/make_training_corpora.sh writes, or your own "
                             "recordings of such words): they join the replay for this run only, "
                             "as relaxed clips whose targets are the model's own answers, so "
                             "the new channels learn to add nothing on them. Measured with "
                             "the TTS words: no better than the default "
                             "(docs/cards/personalization.md#negatives); no hard negatives or "
                             "masked takes with it")
    parser.add_argument("--negatives-clips", type=int, default=1200, metavar="N",
                        help="at most N clips of --negatives, a seeded draw (default 1200)")
    parser.add_argument("--take-share", type=float, default=None,
                        help="share of each batch drawn from the takes (default 0.2; 0.3 "
                             "with --negatives)")
    parser.add_argument("--relaxed-weight", type=float, default=None,
                        help="loss weight of the replay's relaxed clips (unknown words, "
                             f"silence) against the rest (default {NEW_WORD_RELAXED_WEIGHT} "
                             "when a word is added, else 1: every clip alike)")
    parser.add_argument("--hard-negatives", type=float, default=None,
                        help="share in [0, 1) of the relaxed replay draws given to the "
                             "tenth of relaxed clips the head answers most strongly on "
                             f"(default {NEW_WORD_HARD_NEGATIVES} when a word is added, "
                             "else 0: uniform; 0 with --negatives)")
    _take_row_share(parser, "--take-masking", "feature-space masks (a time mask and some "
                    "embedding dimensions)", NEW_WORD_TAKE_MASKING)
    _take_row_share(parser, "--take-shift", "a replay clip's deviation from its own word's "
                    "mean, a stand-in for another voice", NEW_WORD_TAKE_SHIFT)
    parser.add_argument("--take-shift-scale", type=float, default=None,
                        help="scale in (0, 2] of those deviations (default "
                             f"{NEW_WORD_TAKE_SHIFT_SCALE} when a word is added, else 1)")
    parser.add_argument("--replay-placements", type=int, default=3,
                        help="placements per clip when building a replay set from --data "
                             "(default 3)")
    parser.add_argument("--replay-relaxed", type=int, default=None, metavar="N",
                        help="relaxed clips (unknown words, silence) when building a replay "
                             "set from --data: up to N, a seeded draw (default: every one, "
                             "as it was measured)")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `personalize`'s arguments (import-light: torch loads in ``run``)."""
    _add_input_arguments(parser)
    _add_training_arguments(parser)


def _read_takes(root: pathlib.Path) -> tuple[dict, dict, list]:
    """(word -> waves, word -> paths, unreadable problems) of ``root/<word>/*.wav``."""
    from traj_cnn.datasets.speech_commands import load_clip
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.personalization import TakeProblem

    if not root.is_dir():
        raise TrajCnnError(f"takes folder {root} does not exist; record takes with "
                           "`speech-hand record --words WORD --takes 10 --out DIR`")
    waves: dict[str, list] = {}
    paths: dict[str, list] = {}
    problems = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        if folder.name.startswith((".", "_")):
            continue
        for path in sorted(folder.glob("*.wav")):
            try:
                wave = load_clip(path)
            except TrajCnnError as error:
                problems.append(TakeProblem(path, folder.name, f"unreadable: {error}"))
                continue
            waves.setdefault(folder.name, []).append(wave)
            paths.setdefault(folder.name, []).append(path)
    return waves, paths, problems


def _noise_bank(data: list[pathlib.Path] | None) -> list:
    """Background noise for augmentation: the folders' own, else generated noise."""
    import numpy as np

    from traj_cnn.datasets.speech_commands import SpeechCommandsFolder

    bank = [n for d in data or [] for n in SpeechCommandsFolder(d).background_noise()]
    if bank:
        return bank
    rng = np.random.default_rng(20260)
    white = rng.standard_normal(160000)
    brown = np.cumsum(rng.standard_normal(160000))
    brown -= np.convolve(brown, np.ones(1601) / 1601, mode="same")
    return [white * 300.0, brown / max(np.std(brown), 1e-9) * 300.0]


def load_replay_clips(checkpoint: Any, args: argparse.Namespace, network: Any = None) -> Any:
    """The --data folders' clips of --data-splits under --replay-placements placements
    (maps, and word vectors with ``network``, from the shared embedding cache)."""
    from traj_cnn.datasets.speech_commands import SpeechCommandsFolder
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.embedding_training import EmbeddingCache, default_cache_dir, load_set

    cache = EmbeddingCache(checkpoint.front_end, default_cache_dir(), _noise_bank(args.data),
                           0, not args.no_progress)
    splits = [s.strip() for s in args.data_splits.split(",") if s.strip()] or ["all"]
    clips = [c for d in args.data for name in splits for c in SpeechCommandsFolder(d).split(name)]
    if not clips:
        raise TrajCnnError(f"no clips in the {args.data_splits} split(s) of "
                           f"{', '.join(str(d) for d in args.data)} to build a replay from")
    return load_set(cache, clips, max(0, args.replay_placements - 1), False, "replay",
                    network, getattr(checkpoint.model, "word_crop", "central"))


def _replay_from(checkpoint, args: argparse.Namespace, frames: int):
    """A compact replay set of the model's words from the --data folders."""
    import numpy as np

    from traj_cnn.training.embedding_training import crop
    from traj_cnn.training.personalization import select_replay

    loaded = load_replay_clips(checkpoint, args)
    return select_replay(crop(loaded.maps, frames).astype(np.float16), loaded.words,
                         checkpoint.vocabulary, seed=args.seed,
                         relaxed=len(loaded.words) if args.replay_relaxed is None
                         else args.replay_relaxed,
                         placements=args.replay_placements)


def _negatives_from(checkpoint, args: argparse.Namespace, frames: int, vocabulary):
    """Embedding maps of up to ``--negatives-clips`` clips of the --negatives folders'
    words outside ``vocabulary``, as a replay set of relaxed clips (cached like the
    replay's)."""
    import numpy as np

    from traj_cnn.datasets.speech_commands import SpeechCommandsFolder
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.embedding_training import (
        EmbeddingCache,
        crop,
        default_cache_dir,
        load_set,
    )
    from traj_cnn.training.personalization import select_replay

    pool = [c for d in args.negatives for c in SpeechCommandsFolder(d).split("all")
            if c.word not in vocabulary]
    if not pool:
        raise TrajCnnError(f"no clips of words outside the vocabulary in "
                           f"{', '.join(str(d) for d in args.negatives)} (DIR/<word>/*.wav)")
    pick = sorted(np.random.default_rng([args.seed, 23]).permutation(len(pool))
                  [:args.negatives_clips].tolist())
    cache = EmbeddingCache(checkpoint.front_end, default_cache_dir(), _noise_bank(args.data),
                           0, not args.no_progress)
    loaded = load_set(cache, [pool[i] for i in pick], max(0, args.replay_placements - 1),
                      False, "negatives")
    return select_replay(crop(loaded.maps, frames).astype(np.float16), loaded.words,
                         vocabulary, 0, len(loaded.words), seed=args.seed,
                         placements=args.replay_placements)


def _gate_negatives_from(checkpoint, args: argparse.Namespace, frames: int):
    """The word gate's negatives from the --data folders' --data-splits: each clip's
    gate features (its evaluation placement), word and speaker; and noise and silence
    (``word_gate_fit.noise_clips`` of the folders' background noise), which the words
    alone never show a gate."""
    import numpy as np
    from tqdm import tqdm

    from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.embedding_feature import place_clip
    from traj_cnn.runtime.utterance_detector import DetectorConfig
    from traj_cnn.runtime.word_gate import WordNetwork, gate_features
    from traj_cnn.training.word_gate_fit import NOISE_WORD, GateNegatives, noise_clips

    splits = [s.strip() for s in args.data_splits.split(",") if s.strip()] or ["all"]
    clips = [c for d in args.data for name in splits for c in SpeechCommandsFolder(d).split(name)]
    if not clips:
        raise TrajCnnError(f"no clips in the {args.data_splits} split(s) of "
                           f"{', '.join(str(d) for d in args.data)} for the gate's negatives")
    noises, sources = noise_clips(_noise_bank(args.data), args.seed)
    network = WordNetwork()
    detector = DetectorConfig()
    rows = []
    bar = tqdm(total=len(clips) + len(noises), desc="gate negatives", unit="clip",
               disable=args.no_progress, file=sys.stderr, leave=False)
    batches = [load_waveforms(clips[i:i + 64]) for i in range(0, len(clips), 64)]
    batches += [noises[i:i + 64] for i in range(0, len(noises), 64)]
    for waves in batches:
        spans = np.stack([place_clip(np.asarray(w, np.float64), frames, detector)[0]
                          for w in waves])
        rows.append(gate_features(checkpoint.front_end.embed_numpy(spans), list(spans), network))
        bar.update(len(waves))
    bar.close()
    return GateNegatives(np.concatenate(rows),
                         [c.word for c in clips] + [NOISE_WORD] * len(noises),
                         [c.speaker for c in clips] + sources)


def _why_no_gate(args: argparse.Namespace, change, takes_maps: dict, negatives) -> str | None:
    """Why this run cannot use a word gate (None: it can try). A gate stands for whole
    new words on the head as it was, so the run must only add words, from their takes."""
    if args.word_gate == "off":
        return "--word-gate off"
    if not change.added:
        return "no word is added"
    if change.changed or change.removed:
        return "the run also changes or removes words (the head learns those)"
    other = [w for w, m in takes_maps.items() if m.shape[1] and w not in change.added]
    if other:
        return f"takes of known words ({', '.join(other)}) teach the head your voice"
    if negatives is not None or args.train not in ("auto", "expand"):
        return "--negatives and --train other than auto are head-only settings"
    return None


def _fit_gates(checkpoint, args: argparse.Namespace, vocabulary, takes,
               gate_negatives_path):
    """Try the word gate for each added word: (gates, negatives, network sha256, take
    rows, note). ``gates`` is None when it cannot be tried (``note`` says why) or a list
    of fitted gates, each with its take recall."""
    import numpy as np
    from tqdm import tqdm

    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.word_gate import WordNetwork, file_sha256, gate_features
    from traj_cnn.training.word_gate_fit import (
        GateNegatives,
        fit_word_gate,
        speaker_groups,
        take_recall,
    )

    try:
        network = WordNetwork()
        negatives = GateNegatives.load(gate_negatives_path)
    except TrajCnnError as error:
        return None, None, None, {}, str(error)
    sha256 = file_sha256(network.path)
    if checkpoint.word_gates and checkpoint.word_network_sha256 != sha256:
        return None, None, None, {}, ("the model's gates were fitted on another word network "
                                      "file")
    gates, rows = [], {}
    for word, spans in takes.spans.items():
        maps = takes.maps[word]
        k = maps.shape[1]
        bar = tqdm(total=len(spans) + k, desc=f"word gate {word!r}", unit="step",
                   disable=args.no_progress, file=sys.stderr, leave=False)
        # the maps again in float32 from the spans (the takes' maps are float16)
        embedded = np.concatenate([checkpoint.front_end.embed_numpy(np.stack(spans[i:i + 64]))
                                   for i in range(0, len(spans), 64)])
        rows[word] = gate_features(embedded, spans, network)
        bar.update(len(spans))
        others = negatives.without([word])
        groups = speaker_groups(others.speakers, args.seed)
        gate, _ = fit_word_gate(rows[word], others.features, groups, word,
                                vocabulary.trajectory(word))
        gate.take_recall = take_recall(rows[word], k, others.features, groups,
                                       progress=bar.update)
        bar.close()
        gates.append(gate)
    return gates, negatives, sha256, rows, None


def _chain_gate_negatives(loaded, source: pathlib.Path, rows: dict, takes_maps: dict,
                          model_out: pathlib.Path):
    """Write OUT.gate.npz (the negatives plus the new takes' evaluation placements, so
    a later gate learns not to fire on this run's words) when the model had one; the
    path written, or None."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.word_gate_fit import GateNegatives, gate_path_for

    if loaded is None:
        if not source.is_file():
            return None
        try:
            loaded = GateNegatives.load(source)
        except TrajCnnError as error:
            print(f"note: {error}; no {gate_path_for(model_out).name} written", file=sys.stderr)
            return None
    missing = [w for w, m in takes_maps.items() if m.shape[1] and w not in rows]
    if missing:
        print(f"note: the takes of {', '.join(missing)} are not among the word gate's "
              "negatives of the new model (the word gate was not tried)", file=sys.stderr)
    extra = [GateNegatives(rows[w][:takes_maps[w].shape[1]], [w] * takes_maps[w].shape[1],
                           ["your takes"] * takes_maps[w].shape[1]) for w in rows]
    return GateNegatives.join([loaded, *extra]).save(gate_path_for(model_out))


def new_vocabulary(args: argparse.Namespace, checkpoint, model_path: pathlib.Path):
    """(vocabulary, change) the run asks for, printed; TrajCnnError when it changes nothing
    (both heads' runs read it the same way)."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.vocabulary import Vocabulary, load_vocabulary
    from traj_cnn.training.personalization import vocabulary_change

    if args.vocabulary is None or args.out is None:
        raise TrajCnnError("give --vocabulary YAML and --out CKPT (or --write-replay NPZ)")
    given = load_vocabulary(args.vocabulary)
    vocabulary = given if args.replace_vocabulary else Vocabulary(
        {**checkpoint.vocabulary.to_dict(), **given.to_dict()})
    change = vocabulary_change(checkpoint.vocabulary, vocabulary)
    if change.empty:
        raise TrajCnnError(f"{args.vocabulary} changes nothing in the model's vocabulary "
                           f"({', '.join(checkpoint.vocabulary.words)}); give new words or new "
                           "trajectories")
    print(f"model {model_path}; vocabulary changes:\n{change.describe(vocabulary)}")
    return vocabulary, change


def run(args: argparse.Namespace) -> int:
    """Personalise and write the checkpoint; 0 on success, 1 when takes are refused,
    2 for a user error."""
    from traj_cnn.errors import TrajCnnError

    try:
        return _run(args)
    except TrajCnnError as error:
        print(f"speech-hand personalize: {error}", file=sys.stderr)
        return 2


def _config_from(args: argparse.Namespace) -> tuple[Any, dict, int]:
    """(the fine-tuning config, the settings given, placements per take) from the options;
    TrajCnnError for a combination that cannot work, before anything is read."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.personalization import PersonalizeConfig

    # unset: what each setting was measured with (docs/cards/personalization.md#placements-per-take)
    variants = args.variants if args.variants is not None else (8 if args.negatives else 16)
    if variants < 0 or args.threads < 1 or args.replay_placements < 1 \
            or (args.replay_relaxed is not None and args.replay_relaxed < 0):
        raise TrajCnnError("--variants and --replay-relaxed must be >= 0, --threads and "
                           "--replay-placements >= 1")
    if args.data_splits != "all" and not args.data:
        raise TrajCnnError("--data-splits chooses splits of --data; pass --data DIR too")
    if args.negatives_clips < 1:
        raise TrajCnnError("--negatives-clips must be >= 1")
    for folder in args.negatives or []:
        if not folder.is_dir():
            raise TrajCnnError(f"--negatives folder {folder} does not exist")
    take_flags = [flag for flag, value in (
        ("--variants", args.variants), ("--take-share", args.take_share),
        ("--take-masking", args.take_masking), ("--take-shift", args.take_shift),
        ("--take-shift-scale", args.take_shift_scale)) if value is not None]
    if take_flags and args.takes is None:
        raise TrajCnnError(f"{', '.join(take_flags)} act on the takes and there are none; "
                           "give --takes DIR or leave them out")
    tuning = {name: getattr(args, name) for name in ("relaxed_weight", "hard_negatives",
                                                     "take_share", "take_masking",
                                                     "take_shift", "take_shift_scale")
              if getattr(args, name) is not None}
    if args.negatives:
        tuning.setdefault("take_share", 0.3)
    distill = args.distill if args.distill is not None else (1.0 if args.negatives else 0.0)
    config = PersonalizeConfig(steps=args.steps, train=args.train, seed=args.seed,
                               learning_rate=args.learning_rate, distill=distill,
                               expand_channels=args.expand_channels, **tuning)
    config.validate()  # before reading the model and embedding the takes
    return config, tuning, variants


def _write_sets(checkpoint: Any, args: argparse.Namespace, frames: int) -> int:
    """--write-replay / --write-gate-negatives: the files a model ships beside it."""
    from traj_cnn.errors import TrajCnnError

    if not args.data:
        raise TrajCnnError("--write-replay and --write-gate-negatives build from --data "
                           "DIR; give it")
    if args.write_replay is not None:
        replay = _replay_from(checkpoint, args, frames)
        replay.save(args.write_replay)
        print(f"wrote {args.write_replay}: {len(replay.words)} maps "
              f"({args.write_replay.stat().st_size / 1024:.0f} KiB on disk)")
    if args.write_gate_negatives is not None:
        gate_negatives = _gate_negatives_from(checkpoint, args, frames)
        gate_negatives.save(args.write_gate_negatives)
        print(f"wrote {args.write_gate_negatives}: {len(gate_negatives.words)} clips' gate "
              f"features ({args.write_gate_negatives.stat().st_size / 1024:.0f} KiB)")
    return 0


def embed_user_takes(args: argparse.Namespace, checkpoint: Any, vocabulary: Any, frames: int,
                     variants: int, keep_spans: bool) -> tuple[Any, list]:
    """--takes read, checked and embedded (None without --takes), and the refused takes."""
    from tqdm import tqdm

    from traj_cnn.training.personalization import embed_takes

    if args.takes is None:
        return None, []
    waves, paths, problems = _read_takes(args.takes)
    unused = [w for w in waves if w not in vocabulary]
    if unused:
        print(f"note: takes of {', '.join(unused)} are not in the vocabulary; they teach "
              "the relaxed hand")
    total = sum(len(w) for w in waves.values()) * (variants + 1)
    bar = tqdm(total=total, desc="embedding takes", unit="map", disable=args.no_progress,
               file=sys.stderr, leave=False)
    takes = embed_takes(checkpoint.front_end, waves, paths, frames, variants,
                        checkpoint.normaliser, _noise_bank(args.data), args.seed,
                        bar.update, keep_spans=keep_spans)
    bar.close()
    return takes, problems + takes.problems


def _user_takes(args: argparse.Namespace, checkpoint: Any, vocabulary: Any, frames: int,
                variants: int) -> tuple[Any, dict, list]:
    """(the embedded takes or None, word -> maps, refused takes) of --takes."""
    takes, problems = embed_user_takes(args, checkpoint, vocabulary, frames, variants,
                                       keep_spans=args.word_gate != "off")
    for problem in problems:
        print(f"refused take {problem.path}: {problem.reason}", file=sys.stderr)
    return takes, {} if takes is None else takes.maps, problems


def _change_lines(checkpoint: Any, model: Any, vocabulary: Any, change: Any, replay: Any,
                  negatives: Any, takes_maps: dict, gate_rows: dict,
                  word_gates: list | None) -> list[str]:
    """What changed, on the takes and on the replay (training data: a sanity check);
    ``word_gates`` when the gates, not a new head, carry the new words."""
    import numpy as np
    import torch

    from traj_cnn.runtime.vocabulary import Vocabulary
    from traj_cnn.runtime.word_gate import apply_word_gates
    from traj_cnn.training.embedding_training import predict_maps

    def accuracy(head: torch.nn.Module, maps: np.ndarray, words: list,
                 vocab: Vocabulary, rows: np.ndarray | None = None) -> float:
        if not words:
            return float("nan")
        out = predict_maps(head, checkpoint.normaliser, maps)
        if rows is not None and word_gates is not None:
            out = apply_word_gates(out, rows, word_gates)[0]
        target = np.stack([vocab.trajectory(w) for w in words])
        return float(np.mean(np.all(np.abs(out - target) <= 0.25, axis=1)))

    lines = []
    for word, maps in takes_maps.items():
        if maps.shape[1]:
            said = [word] * maps.shape[1]
            before = accuracy(checkpoint.model, maps[0], said, vocabulary)
            after = accuracy(model, maps[0], said, vocabulary,
                             gate_rows[word][:maps.shape[1]] if word in gate_rows else None)
            lines.append(f"  takes of {word!r}: {maps.shape[1]} used, right {before:.0%} "
                         f"before, {after:.0%} after")
    kept = [i for i, w in enumerate(replay.words) if w not in change.changed + change.added]
    kept_words = [replay.words[i] for i in kept]
    before = accuracy(checkpoint.model, replay.maps[kept], kept_words, vocabulary)
    after = accuracy(model, replay.maps[kept], kept_words, vocabulary)
    lines.append(f"  replay of unchanged words: right {before:.0%} before, {after:.0%} after")
    if negatives:
        def fired(head: torch.nn.Module) -> float:
            out = predict_maps(head, checkpoint.normaliser, negatives.maps)
            return float(np.mean(np.any(out > 0.5, axis=1)))
        lines.append(f"  negatives: fire (a finger > 0.5) on {fired(checkpoint.model):.1%} "
                     f"before, {fired(model):.1%} after")
    for word in change.changed:
        index = [i for i, w in enumerate(replay.words) if w == word]
        after = accuracy(model, replay.maps[index], [word] * len(index), vocabulary)
        lines.append(f"  replay of {word!r} (new trajectory): right {after:.0%} after")
    return lines


def _for_the_change(config: Any, tuning: dict, change: Any, args: argparse.Namespace) -> Any:
    """A new word gets the NEW_WORD_* defaults above; a trajectory-only change and
    --negatives keep what they were measured with."""
    from traj_cnn.errors import TrajCnnError

    if change.added and not args.negatives:
        config = dataclasses.replace(
            config, hard_negatives=tuning.get("hard_negatives", NEW_WORD_HARD_NEGATIVES),
            take_masking=tuning.get("take_masking", NEW_WORD_TAKE_MASKING),
            take_shift=tuning.get("take_shift", NEW_WORD_TAKE_SHIFT),
            take_shift_scale=tuning.get("take_shift_scale", NEW_WORD_TAKE_SHIFT_SCALE),
            relaxed_weight=tuning.get("relaxed_weight", NEW_WORD_RELAXED_WEIGHT))
        config.validate()
    if args.take_shift_scale is not None and config.take_shift == 0:
        raise TrajCnnError("--take-shift-scale scales the shifted take rows and there are "
                           "none (--take-shift is 0 here); give --take-shift too or leave "
                           "it out")
    return config


def _replay_and_negatives(checkpoint: Any, args: argparse.Namespace, frames: int,
                          vocabulary: Any, model_path: Any) -> tuple[Any, Any]:
    """The replay of the old words (--data, --replay or the model's own), and the
    --negatives maps (None without)."""
    from traj_cnn.training.personalization import ReplaySet, replay_path_for

    if args.data:
        replay = _replay_from(checkpoint, args, frames)
    else:
        replay = ReplaySet.load(args.replay or replay_path_for(model_path))
    print(f"replay: {len(replay.words)} embedding maps of the old words "
          f"({replay.size_bytes / 1024:.0f} KiB)")
    negatives = None
    if args.negatives:
        negatives = _negatives_from(checkpoint, args, frames, vocabulary)
        print(f"negatives: {len(negatives.words)} embedding maps of "
              f"{len(set(negatives.words))} words that must stay relaxed (this run only)")
    return replay, negatives


@dataclasses.dataclass
class _GateChoice:
    """The word gates fitted for the added words, and whether they carry them."""

    gates: Any
    negatives: Any
    rows: dict
    sha256: str | None
    used: bool
    why_not: str | None


def _gate_choice(checkpoint: Any, args: argparse.Namespace, vocabulary: Any, change: Any,
                 takes: Any, takes_maps: dict, negatives: Any,
                 gate_negatives_path: Any) -> _GateChoice:
    """A word gate fitted for each added word, used where its take recall reaches
    CHOICE_TAKE_RECALL, on the head as it was (docs/cards/personalization.md#gate-or-head)."""
    why_not = _why_no_gate(args, change, takes_maps, negatives)
    gates = gate_negatives = None
    rows: dict = {}
    sha256 = new_sha256 = checkpoint.word_network_sha256
    if why_not is None:
        gates, gate_negatives, new_sha256, rows, why_not = _fit_gates(
            checkpoint, args, vocabulary, takes, gate_negatives_path)
    if gates is None and args.word_gate != "off" and change.added:
        print(f"word gate not tried: {why_not}")
    for gate in gates or []:
        print(f"word gate {gate.word!r}: passes {gate.take_recall:.0%} of its takes left "
              f"out in turn (uses it at {CHOICE_TAKE_RECALL:.0%} or more)")
    used = bool(gates) and all(g.take_recall >= CHOICE_TAKE_RECALL for g in gates)
    return _GateChoice(gates, gate_negatives, rows, new_sha256 if used else sha256, used,
                       why_not)


def _save_and_report(args: argparse.Namespace, checkpoint: Any, model: Any, summary: dict,
                     vocabulary: Any, change: Any, replay: Any, negatives: Any,
                     takes_maps: dict, problems: list, choice: _GateChoice, word_gates: list,
                     gate_negatives_path: Any, model_path: Any, started: float) -> None:
    """Write the personalised checkpoint and its replay (and gate negatives); say what
    changed."""
    from traj_cnn.runtime.checkpoint import save_checkpoint
    from traj_cnn.training.personalization import ReplaySet, replay_path_for, takes_replay

    lines = _change_lines(checkpoint, model, vocabulary, change, replay, negatives, takes_maps,
                          choice.rows, word_gates if choice.used else None)
    metrics = dict(checkpoint.metrics)
    metrics["personalization"] = {**summary, "from_model": str(model_path),
                                  "refused_takes": [[str(p.path), p.reason] for p in problems],
                                  "negatives": [str(d) for d in args.negatives or []],
                                  "negative_maps": len(negatives.words) if negatives else 0,
                                  "seconds": time.monotonic() - started}
    path = save_checkpoint(args.out, model, checkpoint.feature_config, checkpoint.normaliser,
                           vocabulary, metrics, front_end=checkpoint.front_end,
                           word_gates=word_gates,
                           word_network_sha256=choice.sha256 if word_gates else None)
    extra = takes_replay({w: m for w, m in takes_maps.items() if m.shape[1]})
    replay_out = ReplaySet.join([replay] + ([extra] if extra else [])).save(
        replay_path_for(path))
    gate_out = _chain_gate_negatives(choice.negatives, gate_negatives_path, choice.rows,
                                     takes_maps, path)
    if gate_out is not None:
        replay_out = f"{replay_out} and {gate_out}"
    if choice.used:
        lines.append("  the head is as it was; where the word gate fires the hand takes "
                     f"the new word's trajectory ({', '.join(g.word for g in choice.gates)})")
    width = summary["channels"]
    if width["after"] != width["before"]:
        lines.append(f"  head widened from {width['before']} to {width['after']} channels; its "
                     f"old weights are unchanged")
    print("\n".join(lines))
    done = ("fitted the word gate" if choice.used
            else f"trained {summary['trained']} for {summary['steps']} steps")
    print(f"{done} in {time.monotonic() - started:.0f} s; wrote {path} and {replay_out}")
    print(json.dumps({"added": change.added, "changed": change.changed,
                      "removed": change.removed, "refused_takes": len(problems)}))


def _run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.checkpoint import default_model_path, load_checkpoint
    from traj_cnn.training.personalization import (
        ReplaySet,
        personalize_head,
    )
    from traj_cnn.training.word_gate_fit import gate_path_for

    started = time.monotonic()
    config, tuning, variants = _config_from(args)
    torch.set_num_threads(args.threads)
    model_path = args.model or default_model_path()
    checkpoint = load_checkpoint(model_path)
    if checkpoint.front_end is None:
        raise TrajCnnError(f"{model_path} is not a speech_embedding model; personalisation "
                           "needs the pretrained front end (train one with embedding_training)")
    from traj_cnn.runtime.heads import PosteriorHead

    if isinstance(checkpoint.model, PosteriorHead):
        from traj_cnn.cli.personalize_posterior import run_posterior

        return run_posterior(args, checkpoint, model_path, variants, started)
    frames = checkpoint.model.in_shape[1]
    if args.write_replay is not None or args.write_gate_negatives is not None:
        return _write_sets(checkpoint, args, frames)
    vocabulary, change = new_vocabulary(args, checkpoint, model_path)
    config = _for_the_change(config, tuning, change, args)
    replay, negatives = _replay_and_negatives(checkpoint, args, frames, vocabulary, model_path)

    takes, takes_maps, problems = _user_takes(args, checkpoint, vocabulary, frames, variants)
    short = [w for w in change.added
             if takes_maps.get(w) is None or takes_maps[w].shape[1] < MIN_GOOD_TAKES]
    if short:
        counts = {w: (0 if takes_maps.get(w) is None else takes_maps[w].shape[1]) for w in short}
        print(f"speech-hand personalize: new word(s) need at least {MIN_GOOD_TAKES} good takes "
              f"each, have {counts}; record more with `speech-hand record --words "
              f"{','.join(short)} --takes 10 --out {args.takes or 'DIR'}` and run again",
              file=sys.stderr)
        return 1

    gate_negatives_path = args.gate_negatives or gate_path_for(model_path)
    choice = _gate_choice(checkpoint, args, vocabulary, change, takes, takes_maps, negatives,
                          gate_negatives_path)
    gates, use_gates = choice.gates, choice.used
    if use_gates:
        model = copy.deepcopy(checkpoint.model).eval()
        summary = {"added": change.added, "changed": change.changed,
                   "removed": change.removed, "trained": "word gate (the head as it was)",
                   "steps": 0, "channels": {"before": checkpoint.model.channels,
                                            "after": checkpoint.model.channels},
                   "takes": {w: int(m.shape[1]) for w, m in takes_maps.items() if m.shape[1]},
                   "replay_clips": len(replay.words)}
    else:
        bar = tqdm(total=config.steps, desc="training head", unit="step",
                   disable=args.no_progress, file=sys.stderr, leave=False)
        model, summary = personalize_head(
            checkpoint, vocabulary, takes_maps,
            ReplaySet.join([replay, negatives]) if negatives else replay, config, bar.update)
        bar.close()
    word_gates = [dataclasses.replace(g, trajectory=vocabulary.trajectory(g.word))
                  for g in checkpoint.word_gates if g.word in vocabulary]
    word_gates += list(gates) if use_gates else []
    summary["word_gate"] = {
        "tried": gates is not None, "why_not": choice.why_not, "used": use_gates,
        "take_recall": {g.word: g.take_recall for g in gates or []},
        "choice_take_recall": CHOICE_TAKE_RECALL,
        "gates": [g.word for g in word_gates]}

    _save_and_report(args, checkpoint, model, summary, vocabulary, change, replay, negatives,
                     takes_maps, problems, choice, word_gates, gate_negatives_path,
                     model_path, started)
    return 0
