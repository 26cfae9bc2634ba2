"""A new word through a "word gate": what would the hand do? A design estimate, bench only.

Why: the word-network probe (``personalize_wordnet_probe.py``) found 0.975 of "stop" at a
1 % relaxed pass rate, where speech_embedding finds 0.775, but at a threshold read off
the scored fold itself (an oracle). This asks what a product could get with a threshold
it chooses without unseen speakers, counting what the gate costs the old words.

The design: for the new word, a class-balanced logistic regression (``--C``) on a clip
feature is fitted on the k takes (the evaluation placement and ``--variants`` augmented
placements, drawn as the probes and ``personalize_new_word.py`` draw them) against every
learn-fold clip that is not the new word: the old command words and the relaxed clips,
what the product's replay holds. Its threshold comes from the learn folds only: the
negatives are split into ``--splits`` speaker groups, each group is scored by a fit
without it, and the threshold lets through ``--pass-rate`` of those cross-fitted scores.
When the gate fires, the hand takes the new word's trajectory; otherwise the base head
answers as before (so it needs no base here). On the scored fold: the new word is right
where the gate fires (its recall); the old commands lose at most the command clips it
fires on; false activations rise by at most the relaxed clips it fires on (both bounds:
a clip the base already got wrong, or already fired on, costs nothing).

Protocols: ``--protocol nested`` (default; fold f left out, learn on the other three,
scored on f + 1, for choosing) or ``scored`` (learn on the other four, scored on f).
Feature rows: the word network's embedding, it concatenated with the pooled
speech_embedding, and the pooled speech_embedding alone (for contrast).

    pip install --no-deps EfficientWord-Net==1.0.5    # make setup installs it
    python experiments/personalize/personalize_word_gate.py --word stop

writes experiments/personalize/results/personalize_word_gate_WORD_PROTOCOL.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch
from personalize_layer_probe import (
    add_probe_arguments,
    placement_inputs,
    protocol_clips,
    refuse_protocol,
    take_spans,
)
from personalize_wordnet_probe import WordNetwork, clip_features, find_network
from traj_cnn.datasets.speech_commands import load_waveforms
from traj_cnn.runtime.embedding_feature import place_clip
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.word_gate_fit import fit_word_gate
from traj_cnn.training.word_gate_fit import take_recall as product_take_recall

ROOT = pathlib.Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "personalize" / "results"
FEATURES = ("word network", "both", "speech_embedding")


def fitted_gate(positive: np.ndarray, negative: np.ndarray, groups: np.ndarray, c: float,
                pass_rate: float, splits: int):
    """The product's gate fit (``traj_cnn.training.word_gate_fit.fit_word_gate``): the
    bench scores exactly what `speech-hand personalize` fits."""
    return fit_word_gate(positive, negative, groups, c=c, pass_rate=pass_rate, splits=splits)


def take_recall(takes: np.ndarray, k: int, negative: np.ndarray, groups: np.ndarray,
                c: float, pass_rate: float, splits: int) -> float:
    """The product's take recall (``traj_cnn.training.word_gate_fit.take_recall``)."""
    return product_take_recall(takes, k, negative, groups, c=c, pass_rate=pass_rate,
                               splits=splits)


def cached_features(cache: pathlib.Path | None, clips, compute) -> dict[str, np.ndarray]:
    """Every clip's features (evaluation placement), from ``cache`` if it holds these
    clips' (the runs of one protocol share them), else computed and written there."""
    paths = np.array([str(c.path) for c in clips])
    if cache is not None and cache.is_file():
        with np.load(cache) as stored:
            if np.array_equal(stored["paths"], paths):
                return {name: stored[name] for name in ("speech_embedding", "word network")
                        } | {"both": np.concatenate([stored["speech_embedding"],
                                                     stored["word network"]], 1)}
        print(f"{cache} holds other clips; recomputing", file=sys.stderr)
    features = compute()
    if cache is not None:
        np.savez(cache, paths=paths, **{name: features[name]
                                        for name in ("speech_embedding", "word network")})
    return features


def speaker_groups(speakers: np.ndarray, fold: int, splits: int) -> np.ndarray:
    """Each row's speaker group 0..splits-1, speakers dealt in a fixed random order per fold."""
    order = np.random.default_rng([fold, 41]).permutation(sorted(set(speakers)))
    group_of = {speaker: i % splits for i, speaker in enumerate(order)}
    return np.array([group_of[s] for s in speakers])


