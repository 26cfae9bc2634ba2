"""Measure `speech-hand personalize`: a Speech Commands word the model never saw, added
from k takes of k different speakers, scored on speakers not used.

Per speaker-grouped fold of ../shared's real clips (``embedding_training.speaker_folds``):
a base temporal_conv head is trained on the other folds *without any clip of the new
word* (so the base never learnt it, not even as "relaxed"); its compact replay set is
drawn from those training clips; for each k, k takes of the new word from k different
training-fold speakers are checked, embedded (``variants`` augmented placements) and the
head fine-tuned (``personalization.personalize_head``). Scored on the held-out fold:
the new word's gesture accuracy (all five fingers within 0.25), and the old words'
command accuracy and false activations before and after. Time = checking + embedding the
takes + fine-tuning, on this machine. Embedding maps of ../shared come from the shared
cache (~/.cache/speech-hand/embeddings). ``--word-gate FEATURES`` adds stage 13's word
gate (``personalize_word_gate.py``; needs EfficientWord-Net): where it fires on a scored
clip, that clip's answer is the new word's trajectory instead of the head's.

    python experiments/personalize/personalize_new_word.py --word yes --folds 0 1 --ks 5 10 20

writes experiments/personalize/results/personalize_new_word.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time

import numpy as np
import torch
from ensemble import EnsembleConfig, personalize_ensemble
from personalize_layer_probe import take_spans
from personalize_word_gate import cached_features, fitted_gate, speaker_groups, take_recall
from personalize_wordnet_probe import WordNetwork, clip_features, find_network
from personalize_words_table import chosen as chosen_arm
from traj_cnn.datasets.augmentation import ChannelAugment
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import Checkpoint
from traj_cnn.runtime.embedding_feature import DEFAULT_AUGMENT, place_clip
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.speech_embedding import load_wheel_front_end
from traj_cnn.runtime.utterance_detector import DetectorConfig
from traj_cnn.runtime.vocabulary import Vocabulary, load_vocabulary
from traj_cnn.training.embedding_training import (
    EmbeddingCache,
    EmbeddingTrainConfig,
    build_head,
    crop,
    default_cache_dir,
    load_set,
    predict_maps,
    report_for,
    speaker_folds,
    train_head,
)
from traj_cnn.training.personalization import (
    ReplaySet,
    embed_takes,
    replay_rows,
    select_replay,
    voices_of,
)
from traj_cnn.training.word_gate_fit import noise_clips

ROOT = pathlib.Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "personalize" / "results"
GATE_SPLITS = 5  # speaker groups for the word gate's cross-fitted threshold
CHOICE_RECALLS = (0.9, 1.0)  # stage 14: the gate where its take recall reaches this
# PersonalizeConfig fields a flag may set (None: the config's default). The levers that
# lost (--anchor-weight, --silence-weight, --additive, --synthetic-share, --mask-replay,
# --take-mixup, --take-shift-nearest, --take-extrapolate, --shift-replay, --loss bce) left
# the product's config in issue 37: run them from commit 84f16a5 (see ../README.md).
TUNED = ("relaxed_weight", "hard_negatives", "ensemble", "bag_takes", "take_masking",
         "take_shift", "take_shift_scale")


def _counts(report: dict, vocabulary: Vocabulary) -> dict[str, int]:
    """Clip counts behind a report's command accuracy and false-activation rate, so folds
    pool by clips rather than by averaging rates."""
    command_words = {w for w in vocabulary.words if np.any(vocabulary.trajectory(w) > 0)}
    commands = sum(v["clips"] for w, v in report["per_word_accuracy"].items()
                   if w in command_words)
    right = sum(round(v["clips"] * v["accuracy"]) for w, v in
                report["per_word_accuracy"].items() if w in command_words)
    relaxed = report["n_clips"] - sum(v["clips"] for v in report["per_word_accuracy"].values())
    false = round((report["false_activation_rate"] or 0.0) * relaxed)
    return {"commands": commands, "commands_right": right, "relaxed": relaxed,
            "false_activations": false}


def _gate_on_base(gate, features: np.ndarray, old_out: np.ndarray, new_out: np.ndarray,
                  old_index: np.ndarray, new_index: np.ndarray, test_old, vocabulary,
                  target: np.ndarray, base_old: dict) -> dict:
    """Stage 14's other arm: the base head, not widened, with the word gate's trajectory
    wherever the gate fires; exact counts on the scored fold (``*_out`` are overwritten)."""
    old_out[gate.scores(features[old_index]) > gate.threshold] = target
    new_out[gate.scores(features[new_index]) > gate.threshold] = target
    old = report_for(old_out, test_old, vocabulary)
    counts = _counts(old, vocabulary)
    new_ok = np.all(np.abs(new_out - target) <= 0.25, axis=1)
    return {"new_word_right": int(new_ok.sum()), "commands_right": counts["commands_right"],
            "false_activations": counts["false_activations"],
            "command_accuracy_change": old["command_accuracy"] - base_old["command_accuracy"],
            "false_activation_change": old["false_activation_rate"]
            - base_old["false_activation_rate"]}


def _pooled_choice(chosen: list[dict], new_clips: int, commands: int, relaxed: int,
                   base_right: float, base_false: float) -> dict:
    """Stage 14's pooled figures when each personalisation used the arm in ``chosen``
    (an entry's own counts or its ``word_gate_on_base`` counts)."""
    return {"personalisations_gated": sum("take_recall" in e for e in chosen),
            "new_word_accuracy": sum(e["new_word_right"] for e in chosen) / new_clips,
            "command_change_points": 100.0 * (sum(e["commands_right"] for e in chosen)
                                              - base_right) / commands,
            "false_activation_change_points": 100.0 * (
                sum(e["false_activations"] for e in chosen) - base_false) / relaxed}


def _share(hits: np.ndarray) -> float | None:
    """The share of true values; None (JSON null, not NaN) when there are none, e.g. the
    inner relaxed clips when ``--replay-relaxed`` puts every one in the replay."""
    return float(np.mean(hits)) if hits.size else None


def _mean_known(values: list[float | None]) -> float | None:
    """Mean of the values that exist; None when none does."""
    known = [v for v in values if v is not None]
    return float(np.mean(known)) if known else None


def _voice_clips(clips, per_speaker: int, seed: int) -> dict[str, np.ndarray]:
    """Up to ``per_speaker`` clips of every speaker of ``clips`` (a seeded draw), loaded:
    the voices the takes may be said in (``--take-voices``)."""
    by_speaker: dict[str, list] = {}
    for i in np.random.default_rng([seed, 31]).permutation(len(clips)):
        chosen = by_speaker.setdefault(clips[i].speaker, [])
        if len(chosen) < per_speaker:
            chosen.append(clips[i])
    return {speaker: load_waveforms(chosen).astype(np.float64)
            for speaker, chosen in sorted(by_speaker.items())}


def load_or_train_base(train_set, vocabulary: Vocabulary, config: EmbeddingTrainConfig,
                       seed: int, cache: pathlib.Path | None
                       ) -> tuple[torch.nn.Module, FeatureNormaliser]:
    """A fold's base head and normaliser: from ``cache`` when it is there, else trained
    (``train_head``) and kept there, so later runs share the same bases."""
    if cache is not None and cache.is_file():
        stored = torch.load(cache, weights_only=True)
        classes = stored["head"]["aux.weight"].shape[0] if "aux.weight" in stored["head"] \
            else len(vocabulary) + 1
        head = build_head(config, classes)
        head.load_state_dict(stored["head"])
        head.eval()
        return head, FeatureNormaliser.from_dict(stored["normaliser"])
    head, normaliser, _ = train_head(train_set, vocabulary, config, seed,
                                     lambda m: print(m, file=sys.stderr))
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"head": head.state_dict(), "normaliser": normaliser.to_dict()}, cache)
    return head, normaliser


