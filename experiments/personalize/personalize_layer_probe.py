"""Where in speech_embedding is a new word best told apart from 10 takes? A layer probe.

Why: the personalised head finds ~78 % of "stop" of unseen speakers (nested protocol)
against a target of 85 %. If an earlier layer of the frozen front end separated the word
better than its final embedding, fine-tuning the top layers on the takes could recover
it; if the final embedding is already the best layer, it could not.

Nested protocol only (as every personalisation selection): for each ``--folds`` fold f,
fold f is left out altogether, the k takes come from k different speakers of the three
training folds (draw d deals the speakers as ``personalize_new_word.py`` does, so the
same takes), and the scores are on fold f + 1. Per listed layer, each clip's output
(after activation and max-pool) is pooled over time (max and mean) into one vector; a
logistic regression (class-balanced, ``--C``) is fitted on the takes (their evaluation
placement and ``--variants`` augmented placements, drawn as ``embed_takes`` draws them)
against every relaxed clip of the training folds (words outside the vocabulary and the
new word; evaluation placement). Scored on the next fold: the share of the new word's
clips above the threshold that lets through ``--fa`` of that fold's relaxed clips. This
is a probe of the features, not the product's head or its decision rule.

    python experiments/personalize/personalize_layer_probe.py --word stop --folds 0 1 2 3 4

writes experiments/personalize/results/personalize_layer_probe_WORD.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch
from layer_taps import LAST_CONV, layer_outputs
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.runtime.embedding_feature import DEFAULT_AUGMENT, place_clip
from traj_cnn.runtime.speech_embedding import load_wheel_front_end
from traj_cnn.runtime.utterance_detector import DetectorConfig
from traj_cnn.runtime.vocabulary import load_vocabulary
from traj_cnn.training.embedding_training import EmbeddingTrainConfig, speaker_folds
from traj_cnn.training.personalization import take_rng

ROOT = pathlib.Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "personalize" / "results"
LAST_LAYER = LAST_CONV  # the embedding itself


def pooled_layers(front_end, spans: list[np.ndarray], layers: list[int],
                  batch: int = 64) -> dict[int, np.ndarray]:
    """Per layer, (clips, 2 x channels x mel): each clip's output, max and mean over time."""
    out: dict[int, list[np.ndarray]] = {layer: [] for layer in layers}
    with torch.inference_mode():
        for start in range(0, len(spans), batch):
            waves = torch.from_numpy(np.stack(spans[start:start + batch]).astype(np.float32))
            maps = layer_outputs(front_end.embedding, front_end.mel(waves), layers)
            for layer, x in zip(layers, maps, strict=True):
                out[layer].append(torch.cat([x.amax(2).flatten(1), x.mean(2).flatten(1)],
                                            1).numpy())
    return {layer: np.concatenate(v) for layer, v in out.items()}


def take_spans(clips, candidates: np.ndarray, fold: int, draw: int,
               args: argparse.Namespace, frames: int, detector: DetectorConfig,
               bank) -> tuple[list, list[np.ndarray]]:
    """Draw ``draw``'s takes (one clip from each of ``args.k`` speakers among
    ``candidates``, dealt as ``personalize_new_word.py`` deals them) and their audio
    spans: the evaluation placement, then ``args.variants`` augmented ones each."""
    rng = np.random.default_rng([fold, 5] if draw == 0 else [fold, 5, draw])
    by_speaker: dict[str, int] = {}
    for i in rng.permutation(candidates):
        by_speaker.setdefault(clips[i].speaker, int(i))
    chosen = [clips[i] for i in list(by_speaker.values())[:args.k]]
    take_waves = load_waveforms(chosen).astype(np.float64)
    spans = [place_clip(w, frames, detector)[0] for w in take_waves]
    for variant in range(1, args.variants + 1):
        spans += [place_clip(w, frames, detector, take_rng(0, variant, c.path, args.word),
                             DEFAULT_AUGMENT, bank)[0]
                  for w, c in zip(take_waves, chosen, strict=True)]
    return chosen, spans


class Gate:
    """A class-balanced logistic regression fitted on ``positive`` against ``negative``
    rows (standardised by the negatives), and a threshold (none until one is set)."""

    def __init__(self, positive: np.ndarray, negative: np.ndarray, c: float) -> None:
        from sklearn.linear_model import LogisticRegression

        self.mean, self.scale = negative.mean(0), negative.std(0) + 1e-3
        x = (np.concatenate([positive, negative]) - self.mean) / self.scale
        y = np.r_[np.ones(len(positive)), np.zeros(len(negative))]
        self._model = LogisticRegression(C=c, max_iter=3000, class_weight="balanced")
        self._model.fit(x, y)
        self.threshold = float("inf")

    def scores(self, rows: np.ndarray) -> np.ndarray:
        """The logistic's decision values of ``rows``."""
        return self._model.decision_function((rows - self.mean) / self.scale)