def main() -> int:
    """Run the estimate; 0 on success, 2 on bad arguments, missing data or network."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_probe_arguments(parser, draws=2)
    parser.add_argument("--protocol", choices=["nested", "scored"], default="nested")
    parser.add_argument("--pass-rate", type=float, default=0.0025,
                        help="share of the cross-fitted negative scores above the threshold")
    parser.add_argument("--splits", type=int, default=5, help="speaker groups for it")
    parser.add_argument("--C", type=float, default=0.01)
    parser.add_argument("--features", nargs="+", choices=FEATURES, default=list(FEATURES))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache", type=pathlib.Path,
                        help="an .npz of every clip's features, written on the first run")
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args()
    problems = []
    if not 0 < args.pass_rate < 1:
        problems.append("--pass-rate must lie in (0, 1)")
    if args.C <= 0:
        problems.append("--C must be > 0")
    if args.k < 1 or args.draws < 1 or args.variants < 0 or args.cv_folds < 3:
        problems.append("--k and --draws need >= 1, --variants >= 0, --cv-folds >= 3")
    if args.splits < 2 or args.threads < 1:
        problems.append("--splits must be >= 2 and --threads >= 1")
    vocabulary = load_vocabulary()
    if refuse_protocol(args, problems, vocabulary):
        return 2
    package_dir = find_network()
    if package_dir is None:
        return 2
    torch.set_num_threads(args.threads)
    out_path = args.out or (RESULTS
                            / f"personalize_word_gate_{args.word}_{args.protocol}.json")
    started = time.monotonic()
    nested = args.protocol == "nested"

    def scored_of(fold: int) -> int:
        return (fold + 1) % args.cv_folds if nested else fold

    loaded = protocol_clips(args, scored_of)
    if loaded is None:
        return 2
    clips, words, folds = loaded
    speakers = np.array([c.speaker for c in clips])

    def learn_and_scored(fold: int) -> tuple[np.ndarray, int]:
        return (folds != fold) & (folds != scored_of(fold)), scored_of(fold)
    command = np.array([w in vocabulary for w in words])
    relaxed = ~command & (words != args.word)
    front_end, bank, frames, detector = placement_inputs(args)
    network = WordNetwork(package_dir, args.threads)
    every = cached_features(args.cache, clips, lambda: clip_features(
        front_end, network, [place_clip(w, frames, detector)[0]
                             for w in load_waveforms(clips).astype(np.float64)]))
    print(f"embedded {len(clips)} clips in {time.monotonic() - started:.0f} s",
          file=sys.stderr, flush=True)
    totals = {name: {"word": [0, 0], "commands": [0, 0], "relaxed": [0, 0]}
              for name in args.features}
    fired_words: dict[str, dict[str, int]] = {name: {} for name in args.features}
    rows = []
    for fold in args.folds:
        learn, scored = learn_and_scored(fold)
        candidates = np.flatnonzero(learn & (words == args.word))
        negatives = np.flatnonzero(learn & (words != args.word))
        groups = speaker_groups(speakers[negatives], fold, args.splits)
        test = {"word": np.flatnonzero((folds == scored) & (words == args.word)),
                "commands": np.flatnonzero((folds == scored) & command),
                "relaxed": np.flatnonzero((folds == scored) & relaxed)}
        for draw in range(args.draws):
            chosen, take_audio = take_spans(clips, candidates, fold, draw, args, frames,
                                            detector, bank)
            takes = clip_features(front_end, network, take_audio)
            row = {"fold": fold, "scored_fold": scored, "draw": draw, "takes": len(chosen),
                   "negatives": len(negatives), **{f"test_{key}_clips": len(value)
                                                   for key, value in test.items()}}
            for name in args.features:
                gate, fitted_pass = fitted_gate(takes[name], every[name][negatives], groups,
                                                args.C, args.pass_rate, args.splits)
                fires = {key: gate.scores(every[name][value]) > gate.threshold
                         for key, value in test.items()}
                for key, fired in fires.items():
                    totals[name][key][0] += int(fired.sum())
                    totals[name][key][1] += len(fired)
                for i in test["relaxed"][fires["relaxed"]]:
                    fired_words[name][words[i]] = fired_words[name].get(words[i], 0) + 1
                row[name] = {"word_right": int(fires["word"].sum()),
                             "command_clips_fired": int(fires["commands"].sum()),
                             "relaxed_clips_fired": int(fires["relaxed"].sum()),
                             "learn_negatives_pass_rate": fitted_pass}
            rows.append(row)
            print(f"fold {fold}->{scored} draw {draw}: " + "; ".join(
                f"{name} {row[name]['word_right']}/{len(test['word'])} right, fires on "
                f"{row[name]['command_clips_fired']}/{len(test['commands'])} commands, "
                f"{row[name]['relaxed_clips_fired']}/{len(test['relaxed'])} relaxed"
                for name in args.features), file=sys.stderr, flush=True)
    pooled = {name: {"new_word_accuracy": t["word"][0] / t["word"][1],
                     "command_change_bound_points": -100.0 * t["commands"][0] / t["commands"][1],
                     "false_activation_rise_bound_points": 100.0 * t["relaxed"][0]
                     / t["relaxed"][1],
                     "clips": {key: value[1] for key, value in t.items()}}
              for name, t in totals.items()}
    result = {"command": "python experiments/personalize/personalize_word_gate.py "
              + " ".join(sys.argv[1:]),
              "word": args.word, "protocol": args.protocol, "k": args.k,
              "draws": args.draws, "variants": args.variants, "pass_rate": args.pass_rate,
              "splits": args.splits, "C": args.C, "folds": rows, "pooled": pooled,
              "relaxed_words_fired": {name: dict(sorted(counts.items(), key=lambda kv: -kv[1]))
                                      for name, counts in fired_words.items()},
              "seconds": time.monotonic() - started}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1) + "\n")
    for name, figures in pooled.items():
        print(f"{name}: new word {figures['new_word_accuracy']:.3f}, commands >= "
              f"{figures['command_change_bound_points']:+.2f} points, false activations <= "
              f"{figures['false_activation_rise_bound_points']:+.2f} points")
    return 0


if __name__ == "__main__":
    sys.exit(main())
