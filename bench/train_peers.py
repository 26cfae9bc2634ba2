"""Train the regressor at second-conv widths 32/128/256 and the two classifier peers.

    .venv/bin/python bench/train_peers.py [--epochs N] [--only NAME ...]

Every run goes through the stages of ``benchmark_inputs.default_recipe`` (the shipped
default model's: synthetic + real, then fine-tuning on real) with one torch thread and,
if given, ``--epochs`` for every stage; the regressors through
``traj_cnn.training.table1_training.train`` and the classifiers through
``peers.keyword_training.train_classifier`` (same data, plan, augmentation,
normalisation, optimiser and epoch selection). Runs land in out/bench/<name>/stage<k>/
and a summary in bench/results/train_peers.json. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from benchmark_inputs import (
    CLASSIFIER_ARCHITECTURES,
    REGRESSOR_WIDTHS,
    RESULTS_DIR,
    RUNS_DIR,
    default_recipe,
    machine_notes,
    write_json,
)
from peers.keyword_training import train_classifier
from traj_cnn.datasets.feature_cache import default_cache_dir
from traj_cnn.training.table1_training import train

RUN_NAMES = (*(f"regressor-c{width}" for width in REGRESSOR_WIDTHS),
             *(f"classifier-{architecture}" for architecture in CLASSIFIER_ARCHITECTURES))


def main() -> int:
    """Train the chosen runs; print one line per run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, help="override the recipe's epoch count")
    parser.add_argument("--only", action="append", choices=RUN_NAMES, help="train only these")
    parser.add_argument("--summary", type=pathlib.Path, default=RESULTS_DIR / "train_peers.json")
    args = parser.parse_args()
    recipe = default_recipe()
    overrides = {"cache_dir": default_cache_dir()}
    if args.epochs:
        overrides["epochs"] = args.epochs
    summary_path = args.summary
    summary = (json.loads(summary_path.read_text()) if summary_path.is_file()
               else {"runs": {}})
    summary.update(recipe_source=recipe.source, recipe=recipe.describe(),
                   machine=machine_notes())
    for name in args.only or RUN_NAMES:
        started = time.monotonic()
        stages = []
        init = None
        for stage in range(len(recipe.stages)):
            out_dir = RUNS_DIR / name / f"stage{stage + 1}"
            if name.startswith("regressor-c"):
                width = int(name.removeprefix("regressor-c"))
                width_override = {"conv2_channels": width} if stage == 0 else {}
                config = recipe.train_config(stage, out_dir, init, **width_override,
                                             **overrides)
                result = train(config)
                init = result.checkpoint_path
            else:
                architecture = name.removeprefix("classifier-")
                config = recipe.train_config(stage, out_dir, init, **overrides)
                result = train_classifier(config, architecture)
                init = result.checkpoint_path
            best = result.history[result.best_epoch - 1]
            stages.append({"checkpoint": str(init), "epochs": config.epochs,
                           "best_epoch": result.best_epoch, "selected_by": config.select_by,
                           "best_validation": best})
            print(f"{name} stage {stage + 1}: kept epoch {result.best_epoch} of "
                  f"{config.epochs} (val {config.select_by} {best[config.select_by]:.4f})",
                  flush=True)
        seconds = time.monotonic() - started
        summary["runs"][name] = {"checkpoint": str(init), "stages": stages,
                                 "training_seconds": seconds, "torch_threads": 1}
        write_json(summary_path, summary)
        print(f"{name}: {seconds:.0f} s in all", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
