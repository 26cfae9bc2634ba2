"""Cross-validated levers of the pretrained-front-end regressor (the model card's CV table).

Every lever is scored by the same 5-fold speaker-grouped cross-validation over all of
../shared/data/speech_commands_real (no speaker in two folds), with the held-out TTS
voices and words (../synth_heldout_words) scored by each fold's model and reported
apart. Nothing here looks at a test split to choose: the shipped model's settings are
the best CV mean. The corpora come from scripts/make_training_corpora.sh.

    .venv/bin/python experiments/frontend/frontend_levers.py [--levers NAME,...] [--folds 5]

Writes experiments/frontend/results/frontend_levers.json and .md. The embedding maps are cached
(~/.cache/speech-hand/embeddings), so a rerun only trains heads.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "src" / "traj_cnn"))

from traj_cnn.training.embedding_training import (  # noqa: E402
    EmbeddingTrainConfig,
    cross_validate,
    default_cache_dir,
    load_data,
)

REAL = REPO.parent / "shared" / "data" / "speech_commands_real"
CORPORA = REPO.parent
BASE = dict(epochs=20, clips_per_epoch=4000, real_variants=2, synth_variants=0)
# name -> (overrides of the base configuration, which data it trains on, what it shows)
LEVERS: dict[str, tuple[dict, str, str]] = {
    "tconv_real_only_clean": ({"real_variants": 0}, "real",
                              "temporal-conv head, real clips only, no augmentation"),
    "tconv_real_only_aug": ({}, "real", "temporal-conv head, real clips only, augmented"),
    "tconv_all_aug": ({}, "all", "+ TTS commands, 4,082 TTS unknown words, TTS silence"),
    "tconv_all_clean": ({"real_variants": 0}, "all", "the same without augmentation"),
    "tconv_all_aug_aux": ({"aux_weight": 0.5}, "all", "+ auxiliary word cross-entropy"),
    "tconv_all_aug_k10": ({"embedding_frames": 10}, "all",
                          "context: 10 embeddings (1.5 s) instead of 16 (1.98 s)"),
    "classifier_table": ({"objective": "classifier"}, "all",
                         "peer: softmax word classifier on the same trunk, then the table"),
    "table1_on_map": ({"head": "table1", "epochs": 6, "learning_rate": 1e-3}, "all",
                      "the paper's Table I CNN on the embedding map (geometry_for scaled; "
                      "6 epochs: its steps cost 20x the head's here)"),
}


def data_dirs(kind: str) -> list[pathlib.Path]:
    """The training folders of a lever."""
    if kind == "real":
        return [REAL]
    return [REAL, CORPORA / "synth_commands", CORPORA / "synth_broad"]


def main() -> int:
    """Run the levers named on the command line (all by default)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levers", default=",".join(LEVERS))
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--only-folds", type=int, default=None,
                        help="score only the first N folds of the split (costly levers)")
    parser.add_argument("--out", type=pathlib.Path,
                        default=pathlib.Path(__file__).parent / "results" / "frontend_levers.json")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(2)
    results = json.loads(args.out.read_text()) if args.out.is_file() else {"levers": {}}
    loaded: dict[tuple, object] = {}
    for name in [n.strip() for n in args.levers.split(",") if n.strip()]:
        overrides, kind, what = LEVERS[name]
        config = EmbeddingTrainConfig(
            data_dirs=data_dirs(kind), out_dir=REPO / "out" / "levers" / name,
            heldout_dirs=[CORPORA / "synth_heldout_words"], cv_folds=args.folds,
            cache_dir=default_cache_dir(), progress=False, **{**BASE, **overrides})
        config.validate()
        key = (kind, config.real_variants, config.synth_variants, config.use_synth_commands)
        if key not in loaded:
            loaded[key] = load_data(config, log=print)
        started = time.monotonic()
        report = cross_validate(config, loaded[key], log=lambda m: print(m, flush=True),
                                folds_to_run=args.only_folds)
        summary = report["real"]["summary"]
        held = report["heldout_synthetic"]["summary"]
        results["levers"][name] = {
            "what": what,
            "config": {k: (str(v) if isinstance(v, pathlib.Path) else v)
                       for k, v in dataclasses.asdict(config).items()
                       if k not in ("data_dirs", "heldout_dirs", "out_dir", "cache_dir")},
            "trains_on": kind,
            "folds_run": report["folds_run"],
            "real_cv": summary,
            "heldout_synthetic": held,
            "seconds": time.monotonic() - started,
        }
        print(f"{name}: paper-weighted {summary['paper_weighted_rmse']['mean']:.4f} "
              f"command acc {summary['command_accuracy']['mean']:.3f} "
              f"FA {summary['false_activation_rate']['mean']:.4f}", flush=True)
        results["machine"] = {"cpu": platform.processor() or platform.machine(),
                              "cores": os.cpu_count(), "load": os.getloadavg(),
                              "torch_threads": torch.get_num_threads()}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
        write_markdown(results, args.out.with_suffix(".md"))
    return 0


def _cell(stat: dict) -> str:
    if stat.get("mean") is None:
        return "n/a"
    return f"{stat['mean']:.3f} ± {stat['std']:.3f}" if "std" in stat and stat[
        "std"] is not None else f"{stat['mean']:.3f}"


def write_markdown(results: dict, path: pathlib.Path) -> None:
    """The card's CV table."""
    lines = [
        "| lever | what | folds | real CV: paper-weighted RMSE | command acc. | false act. "
        "| held-out TTS: command acc. | FA everyday words | FA resembling a command |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, row in results["levers"].items():
        real, held = row["real_cv"], row["heldout_synthetic"]
        lines.append(
            f"| {name} | {row['what']} | {row.get('folds_run', 5)} of 5 | "
            f"{_cell(real['paper_weighted_rmse'])} | "
            f"{_cell(real['command_accuracy'])} | {_cell(real['false_activation_rate'])} | "
            f"{_cell(held['command_accuracy'])} | "
            f"{_cell(held['false_activation_everyday_words'])} | "
            f"{_cell(held['false_activation_resembling_a_command'])} |")
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
