"""Measure a new word learnt from one user's own takes, heard from that same user.

That is the case `speech-hand personalize` is for (one user), which the k-speaker bench
(``personalize_new_word.py``: k takes of k voices, scored on other voices) can only
stand in for.

Some Speech Commands speakers said a word four times or more (in ../shared: 19 speakers
of "stop", 23 of "yes"). Per speaker-grouped fold (``speaker_folds``, seed 0, as in the
other bench), a base head is trained on the other folds without any clip of the word (the
same bases: share ``--base-cache`` with that bench), with the replay the shipped model
has (every relaxed clip of the training folds). For each speaker of the scored fold with
more than ``--takes`` clips of the word, the first ``--takes`` of them by file name are
that user's takes and the rest are what the hand later hears from them. Each setting
personalises the base from those takes alone; scored: the user's held-out clips of the
word (right: all five fingers within 0.25 of its trajectory), the old words' command
accuracy and false activations on every clip of the scored fold, before and after, and
apart, the user's own unknown words and silence that fire (what their own hand would
do). Pooled by clips over the users.

Settings: ``shipped``, what the command does for a new word (its ``NEW_WORD_*``
defaults: hard negatives, masked takes, shifted takes, relaxed clips weighted 2);
``no-shift``, the same without the shifted takes and the relaxed weight (the stage-6b
method), so what the shift (chosen to stand in for the voices ten takes of ten speakers
lack) costs or gives one voice shows; and ``own-negatives``, shipped with one clip of
every other one of the user's own unknown words (alphabetically: what a user could
record besides the takes) added to the replay as relaxed clips. The user's own false
activations are also counted apart on what no setting trained on: the recorded words
said again (their later clips) and the words never recorded. Nothing is chosen on these
figures.

    python experiments/personalize/personalize_one_user.py --word stop --base-cache /tmp/bases

writes experiments/personalize/results/personalize_one_user_stop.json.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np
import torch
from personalize_new_word import (
    _counts,
    add_protocol_arguments,
    load_or_train_base,
    load_real_clips,
    vocabulary_with,
    write_result,
)
from traj_cnn.cli.personalize_command import (
    MIN_GOOD_TAKES,
    NEW_WORD_HARD_NEGATIVES,
    NEW_WORD_RELAXED_WEIGHT,
    NEW_WORD_TAKE_MASKING,
    NEW_WORD_TAKE_SHIFT,
    NEW_WORD_TAKE_SHIFT_SCALE,
)
from traj_cnn.datasets.speech_commands import load_waveforms
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import Checkpoint
from traj_cnn.runtime.embedding_feature import DEFAULT_AUGMENT
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.embedding_training import (
    EmbeddingTrainConfig,
    crop,
    predict_maps,
    report_for,
    speaker_folds,
)
from traj_cnn.training.personalization import (
    PersonalizeConfig,
    ReplaySet,
    embed_takes,
    personalize_head,
    select_replay,
)

GESTURE = 0.25  # all five fingers within this of the target: the gesture is right
SHIPPED = PersonalizeConfig(hard_negatives=NEW_WORD_HARD_NEGATIVES,
                            take_masking=NEW_WORD_TAKE_MASKING, take_shift=NEW_WORD_TAKE_SHIFT,
                            take_shift_scale=NEW_WORD_TAKE_SHIFT_SCALE,
                            relaxed_weight=NEW_WORD_RELAXED_WEIGHT)
SETTINGS = {"shipped": SHIPPED,
            "no-shift": dataclasses.replace(SHIPPED, take_shift=0.0, take_shift_scale=1.0,
                                            relaxed_weight=1.0),
            "own-negatives": SHIPPED}  # shipped, plus one clip of every other one of the
# user's own unknown words (alphabetically) in the replay as relaxed clips
VARIANTS = 16  # the command's placements per take for a new word
REPLAY_PER_WORD = 64
REPLAY_RELAXED = 1600  # more than any fold has: every relaxed clip, as the shipped replay


def users_of(clips, indices: np.ndarray, takes: int) -> dict[str, list[int]]:
    """Speaker -> their clip indices among ``indices``, by file name, for speakers with
    more than ``takes`` of them (some left to hear after the takes)."""
    by_speaker: dict[str, list[int]] = collections.defaultdict(list)
    for i in sorted(indices.tolist(), key=lambda i: clips[i].path.name):
        by_speaker[clips[i].speaker].append(int(i))
    return {s: v for s, v in sorted(by_speaker.items()) if len(v) > takes}


def split_own_clips(clips, words: list[str], rows: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The user's unknown-word clips (``rows``) in three: (recorded as negatives: the
    first clip by file name of every other word, alphabetically; the same words said
    again: their later clips; words never recorded: the other half, every clip).

    Why: a user records an everyday word once; the hand then hears it again, and hears
    words nobody recorded. Neither of those was trained on."""
    by_word: dict[str, list[int]] = collections.defaultdict(list)
    for i in sorted(rows.tolist(), key=lambda i: clips[i].path.name):
        by_word[words[i]].append(int(i))
    ordered = sorted(by_word)
    recorded = [by_word[w][0] for w in ordered[0::2]]
    again = [i for w in ordered[0::2] for i in by_word[w][1:]]
    never = [i for w in ordered[1::2] for i in by_word[w]]
    return (np.array(sorted(recorded), int), np.array(sorted(again), int),
            np.array(sorted(never), int))


