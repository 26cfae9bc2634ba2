"""Latency of the regressor and its peers on this CPU, all measured in one run.

    .venv/bin/python bench/latency.py [--windows 1000] [--dictation-utterances 300]

Per one-second window (real held-out clips, cycled): feature extraction
(``prepare_waveform`` + spectrogram + the recipe's feature, what the node runs before the
network), then the network forward pass alone (normalised input, batch of one, eval
mode) with 1 torch thread and with all cores, as p50/p95/p99 over ``--windows`` windows
after a warm-up; parameter and multiply-accumulate counts (``peers.mac_count``,
analytic per layer). The regressor is also timed as TorchScript (traced, frozen) after
checking it gives the eager outputs. PocketSphinx is timed per utterance decode (it
does its own feature extraction). Forward timings do not depend on the weights, so the
networks are built fresh at the recipe's input size (and the regressor also at Table I's
129 x 71). Writes bench/results/latency.json and latency.md. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from benchmark_inputs import (
    RESULTS_DIR,
    default_recipe,
    fmt,
    heldout_sets,
    machine_notes,
    write_json,
)
from peers.keyword_classifier import DSCNN, KeywordCNN, class_names
from peers.mac_count import total_macs
from peers.sphinx_recognizer import SphinxWordRecognizer
from traj_cnn.runtime.checkpoint import Checkpoint
from traj_cnn.runtime.features import FeatureConfig, features_from_power, power_spectrogram
from traj_cnn.runtime.features import prepare_waveform as prepare
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.model import TrajCNN
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.vocabulary import load_vocabulary

WARMUP = 30


def percentiles(samples_ms: list[float]) -> dict[str, float]:
    """p50/p95/p99, mean and count of a list of milliseconds."""
    values = np.asarray(samples_ms, dtype=np.float64)
    return {"p50_ms": float(np.percentile(values, 50)), "p95_ms": float(np.percentile(values, 95)),
            "p99_ms": float(np.percentile(values, 99)), "mean_ms": float(values.mean()),
            "n": int(values.size)}


def time_each(items: list[Any], step: Callable[[Any], Any]) -> dict[str, float]:
    """Run ``step`` on a few items to warm up, then time it on every item."""
    for item in items[:WARMUP]:
        step(item)
    samples = []
    for item in items:
        started = time.perf_counter_ns()
        step(item)
        samples.append((time.perf_counter_ns() - started) / 1e6)
    return percentiles(samples)


def forward_timings(model: torch.nn.Module, inputs: list[torch.Tensor],
                    thread_counts: list[int]) -> dict[str, dict[str, float]]:
    """Eval-mode forward of one input at a time, per torch thread count."""
    model.eval()
    timings = {}
    for threads in thread_counts:
        torch.set_num_threads(threads)
        with torch.inference_mode():
            timings[f"{threads}_thread"] = time_each(inputs, model)
    torch.set_num_threads(1)
    return timings


def torchscript(model: torch.nn.Module, example: torch.Tensor) -> torch.jit.ScriptModule:
    """Traced and frozen for inference; refuses one whose outputs differ from eager."""
    model.eval()
    with torch.inference_mode():
        eager = model(example)
    traced = torch.jit.freeze(torch.jit.trace(model, example))
    with torch.inference_mode():
        scripted = traced(example)
    if not torch.allclose(eager, scripted, atol=1e-5):
        raise RuntimeError("the TorchScript export changes the outputs; do not ship it")
    return traced


def main() -> int:
    """Measure everything, write the JSON and markdown."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--windows", type=int, default=1000)
    parser.add_argument("--dictation-utterances", type=int, default=300,
                        help="PocketSphinx dictation takes ~0.3 s a clip here")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR / "latency")
    args = parser.parse_args()
    torch.manual_seed(0)
    all_threads = os.cpu_count() or 1
    thread_counts = sorted({1, all_threads})

    recipe = default_recipe()
    feature = recipe.feature
    clips = np.concatenate([data.waveforms for data in heldout_sets(recipe)])
    rng = np.random.default_rng(0)
    picks = rng.choice(len(clips), size=args.windows, replace=len(clips) < args.windows)
    windows = [np.clip(np.rint(clips[i]), -32768, 32767).astype(np.int16) for i in picks]
    print(f"{len(windows)} windows from {len(clips)} held-out clips; recipe feature "
          f"{feature.name} {feature.shape}", flush=True)

    features: dict[str, Any] = {}
    feature_inputs: dict[tuple[int, int], list[torch.Tensor]] = {}
    table_one = FeatureConfig("log_spectrogram")
    for config in (feature, table_one) if feature != table_one else (feature,):
        def extract(window: np.ndarray, c: FeatureConfig = config) -> np.ndarray:
            return features_from_power(power_spectrogram(prepare(window, 16000)), c)

        torch.set_num_threads(1)
        features[f"{config.name} {config.shape[0]}x{config.shape[1]}"] = time_each(
            windows, extract)
        raw = np.stack([extract(window) for window in windows])
        normaliser = FeatureNormaliser.fit(raw, recipe.per_utterance
                                           if config == feature else "none")
        feature_inputs[config.shape] = [torch.from_numpy(normaliser.apply(x[None]))
                                        for x in raw]
        print(f"features {config.name}: {features[next(reversed(features))]}", flush=True)

    n_classes = len(class_names(load_vocabulary()))
    dropout = float(recipe.stages[0].get("dropout", 0.5))
    networks: list[tuple[str, torch.nn.Module, tuple[int, int]]] = []
    for width in (32, 128, 256):
        networks.append((f"regressor conv2={width}", TrajCNN(feature.shape, width, dropout),
                         feature.shape))
    if feature.shape != table_one.shape:
        networks.append(("regressor conv2=256, Table I 129x71", TrajCNN(), table_one.shape))
    networks.append(("CNN-trunk classifier", KeywordCNN(feature.shape, n_classes, 256, dropout),
                     feature.shape))
    networks.append(("DS-CNN classifier", DSCNN(feature.shape, n_classes, dropout=dropout),
                     feature.shape))

    models = []
    for name, network, shape in networks:
        inputs = feature_inputs[shape]
        row = {"name": name, "input": list(shape),
               "parameters": sum(p.numel() for p in network.parameters()),
               "macs": total_macs(network, shape),
               "forward": forward_timings(network, inputs, thread_counts)}
        if name.startswith("regressor conv2=256"):
            scripted = torchscript(network, inputs[0])
            row["torchscript_forward"] = forward_timings(scripted, inputs, thread_counts)
        models.append(row)
        print(f"{name}: {row['parameters']:,} params, {row['macs']:,} MACs, forward "
              f"{row['forward']}", flush=True)

    vocabulary = load_vocabulary()
    regressor = TrajCNN(feature.shape, 256, dropout).eval()
    raw = np.stack([features_from_power(power_spectrogram(prepare(w, 16000)), feature)
                    for w in windows[:200]])
    predictor = TrajectoryPredictor(Checkpoint(
        regressor, feature, FeatureNormaliser.fit(raw, recipe.per_utterance), vocabulary, {}),
        num_threads=1)
    in_process = time_each(windows, lambda window: predictor.predict(window, 16000))
    print(f"TrajectoryPredictor.predict (the node's inference_ms): {in_process}", flush=True)

    sphinx = {}
    torch.set_num_threads(1)
    for mode, count in (("keywords", args.windows), ("dictation", args.dictation_utterances)):
        recognizer = SphinxWordRecognizer(vocabulary, mode, 1e5)
        sphinx[mode] = time_each(windows[:count], recognizer.recognize)
        print(f"PocketSphinx {mode}: {sphinx[mode]}", flush=True)

    report = {"recipe_source": recipe.source, "feature": feature.to_dict(),
              "windows": len(windows), "thread_counts": thread_counts,
              "feature_extraction": features, "models": models, "pocketsphinx": sphinx,
              "regressor_predict_in_process": in_process,
              "onnx": "not measured: the onnx/onnxruntime packages are not installed "
                      "(optional; TorchScript covers the export path)",
              "machine": machine_notes()}
    write_json(args.out.with_suffix(".json"), report)
    args.out.with_suffix(".md").write_text(markdown(report))
    print(f"wrote {args.out.with_suffix('.json')} and .md")
    return 0


