"""Training throughput on this CPU: clips per second per epoch, with and without the cache.

    .venv/bin/python bench/throughput.py [--threads 1 --threads 2]

Against the paper's figure: ~90 s per epoch over ~85k clips on a Jetson TX2 (~940
clips/s, its GPU). For the recipe's feature and for Table I exactly (129 x 71 log
spectrogram, conv2=256), one epoch of ``traj_cnn.training.table1_training.train`` on the
default model's stage-1 training data (synthetic + real x3):

- "cached features": no waveform augmentation, so the clean features come from the
  feature cache (``feature_cache``) and an epoch is only the network's work;
- "features per batch": `speech-hand train`'s default waveform augmentation (shift
  100 ms, gain 6 dB, background noise on half the clips), so every batch's spectrograms
  are computed afresh from the augmented waveforms (the default model's recipe trains
  without it, on cached features).

The epoch time is ``history.csv``'s ``epoch_seconds`` (it includes scoring the small
validation split). Also timed: building the cache once (WAV reading excluded) and
reading it back. Writes bench/results/throughput.json and .md. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import tempfile
import time
from typing import Any

from benchmark_inputs import RESULTS_DIR, default_recipe, fmt, machine_notes, write_json
from traj_cnn.datasets.augmentation import NO_AUGMENTATION, AugmentConfig
from traj_cnn.datasets.feature_cache import cached_features
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.training.table1_training import load_split, train

PAPER_SECONDS_PER_EPOCH = 90.0
PAPER_CLIPS_PER_EPOCH = 85_000
PAPER_CLIPS_PER_SECOND = PAPER_CLIPS_PER_EPOCH / PAPER_SECONDS_PER_EPOCH


def main() -> int:
    """Run the epochs, write JSON and markdown."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, action="append",
                        help="torch thread counts to measure (default: 1)")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR / "throughput")
    args = parser.parse_args()
    thread_counts = args.threads or [1]
    recipe = default_recipe()
    base = recipe.train_config(0, pathlib.Path("/nonexistent"))
    configurations = [("recipe", base.feature, base.conv2_channels)]
    if base.feature != FeatureConfig() or base.conv2_channels != 256:
        configurations.append(("Table I", FeatureConfig(), 256))

    rows: list[dict[str, Any]] = []
    cache_rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="speech-hand-throughput-") as scratch:
        cache = pathlib.Path(scratch) / "cache"
        folders = [SpeechCommandsFolder(d, *recipe.split_percent) for d in base.data_dirs]
        split = load_split(folders, "training")
        for label, feature, _ in configurations:
            started = time.perf_counter()
            cached_features(split.clips, split.waveforms, feature, cache)
            build = time.perf_counter() - started
            started = time.perf_counter()
            features = cached_features(split.clips, split.waveforms, feature, cache)
            float(features.sum())  # touch every page of the memory map
            read = time.perf_counter() - started
            cache_rows.append({"configuration": label, "feature": feature.to_dict(),
                               "clips": len(split.clips), "build_seconds": build,
                               "build_clips_per_second": len(split.clips) / build,
                               "read_seconds": read})
            print(f"cache {label}: built {len(split.clips)} clips in {build:.1f} s, read back "
                  f"in {read:.2f} s", flush=True)
        for threads in thread_counts:
            for label, feature, width in configurations:
                for mode in ("cached features", "features per batch"):
                    overrides: dict[str, Any] = {
                        "epochs": 1, "feature": feature, "conv2_channels": width,
                        "cache_dir": cache, "num_threads": threads}
                    overrides["augment"] = (NO_AUGMENTATION if mode == "cached features"
                                            else AugmentConfig())
                    config = recipe.train_config(0, pathlib.Path(scratch) / "run", **overrides)
                    result = train(config, log=lambda _message: None)
                    summary = json.loads(result.summary_json.read_text())
                    clips = summary["data"]["epoch_composition"]["clips_per_epoch"]
                    seconds = result.history[0]["epoch_seconds"]
                    rows.append({"configuration": label, "feature": feature.to_dict(),
                                 "conv2_channels": width, "mode": mode, "threads": threads,
                                 "clips_per_epoch": clips, "epoch_seconds": seconds,
                                 "clips_per_second": clips / seconds,
                                 "vs_paper_tx2": clips / seconds / PAPER_CLIPS_PER_SECOND})
                    print(f"{label} {feature.name} conv2={width}, {mode}, {threads} thread(s): "
                          f"{clips} clips in {seconds:.1f} s = {clips / seconds:.0f} clips/s",
                          flush=True)
    report = {"recipe_source": recipe.source,
              "paper": {"seconds_per_epoch": PAPER_SECONDS_PER_EPOCH,
                        "clips_per_epoch": PAPER_CLIPS_PER_EPOCH,
                        "clips_per_second": PAPER_CLIPS_PER_SECOND, "device": "Jetson TX2"},
              "epochs": rows, "feature_cache": cache_rows, "machine": machine_notes()}
    write_json(args.out.with_suffix(".json"), report)
    args.out.with_suffix(".md").write_text(markdown(report))
    print(f"wrote {args.out.with_suffix('.json')} and .md")
    return 0


def markdown(report: dict[str, Any]) -> str:
    """The epoch table and the cache table."""
    paper = report["paper"]
    lines = ["# Training throughput", "",
             f"Paper: ~{paper['seconds_per_epoch']:.0f} s per epoch over ~"
             f"{paper['clips_per_epoch']:,} clips on a {paper['device']} = "
             f"~{paper['clips_per_second']:.0f} clips/s. Here: {report['machine']['cpu']}, "
             f"{report['machine']['logical_cores']} logical cores, load average "
             f"{report['machine']['load_average_1_5_15']} at the end.", "",
             "| configuration | feature | conv2 | features | threads | clips/epoch | s/epoch | "
             "clips/s | x paper TX2 | 85k-clip epoch |",
             "|---|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for row in report["epochs"]:
        feature = row["feature"]
        name = feature["name"] + (f" {feature['n_mels']}" if feature["name"] != "log_spectrogram"
                                  else "")
        lines.append(f"| {row['configuration']} | {name} | {row['conv2_channels']} | "
                     f"{row['mode']} | {row['threads']} | {row['clips_per_epoch']:,} | "
                     f"{fmt(row['epoch_seconds'], 1)} | {row['clips_per_second']:.0f} | "
                     f"{fmt(row['vs_paper_tx2'], 2)} | "
                     f"{paper['clips_per_epoch'] / row['clips_per_second']:.0f} s |")
    lines += ["", "| feature cache | clips | build (s) | build clips/s | read back (s) |",
              "|---|---:|---:|---:|---:|"]
    for row in report["feature_cache"]:
        lines.append(f"| {row['configuration']} {row['feature']['name']} | {row['clips']:,} | "
                     f"{fmt(row['build_seconds'], 1)} | {row['build_clips_per_second']:.0f} | "
                     f"{fmt(row['read_seconds'], 2)} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
