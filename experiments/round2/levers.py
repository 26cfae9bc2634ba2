"""Issue 35's levers, cross-validated on the pooled real folders (see README.md here).

Each lever is a head on frozen pretrained features: speech_embedding's map (96 x 16
embeddings, the shipped feature) and/or EfficientWord-Net's 2048-d word embedding of the
same audio span. ``regressor`` is the shipped recipe; the ``posterior_*`` levers give the
trajectory as the word posterior times the vocabulary table (the relaxed hand a class),
trained on the trajectory MSE plus a cross-entropy term.

    .venv/bin/python experiments/round2/levers.py [--levers a,b] [--folds 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pathlib
import platform
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "src" / "traj_cnn"))

import torch  # noqa: E402
from traj_cnn.datasets.speech_commands import (  # noqa: E402
    SpeechCommandsFolder,
    clip_fingerprint,
    load_waveforms,
)
from traj_cnn.datasets.synth import SILENCE_FOLDER, SPEECH_COMMANDS_OTHER_WORDS  # noqa: E402
from traj_cnn.datasets.word_lists import resembles_command  # noqa: E402
from traj_cnn.runtime.embedding_feature import place_clip  # noqa: E402
from traj_cnn.runtime.speech_embedding import load_wheel_front_end  # noqa: E402
from traj_cnn.runtime.trajectory_decision import decide  # noqa: E402
from traj_cnn.runtime.utterance_detector import DetectorConfig  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.runtime.word_gate import WordNetwork  # noqa: E402
from traj_cnn.training.embedding_training import (  # noqa: E402
    ClipSet,
    EmbeddingCache,
    EmbeddingTrainConfig,
    cap_per_speaker_word,
    default_cache_dir,
    load_set,
    predict_set,
    speaker_folds,
    train_head,
)
from traj_cnn.training.metrics import trajectory_metrics  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
REAL_DIRS = [SHARED / n for n in ("speech_commands_real", "speech_commands_more",
                                  "audiomnist_digits", "felixchen_digits")]
SYNTH_DIRS = [REPO.parent / "synth_commands", REPO.parent / "synth_broad"]
NEGATIVE_DIRS = [REPO.parent / "synth_neg_broad", REPO.parent / "synth_neg_near"]  # round 2e
HELDOUT_DIR = REPO.parent / "synth_heldout_words"
SINGLE_VOICE_CAP = 8  # clips per speaker and word (the one-speaker folder; README: protocol)
REAL_VARIANTS = 2  # augmented placements per real clip, as the shipped recipe
MOVING = ("zero", "one", "two", "three", "four", "on")
RELAXED_WORDS = ("five", "off")
RESULTS = pathlib.Path(__file__).resolve().parent / "results"


@dataclasses.dataclass
class Lever:
    """One head to cross-validate."""

    what: str
    kind: str  # "regressor" | "posterior"
    use_word: bool = False
    ce_weight: float = 1.0
    epochs: int = 20
    word_crop: str = "central"  # which 1.5 s of the span the word network reads
    real_weight: float = 3.0
    dropout: float = 0.2
    members: int = 1  # heads trained from different seeds, their trajectories averaged
    extra_synth: bool = False  # round 2e's two negative corpora join the TTS training data
    relaxed_offset: float = 0.0  # taken off the relaxed logit when deciding (round 2d/2e)


LEVERS = {
    "regressor": Lever("the shipped recipe: temporal-conv regressor on the map", "regressor"),
    "posterior_map": Lever("word posterior x table on the map (MSE + CE)", "posterior"),
    "posterior_map_mse": Lever("word posterior x table on the map, MSE only", "posterior",
                               ce_weight=0.0),
    "posterior_both": Lever("word posterior x table on the map and the word embedding",
                            "posterior", use_word=True),
    "posterior_both_end": Lever("posterior_both, the word network on the span's newest 1.5 s",
                                "posterior", use_word=True, word_crop="end"),
    # round 2c (README.md): recipe variants of the end crop, screened by plain CV
    "end_epochs40": Lever("posterior_both_end, 40 epochs", "posterior", use_word=True,
                          word_crop="end", epochs=40),
    "end_real_weight6": Lever("posterior_both_end, real clips weighted 6 (not 3)",
                              "posterior", use_word=True, word_crop="end", real_weight=6.0),
    "end_ce3": Lever("posterior_both_end, cross-entropy weight 3", "posterior",
                     use_word=True, word_crop="end", ce_weight=3.0),
    "end_dropout4": Lever("posterior_both_end, dropout 0.4 (not 0.2)", "posterior",
                          use_word=True, word_crop="end", dropout=0.4),
    "end_ens3": Lever("posterior_both_end, mean trajectory of 3 heads (seeds)", "posterior",
                      use_word=True, word_crop="end", members=3),
    # round 2e's shipped recipe (README.md), here for its grid-phase figures
    "negatives_b1": Lever("end_dropout4 + the two negative corpora, relaxed offset 1",
                          "posterior", use_word=True, word_crop="end", dropout=0.4,
                          extra_synth=True, relaxed_offset=1.0),
}


# --------------------------------------------------------------------------------------
# Data


PHASES = (0, 320, 640, 960)  # grid offsets in samples: 0, 20, 40 (evaluation), 60 ms


def phase_sets(real: ClipSet, cache: EmbeddingCache, network: WordNetwork | None,
               crop: str = "central", offsets: tuple[int, ...] = PHASES) -> dict[int, ClipSet]:
    """A set's evaluation placements with the 80 ms grid at each of ``offsets``."""
    out = {}
    for offset in offsets:
        digest = hashlib.sha256(f"phase|{offset}|{cache._digest}".encode() + (
            b"" if crop == "central" else f"|{crop}".encode())
            + (b"" if cache.detector == DetectorConfig() else repr(cache.detector).encode()))
        for clip in real.clips:
            digest.update(f"\n{clip_fingerprint(clip)}".encode())
        path = default_cache_dir() / f"phase-{digest.hexdigest()[:24]}.npz"
        if path.is_file():
            stored = np.load(path)
            maps, vectors = stored["maps"], stored["vectors"]
        else:
            spans = [place_clip(w, 16, cache.detector, grid_offset=offset)[0]
                     for w in load_waveforms(real.clips).astype(np.float64)]
            maps = np.concatenate([cache.front_end.embed_numpy(np.stack(spans[i:i + 64]))
                                   for i in range(0, len(spans), 64)]).astype(np.float16)
            vectors = (network.embed(spans, crop).astype(np.float16) if network is not None
                       else np.zeros((len(spans), 1), np.float16))
            np.savez(path, maps=maps, vectors=vectors)
        out[offset] = ClipSet(real.clips, maps[None], real.synthetic,
                              vectors[None] if network is not None else None)
    return out