def pooled(entries: list[dict]) -> dict:
    """Clip-pooled figures of one setting's personalisations."""
    users = [e for e in entries if "user_right" in e]
    if not users:
        return {"users": 0}
    commands = sum(e["command_clips"] for e in users)
    relaxed = sum(e["relaxed_clips"] for e in users)
    return {
        "users": len(users),
        "user_clips": sum(e["user_clips"] for e in users),
        "user_accuracy": sum(e["user_right"] for e in users)
        / sum(e["user_clips"] for e in users),
        "user_accuracy_mean_of_users": float(np.mean([e["user_right"] / e["user_clips"]
                                                      for e in users])),
        "users_all_right": sum(e["user_right"] == e["user_clips"] for e in users),
        "command_accuracy_change": (sum(e["commands_right"] - e["base_commands_right"]
                                        for e in users) / commands),
        "false_activation_change": (sum(e["false_activations"] - e["base_false_activations"]
                                        for e in users) / relaxed),
        "user_relaxed_clips": sum(e["user_relaxed_clips"] for e in users),
        "user_false_activations_before": sum(e["base_user_false_activations"] for e in users),
        "user_false_activations_after": sum(e["user_false_activations"] for e in users),
        "user_again_relaxed_clips": sum(e["user_again_relaxed_clips"] for e in users),
        "user_again_false_activations_before": sum(
            e["base_user_again_false_activations"] for e in users),
        "user_again_false_activations_after": sum(
            e["user_again_false_activations"] for e in users),
        "user_heldout_relaxed_clips": sum(e["user_heldout_relaxed_clips"] for e in users),
        "user_heldout_false_activations_before": sum(
            e["base_user_heldout_false_activations"] for e in users),
        "user_heldout_false_activations_after": sum(
            e["user_heldout_false_activations"] for e in users),
        "mean_seconds": float(np.mean([e["seconds"] for e in users])),
    }


