"""Would a front end fine-tuned on word identities make a new word easier to learn? A probe.

Why: the personalised head finds ~78 % of "stop" of unseen speakers from 10 takes
(target 85 %), and the layer probe (``personalize_layer_probe.py``) found the frozen
``speech_embedding``'s last layers the best place to tell it apart: "stop" is confused
with "up", "dog" and "down" there. If training the top of the front end to keep every
training word apart (a word classifier, cross-entropy) separated such words better,
a new word could be learnt from fewer takes; this is the one lever personalisation had
not tried, and it would change the shipped front end, so it is probed first.

Nested protocol only, as ``personalize_layer_probe.py`` (the same folds, speakers, take
draws, take placements, negatives and logistic probe): for each ``--folds`` fold f,
fold f is left out altogether and fold f + 1 is scored. Per fold, convolutions
``--first``..19 of a copy of the front end are fine-tuned on the three learn folds only
(every word but the new one, which it never hears; an evaluation and ``--placements``
augmented placements per clip, the lower layers frozen and their outputs cached), with
a linear word classifier on the time-max of the embedding. Then the probe (class-balanced
logistic regression, ``--C``) is fitted on the takes against the learn folds' relaxed
clips, once on the frozen embedding and once on the fine-tuned one, and read on the
scored fold: the share of the new word's clips above the threshold that lets through
``--fa`` of the scored fold's relaxed clips. A probe of the features, not the product.

    python experiments/personalize/personalize_frontend_top_probe.py --word stop

writes experiments/personalize/results/personalize_frontend_top_probe_WORD.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch
from front_end_tuning import (
    TopTuneConfig,
    lower_outputs,
    top_embeddings,
    tune_top,
)
from personalize_layer_probe import (
    LAST_LAYER,
    add_probe_arguments,
    probe_scores,
    recall_at,
    refuse_protocol,
    take_spans,
)
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.runtime.embedding_feature import DEFAULT_AUGMENT, place_clip
from traj_cnn.runtime.speech_embedding import load_wheel_front_end
from traj_cnn.runtime.utterance_detector import DetectorConfig
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.embedding_training import EmbeddingTrainConfig, speaker_folds

ROOT = pathlib.Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "personalize" / "results"


def pooled(sequences: np.ndarray) -> np.ndarray:
    """Max and mean over time, as the layer probe pools (clips, 2 x 96)."""
    return np.concatenate([sequences.max(2), sequences.mean(2)], 1)


def main() -> int:
    """Run the probe; 0 on success, 2 on bad arguments or missing data."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_probe_arguments(parser, draws=2)
    parser.add_argument("--first", type=int, default=15,
                        help=f"first fine-tuned convolution (1..{LAST_LAYER})")
    parser.add_argument("--placements", type=int, default=4,
                        help="augmented placements per training clip (plus the evaluation one)")
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--fa", type=float, nargs="+", default=[0.005, 0.01, 0.02])
    parser.add_argument("--C", type=float, default=0.01)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args()
    problems = []
    if not 1 <= args.first <= LAST_LAYER:
        problems.append(f"--first must lie in 1..{LAST_LAYER}")
    if any(not 0 < rate < 1 for rate in args.fa):
        problems.append("--fa rates must lie in (0, 1)")
    if args.C <= 0 or args.lr <= 0:
        problems.append("--C and --lr must be > 0")
    if (args.k < 1 or args.draws < 1 or args.variants < 0 or args.cv_folds < 3
            or args.placements < 0 or args.epochs < 1 or args.batch < 1):
        problems.append("--k, --draws, --epochs and --batch need >= 1, --variants and "
                        "--placements >= 0, --cv-folds >= 3")
    vocabulary = load_vocabulary()
    if refuse_protocol(args, problems, vocabulary):
        return 2
    torch.set_num_threads(args.threads)
    out_path = args.out or (RESULTS
                            / f"personalize_frontend_top_probe_{args.word}.json")
    started = time.monotonic()
    clips = list(SpeechCommandsFolder(args.data).split("all"))
    words = np.array([c.word for c in clips])
    if args.word not in set(words):
        print(f"no clips of {args.word!r} in {args.data}", file=sys.stderr)
        return 2
    folds = speaker_folds(clips, args.cv_folds, 0)
    relaxed = np.array([w not in vocabulary and w != args.word for w in words])
    front_end = load_wheel_front_end()
    front_end.eval()
    bank = SpeechCommandsFolder(args.data).background_noise()
    frames = EmbeddingTrainConfig(data_dirs=[args.data], out_dir=pathlib.Path("unused")
                                  ).embedding_frames
    detector = DetectorConfig()
    waves = load_waveforms(clips).astype(np.float64)
    lower = [lower_outputs(front_end, [place_clip(w, frames, detector)[0] for w in waves],
                           args.first)]
    for placement in range(1, args.placements + 1):
        rng = np.random.default_rng([7, placement])
        lower.append(lower_outputs(front_end, [place_clip(w, frames, detector, rng,
                                                          DEFAULT_AUGMENT, bank)[0]
                                               for w in waves], args.first))
    print(f"lower layers cached ({time.monotonic() - started:.0f} s)", file=sys.stderr,
          flush=True)
    class_names = sorted(set(words) - {args.word})
    class_of = {w: i for i, w in enumerate(class_names)}
    frozen_pooled = pooled(top_embeddings(front_end.embedding, lower[0], args.first))
    scores: dict[str, dict[str, list[dict]]] = {"frozen": {}, "fine_tuned": {}}
    passing_words: dict[str, dict[str, int]] = {"frozen": {}, "fine_tuned": {}}
    rows = []
    for fold in args.folds:
        scored = (fold + 1) % args.cv_folds
        learn = (folds != fold) & (folds != scored)
        train_rows = np.flatnonzero(learn & (words != args.word))
        tuned_at = time.monotonic()
        tuned, losses = tune_top(
            front_end.embedding, np.concatenate([p[train_rows] for p in lower]),
            np.tile(np.array([class_of[w] for w in words[train_rows]]), len(lower)),
            len(class_names), TopTuneConfig(first=args.first, epochs=args.epochs,
                                            learning_rate=args.lr, batch_size=args.batch,
                                            seed=fold))
        tuning_seconds = time.monotonic() - tuned_at
        tuned_pooled = pooled(top_embeddings(tuned, lower[0], args.first))
        candidates = np.flatnonzero(learn & (words == args.word))
        negatives = np.flatnonzero(learn & relaxed)
        test_word = np.flatnonzero((folds == scored) & (words == args.word))
        test_relaxed = np.flatnonzero((folds == scored) & relaxed)
        for draw in range(args.draws):
            chosen, spans = take_spans(clips, candidates, fold, draw, args, frames,
                                       detector, bank)
            take_lower = lower_outputs(front_end, spans, args.first)
            row = {"fold": fold, "scored_fold": scored, "draw": draw, "takes": len(chosen),
                   "negatives": len(negatives), "test_word_clips": len(test_word),
                   "test_relaxed_clips": len(test_relaxed), "fine_tune_losses": losses,
                   "fine_tune_seconds": tuning_seconds, "recall": {}}
            for name, net, features in (("frozen", front_end.embedding, frozen_pooled),
                                        ("fine_tuned", tuned, tuned_pooled)):
                positive = pooled(top_embeddings(net, take_lower, args.first))
                word_scores, relaxed_scores = probe_scores(
                    positive, features[negatives], features[test_word],
                    features[test_relaxed], args.C)
                for rate in args.fa:
                    key = f"relaxed pass {rate}"
                    value = recall_at(word_scores, relaxed_scores, rate)
                    row["recall"][f"{name}, {key}"] = value
                    scores[name].setdefault(key, []).append({"recall": value,
                                                             "clips": len(test_word)})
                    passing = relaxed_scores > np.quantile(relaxed_scores, 1.0 - rate)
                    counts = passing_words[name].setdefault(key, {})
                    for i in np.flatnonzero(passing):
                        counts[words[test_relaxed[i]]] = counts.get(
                            words[test_relaxed[i]], 0) + 1
            rows.append(row)
            shown = f"relaxed pass {args.fa[0]}"
            print(f"fold {fold}->{scored} draw {draw} ({shown}): frozen "
                  f"{row['recall'][f'frozen, {shown}']:.2f}, fine-tuned "
                  f"{row['recall'][f'fine_tuned, {shown}']:.2f} (losses "
                  f"{losses[0]:.2f}->{losses[-1]:.2f}, {tuning_seconds:.0f} s)",
                  file=sys.stderr, flush=True)
    pooled_recall = {name: {key: sum(v["recall"] * v["clips"] for v in values)
                            / sum(v["clips"] for v in values)
                            for key, values in by_key.items()}
                     for name, by_key in scores.items()}
    result = {"command": "python experiments/personalize/personalize_frontend_top_probe.py "
                         + " ".join(sys.argv[1:]),
              "word": args.word, "k": args.k, "draws": args.draws, "variants": args.variants,
              "first": args.first, "placements": args.placements, "epochs": args.epochs,
              "lr": args.lr, "batch": args.batch, "fa": args.fa, "C": args.C,
              "classes": class_names, "nested": True, "folds": rows,
              "pooled_recall": pooled_recall,
              "passing_relaxed_words": {
                  name: {key: dict(sorted(counts.items(), key=lambda kv: -kv[1]))
                         for key, counts in by_key.items()}
                  for name, by_key in passing_words.items()},
              "seconds": time.monotonic() - started}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1) + "\n")
    for name, by_key in pooled_recall.items():
        for key, value in by_key.items():
            print(f"{name}, {key}: {value:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