def probe_scores(positive: np.ndarray, negative: np.ndarray, word: np.ndarray,
                 relaxed: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """A probe (``Gate``) fitted on ``positive`` against ``negative`` rows, and its scores
    of the ``word`` and ``relaxed`` rows."""
    probe = Gate(positive, negative, c)
    return probe.scores(word), probe.scores(relaxed)


def add_probe_arguments(parser: argparse.ArgumentParser, draws: int) -> None:
    """The protocol arguments both probes share: data, word, folds, takes and draws."""
    parser.add_argument("--data", type=pathlib.Path,
                        default=ROOT.parent / "shared" / "data" / "speech_commands_real")
    parser.add_argument("--word", default="stop")
    parser.add_argument("--cv-folds", type=int, default=5)
    parser.add_argument("--folds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--k", type=int, default=10, help="takes, from k speakers")
    parser.add_argument("--draws", type=int, default=draws)
    parser.add_argument("--variants", type=int, default=16,
                        help="augmented placements per take")


def refuse_protocol(args: argparse.Namespace, problems: list[str], vocabulary) -> bool:
    """Say on stderr why a probe cannot run (``problems`` found by the caller, bad folds,
    missing data, a word already in the vocabulary) and return True; False if it can."""
    if any(not 0 <= f < args.cv_folds for f in args.folds):
        problems.append(f"--folds must lie in 0..{args.cv_folds - 1}")
    if problems:
        print("; ".join(problems), file=sys.stderr)
    elif not args.data.is_dir():
        print(f"no data at {args.data}; pass --data DIR", file=sys.stderr)
    elif args.word in vocabulary:
        print(f"{args.word!r} is already in the vocabulary", file=sys.stderr)
    else:
        return False
    return True


def protocol_clips(args: argparse.Namespace, scored_of=None):
    """Every clip of ``args.data``, their words and speaker folds, or None (said on
    stderr) when some fold's learn folds hold fewer than ``args.k`` speakers of the word:
    checked before any work. ``scored_of(fold)`` is the fold a run scores (default the
    next one: the nested protocol); the learn folds are the others but ``fold``."""
    clips = list(SpeechCommandsFolder(args.data).split("all"))
    words = np.array([c.word for c in clips])
    folds = speaker_folds(clips, args.cv_folds, 0)
    for fold in args.folds:
        scored = (fold + 1) % args.cv_folds if scored_of is None else scored_of(fold)
        learn = (folds != fold) & (folds != scored)
        speakers = {clips[i].speaker for i in np.flatnonzero(learn & (words == args.word))}
        if len(speakers) < args.k:
            print(f"fold {fold}: {len(speakers)} speakers of {args.word!r} in its training "
                  f"folds, fewer than --k {args.k}; lower --k or check --word",
                  file=sys.stderr)
            return None
    return clips, words, folds


def placement_inputs(args: argparse.Namespace) -> tuple:
    """The front end, the background noise bank, the embedding frames and the detector
    settings that place a clip as the product and ``personalize_new_word.py`` do."""
    frames = EmbeddingTrainConfig(data_dirs=[args.data], out_dir=pathlib.Path("unused")
                                  ).embedding_frames
    return (load_wheel_front_end(), SpeechCommandsFolder(args.data).background_noise(),
            frames, DetectorConfig())


def recall_at(scores_word: np.ndarray, scores_relaxed: np.ndarray, rate: float) -> float:
    """Share of the word's scores above the threshold that ``rate`` of relaxed ones pass."""
    threshold = np.quantile(scores_relaxed, 1.0 - rate)
    return float(np.mean(scores_word > threshold))


def nested_rows(fold: int, args: argparse.Namespace, folds: np.ndarray, words: np.ndarray,
                relaxed: np.ndarray, row_of: dict[int, int]) -> tuple:
    """Outer fold ``fold``'s scored fold (the next one), its take candidates (clip indices
    of the new word in the learn folds) and the feature rows (``row_of`` a clip's row) of
    the learn folds' relaxed clips and of the scored fold's new-word and relaxed clips."""
    scored = (fold + 1) % args.cv_folds
    learn = (folds != fold) & (folds != scored)
    candidates = np.flatnonzero(learn & (words == args.word))
    negatives = [row_of[int(i)] for i in np.flatnonzero(learn & relaxed)]
    test_word = [row_of[int(i)] for i in np.flatnonzero((folds == scored)
                                                        & (words == args.word))]
    test_relaxed = [row_of[int(i)] for i in np.flatnonzero((folds == scored) & relaxed)]
    return scored, candidates, negatives, test_word, test_relaxed


def write_probe_result(out_path: pathlib.Path, script: str, settings: dict, rows: list,
                       scores: dict[str, list[dict]], passing_words: dict[str, dict[str, int]],
                       started: float) -> None:
    """Write a probe's JSON (its command, ``settings``, per-fold ``rows``, the recalls of
    ``scores`` pooled over clips, the relaxed words that passed) and print the pooled."""
    pooled = {key: sum(v["recall"] * v["clips"] for v in values)
              / sum(v["clips"] for v in values) for key, values in scores.items()}
    result = {"command": f"python experiments/personalize/{script} "
              + " ".join(sys.argv[1:]), **settings,
              "folds": rows, "pooled_recall": pooled,
              "passing_relaxed_words": {key: dict(sorted(counts.items(), key=lambda kv: -kv[1]))
                                        for key, counts in passing_words.items()},
              "seconds": time.monotonic() - started}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1) + "\n")
    for key, value in pooled.items():
        print(f"{key}: {value:.3f}")


