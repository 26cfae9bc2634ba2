"""Would a front end trained on word identities tell a new word apart from 10 takes? A probe.

Why: the personalised head finds ~78 % of "stop" of unseen speakers from 10 takes
(target 85 %); the layer probe (``personalize_layer_probe.py``) found no layer of
``speech_embedding`` better than its embedding, where "stop" lies close to "up", "dog"
and "down", and tuning its top on the training words (``personalize_frontend_top_probe.py``)
did not move them. A different pretrained network could: EfficientWord-Net's
``resnet_50_arc`` (Apache 2.0, PyPI ``EfficientWord-Net==1.0.5``, 2048-d) was trained
with an ArcFace loss to give the same word in any voice the same direction, on MLCommons'
Multilingual Spoken Words (from Common Voice, not Speech Commands). It reads 1.5 s of
audio as a 64-band log filterbank.

Nested protocol only, exactly the layer probe's (the same folds, take speakers and
draws, take placements, negatives, class-balanced logistic probe ``--C`` and read-out):
for each ``--folds`` fold f, fold f is left out altogether, the probe is fitted on the
takes (evaluation placement + ``--variants`` augmented ones) against every relaxed clip
of the three training folds and read on fold f + 1: the share of the new word's clips
above the threshold that lets through ``--fa`` of that fold's relaxed clips. Each clip is
the central 1.5 s of the audio span the product's front end reads. Rows: the
speech_embedding embedding pooled over time (max and mean, the layer probe's layer 19),
the word network's embedding, both concatenated, and a score that trains nothing (the
mean cosine similarity to the takes' evaluation placements, the engine's own use).
A probe of the features, not the product.

    pip install --no-deps EfficientWord-Net==1.0.5    # the network (101 MB wheel)
    python experiments/personalize/personalize_wordnet_probe.py --word stop

writes experiments/personalize/results/personalize_wordnet_probe_WORD.json.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import _paths  # noqa: F401  (bench/ on sys.path: word_network)
import numpy as np
import torch
from personalize_layer_probe import (
    LAST_LAYER,
    add_probe_arguments,
    nested_rows,
    placement_inputs,
    pooled_layers,
    probe_scores,
    protocol_clips,
    recall_at,
    refuse_protocol,
    take_spans,
    write_probe_result,
)
from traj_cnn.datasets.speech_commands import load_waveforms
from traj_cnn.runtime.embedding_feature import place_clip
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.runtime.word_gate import WORD_NETWORK_FILE
from word_network import WordNetwork, find_network

ROOT = pathlib.Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "personalize" / "results"


def clip_features(front_end, network: WordNetwork,
                  spans: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Each span's features by source: the speech_embedding embedding pooled over time
    (max and mean, the layer probe's layer 19), the word network's embedding, and both."""
    speech = pooled_layers(front_end, spans, [LAST_LAYER])[LAST_LAYER]
    word = network.embed(spans)
    return {"speech_embedding": speech, "word network": word,
            "both": np.concatenate([speech, word], 1)}


def main() -> int:
    """Run the probe; 0 on success, 2 on bad arguments, missing data or network."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_probe_arguments(parser, draws=2)
    parser.add_argument("--fa", type=float, nargs="+", default=[0.005, 0.01, 0.02],
                        help="relaxed pass rates to read the recall at")
    parser.add_argument("--C", type=float, default=0.01)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args()
    problems = []
    if any(not 0 < rate < 1 for rate in args.fa):
        problems.append("--fa rates must lie in (0, 1)")
    if args.C <= 0:
        problems.append("--C must be > 0")
    if args.k < 1 or args.draws < 1 or args.variants < 0 or args.cv_folds < 3:
        problems.append("--k and --draws need >= 1, --variants >= 0, --cv-folds >= 3")
    if args.threads < 1:
        problems.append("--threads must be >= 1")
    vocabulary = load_vocabulary()
    if refuse_protocol(args, problems, vocabulary):
        return 2
    package_dir = find_network()
    if package_dir is None:
        return 2
    torch.set_num_threads(args.threads)
    out_path = args.out or (RESULTS
                            / f"personalize_wordnet_probe_{args.word}.json")
    started = time.monotonic()
    loaded = protocol_clips(args)
    if loaded is None:
        return 2
    clips, words, folds = loaded
    relaxed = np.array([w not in vocabulary and w != args.word for w in words])
    front_end, bank, frames, detector = placement_inputs(args)
    network = WordNetwork(package_dir, args.threads)
    used = np.flatnonzero(relaxed | (words == args.word))
    row_of = {int(c): j for j, c in enumerate(used)}
    waves = load_waveforms([clips[i] for i in used]).astype(np.float64)
    spans = [place_clip(w, frames, detector)[0] for w in waves]

    every = clip_features(front_end, network, spans)
    print(f"embedded {len(spans)} clips in {time.monotonic() - started:.0f} s",
          file=sys.stderr, flush=True)
    names = [*every, "word network, mean cosine to the takes"]
    scores: dict[str, list[dict]] = {}
    passing_words: dict[str, dict[str, int]] = {}
    rows = []
    for fold in args.folds:
        scored, candidates, negatives, test_word, test_relaxed = nested_rows(
            fold, args, folds, words, relaxed, row_of)
        for draw in range(args.draws):
            chosen, take_audio = take_spans(clips, candidates, fold, draw, args, frames,
                                            detector, bank)
            takes = clip_features(front_end, network, take_audio)
            row = {"fold": fold, "scored_fold": scored, "draw": draw, "takes": len(chosen),
                   "negatives": len(negatives), "test_word_clips": len(test_word),
                   "test_relaxed_clips": len(test_relaxed), "recall": {}}
            for name in names:
                if name in every:
                    word_scores, relaxed_scores = probe_scores(
                        takes[name], every[name][negatives], every[name][test_word],
                        every[name][test_relaxed], args.C)
                else:  # the evaluation placements of the takes come first
                    references = takes["word network"][:len(chosen)]
                    word_scores = (every["word network"][test_word] @ references.T).mean(1)
                    relaxed_scores = (every["word network"][test_relaxed]
                                      @ references.T).mean(1)
                for rate in args.fa:
                    key = f"{name}, relaxed pass {rate}"
                    value = recall_at(word_scores, relaxed_scores, rate)
                    row["recall"][key] = value
                    scores.setdefault(key, []).append({"recall": value,
                                                       "clips": len(test_word)})
                    passing = relaxed_scores > np.quantile(relaxed_scores, 1.0 - rate)
                    counts = passing_words.setdefault(key, {})
                    for i in np.flatnonzero(passing):
                        relaxed_word = clips[used[test_relaxed[i]]].word
                        counts[relaxed_word] = counts.get(relaxed_word, 0) + 1
            rows.append(row)
            shown = f"relaxed pass {args.fa[0]}"
            print(f"fold {fold}->{scored} draw {draw} ({shown}): " + ", ".join(
                f"{name} {row['recall'][f'{name}, {shown}']:.2f}" for name in names),
                file=sys.stderr, flush=True)
    write_probe_result(out_path, "personalize_wordnet_probe.py",
                       {"word": args.word, "k": args.k, "draws": args.draws,
                        "variants": args.variants, "fa": args.fa, "C": args.C, "nested": True,
                        "network": WORD_NETWORK_FILE}, rows, scores, passing_words, started)
    return 0


if __name__ == "__main__":
    sys.exit(main())
