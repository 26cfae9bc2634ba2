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
cache (~/.cache/speech-hand/embeddings).

    python bench/personalize_new_word.py --word yes --folds 0 1 --ks 5 10 20

writes bench/results/personalize_new_word.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.runtime.checkpoint import Checkpoint
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.speech_embedding import load_wheel_front_end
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
    PersonalizeConfig,
    embed_takes,
    personalize_head,
    select_replay,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main() -> int:
    """Run the measurement; 0 on success."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=pathlib.Path,
                        default=ROOT.parent / "shared" / "data" / "speech_commands_real")
    parser.add_argument("--word", default="yes")
    parser.add_argument("--trajectory", default="0,1,1,1,1", help="the new word's 5 positions")
    parser.add_argument("--cv-folds", type=int, default=5)
    parser.add_argument("--folds", type=int, nargs="+", default=[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--variants", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--base-epochs", type=int, default=20)
    parser.add_argument("--replay-per-word", type=int, default=64)
    parser.add_argument("--replay-relaxed", type=int, default=400)
    parser.add_argument("--train", default="auto")
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--anchor-weight", type=float, default=0.0)
    parser.add_argument("--base-cache", type=pathlib.Path,
                        help="keep the base heads here and reuse them on the next run")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=pathlib.Path,
                        default=ROOT / "bench" / "results" / "personalize_new_word.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not args.data.is_dir():
        print(f"no data at {args.data}; pass --data DIR", file=sys.stderr)
        return 2
    folder = SpeechCommandsFolder(args.data)
    bank = folder.background_noise()
    front_end = load_wheel_front_end()
    cache = EmbeddingCache(front_end, default_cache_dir(), bank, 0, progress=False)
    clips = list(folder.split("all"))
    real = load_set(cache, clips, 2, False, "real")
    base_vocabulary = load_vocabulary()
    if args.word in base_vocabulary:
        print(f"{args.word!r} is already in the vocabulary", file=sys.stderr)
        return 2
    new_words = {**base_vocabulary.to_dict(),
                 args.word: [float(v) for v in args.trajectory.split(",")]}
    vocabulary = Vocabulary(new_words)
    folds = speaker_folds(real.clips, args.cv_folds, 0)
    words = np.array(real.words)
    config = EmbeddingTrainConfig(data_dirs=[args.data], out_dir=pathlib.Path("unused"),
                                  epochs=args.base_epochs, progress=False)
    results = []
    for fold in args.folds:
        train_index = np.flatnonzero((folds != fold) & (words != args.word))
        test_old = real.subset(np.flatnonzero((folds == fold) & (words != args.word)))
        test_new = real.subset(np.flatnonzero((folds == fold) & (words == args.word)))
        train_set = real.subset(train_index)
        started = time.monotonic()
        cached = (args.base_cache / f"base-{args.word}-{args.cv_folds}-{fold}-"
                  f"{args.base_epochs}.pt") if args.base_cache else None
        if cached is not None and cached.is_file():
            stored = torch.load(cached, weights_only=True)
            head = build_head(config, len(base_vocabulary) + 1)
            head.load_state_dict(stored["head"])
            head.eval()
            normaliser = FeatureNormaliser.from_dict(stored["normaliser"])
        else:
            head, normaliser, _ = train_head(train_set, base_vocabulary, config, fold,
                                             lambda m: print(m, file=sys.stderr))
            if cached is not None:
                cached.parent.mkdir(parents=True, exist_ok=True)
                torch.save({"head": head.state_dict(), "normaliser": normaliser.to_dict()},
                           cached)
        base_seconds = time.monotonic() - started
        frames = config.embedding_frames
        base_old = report_for(predict_maps(head, normaliser, crop(test_old.maps[0], frames)),
                              test_old, vocabulary)
        base_new = predict_maps(head, normaliser, crop(test_new.maps[0], frames))
        target = vocabulary.trajectory(args.word)
        checkpoint = Checkpoint(head, FeatureConfig(name="speech_embedding",
                                                    embedding_frames=frames),
                                normaliser, base_vocabulary, {}, None, front_end)
        replay = select_replay(crop(train_set.maps, frames).astype(np.float16),
                               train_set.words, base_vocabulary, args.replay_per_word,
                               args.replay_relaxed, seed=fold)
        # candidate takes: one clip per training-fold speaker of the new word
        candidates = np.flatnonzero((folds != fold) & (words == args.word))
        rng = np.random.default_rng([fold, 5])
        by_speaker: dict[str, int] = {}
        for i in rng.permutation(candidates):
            by_speaker.setdefault(real.clips[i].speaker, int(i))
        speakers = list(by_speaker.values())
        row = {"fold": fold, "base_training_seconds": base_seconds,
               "test_speakers": len({c.speaker for c in test_old.clips}),
               "test_new_word_clips": len(test_new.clips), "test_old_clips": len(test_old.clips),
               "replay_clips": len(replay.words), "replay_kib": replay.size_bytes / 1024,
               "base": {"command_accuracy": base_old["command_accuracy"],
                        "false_activation_rate": base_old["false_activation_rate"],
                        "new_word_accuracy": float(np.mean(np.all(
                            np.abs(base_new - target) <= 0.25, axis=1)))},
               "k": {}}
        for k in args.ks:
            if k > len(speakers):
                print(f"fold {fold}: only {len(speakers)} speakers of {args.word!r}; "
                      f"skipping k={k}", file=sys.stderr)
                continue
            chosen = [real.clips[i] for i in speakers[:k]]
            started = time.monotonic()
            waves = load_waveforms(chosen).astype(np.float64)
            takes = embed_takes(front_end, {args.word: list(waves)},
                                {args.word: [c.path for c in chosen]}, frames, args.variants,
                                normaliser, bank, seed=0)
            model, summary = personalize_head(
                checkpoint, vocabulary, takes.maps, replay,
                PersonalizeConfig(steps=args.steps, train=args.train, seed=fold,
                                  learning_rate=args.learning_rate,
                                  anchor_weight=args.anchor_weight))
            seconds = time.monotonic() - started
            old = report_for(predict_maps(model, normaliser, crop(test_old.maps[0], frames)),
                             test_old, vocabulary)
            new = predict_maps(model, normaliser, crop(test_new.maps[0], frames))
            entry = {
                "takes_used": sum(m.shape[1] for m in takes.maps.values()),
                "takes_refused": [(p.path.name, p.reason) for p in takes.problems],
                "new_word_accuracy": float(np.mean(np.all(np.abs(new - target) <= 0.25,
                                                          axis=1))),
                "command_accuracy": old["command_accuracy"],
                "false_activation_rate": old["false_activation_rate"],
                "command_accuracy_change": old["command_accuracy"]
                - base_old["command_accuracy"],
                "false_activation_change": old["false_activation_rate"]
                - base_old["false_activation_rate"],
                "seconds_total": seconds, "seconds_embedding_takes": takes.seconds,
                "seconds_fine_tune": summary["fine_tune_seconds"],
            }
            row["k"][str(k)] = entry
            print(f"fold {fold} k={k}: {json.dumps(entry)}", file=sys.stderr, flush=True)
        results.append(row)
    summary_k = {}
    for k in args.ks:
        rows = [r["k"][str(k)] for r in results if str(k) in r["k"]]
        if rows:
            summary_k[str(k)] = {key: float(np.mean([r[key] for r in rows])) for key in (
                "new_word_accuracy", "command_accuracy_change", "false_activation_change",
                "seconds_total")}
    out = {"command": " ".join(["python", "bench/personalize_new_word.py", *sys.argv[1:]]),
           "word": args.word, "trajectory": args.trajectory, "variants": args.variants,
           "steps": args.steps, "learning_rate": args.learning_rate,
           "anchor_weight": args.anchor_weight, "train": args.train,
           "replay_per_word": args.replay_per_word, "replay_relaxed": args.replay_relaxed,
           "threads": args.threads, "folds": results,
           "summary": summary_k}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(summary_k, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