def load_features(with_words: bool, crop: str = "central", hangover_ms: float | None = None,
                  extra_synth: bool = False, real_variants: int = REAL_VARIANTS,
                  synth_variants: int = 0
                  ) -> tuple[ClipSet, ClipSet, ClipSet, EmbeddingCache, WordNetwork | None]:
    """Real (capped, 1 + ``real_variants`` placements), TTS (1 + ``synth_variants``; with
    round 2e's negatives when ``extra_synth``) and held-out TTS features, placed by the
    default detector or by one with another end-of-speech hangover."""
    real_clips = cap_per_speaker_word(
        [c for d in REAL_DIRS for c in SpeechCommandsFolder(d).split("all")], SINGLE_VOICE_CAP)
    synth_clips = [c for d in SYNTH_DIRS + (NEGATIVE_DIRS if extra_synth else [])
                   for c in SpeechCommandsFolder(d).split("all")]
    heldout_clips = SpeechCommandsFolder(HELDOUT_DIR).split("all")
    bank = SpeechCommandsFolder(REAL_DIRS[0]).background_noise()
    front_end = load_wheel_front_end()
    detector = None if hangover_ms is None else DetectorConfig(hangover_ms=hangover_ms)
    cache = EmbeddingCache(front_end, default_cache_dir(), bank, 0, True, detector=detector)
    network = WordNetwork() if with_words else None
    real = load_set(cache, real_clips, real_variants, False, "real", network, crop)
    synth = load_set(cache, synth_clips, synth_variants, True, "synthetic", network, crop)
    heldout = load_set(cache, heldout_clips, 0, True, "held-out synthetic", network, crop)
    return real, synth, heldout, cache, network


