"""Per-decision compute of a checkpoint as the node runs it at a word's end.

The node has the embedding map already (one embedding per 80 ms as audio arrives), so a
decision is the head, plus the word network on the audio span when the head reads it.
One torch and one onnxruntime thread, batch of one, after a warm-up.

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
from traj_cnn.runtime.inference import TrajectoryPredictor  # noqa: E402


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
    spans = predictor.placed_spans(load_waveforms(clips).astype(np.float64))
    maps = predictor.front_end.embed_numpy(spans)
    load_before = os.getloadavg()
    times = []
    for i in range(len(maps) + 20):
        j = i % len(maps)
        started = time.perf_counter()
        predictor.predict_features(maps[j:j + 1], spans[j:j + 1] if predictor.needs_audio
                                   else None)
        if i >= 20:  # warm-up
            times.append((time.perf_counter() - started) * 1000.0)
    result = {
        "model": str(args.model or "shipped default"),
        "reads_word_network": predictor.needs_audio,
        "decisions": len(times),
        "p50_ms": float(np.percentile(times, 50)), "p95_ms": float(np.percentile(times, 95)),
        "p99_ms": float(np.percentile(times, 99)),
        "load_average_before": load_before, "load_average_after": os.getloadavg(),
        "cpus": os.cpu_count(),
    }
    print(json.dumps(result, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
