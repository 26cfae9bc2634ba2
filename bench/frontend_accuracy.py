"""The new front end's regressor beside its peers, and the latency of the new path.

Accuracy, real and synthetic apart:
- on the 5 CV folds of experiments/frontend/frontend_levers.py (speaker-grouped, all real
  clips):
  the regressor (the shipped recipe, lever ``tconv_all_aug``) and the classifier peer
  (softmax on the same trunk + table, ``classifier_table``) from frontend_levers.json,
  and CMU PocketSphinx free dictation -> table (no training, so its fold figures are
  its scores on each fold's clips);
- on the real testing split (never trained on by the shipped model) and the held-out
  TTS voices and words: the shipped default model and PocketSphinx.

Latency on one torch thread: the streaming front end per 100 ms chunk (it makes one
embedding per 80 ms) and the head per decision, p50/p95/p99 over many runs.

    .venv/bin/python bench/frontend_accuracy.py [--skip-sphinx]

Writes bench/results/frontend_accuracy.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src" / "traj_cnn"))

from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms  # noqa: E402
from traj_cnn.runtime.inference import TrajectoryPredictor  # noqa: E402
from traj_cnn.runtime.speech_embedding import StreamingEmbedder  # noqa: E402
from traj_cnn.training.embedding_training import (  # noqa: E402
    ClipSet,  # noqa: E402
    report_for,
    speaker_folds,
    summarise_folds,
)

REAL = REPO.parent / "shared" / "data" / "speech_commands_real"
HELDOUT = REPO.parent / "synth_heldout_words"
RESULTS = REPO / "bench" / "results"
LEVERS = REPO / "experiments" / "frontend" / "results" / "frontend_levers.json"  # the CV runs


def clip_set(clips, synthetic: bool) -> ClipSet:
    """A ClipSet without maps, for report_for."""
    return ClipSet(list(clips), np.zeros((1, len(clips), 1, 1), np.float16),
                   np.full(len(clips), synthetic))


def percentiles(values: list[float]) -> dict[str, float]:
    """p50/p95/p99 in ms."""
    array = np.asarray(values)
    return {f"p{q}": float(np.percentile(array, q)) for q in (50, 95, 99)} | {
        "n": int(array.size)}


def latency(predictor: TrajectoryPredictor, runs: int) -> dict[str, object]:
    """Streaming front end per 100 ms chunk and the head per decision, one thread."""
    import torch

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    audio = (rng.standard_normal(16000 * 30) * 1000).astype(np.int16)
    embedder = StreamingEmbedder(predictor.front_end)
    push = []
    for start in range(0, audio.size, 1600):
        t0 = time.perf_counter()
        embedder.push(audio[start:start + 1600])
        push.append((time.perf_counter() - t0) * 1000)
    frames = predictor.feature_config.embedding_frames
    head = []
    for _ in range(runs):
        t0 = time.perf_counter()
        embedding_map = embedder.window_ending(embedder.starts[-1] + 12512, frames)
        predictor.predict_features(embedding_map[None])
        head.append((time.perf_counter() - t0) * 1000)
    return {"frontend_per_100ms_chunk_ms": percentiles(push[5:]),
            "head_per_decision_ms": percentiles(head), "torch_threads": 1}


def main() -> int:
    """Score and time; write the results."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-sphinx", action="store_true")
    parser.add_argument("--runs", type=int, default=2000)
    parser.add_argument("--sphinx-heldout", action="store_true",
                        help="also decode the held-out TTS corpus with PocketSphinx (slow)")
    args = parser.parse_args()
    predictor = TrajectoryPredictor.from_checkpoint()
    vocabulary = predictor.vocabulary
    real = SpeechCommandsFolder(REAL).split("all")
    testing = [c for c in real if c.split == "testing"]
    heldout = SpeechCommandsFolder(HELDOUT).split("all") if HELDOUT.is_dir() else []
    out: dict[str, object] = {"load": os.getloadavg()}
    out["latency"] = latency(predictor, args.runs)
    print(json.dumps(out["latency"], indent=2), flush=True)

    def model_report(clips, synthetic):
        predictions = predictor.predict_waveforms(load_waveforms(clips).astype(np.float64))
        return report_for(predictions, clip_set(clips, synthetic), vocabulary)

    out["shipped_model"] = {"real_testing": model_report(testing, False)}
    if heldout:
        out["shipped_model"]["heldout_synthetic"] = model_report(heldout, True)
    levers = json.loads(LEVERS.read_text())["levers"]
    out["cv"] = {name: levers[name]["real_cv"] for name in ("tconv_all_aug", "classifier_table")
                 if name in levers}
    if not args.skip_sphinx:
        from peers.sphinx_recognizer import SphinxWordRecognizer

        sphinx = SphinxWordRecognizer(vocabulary, "dictation")
        started = time.monotonic()
        predictions = sphinx.trajectories(load_waveforms(real).astype(np.float64))
        folds = speaker_folds(real, 5, 0)
        per_fold = [report_for(predictions[folds == f], clip_set(
            [c for c, g in zip(real, folds, strict=True) if g == f], False), vocabulary)
            for f in range(5)]
        out["cv"]["pocketsphinx_dictation"] = summarise_folds(per_fold)
        test_mask = np.array([c.split == "testing" for c in real])
        out["pocketsphinx_dictation"] = {
            "real_testing": report_for(predictions[test_mask], clip_set(testing, False),
                                       vocabulary),
            "seconds_all_real": time.monotonic() - started}
        if heldout and args.sphinx_heldout:
            held_predictions = sphinx.trajectories(load_waveforms(heldout).astype(np.float64))
            out["pocketsphinx_dictation"]["heldout_synthetic"] = report_for(
                held_predictions, clip_set(heldout, True), vocabulary)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "frontend_accuracy.json").write_text(json.dumps(out, indent=2) + "\n")
    (RESULTS / "frontend_accuracy.md").write_text(markdown(out))
    print(markdown(out))
    return 0