def _cell(timing: dict[str, float]) -> str:
    return f"{fmt(timing['p50_ms'], 2)} / {fmt(timing['p95_ms'], 2)} / {fmt(timing['p99_ms'], 2)}"


def markdown(report: dict[str, Any]) -> str:
    """Feature, network and PocketSphinx tables (ms as p50 / p95 / p99)."""
    threads = report["thread_counts"]
    lines = ["# Latency (ms, p50 / p95 / p99)", "",
             f"{report['windows']} one-second windows; {report['machine']['cpu']}, "
             f"{report['machine']['logical_cores']} logical cores, load average "
             f"{report['machine']['load_average_1_5_15']} at the end.", "",
             "| feature extraction (1 thread) | ms |", "|---|---:|"]
    for name, timing in report["feature_extraction"].items():
        lines.append(f"| {name} | {_cell(timing)} |")
    header = " | ".join(f"forward, {t} thread{'s' if t > 1 else ''}" for t in threads)
    lines += ["", f"| network | input | params | MACs | {header} |",
              "|---|---|---:|---:|" + "---:|" * len(threads)]
    for row in report["models"]:
        cells = " | ".join(_cell(row["forward"][f"{t}_thread"]) for t in threads)
        shape = "x".join(map(str, row["input"]))
        lines.append(f"| {row['name']} | {shape} | {row['parameters']:,} | {row['macs']:,} | "
                     f"{cells} |")
        if "torchscript_forward" in row:
            cells = " | ".join(_cell(row["torchscript_forward"][f"{t}_thread"]) for t in threads)
            lines.append(f"| {row['name']}, TorchScript (traced, frozen) | {shape} | "
                         f"{row['parameters']:,} | {row['macs']:,} | {cells} |")
    lines += ["", "Whole in-process regressor path, `TrajectoryPredictor.predict` (waveform -> "
              "feature -> normalisation -> conv2=256 forward -> clamp; what the node reports as "
              f"inference_ms), 1 thread: {_cell(report['regressor_predict_in_process'])} ms.",
              "", "| PocketSphinx, whole decode of one clip (1 thread) | n | ms |",
              "|---|---:|---:|"]
    for mode, timing in report["pocketsphinx"].items():
        lines.append(f"| {mode} | {timing['n']} | {_cell(timing)} |")
    lines += ["", f"ONNX: {report['onnx']}."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