# --------------------------------------------------------------------------------------
# Training: the product's own trainer


def train_lever(train: ClipSet, vocabulary, lever: Lever, seed: int):
    """Train ``lever`` with ``embedding_training.train_head``; returns predict(set)."""
    config = EmbeddingTrainConfig(
        data_dirs=[], out_dir=RESULTS, epochs=lever.epochs, clips_per_epoch=4000,
        real_variants=REAL_VARIANTS, progress=False,
        head="temporal_conv" if lever.kind == "regressor" else "posterior",
        word_network=lever.use_word, ce_weight=lever.ce_weight, word_crop=lever.word_crop,
        real_weight=lever.real_weight, dropout=lever.dropout,
        relaxed_offset=lever.relaxed_offset)
    config.validate()
    members = [train_head(train, vocabulary, config, seed + 1000 * m, lambda _m: None)[:2]
               for m in range(lever.members)]
    return lambda clip_set: np.mean(
        [predict_set(model, normaliser, clip_set, 16) for model, normaliser in members], axis=0)


# --------------------------------------------------------------------------------------
# Scoring: the node's decision


def decisions(outputs: np.ndarray, vocabulary, max_distance: float = 0.4
              ) -> tuple[list[str | None], np.ndarray]:
    """Per clip: the decided word (None = relaxed) and the published trajectory."""
    words, published = [], []
    for output in outputs:
        d = decide(output, vocabulary, max_distance=max_distance, on_uncertain="relax")
        words.append(d.nearest_word if d.decision == "command" else None)
        published.append(d.published)
    return words, np.stack(published)


def score(outputs: np.ndarray, clip_set: ClipSet, vocabulary, max_distance: float = 0.4
          ) -> dict:
    """Per-word accuracy, moving-command accuracy, false activations by kind, RMSE."""
    truth = clip_set.words
    decided, published = decisions(outputs, vocabulary, max_distance)
    moves = np.any(published > 0.5, axis=1)
    per_word = {}
    for word in (*MOVING, *RELAXED_WORDS):
        index = [i for i, w in enumerate(truth) if w == word]
        if not index:
            continue
        if word in MOVING:
            right = [decided[i] == word for i in index]
        else:
            right = [not moves[i] for i in index]
        per_word[word] = {"clips": len(index), "right": int(sum(right))}
        if word in MOVING:  # what the wrong ones became (None: the hand relaxed)
            wrong = [str(decided[i]) for i in index if decided[i] != word]
            per_word[word]["became"] = {w: wrong.count(w) for w in sorted(set(wrong))}
    moving = [i for i, w in enumerate(truth) if w in MOVING]
    others = np.array([w not in vocabulary for w in truth])
    sc = others & np.array([w in SPEECH_COMMANDS_OTHER_WORDS for w in truth])
    silence = np.array([w == SILENCE_FOLDER for w in truth])
    resembling = np.array([resembles_command(w) for w in truth])
    everyday = others & ~sc & ~silence & ~resembling

    def rate(mask: np.ndarray) -> float | None:
        return float(moves[mask].mean()) if mask.any() else None

    targets = np.stack([vocabulary.trajectory(w) for w in truth])
    metrics = trajectory_metrics(outputs, targets, truth, vocabulary)
    return {
        "clips": len(truth),
        "moving_command_accuracy": (float(np.mean([decided[i] == truth[i] for i in moving]))
                                    if moving else None),
        "per_word": per_word,
        "false_activation_speech_commands": rate(sc),
        "false_activation_everyday": rate(everyday),
        "false_activation_resembling": rate(others & resembling),
        "false_activation_silence": rate(others & silence),
        "paper_weighted_rmse": metrics["paper_weighted_rmse"],
        "fired_on": sorted({truth[i] for i in np.flatnonzero(moves & others)})[:40],
    }