def _f(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def markdown(out: dict) -> str:
    """The README/card tables."""
    lines = ["| approach | real CV paper-weighted RMSE | command acc. | false act. |",
             "|---|---:|---:|---:|"]
    for name, summary in out["cv"].items():
        lines.append(f"| {name} | {_f(summary['paper_weighted_rmse']['mean'])} ± "
                     f"{_f(summary['paper_weighted_rmse']['std'])} | "
                     f"{_f(summary['command_accuracy']['mean'])} ± "
                     f"{_f(summary['command_accuracy']['std'])} | "
                     f"{_f(summary['false_activation_rate']['mean'])} ± "
                     f"{_f(summary['false_activation_rate']['std'])} |")
    lines += ["", "| approach | set | paper-weighted RMSE | command acc. | false act. "
              "| FA everyday words | FA resembling |", "|---|---|---:|---:|---:|---:|---:|"]
    for name in ("shipped_model", "pocketsphinx_dictation"):
        for subset, report in out.get(name, {}).items():
            if not isinstance(report, dict):
                continue
            relaxed = report["relaxed"]
            lines.append(
                f"| {name} | {subset} | {_f(report['paper_weighted_rmse'])} | "
                f"{_f(report['command_accuracy'])} | {_f(report['false_activation_rate'])} | "
                f"{_f(relaxed['everyday_words']['false_activation_rate'])} | "
                f"{_f(relaxed['resembling_a_command']['false_activation_rate'])} |")
    lat = out["latency"]
    lines += ["", "| one thread | p50 ms | p95 ms | p99 ms |", "|---|---:|---:|---:|"]
    for key in ("frontend_per_100ms_chunk_ms", "head_per_decision_ms"):
        v = lat[key]
        lines.append(f"| {key} | {v['p50']:.2f} | {v['p95']:.2f} | {v['p99']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