def _aux_tag(args: argparse.Namespace) -> str:
    """The base cache's name part for an auxiliary classifier ("" without one, so the
    earlier caches keep their names)."""
    if not args.base_aux_weight:
        return ""
    return f"-aux{args.base_aux_weight:g}{args.base_aux_classes}"


def _new_false_activations(before: np.ndarray, after: np.ndarray, clips, vocabulary: Vocabulary
                           ) -> list[dict]:
    """Relaxed clips (unknown words, silence) that fire (a finger > 0.5) after the
    personalisation but did not before: word, speaker and both answers."""
    found = []
    for i, clip in enumerate(clips.clips):
        if clips.words[i] in vocabulary:
            continue
        if after[i].max() > 0.5 and before[i].max() <= 0.5:
            found.append({"word": clips.words[i], "speaker": clip.speaker,
                          "before": [round(float(v), 2) for v in before[i]],
                          "after": [round(float(v), 2) for v in after[i]]})
    return found


def _reference(train_set, test_old, test_new, vocabulary: Vocabulary, word: str,
               config: EmbeddingTrainConfig, fold: int) -> dict:
    """A head trained from scratch with the new word in its vocabulary, on every training
    clip of it: what the word reaches when the model has all those speakers, not k takes."""
    frames = config.embedding_frames
    started = time.monotonic()
    head, normaliser, _ = train_head(train_set, vocabulary, config, fold,
                                     lambda m: print(m, file=sys.stderr))
    old = report_for(predict_maps(head, normaliser, crop(test_old.maps[0], frames)),
                     test_old, vocabulary)
    new = predict_maps(head, normaliser, crop(test_new.maps[0], frames))
    right = np.all(np.abs(new - vocabulary.trajectory(word)) <= 0.25, axis=1)
    counts = _counts(old, vocabulary)
    return {"new_word_clips_trained": int(sum(w == word for w in train_set.words)),
            "new_word_speakers_trained": len({c.speaker for c in train_set.clips
                                              if c.word == word}),
            "new_word_accuracy": float(np.mean(right)), "new_word_right": int(right.sum()),
            "command_accuracy": old["command_accuracy"],
            "commands_right": counts["commands_right"],
            "false_activation_rate": old["false_activation_rate"],
            "false_activations": counts["false_activations"],
            "seconds": time.monotonic() - started}