def summary(reports: list[dict]) -> dict:
    """Mean and std over folds, and per-word accuracy pooled over folds."""
    out = {}
    for key in ("moving_command_accuracy", "false_activation_speech_commands",
                "false_activation_everyday", "false_activation_resembling",
                "paper_weighted_rmse"):
        values = [r[key] for r in reports if r.get(key) is not None]
        out[key] = {"mean": float(np.mean(values)) if values else None,
                    "std": float(np.std(values)) if values else None}
    pooled = {}
    for report in reports:
        for word, counts in report["per_word"].items():
            entry = pooled.setdefault(word, {"clips": 0, "right": 0})
            entry["clips"] += counts["clips"]
            entry["right"] += counts["right"]
            for became, n in counts.get("became", {}).items():
                entry.setdefault("became", {})
                entry["became"][became] = entry["became"].get(became, 0) + n
    out["per_word"] = {w: {**c, "accuracy": c["right"] / c["clips"]} for w, c in pooled.items()}
    if all("phases" in r for r in reports) and reports:
        means = {o: float(np.mean([r["phases"][o] for r in reports]))
                 for o in reports[0]["phases"]}
        out["phases"] = {"moving_command_accuracy_by_offset": means,
                         "spread": max(means.values()) - min(means.values()),
                         "flip_rate": float(np.mean([r["phase_flip_rate"] for r in reports])),
                         "two_phase_accuracy": float(np.mean(
                             [r["two_phase"]["moving_command_accuracy"] for r in reports])),
                         "two_phase_flip_rate": float(np.mean(
                             [r["two_phase"]["flip_rate"] for r in reports])),
                         "single_flip_rate_20ms": float(np.mean(
                             [r["two_phase"]["single_flip_rate"] for r in reports]))}
    return out


def main() -> int:
    """Cross-validate the levers named on the command line; write the JSON and table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levers", default=",".join(LEVERS))
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--only-folds", type=int, default=None)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "levers.json")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--hangover-ms", type=float, default=None,
                        help="place every span with this end-of-speech hangover (default: "
                             "the detector's 250 ms)")
    parser.add_argument("--phases", action="store_true",
                        help="also score the real clips with the grid at 0/20/40/60 ms")
    args = parser.parse_args()
    if args.hangover_ms is not None and not 10.0 <= args.hangover_ms <= 5000.0:
        parser.error("--hangover-ms must be in [10, 5000] ms, as the node's vad_hangover_ms")
    names = [n.strip() for n in args.levers.split(",") if n.strip()]
    unknown = [n for n in names if n not in LEVERS]
    if unknown:
        parser.error(f"unknown levers {unknown}; known: {', '.join(LEVERS)}")
    torch.set_num_threads(args.threads)
    with_words = any(LEVERS[n].use_word for n in names)
    crops = {LEVERS[n].word_crop for n in names if LEVERS[n].use_word}
    if len(crops) > 1:
        parser.error("run levers of different word crops one at a time")
    crop = crops.pop() if crops else "central"
    extra = {LEVERS[n].extra_synth for n in names}
    if len(extra) > 1:
        parser.error("run levers with and without round 2e's negatives one at a time")
    real, synth, heldout, cache, network = load_features(with_words, crop, args.hangover_ms,
                                                         extra.pop())
    phases = phase_sets(real, cache, network, crop) if args.phases else {}
    vocabulary = load_vocabulary()
    folds = speaker_folds(real.clips, args.folds, 0)
    results = json.loads(args.out.read_text()) if args.out.is_file() else {"levers": {}}
    results["protocol"] = {
        "real_clips": len(real.clips),
        "real_speakers": len({c.speaker for c in real.clips}),
        "tts_training_clips": len(synth.clips),
        "heldout_tts_clips": len(heldout.clips),
        "folds": args.folds, "machine": platform.processor() or platform.machine(),
        "hangover_ms": cache.detector.hangover_ms,
    }
    for name in names:
        lever = LEVERS[name]
        started = time.monotonic()
        real_reports, heldout_reports = [], []
        run = args.folds if args.only_folds is None else min(args.only_folds, args.folds)
        for fold in range(run):
            train = ClipSet.join([real.subset(np.flatnonzero(folds != fold)), synth])
            test = real.subset(np.flatnonzero(folds == fold))
            predict = train_lever(train, vocabulary, lever, fold)
            real_reports.append(score(predict(test), test, vocabulary))
            heldout_reports.append(score(predict(heldout), heldout, vocabulary))
            if phases:
                index = np.flatnonzero(folds == fold)
                decided = {}
                for offset, phase_set in phases.items():
                    subset = phase_set.subset(index)
                    outputs = predict(subset)
                    real_reports[-1].setdefault("phases", {})[str(offset)] = score(
                        outputs, subset, vocabulary)["moving_command_accuracy"]
                    decided[offset] = decisions(outputs, vocabulary)[0]
                moving = [i for i, c in enumerate(test.clips) if c.word in MOVING]
                flips = [i for i in moving if len({decided[o][i] for o in PHASES}) > 1]
                real_reports[-1]["phase_flip_rate"] = len(flips) / max(1, len(moving))
                # deciding on the mean of two grids 40 ms apart: does it steady the decision?
                pairs = {}
                for a, b in ((0, 640), (320, 960)):
                    mean = 0.5 * (predict(phases[a].subset(index))
                                  + predict(phases[b].subset(index)))
                    pairs[a] = (score(mean, test, vocabulary)["moving_command_accuracy"],
                                decisions(mean, vocabulary)[0])
                real_reports[-1]["two_phase"] = {
                    "moving_command_accuracy": pairs[0][0],
                    # one grid, 20 ms apart (the same shift as between the two pairs)
                    "single_flip_rate": float(np.mean([
                        sum(decided[a][i] != decided[b][i] for i in moving) / max(1, len(moving))
                        for a, b in ((0, 320), (640, 960))])),
                    "flip_rate": sum(pairs[0][1][i] != pairs[320][1][i] for i in moving)
                    / max(1, len(moving))}
            r, h = real_reports[-1], heldout_reports[-1]
            print(f"{name} fold {fold + 1}/{args.folds}: moving {r['moving_command_accuracy']:.3f}"
                  f", FA SC {r['false_activation_speech_commands']:.4f}, FA everyday TTS "
                  f"{h['false_activation_everyday']:.4f}", file=sys.stderr, flush=True)
        results["levers"][name] = {
            "what": lever.what, "lever": dataclasses.asdict(lever), "folds_run": run,
            "real": {"summary": summary(real_reports), "per_fold": real_reports},
            "heldout_tts": {"summary": summary(heldout_reports), "per_fold": heldout_reports},
            "seconds": time.monotonic() - started,
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    write_table(results, args.out.with_suffix(".md"))
    return 0


def pct(entry: dict) -> str:
    """A fraction's fold mean ± std in per cent."""
    if entry["mean"] is None:
        return "-"
    return f"{100 * entry['mean']:.1f} ± {100 * entry['std']:.1f}"


