"""Per-decision compute of a checkpoint as the node runs it at a word's end.

The node has the embedding map already (one embedding per 80 ms as audio arrives), so a
decision is the head, plus the word network on the audio span when the head reads it,
once per grid the model decides on (one batched call). One torch and one onnxruntime
thread, after a warm-up. Also timed: the front end streaming 60 s of audio in 100 ms
chunks on the model's grids, the cost the node pays as audio arrives.

    .venv/bin/python experiments/round2/decision_latency.py [--model CKPT] [--decisions 300]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "src" / "traj_cnn"))

import torch  # noqa: E402
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms  # noqa: E402
from traj_cnn.runtime.embedding_feature import decision_grid_shifts  # noqa: E402
from traj_cnn.runtime.inference import TrajectoryPredictor  # noqa: E402
from traj_cnn.runtime.speech_embedding import StreamingEmbedder  # noqa: E402


def streaming_ms_per_second(predictor: TrajectoryPredictor, audio: np.ndarray) -> float:
    """Front-end milliseconds per second of audio, streamed in 100 ms chunks on the
    model's grids (the node's per-chunk work before any decision)."""
    embedders = [StreamingEmbedder(predictor.front_end, grid_shift=shift)
                 for shift in decision_grid_shifts(predictor.decision_grids)]
    started = time.perf_counter()
    for start in range(0, audio.size, 1600):
        for embedder in embedders:
            embedder.push(audio[start:start + 1600])
    return (time.perf_counter() - started) * 1000.0 / (audio.size / 16000)


def main() -> int:
    """Time ``--decisions`` decisions on real testing clips; print and write JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=pathlib.Path, help="checkpoint (default: shipped)")
    parser.add_argument("--decisions", type=int, default=300)
    parser.add_argument("--out", type=pathlib.Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    predictor = TrajectoryPredictor.from_checkpoint(args.model, num_threads=1)
    clips = SpeechCommandsFolder(REPO.parent / "shared" / "data" / "speech_commands_real"
                                 ).split("testing")[:args.decisions]
    grids = predictor.decision_grids
    waveforms = load_waveforms(clips).astype(np.float64)
    spans = predictor.placed_spans(waveforms, grids)
    maps = predictor.front_end.embed_numpy(spans)
    load_before = os.getloadavg()
    times = []
    for i in range(len(clips) + 20):
        j = grids * (i % len(clips))
        started = time.perf_counter()
        predictor.predict_features(maps[j:j + grids], spans[j:j + grids]
                                   if predictor.needs_audio else None, grids=grids)
        if i >= 20:  # warm-up
            times.append((time.perf_counter() - started) * 1000.0)
    stream = np.concatenate(list(waveforms))[:60 * 16000].astype(np.float32)
    streaming_ms_per_second(predictor, stream[:16000])  # warm-up
    result = {
        "model": str(args.model or "shipped default"),
        "reads_word_network": predictor.needs_audio,
        "decision_grids": grids,
        "decisions": len(times),
        "p50_ms": float(np.percentile(times, 50)), "p95_ms": float(np.percentile(times, 95)),
        "p99_ms": float(np.percentile(times, 99)),
        "front_end_ms_per_audio_second": streaming_ms_per_second(predictor, stream),
        "streamed_seconds": stream.size / 16000,
        "load_average_before": load_before, "load_average_after": os.getloadavg(),
        "cpus": os.cpu_count(),
    }
    print(json.dumps(result, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