def add_protocol_arguments(parser: argparse.ArgumentParser, word: str, trajectory: str,
                           folds: list[int], out: str) -> None:
    """The arguments both personalisation benches share: the data, the word and its new
    trajectory, the speaker folds, the base heads, the nested protocol and the result."""
    parser.add_argument("--data", type=pathlib.Path,
                        default=ROOT.parent / "shared" / "data" / "speech_commands_real")
    parser.add_argument("--word", default=word)
    parser.add_argument("--trajectory", default=trajectory, help="the word's new 5 positions")
    parser.add_argument("--cv-folds", type=int, default=5)
    parser.add_argument("--folds", type=int, nargs="+", default=folds)
    parser.add_argument("--base-epochs", type=int, default=20)
    parser.add_argument("--base-aux-weight", type=float, default=0.0,
                        help="train the bases with an auxiliary word classifier of this "
                             "weight (EmbeddingTrainConfig.aux_weight); 0: none, as shipped")
    parser.add_argument("--base-aux-classes", choices=("vocabulary", "words"),
                        default="vocabulary",
                        help="its classes: the vocabulary's words + other, or every word")
    parser.add_argument("--base-cache", type=pathlib.Path,
                        help="keep the base heads here and reuse them on the next run")
    parser.add_argument("--nested", action="store_true",
                        help="leave each --folds fold out and score the next fold instead "
                             "(choosing a method without the outer fold's speakers)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / out)


def vocabulary_with(base: Vocabulary, word: str, trajectory: str) -> Vocabulary:
    """``base`` plus the new ``word`` at ``trajectory`` ("thumb,index,middle,ring,pinky");
    TrajCnnError for a word already in it or a trajectory that is not five positions in
    [0, 1], so a bench refuses it before reading any data."""
    if word in base:
        raise TrajCnnError(f"{word!r} is already in the vocabulary")
    try:
        values = [float(v) for v in trajectory.split(",")]
    except ValueError:
        raise TrajCnnError(f"--trajectory {trajectory!r}: give five comma-separated "
                           "positions in [0, 1], e.g. 0,1,1,1,1") from None
    return Vocabulary({**base.to_dict(), word: values})


def write_result(path: pathlib.Path, record: dict) -> None:
    """Write a run's record as strict JSON (a figure that cannot be measured is null, never
    NaN) and print its summary."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2, allow_nan=False) + "\n")
    print(json.dumps(record["summary"], indent=2))


def load_real_clips(data: pathlib.Path):
    """(front end, background noise, every clip of ``data`` under the evaluation
    placement and 2 augmented ones), or None when ``data`` is missing (said on stderr)."""
    if not data.is_dir():
        print(f"no data at {data}; pass --data DIR", file=sys.stderr)
        return None
    folder = SpeechCommandsFolder(data)
    bank = folder.background_noise()
    front_end = load_wheel_front_end()
    cache = EmbeddingCache(front_end, default_cache_dir(), bank, 0, progress=False)
    return front_end, bank, cache, load_set(cache, list(folder.split("all")), 2, False,
                                            "real")


def main() -> int:
    """Run the measurement; 0 on success."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_protocol_arguments(parser, "yes", "0,1,1,1,1", [0], "personalize_new_word.json")
    parser.add_argument("--ks", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--variants", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--replay-per-word", type=int, default=64)
    parser.add_argument("--replay-relaxed", type=int, default=400)
    parser.add_argument("--replay-placements", type=int, default=3)
    parser.add_argument("--replay-synth", type=pathlib.Path,
                        help="a TTS corpus (speech-hand synth) whose words outside the "
                             "vocabulary and the new word join the replay as relaxed clips")
    parser.add_argument("--replay-synth-clips", type=int, default=0,
                        help="how many of its clips (each under --replay-placements)")
    parser.add_argument("--train", default="auto")
    parser.add_argument("--learning-rate", type=float, default=None,
                        help="default: the shipped one for --train (PersonalizeConfig)")
    parser.add_argument("--distill", type=float, default=0.0)
    parser.add_argument("--take-share", type=float, default=0.2)
    parser.add_argument("--other-share", type=float, default=0.45)
    parser.add_argument("--expand-channels", type=int, default=32)
    parser.add_argument("--relaxed-weight", type=float, default=None,
                        help="default: PersonalizeConfig's")
    parser.add_argument("--hard-negatives", type=float, default=None,
                        help="default: PersonalizeConfig's")
    parser.add_argument("--take-speed", type=float, nargs=2, metavar=("MIN", "MAX"),
                        help="speed range of the takes' augmented placements (default: the "
                             "training placements' 0.9-1.1), e.g. 0.8 1.25 to stand in for "
                             "other voices")
    parser.add_argument("--take-vtlp", type=float, nargs=2, metavar=("LOW", "HIGH"),
                        help="warp each augmented placement's spectrum by a vocal tract "
                             "length factor in this range (e.g. 0.9 1.1); default: none")
    parser.add_argument("--take-eq", type=float, default=0.0, metavar="DB",
                        help="give each augmented placement a random microphone response "
                             "(smooth gains within +-DB dB); default 0: none")
    parser.add_argument("--take-reverb", type=float, default=0.0, metavar="P",
                        help="chance of a synthetic room (reverberation) per augmented "
                             "placement; default 0: none")
    parser.add_argument("--take-voices", type=float, default=0.0, metavar="SHARE",
                        help="share of the augmented placements said in a training-fold "
                             "speaker's voice (nearest-neighbour conversion of log-mel "
                             "frames); default 0: none")
    parser.add_argument("--take-voice-clips", type=int, default=6, metavar="N",
                        help="with --take-voices: clips per speaker that make its voice")
    parser.add_argument("--take-voice-neighbours", type=int, default=4, metavar="K",
                        help="with --take-voices: frames averaged per converted frame")
    parser.add_argument("--synth-takes", type=pathlib.Path,
                        help="a TTS corpus (speech-hand synth) with clips of the new word, "
                             "added as synthetic takes")
    parser.add_argument("--synth-takes-count", type=int, default=100)
    # feature-space changes of the take rows; unset: PersonalizeConfig's default
    for flag, kind, what in (
            ("--take-masking", float, "share of take rows given feature-space masks"),
            ("--take-shift", float, "share of take rows given a replay row's deviation from "
                                    "its word's mean"),
            ("--take-shift-scale", float, "with --take-shift: scale of the deviations")):
        parser.add_argument(flag, type=kind, default=None,
                            help=f"{what} (default: PersonalizeConfig's)")
    parser.add_argument("--bag-takes", type=float, default=None,
                        help="with --ensemble: share of the takes each member sees")
    parser.add_argument("--ensemble", type=int, default=None,
                        help="widenings trained apart and merged (ensemble.py; default 1)")
    parser.add_argument("--reference", action="store_true",
                        help="also train, per fold, a head whose vocabulary has the new word "
                             "on every training-fold clip of it (all those speakers, not k "
                             "takes): the ceiling k takes are measured against")
    parser.add_argument("--draws", type=int, default=1,
                        help="independent draws of the k takes (other speakers) per fold")
    parser.add_argument("--word-gate", choices=("both", "word network"),
                        help="also a word gate on these features (personalize_word_gate.py): "
                             "where it fires the hand takes the new word's trajectory, "
                             "elsewhere the personalised head answers")
    parser.add_argument("--word-gate-pass-rate", type=float, default=0.0025,
                        help="share of the gate's cross-fitted negative scores it lets through")
    parser.add_argument("--word-gate-choice", action="store_true",
                        help="stage 14: instead of the union, also score the gate on the "
                             "base (not widened) head and the gate's leave-one-take-out "
                             "recall, for a per-personalisation choice between the two")
    parser.add_argument("--word-gate-noise", action="store_true",
                        help="stage 15: the gate's negatives also hold noise and silence "
                             "(word_gate_fit.noise_clips of the augmentation's noise bank), "
                             "as `speech-hand personalize` fits it")
    parser.add_argument("--word-gate-cache", type=pathlib.Path,
                        help="an .npz of every clip's gate features (personalize_word_gate.py "
                             "--cache writes the same)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    network_dir = None
    if args.word_gate_noise and args.word_gate is None:
        print("--word-gate-noise needs --word-gate", file=sys.stderr)
        return 2
    if args.word_gate_choice and args.word_gate is None:
        print("--word-gate-choice needs --word-gate", file=sys.stderr)
        return 2
    if args.word_gate is not None:
        if not 0 < args.word_gate_pass_rate < 1:
            print("--word-gate-pass-rate must lie in (0, 1)", file=sys.stderr)
            return 2
        network_dir = find_network()
        if network_dir is None:
            return 2
    if args.take_vtlp is not None and not 0.5 <= args.take_vtlp[0] <= args.take_vtlp[1] <= 2:
        print("--take-vtlp LOW HIGH needs 0.5 <= LOW <= HIGH <= 2", file=sys.stderr)
        return 2
    try:
        take_channel = ChannelAugment(eq_db=args.take_eq, reverb_prob=args.take_reverb)
    except TrajCnnError as error:
        print(f"--take-eq/--take-reverb: {error}", file=sys.stderr)
        return 2
    if not 0 <= args.take_voices <= 1 or args.take_voice_clips < 1 \
            or args.take_voice_neighbours < 1:
        print("--take-voices must be in [0, 1], --take-voice-clips and "
              "--take-voice-neighbours >= 1", file=sys.stderr)
        return 2
    if args.take_speed is not None and not 0 < args.take_speed[0] <= args.take_speed[1]:
        print("--take-speed MIN MAX needs 0 < MIN <= MAX", file=sys.stderr)
        return 2
    if args.take_shift_scale is not None and not (args.take_shift or 0) > 0:
        print("--take-shift-scale needs --take-shift > 0", file=sys.stderr)
        return 2
    tuning = {name: getattr(args, name) for name in TUNED if getattr(args, name) is not None}
    recipe = EnsembleConfig(steps=args.steps, train=args.train,
                               learning_rate=args.learning_rate,
                               distill=args.distill,
                               take_share=args.take_share, other_share=args.other_share,
                               expand_channels=args.expand_channels, **tuning)
    base_vocabulary = load_vocabulary()
    try:
        recipe.validate()  # a bad setting stops the run before any data is read
        vocabulary = vocabulary_with(base_vocabulary, args.word, args.trajectory)
    except TrajCnnError as error:
        print(error, file=sys.stderr)
        return 2
    loaded = load_real_clips(args.data)
    if loaded is None:
        return 2
    front_end, bank, cache, real = loaded
    folds = speaker_folds(real.clips, args.cv_folds, 0)
    synth_set = None
    if args.replay_synth is not None and args.replay_synth_clips > 0:
        pool = [c for c in SpeechCommandsFolder(args.replay_synth).split("all")
                if c.word not in base_vocabulary and c.word != args.word]
        pick = sorted(np.random.default_rng([0, 23]).permutation(len(pool))
                      [:args.replay_synth_clips].tolist())
        synth_set = load_set(cache, [pool[i] for i in pick],
                             max(0, args.replay_placements - 1), True, "replay synth")
    take_augment = DEFAULT_AUGMENT if args.take_speed is None else dataclasses.replace(
        DEFAULT_AUGMENT, speed_range=tuple(args.take_speed))
    synthetic_takes = None
    if args.synth_takes is not None:
        pool = [c for c in SpeechCommandsFolder(args.synth_takes).split("all")
                if c.word == args.word]
        pick = sorted(np.random.default_rng([0, 29]).permutation(len(pool))
                      [:args.synth_takes_count].tolist())
        tts = [pool[i] for i in pick]
        synthetic_takes = embed_takes(front_end, {args.word: list(load_waveforms(tts).astype(
            np.float64))}, {args.word: [c.path for c in tts]},
            EmbeddingTrainConfig(data_dirs=[args.data], out_dir=pathlib.Path("unused"))
            .embedding_frames, 2, None, bank, seed=0,
            check_outliers=False)
    words = np.array(real.words)
    config = EmbeddingTrainConfig(data_dirs=[args.data], out_dir=pathlib.Path("unused"),
                                  epochs=args.base_epochs, progress=False,
                                  aux_weight=args.base_aux_weight,
                                  aux_classes=args.base_aux_classes)
    gate_features = clip_speakers = None
    if network_dir is not None:
        gate_detector = DetectorConfig()
        network = WordNetwork(network_dir, args.threads)

        def every_clip() -> dict[str, np.ndarray]:
            return clip_features(front_end, network, [
                place_clip(w, config.embedding_frames, gate_detector)[0]
                for w in load_waveforms(real.clips).astype(np.float64)])

        gate_features = cached_features(args.word_gate_cache, real.clips, every_clip)
        clip_speakers = np.array([c.speaker for c in real.clips])
        noise_rows, noise_sources = np.zeros((0, gate_features[args.word_gate].shape[1])), []
        if args.word_gate_noise:  # as `speech-hand personalize` fits it (stage 15)
            noises, noise_sources = noise_clips(bank, 0)
            noise_rows = clip_features(front_end, network, [
                place_clip(np.asarray(w, np.float64), config.embedding_frames,
                           gate_detector)[0] for w in noises])[args.word_gate]
    results = []
    for fold in args.folds:
        # --nested: fold ``fold`` is left out altogether (it is the one a final run
        # scores); the base learns on 3 folds and is scored on the next fold, so a method
        # can be chosen on unseen speakers without ever touching the outer fold's
        scored = (fold + 1) % args.cv_folds if args.nested else fold
        usable = folds != fold if args.nested else np.ones(len(folds), dtype=bool)
        learn = usable & (folds != scored)
        train_index = np.flatnonzero(learn & (words != args.word))
        test_old_index = np.flatnonzero((folds == scored) & (words != args.word))
        test_new_index = np.flatnonzero((folds == scored) & (words == args.word))
        test_old = real.subset(test_old_index)
        test_new = real.subset(test_new_index)
        train_set = real.subset(train_index)
        started = time.monotonic()
        tag = f"nested{scored}-" if args.nested else ""
        cached = (args.base_cache / f"base-{args.word}-{args.cv_folds}-{tag}{fold}-"
                  f"{args.base_epochs}{_aux_tag(args)}.pt") if args.base_cache else None
        head, normaliser = load_or_train_base(train_set, base_vocabulary, config, fold, cached)
        base_seconds = time.monotonic() - started
        frames = config.embedding_frames
        old_base_out = predict_maps(head, normaliser, crop(test_old.maps[0], frames))
        base_old = report_for(old_base_out, test_old, vocabulary)
        base_new = predict_maps(head, normaliser, crop(test_new.maps[0], frames))
        target = vocabulary.trajectory(args.word)
        checkpoint = Checkpoint(head, FeatureConfig(name="speech_embedding",
                                                    embedding_frames=frames),
                                normaliser, base_vocabulary, {}, None, front_end)
        replay = select_replay(crop(train_set.maps, frames).astype(np.float16),
                               train_set.words, base_vocabulary, args.replay_per_word,
                               args.replay_relaxed, seed=fold,
                               placements=args.replay_placements)
        if synth_set is not None:
            replay = ReplaySet.join([replay, select_replay(
                crop(synth_set.maps, frames).astype(np.float16), synth_set.words,
                base_vocabulary, 0, len(synth_set.words), seed=fold,
                placements=args.replay_placements)])
        voices = []
        if args.take_voices:
            voices = voices_of(front_end, _voice_clips(train_set.clips, args.take_voice_clips,
                                                       fold), frames)
        # inner validation, inside the training folds only (for choosing a method without
        # the scored fold's speakers): relaxed clips the replay does not hold, and clips of
        # the new word from training speakers whose take was not used
        held = set(replay_rows(train_set.maps.shape[0], train_set.words, base_vocabulary,
                               args.replay_per_word, args.replay_relaxed, fold,
                               args.replay_placements)[0].tolist())
        inner_relaxed = [i for i, w in enumerate(train_set.words)
                         if w not in vocabulary and i not in held]
        inner_maps = crop(train_set.maps[0, inner_relaxed], frames)
        inner_base_fa = _share(np.any(predict_maps(head, normaliser, inner_maps) > 0.5,
                                      axis=1))
        # candidate takes: one clip per training-fold speaker of the new word; draw d
        # deals the speakers in its own random order
        candidates = np.flatnonzero(learn & (words == args.word))
        if gate_features is not None:
            gate_negatives = np.flatnonzero(learn & (words != args.word))
            gate_negative_rows = np.concatenate([
                gate_features[args.word_gate][gate_negatives], noise_rows])
            gate_groups = speaker_groups(np.r_[clip_speakers[gate_negatives], noise_sources],
                                         fold, GATE_SPLITS)
        base_cmd = _counts(base_old, vocabulary)
        row = {"fold": fold, "scored_fold": scored, "base_training_seconds": base_seconds,
               "test_speakers": len({c.speaker for c in test_old.clips}),
               "test_new_word_clips": len(test_new.clips), "test_old_clips": len(test_old.clips),
               "test_command_clips": base_cmd["commands"],
               "test_relaxed_clips": base_cmd["relaxed"],
               "replay_clips": len(replay.words), "replay_kib": replay.size_bytes / 1024,
               "base": {"command_accuracy": base_old["command_accuracy"],
                        "false_activation_rate": base_old["false_activation_rate"],
                        "new_word_accuracy": float(np.mean(np.all(
                            np.abs(base_new - target) <= 0.25, axis=1)))},
               "k": {}}
        if args.reference:
            row["reference"] = _reference(real.subset(np.flatnonzero(learn)), test_old,
                                          test_new, vocabulary, args.word, config, fold)
            print(f"fold {fold} reference: {json.dumps(row['reference'])}", file=sys.stderr,
                  flush=True)
        for k in args.ks:
            entries = []
            for draw in range(args.draws):
                rng = np.random.default_rng([fold, 5] if draw == 0 else [fold, 5, draw])
                by_speaker: dict[str, int] = {}
                for i in rng.permutation(candidates):
                    by_speaker.setdefault(real.clips[i].speaker, int(i))
                speakers = list(by_speaker.values())
                if k > len(speakers):
                    print(f"fold {fold}: only {len(speakers)} speakers of {args.word!r}; "
                          f"skipping k={k}", file=sys.stderr)
                    break
                chosen = [real.clips[i] for i in speakers[:k]]
                started = time.monotonic()
                waves = load_waveforms(chosen).astype(np.float64)
                takes = embed_takes(front_end, {args.word: list(waves)},
                                    {args.word: [c.path for c in chosen]}, frames,
                                    args.variants, normaliser, bank, seed=0,
                                    augment=take_augment,
                                    vtlp=tuple(args.take_vtlp) if args.take_vtlp else None,
                                    channel=take_channel, voices=voices,
                                    voice_share=args.take_voices,
                                    voice_neighbours=args.take_voice_neighbours)
                model, summary = personalize_ensemble(
                    checkpoint, vocabulary, takes.maps, replay,
                    dataclasses.replace(recipe, seed=fold + 100 * draw),
                    synthetic=synthetic_takes.maps if synthetic_takes else None)
                seconds = time.monotonic() - started
                old_out = predict_maps(model, normaliser, crop(test_old.maps[0], frames))
                new = predict_maps(model, normaliser, crop(test_new.maps[0], frames))
                used = {c.speaker for c in chosen}
                inner_new = [int(i) for i in candidates if real.clips[i].speaker not in used]
                inner_new_out = predict_maps(model, normaliser, crop(real.maps[0, inner_new],
                                                                     frames))
                inner_out = predict_maps(model, normaliser, inner_maps)
                gate_fired = gate_alone = None
                if gate_features is not None:  # the gate's answer wins where it fires
                    gate_chosen, take_audio = take_spans(
                        real.clips, candidates, fold, draw,
                        argparse.Namespace(k=k, variants=args.variants, word=args.word),
                        frames, gate_detector, bank)
                    if [c.path for c in gate_chosen] != [c.path for c in chosen]:
                        raise RuntimeError("the gate's takes are not the head's")
                    take_rows = clip_features(front_end, network, take_audio)[args.word_gate]
                    gate, _ = fitted_gate(
                        take_rows, gate_negative_rows, gate_groups,
                        0.01, args.word_gate_pass_rate, GATE_SPLITS)
                    gate_fired = {}
                    if args.word_gate_choice:  # the head stays as trained; the gate on the base
                        gate_alone = _gate_on_base(
                            gate, gate_features[args.word_gate], old_base_out.copy(),
                            base_new.copy(), test_old_index, test_new_index, test_old,
                            vocabulary, target, base_old)
                        gate_alone["take_recall"] = take_recall(
                            take_rows, k, gate_negative_rows,
                            gate_groups, 0.01, args.word_gate_pass_rate, GATE_SPLITS)
                    for name, outputs, index in () if args.word_gate_choice else (
                            ("old", old_out, test_old_index), ("new", new, test_new_index),
                            ("inner_new", inner_new_out, np.array(inner_new, dtype=int)),
                            ("inner_relaxed", inner_out,
                             train_index[np.array(inner_relaxed, dtype=int)])):
                        if index.size:  # no inner relaxed clips when the replay has all
                            fires = gate.scores(gate_features[args.word_gate][index]) \
                                > gate.threshold
                            outputs[fires] = target
                            gate_fired[name] = int(fires.sum())
                old = report_for(old_out, test_old, vocabulary)
                new_ok = np.all(np.abs(new - target) <= 0.25, axis=1)
                inner_fa = _share(np.any(inner_out > 0.5, axis=1))
                counts = _counts(old, vocabulary)
                entry = {
                    "draw": draw,
                    "takes_used": sum(m.shape[1] for m in takes.maps.values()),
                    "takes_refused": [(p.path.name, p.reason) for p in takes.problems],
                    "new_word_accuracy": float(np.mean(new_ok)),
                    "new_word_right": int(new_ok.sum()),
                    "command_accuracy": old["command_accuracy"],
                    "false_activation_rate": old["false_activation_rate"],
                    "commands_right": counts["commands_right"],
                    "false_activations": counts["false_activations"],
                    "command_accuracy_change": old["command_accuracy"]
                    - base_old["command_accuracy"],
                    "false_activation_change": old["false_activation_rate"]
                    - base_old["false_activation_rate"],
                    "fired_words": old["relaxed"]["fired_words"],
                    "new_false_activations": _new_false_activations(
                        old_base_out, old_out, test_old, vocabulary),
                    "inner_new_word_accuracy": _share(np.all(
                        np.abs(inner_new_out - target) <= 0.25, axis=1)),
                    "inner_new_word_clips": len(inner_new),
                    "inner_false_activation_change": (
                        None if inner_fa is None or inner_base_fa is None
                        else inner_fa - inner_base_fa),
                    "inner_relaxed_clips": len(inner_relaxed),
                    "per_word_accuracy": {w: v["accuracy"] for w, v in
                                          old["per_word_accuracy"].items()},
                    "word_gate_fired": gate_fired,
                    "word_gate_on_base": gate_alone,
                    "seconds_total": seconds, "seconds_embedding_takes": takes.seconds,
                    "seconds_fine_tune": summary["fine_tune_seconds"],
                }
                entries.append(entry)
                print(f"fold {fold} k={k} draw {draw}: {json.dumps(entry)}", file=sys.stderr,
                      flush=True)
            if entries:
                row["k"][str(k)] = entries
        results.append(row)
    summary_k = {}
    for k in args.ks:
        rows = [(r, e) for r in results for e in r["k"].get(str(k), [])]
        if not rows:
            continue
        n_draws = len(rows)
        commands = sum(r["test_command_clips"] for r, _ in rows)
        relaxed = sum(r["test_relaxed_clips"] for r, _ in rows)
        new_clips = sum(r["test_new_word_clips"] for r, _ in rows)
        base_right = sum(r["base"]["command_accuracy"] * r["test_command_clips"]
                         for r, _ in rows)
        base_false = sum(r["base"]["false_activation_rate"] * r["test_relaxed_clips"]
                         for r, _ in rows)
        after_right = sum(e["commands_right"] for _, e in rows)
        after_false = sum(e["false_activations"] for _, e in rows)
        summary_k[str(k)] = {
            "folds": sorted({r["fold"] for r, _ in rows}), "personalisations": n_draws,
            "pooled_new_word_accuracy": sum(e["new_word_right"] for _, e in rows) / new_clips,
            "pooled_base_command_accuracy": base_right / commands,
            "pooled_command_accuracy": after_right / commands,
            "pooled_command_accuracy_change": (after_right - base_right) / commands,
            "pooled_base_false_activation_rate": base_false / relaxed,
            "pooled_false_activation_rate": after_false / relaxed,
            "pooled_false_activation_change": (after_false - base_false) / relaxed,
            "command_clips_per_draw": commands / n_draws,
            "relaxed_clips_per_draw": relaxed / n_draws,
            "worst_fold_command_accuracy_change": min(
                float(np.mean([e["command_accuracy_change"] for e in r2["k"][str(k)]]))
                for r2 in results if str(k) in r2["k"]),
            "inner_new_word_accuracy": _mean_known(
                [e["inner_new_word_accuracy"] for _, e in rows]),
            "inner_false_activation_change": _mean_known(
                [e["inner_false_activation_change"] for _, e in rows]),
            "mean_seconds_total": float(np.mean([e["seconds_total"] for _, e in rows])),
            "max_seconds_total": float(np.max([e["seconds_total"] for _, e in rows])),
        }
        if args.word_gate_choice:
            arms = {"always (the gate on the base)": 0.0,
                    **{f"take_recall >= {r:g}": r for r in CHOICE_RECALLS},
                    "never (the head alone)": math.inf}
            summary_k[str(k)]["word_gate_choice"] = {
                name: _pooled_choice([chosen_arm(e, r) for _, e in rows],
                                     new_clips, commands, relaxed, base_right, base_false)
                for name, r in arms.items()}
            summary_k[str(k)]["take_recalls"] = [
                e["word_gate_on_base"]["take_recall"] for _, e in rows]
    references = [r["reference"] for r in results if "reference" in r]
    if references:
        summary_k["reference"] = {
            "folds": [r["fold"] for r in results if "reference" in r],
            "pooled_new_word_accuracy": sum(x["new_word_right"] for x in references)
            / sum(r["test_new_word_clips"] for r in results if "reference" in r),
            "pooled_command_accuracy": sum(x["commands_right"] for x in references)
            / sum(r["test_command_clips"] for r in results if "reference" in r),
            "pooled_false_activation_rate": sum(x["false_activations"] for x in references)
            / sum(r["test_relaxed_clips"] for r in results if "reference" in r),
        }
    out = {"command": " ".join(["python", "experiments/personalize/personalize_new_word.py",
                                *sys.argv[1:]]),
           "word": args.word, "trajectory": args.trajectory, "variants": args.variants,
           "steps": args.steps, "learning_rate": args.learning_rate,
           "train": args.train,
           "distill": args.distill, "expand_channels": args.expand_channels,
           **{name: getattr(recipe, name) for name in TUNED},
           "take_share": args.take_share,
           "other_share": args.other_share,
           "draws": args.draws, "nested": args.nested,
           "replay_placements": args.replay_placements,
           "replay_per_word": args.replay_per_word, "replay_relaxed": args.replay_relaxed,
           "replay_synth": str(args.replay_synth) if args.replay_synth else None,
           "replay_synth_clips": args.replay_synth_clips,
           "take_speed": args.take_speed, "take_vtlp": args.take_vtlp,
           "take_eq": args.take_eq, "take_reverb": args.take_reverb,
           "take_voices": args.take_voices, "take_voice_clips": args.take_voice_clips,
           "take_voice_neighbours": args.take_voice_neighbours,
           "base_aux_weight": args.base_aux_weight, "base_aux_classes": args.base_aux_classes,
           "threads": args.threads, "word_gate": args.word_gate,
           "word_gate_noise": args.word_gate_noise,
           "word_gate_pass_rate": args.word_gate_pass_rate if args.word_gate else None,
           "folds": results,
           "summary": summary_k}
    write_result(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