def write_table(results: dict, path: pathlib.Path) -> None:
    """The CV table (every lever) and the per-word table."""
    lines = ["| lever | what | folds | moving commands % | FA Speech Commands unknown % | "
             "FA held-out TTS everyday % | held-out TTS moving % | paper-weighted RMSE | "
             "grid phase: accuracy spread / decisions changed % |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, entry in results["levers"].items():
        r, h = entry["real"]["summary"], entry["heldout_tts"]["summary"]
        rmse = r["paper_weighted_rmse"]
        phase = (f"{100 * r['phases']['spread']:.1f} / {100 * r['phases']['flip_rate']:.1f}"
                 if "phases" in r else "-")
        lines.append(f"| {name} | {entry['what']} | {entry['folds_run']} | "
                     f"{pct(r['moving_command_accuracy'])} | "
                     f"{pct(r['false_activation_speech_commands'])} | "
                     f"{pct(h['false_activation_everyday'])} | "
                     f"{pct(h['moving_command_accuracy'])} | "
                     f"{rmse['mean']:.3f} ± {rmse['std']:.3f} | {phase} |")
    words = [*MOVING, *RELAXED_WORDS]
    lines += ["", "Per word, real CV clips pooled over folds (five/off: right = the hand "
              "stays relaxed):", "", "| lever | " + " | ".join(words) + " |",
              "|---|" + "---:|" * len(words)]
    for name, entry in results["levers"].items():
        per = entry["real"]["summary"]["per_word"]
        lines.append(f"| {name} | " + " | ".join(
            f"{per[w]['accuracy']:.2f}" if w in per else "-" for w in words) + " |")
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