def main() -> int:
    """Run the probe; 0 on success, 2 on bad arguments or missing data."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_probe_arguments(parser, draws=1)
    parser.add_argument("--layers", type=int, nargs="+", default=[6, 10, 14, 18, LAST_LAYER],
                        help=f"convolution indices 0..{LAST_LAYER} ({LAST_LAYER}: the embedding)")
    parser.add_argument("--fa", type=float, nargs="+", default=[0.005, 0.01, 0.02],
                        help="relaxed pass rates to read the recall at")
    parser.add_argument("--C", type=float, nargs="+", default=[0.01, 0.1])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args()
    problems = []
    if any(not 0 <= layer <= LAST_LAYER for layer in args.layers) or len(
            set(args.layers)) != len(args.layers):
        problems.append(f"--layers needs distinct indices 0..{LAST_LAYER}")
    if any(not 0 < rate < 1 for rate in args.fa):
        problems.append("--fa rates must lie in (0, 1)")
    if any(c <= 0 for c in args.C):
        problems.append("--C must be > 0")
    if args.k < 1 or args.draws < 1 or args.variants < 0 or args.cv_folds < 3:
        problems.append("--k and --draws need >= 1, --variants >= 0, --cv-folds >= 3")
    vocabulary = load_vocabulary()
    if refuse_protocol(args, problems, vocabulary):
        return 2
    torch.set_num_threads(args.threads)
    out_path = args.out or RESULTS / f"personalize_layer_probe_{args.word}.json"
    started = time.monotonic()
    loaded = protocol_clips(args)
    if loaded is None:
        return 2
    clips, words, folds = loaded
    relaxed = np.array([w not in vocabulary and w != args.word for w in words])
    front_end, bank, frames, detector = placement_inputs(args)
    used = np.flatnonzero(relaxed | (words == args.word))
    row_of = {int(c): j for j, c in enumerate(used)}
    waves = load_waveforms([clips[i] for i in used]).astype(np.float64)
    features = pooled_layers(front_end, [place_clip(w, frames, detector)[0] for w in waves],
                             args.layers)
    scores: dict[str, list[dict]] = {}
    passing_words: dict[str, dict[str, int]] = {}  # the last layer's, first --C
    rows = []
    for fold in args.folds:
        scored, candidates, negatives, test_word, test_relaxed = nested_rows(
            fold, args, folds, words, relaxed, row_of)
        for draw in range(args.draws):
            chosen, spans = take_spans(clips, candidates, fold, draw, args, frames, detector,
                                       bank)
            take_features = pooled_layers(front_end, spans, args.layers)
            row = {"fold": fold, "scored_fold": scored, "draw": draw, "takes": len(chosen),
                   "negatives": len(negatives), "test_word_clips": len(test_word),
                   "test_relaxed_clips": len(test_relaxed), "recall": {}}
            for layer in args.layers:
                positive, negative = take_features[layer], features[layer][negatives]
                for c in args.C:
                    word_scores, relaxed_scores = probe_scores(
                        positive, negative, features[layer][test_word],
                        features[layer][test_relaxed], c)
                    for rate in args.fa:
                        key = f"layer {layer}, C {c}, relaxed pass {rate}"
                        value = recall_at(word_scores, relaxed_scores, rate)
                        if layer == args.layers[-1] and c == args.C[0]:
                            passing = relaxed_scores > np.quantile(relaxed_scores, 1.0 - rate)
                            for i in np.flatnonzero(passing):
                                word = clips[used[test_relaxed[i]]].word
                                counts = passing_words.setdefault(f"relaxed pass {rate}", {})
                                counts[word] = counts.get(word, 0) + 1
                        row["recall"][key] = value
                        scores.setdefault(key, []).append({"recall": value,
                                                           "clips": len(test_word)})
            rows.append(row)
            shown = f"C {args.C[0]}, relaxed pass {args.fa[0]}"
            print(f"fold {fold}->{scored} draw {draw} ({shown}): " + ", ".join(
                f"layer {layer} {row['recall'][f'layer {layer}, {shown}']:.2f}"
                for layer in args.layers), file=sys.stderr, flush=True)
    write_probe_result(out_path, "personalize_layer_probe.py",
                       {"word": args.word, "k": args.k, "draws": args.draws,
                        "variants": args.variants, "layers": args.layers, "fa": args.fa,
                        "C": args.C, "nested": True}, rows, scores, passing_words, started)
    return 0


if __name__ == "__main__":
    sys.exit(main())
