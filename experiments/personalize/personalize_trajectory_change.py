"""Measure `speech-hand personalize` for the paper's other personalisation: the same words,
a different hand (a new trajectory for a word the model knows, no takes), cross-validated.

Per speaker-grouped fold of ../shared's real clips (``embedding_training.speaker_folds``,
as in ``personalize_new_word.py``): a base head with the default vocabulary is
trained on the other folds, its compact replay drawn from those clips, and the word's
trajectory changed (``personalization.personalize_head``: no takes, the output layer
retrained on the relabelled replay). Scored on the held-out fold: the changed word at
its new trajectory (the base at its old one), the other command words' accuracy and
false activations on relaxed clips, before and after; pooled by clips over the folds.

    python experiments/personalize/personalize_trajectory_change.py --word on --trajectory 1,1,0,0,0

writes experiments/personalize/results/personalize_trajectory_change.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch
from personalize_new_word import (
    _aux_tag,
    _counts,
    add_protocol_arguments,
    load_or_train_base,
    load_real_clips,
)
from traj_cnn.runtime.checkpoint import Checkpoint
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.vocabulary import Vocabulary, load_vocabulary
from traj_cnn.training.embedding_training import (
    EmbeddingTrainConfig,
    crop,
    predict_maps,
    report_for,
    speaker_folds,
)
from traj_cnn.training.personalization import (
    PersonalizeConfig,
    personalize_head,
    select_replay,
)

ROOT = pathlib.Path(__file__).resolve().parents[2]
GESTURE = 0.25  # all five fingers within this of the target: the gesture is right


def main() -> int:
    """Run the measurement; 0 on success, 2 on bad arguments."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_protocol_arguments(parser, "on", "1,1,0,0,0", [0, 1, 2, 3, 4],
                           "personalize_trajectory_change.json")
    parser.add_argument("--train", default="auto", help="PersonalizeConfig.train")
    parser.add_argument("--distill", type=float, default=0.0)
    parser.add_argument("--replay-relaxed", type=int, default=400,
                        help="relaxed clips in each fold's replay (the CLI's shipped replay "
                             "holds every one: pass 1600)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    base_vocabulary = load_vocabulary()
    if args.word not in base_vocabulary:
        print(f"{args.word!r} is not in the vocabulary; "
              "experiments/personalize/personalize_new_word.py adds a word", file=sys.stderr)
        return 2
    new_trajectory = [float(v) for v in args.trajectory.split(",")]
    vocabulary = Vocabulary({**base_vocabulary.to_dict(), args.word: new_trajectory})
    loaded = load_real_clips(args.data)
    if loaded is None:
        return 2
    front_end, _, _, real = loaded
    words = np.array(real.words)
    folds = speaker_folds(real.clips, args.cv_folds, 0)
    config = EmbeddingTrainConfig(data_dirs=[args.data], out_dir=pathlib.Path("unused"),
                                  epochs=args.base_epochs, progress=False,
                                  aux_weight=args.base_aux_weight,
                                  aux_classes=args.base_aux_classes)
    frames = config.embedding_frames
    old_target = base_vocabulary.trajectory(args.word)
    new_target = vocabulary.trajectory(args.word)
    others = Vocabulary({w: base_vocabulary.trajectory(w).tolist()
                         for w in base_vocabulary.words if w != args.word})
    rows = []
    for outer in args.folds:
        # --nested: fold ``outer`` is left out altogether; the base learns on the other
        # 3 folds and is scored on the next one
        fold = (outer + 1) % args.cv_folds if args.nested else outer
        usable = folds != outer if args.nested else np.ones(len(folds), dtype=bool)
        train_set = real.subset(np.flatnonzero(usable & (folds != fold)))
        test = real.subset(np.flatnonzero(folds == fold))
        tag = f"nested{fold}-" if args.nested else ""
        cached = (args.base_cache / f"base-default-{args.cv_folds}-{tag}{outer}-"
                  f"{args.base_epochs}{_aux_tag(args)}.pt" if args.base_cache else None)
        head, normaliser = load_or_train_base(train_set, base_vocabulary, config, fold, cached)
        checkpoint = Checkpoint(head, FeatureConfig(name="speech_embedding",
                                                    embedding_frames=frames),
                                normaliser, base_vocabulary, {}, None, front_end)
        replay = select_replay(crop(train_set.maps, frames).astype(np.float16),
                               train_set.words, base_vocabulary, relaxed=args.replay_relaxed,
                               seed=fold, placements=3)
        started = time.monotonic()
        model, summary = personalize_head(checkpoint, vocabulary, {}, replay,
                                          PersonalizeConfig(seed=fold, train=args.train,
                                                            distill=args.distill))
        seconds = time.monotonic() - started
        maps = crop(test.maps[0], frames)
        before = predict_maps(head, normaliser, maps)
        after = predict_maps(model, normaliser, maps)
        changed = words[folds == fold] == args.word
        # the other words, scored as a vocabulary without the changed one
        rest = test.subset(np.flatnonzero(~changed))
        before_rest = _counts(report_for(before[~changed], rest, others), others)
        after_rest = _counts(report_for(after[~changed], rest, others), others)
        rows.append({
            "fold": outer, "scored_fold": fold,
            "test_speakers": len({c.speaker for c in test.clips}),
            "word_clips": int(changed.sum()),
            "word_right_before_at_old": int(np.sum(np.all(
                np.abs(before[changed] - old_target) <= GESTURE, axis=1))),
            "word_right_after_at_new": int(np.sum(np.all(
                np.abs(after[changed] - new_target) <= GESTURE, axis=1))),
            "word_right_after_at_old": int(np.sum(np.all(
                np.abs(after[changed] - old_target) <= GESTURE, axis=1))),
            "other_command_clips": before_rest["commands"],
            "other_commands_right_before": before_rest["commands_right"],
            "other_commands_right_after": after_rest["commands_right"],
            "relaxed_clips": before_rest["relaxed"],
            "false_activations_before": before_rest["false_activations"],
            "false_activations_after": after_rest["false_activations"],
            "seconds": seconds, "trained": summary["trained"],
            "replay_clips": summary["replay_clips"],
        })
        print(f"fold {fold}: {json.dumps(rows[-1])}", file=sys.stderr, flush=True)

    def pooled(key: str, total: str) -> float:
        return sum(r[key] for r in rows) / max(1, sum(r[total] for r in rows))

    summary = {
        "word_right_before_at_old": pooled("word_right_before_at_old", "word_clips"),
        "word_right_after_at_new": pooled("word_right_after_at_new", "word_clips"),
        "other_command_accuracy_before": pooled("other_commands_right_before",
                                                "other_command_clips"),
        "other_command_accuracy_after": pooled("other_commands_right_after",
                                               "other_command_clips"),
        "false_activation_rate_before": pooled("false_activations_before", "relaxed_clips"),
        "false_activation_rate_after": pooled("false_activations_after", "relaxed_clips"),
        "word_clips": sum(r["word_clips"] for r in rows),
        "other_command_clips": sum(r["other_command_clips"] for r in rows),
        "relaxed_clips": sum(r["relaxed_clips"] for r in rows),
        "mean_seconds": float(np.mean([r["seconds"] for r in rows])),
        "max_seconds": float(np.max([r["seconds"] for r in rows])),
    }
    out = {"command": " ".join(["python",
                                "experiments/personalize/personalize_trajectory_change.py",
                                *sys.argv[1:]]),
           "word": args.word, "old_trajectory": old_target.tolist(),
           "new_trajectory": new_trajectory, "train": args.train, "distill": args.distill,
           "replay_relaxed": args.replay_relaxed,
           "nested": args.nested, "threads": args.threads, "folds": rows,
           "summary": summary}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