def main() -> int:
    """Run the measurement; 0 on success, 2 on bad arguments or missing data."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_protocol_arguments(parser, "stop", "0,1,1,1,1", [0, 1, 2, 3, 4],
                           "personalize_one_user_WORD.json")
    parser.add_argument("--takes", type=int, default=3,
                        help="the user's takes (>= 3, as the command needs); the rest of "
                             "their clips of the word are scored")
    parser.add_argument("--settings", nargs="+", choices=tuple(SETTINGS),
                        default=list(SETTINGS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.takes < MIN_GOOD_TAKES:
        print(f"--takes must be >= {MIN_GOOD_TAKES} (the command refuses fewer good takes)",
              file=sys.stderr)
        return 2
    if args.nested:
        print("--nested is not offered: nothing is chosen on this bench", file=sys.stderr)
        return 2
    if args.out.name == "personalize_one_user_WORD.json":
        args.out = args.out.with_name(f"personalize_one_user_{args.word}.json")
    base_vocabulary = load_vocabulary()
    try:
        vocabulary = vocabulary_with(base_vocabulary, args.word, args.trajectory)
    except TrajCnnError as error:
        print(error, file=sys.stderr)
        return 2
    loaded = load_real_clips(args.data)
    if loaded is None:
        return 2
    front_end, bank, _, real = loaded
    target = vocabulary.trajectory(args.word)
    words = np.array(real.words)
    if not users_of(real.clips, np.flatnonzero(words == args.word), args.takes):
        print(f"no speaker in {args.data} has more than {args.takes} clips of "
              f"{args.word!r}: nobody to use as a user", file=sys.stderr)
        return 2
    folds = speaker_folds(real.clips, args.cv_folds, 0)
    config = EmbeddingTrainConfig(data_dirs=[args.data], out_dir=pathlib.Path("unused"),
                                  epochs=args.base_epochs, progress=False)
    frames = config.embedding_frames
    rows = []
    for fold in args.folds:
        learn = folds != fold
        train_set = real.subset(np.flatnonzero(learn & (words != args.word)))
        test_old = real.subset(np.flatnonzero((folds == fold) & (words != args.word)))
        cached = (args.base_cache / f"base-{args.word}-{args.cv_folds}-{fold}-"
                  f"{args.base_epochs}.pt") if args.base_cache else None
        head, normaliser = load_or_train_base(train_set, base_vocabulary, config, fold, cached)
        base_out = predict_maps(head, normaliser, crop(test_old.maps[0], frames))
        base_old = report_for(base_out, test_old, base_vocabulary)
        base_counts = _counts(base_old, base_vocabulary)
        checkpoint = Checkpoint(head, FeatureConfig(name="speech_embedding",
                                                    embedding_frames=frames),
                                normaliser, base_vocabulary, {}, None, front_end)
        replay = select_replay(crop(train_set.maps, frames).astype(np.float16),
                               train_set.words, base_vocabulary, REPLAY_PER_WORD,
                               REPLAY_RELAXED, seed=fold, placements=3)
        users = users_of(real.clips, np.flatnonzero((folds == fold) & (words == args.word)),
                         args.takes)
        for speaker, clip_index in users.items():
            chosen = [real.clips[i] for i in clip_index[:args.takes]]
            heard = np.array(clip_index[args.takes:])
            # the user's own unknown words and silence: what their hand hears most
            own_relaxed = np.array([c.speaker == speaker and w not in vocabulary
                                    for c, w in zip(test_old.clips, test_old.words,
                                                    strict=True)])
            own_negative, own_again, own_heldout = split_own_clips(
                test_old.clips, test_old.words, np.flatnonzero(own_relaxed))
            started = time.monotonic()
            takes = embed_takes(front_end, {args.word: list(load_waveforms(chosen)
                                                            .astype(np.float64))},
                                {args.word: [c.path for c in chosen]}, frames, VARIANTS,
                                normaliser, bank, seed=0, augment=DEFAULT_AUGMENT)
            embed_seconds = time.monotonic() - started
            row = {"fold": fold, "speaker": speaker, "takes": [c.path.name for c in chosen],
                   "takes_refused": [(p.path.name, p.reason) for p in takes.problems],
                   "settings": {}}
            good = takes.maps[args.word].shape[1] if args.word in takes.maps else 0
            if good < MIN_GOOD_TAKES:
                row["skipped"] = (f"{good} good takes of {args.takes}: the command refuses "
                                  f"fewer than {MIN_GOOD_TAKES}")
                rows.append(row)
                print(f"fold {fold} {speaker}: {row['skipped']}", file=sys.stderr, flush=True)
                continue
            for name in args.settings:
                started = time.monotonic()
                used = replay
                if name == "own-negatives" and own_negative.size:
                    used = ReplaySet.join([replay, select_replay(
                        crop(test_old.maps[:, own_negative], frames).astype(np.float16),
                        [test_old.words[i] for i in own_negative], vocabulary, 0,
                        int(own_negative.size), seed=fold, placements=3)])
                model, _ = personalize_head(checkpoint, vocabulary, takes.maps, used,
                                            dataclasses.replace(SETTINGS[name], seed=fold))
                seconds = embed_seconds + time.monotonic() - started
                new = predict_maps(model, normaliser, crop(real.maps[0, heard], frames))
                right = np.all(np.abs(new - target) <= GESTURE, axis=1)
                old_out = predict_maps(model, normaliser, crop(test_old.maps[0], frames))
                old = report_for(old_out, test_old, vocabulary)
                counts = _counts(old, vocabulary)
                row["settings"][name] = {
                    "user_clips": int(heard.size), "user_right": int(right.sum()),
                    "commands_right": counts["commands_right"],
                    "base_commands_right": base_counts["commands_right"],
                    "command_clips": counts["commands"],
                    "false_activations": counts["false_activations"],
                    "base_false_activations": base_counts["false_activations"],
                    "relaxed_clips": counts["relaxed"],
                    "user_relaxed_clips": int(own_relaxed.sum()),
                    "user_false_activations": int(np.sum(old_out[own_relaxed].max(axis=1)
                                                         > 0.5)),
                    "base_user_false_activations": int(np.sum(
                        base_out[own_relaxed].max(axis=1) > 0.5)),
                    "user_negatives": int(own_negative.size),
                    "user_again_relaxed_clips": int(own_again.size),
                    "user_again_false_activations": int(np.sum(
                        old_out[own_again].max(axis=1) > 0.5)) if own_again.size else 0,
                    "base_user_again_false_activations": int(np.sum(
                        base_out[own_again].max(axis=1) > 0.5)) if own_again.size else 0,
                    "user_heldout_relaxed_clips": int(own_heldout.size),
                    "user_heldout_false_activations": int(np.sum(
                        old_out[own_heldout].max(axis=1) > 0.5)),
                    "base_user_heldout_false_activations": int(np.sum(
                        base_out[own_heldout].max(axis=1) > 0.5)),
                    "seconds": seconds}
            rows.append(row)
            print(f"fold {fold} {speaker}: {json.dumps(row['settings'])}", file=sys.stderr,
                  flush=True)
    summary = {name: pooled([r["settings"][name] for r in rows if name in r["settings"]])
               for name in args.settings}
    out = {"command": " ".join(["python", "experiments/personalize/personalize_one_user.py",
                                *sys.argv[1:]]),
           "word": args.word, "trajectory": args.trajectory, "takes": args.takes,
           "variants": VARIANTS, "replay_relaxed": REPLAY_RELAXED,
           "settings": {n: dataclasses.asdict(SETTINGS[n]) for n in args.settings},
           "users": rows, "summary": summary}
    write_result(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
