"""Time the word network per decision: what the node would pay to carry the word gate.

    .venv/bin/python bench/word_network_latency.py --out bench/results/word_network_latency.json

Why: stages 12-14 of the personalisation card put a word gate on EfficientWord-Net's
ResNet-50 (``bench/word_network.py``). The node does not run it today;
before it could, its cost per utterance has to be known. What is timed is
``WordNetwork.embed`` on one span, as a decision would call it: the central 1.5 s of the
utterance, the log filterbank, the ONNX network on onnxruntime's CPU provider, the
normalisation. Spans are the evaluation placements of the first --utterances clips (by
file name) of the data, the placement the gate was measured on. Each --threads setting
gets its own session, a warm-up of --warmup spans, then the timed ones, one at a time.
The load average before and after is recorded: run it on a quiet machine.

Writes the JSON to --out: per thread count the median, p95 and max milliseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.runtime.embedding_feature import place_clip
from traj_cnn.runtime.utterance_detector import DetectorConfig
from traj_cnn.training.embedding_training import EmbeddingTrainConfig
from word_network import WordNetwork, find_network

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main() -> int:
    """Time it; 0 on success, 2 on bad arguments, missing data or network."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=pathlib.Path,
                        default=ROOT.parent / "shared" / "data" / "speech_commands_real")
    parser.add_argument("--utterances", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=pathlib.Path,
                        default=ROOT / "bench" / "results" / "word_network_latency.json")
    args = parser.parse_args()
    if args.utterances < 1 or args.warmup < 0 or min(args.threads) < 1:
        print("--utterances and --threads need >= 1, --warmup >= 0", file=sys.stderr)
        return 2
    if not args.data.is_dir():
        print(f"no data at {args.data}; pass --data DIR", file=sys.stderr)
        return 2
    package_dir = find_network()
    if package_dir is None:
        return 2
    clips = sorted(SpeechCommandsFolder(args.data).split("all"), key=lambda c: c.path.name)
    clips = clips[:args.warmup + args.utterances]
    if len(clips) < args.warmup + args.utterances:
        print(f"only {len(clips)} clips in {args.data}", file=sys.stderr)
        return 2
    frames = EmbeddingTrainConfig(data_dirs=[args.data],
                                  out_dir=pathlib.Path("unused")).embedding_frames
    detector = DetectorConfig()
    spans = [place_clip(w, frames, detector)[0]
             for w in load_waveforms(clips).astype(np.float64)]
    load_before = os.getloadavg()
    timings = {}
    for threads in args.threads:
        network = WordNetwork(package_dir, threads)
        network.embed(spans[:args.warmup])
        ms = []
        for span in spans[args.warmup:]:
            started = time.perf_counter()
            network.embed([span])
            ms.append(1000.0 * (time.perf_counter() - started))
        timings[str(threads)] = {"median_ms": float(np.median(ms)),
                                 "p95_ms": float(np.percentile(ms, 95)),
                                 "max_ms": float(np.max(ms)), "utterances": len(ms)}
        print(f"{threads} thread(s): median {timings[str(threads)]['median_ms']:.1f} ms, "
              f"p95 {timings[str(threads)]['p95_ms']:.1f} ms", flush=True)
    result = {"command": "python bench/word_network_latency.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor(),
                          "load_average_before": load_before,
                          "load_average_after": os.getloadavg()},
              "network": str(package_dir.name) + "/resnet_50_arc", "threads": timings}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
