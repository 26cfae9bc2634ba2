"""Pool `experiments/personalize/personalize_new_word.py --nested` runs into one selection record.

A selection stage compares several settings on the nested protocol; each run writes its
own JSON. This reads them and writes, per setting, the pooled figures (new word right,
command and false-activation change in points, worst outer fold) and the per-outer-fold
counts, so the model card's selection tables can be checked against one file:

    python experiments/personalize/personalize_selection_table.py --k 10 \
        --what "stage 4: ..." --chosen "shipped (no change)" \
        --out experiments/personalize/results/personalize_stage4_selection.json \
        "shipped=/tmp/s4/S.json" "ensemble 3=/tmp/s4/E3.json"

Each argument is ``NAME=RUN.json``; a row's flags are read from the run's own command.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import shlex
import sys

# flags every nested run of one stage shares (the rest of a command is the setting)
SHARED = {"--nested", "--folds", "--ks", "--draws", "--base-cache", "--out"}


def setting_flags(command: str) -> str:
    """The flags of a run's command other than the protocol's own."""
    words = shlex.split(command)[2:]
    kept, skip = [], False
    for word in words:
        if word.startswith("--"):
            skip = word in SHARED
            if not skip:
                kept.append(word)
        elif not skip:
            kept.append(word)
    return " ".join(kept)


def _rounded(value: float | None, scale: float, digits: int) -> float | None:
    """``value * scale`` rounded; None (JSON null) for a figure a run could not measure,
    written as null or, by runs before that was fixed, as NaN."""
    if value is None or math.isnan(value):
        return None
    return round(scale * value, digits)


def row_for(name: str, run: dict, k: str) -> dict:
    """One setting's pooled figures and per-outer-fold counts."""
    summary = run["summary"][k]
    folds = []
    for fold in run["folds"]:
        entries = fold["k"][k]
        folds.append({
            "outer_fold": fold["fold"], "scored_fold": fold["scored_fold"],
            "new_word_right": [e["new_word_right"] for e in entries],
            "new_word_clips": fold["test_new_word_clips"],
            "commands_right": [e["commands_right"] for e in entries],
            "command_clips": fold["test_command_clips"],
            "false_activations": [e["false_activations"] for e in entries],
            "relaxed_clips": fold["test_relaxed_clips"],
            "base_false_activations": round(fold["base"]["false_activation_rate"]
                                            * fold["test_relaxed_clips"]),
        })
    return {
        "name": name, "word": run["word"], "flags": setting_flags(run["command"]),
        "command": run["command"],
        "base_command_accuracy": round(summary["pooled_base_command_accuracy"], 4),
        "base_false_activation_rate": round(summary["pooled_base_false_activation_rate"], 4),
        "new_word_accuracy": round(summary["pooled_new_word_accuracy"], 4),
        "command_accuracy_change_pts": round(100 * summary["pooled_command_accuracy_change"],
                                             2),
        "worst_outer_fold_command_change_pts": round(
            100 * summary["worst_fold_command_accuracy_change"], 2),
        "false_activation_change_pts": round(100 * summary["pooled_false_activation_change"],
                                             2),
        "inner_new_word_accuracy": _rounded(summary["inner_new_word_accuracy"], 1, 4),
        "inner_false_activation_change_pts": _rounded(
            summary["inner_false_activation_change"], 100, 2),
        "relaxed_clips_pooled": round(summary["relaxed_clips_per_draw"]
                                      * summary["personalisations"]),
        "mean_seconds": round(summary["mean_seconds_total"], 1),
        "per_outer_fold": folds,
    }


def main() -> int:
    """Write the record; 0 on success, 2 on a run that is not nested or lacks k."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="NAME=RUN.json")
    parser.add_argument("--k", default="10")
    parser.add_argument("--what", required=True, help="the stage, its rule and outcome")
    parser.add_argument("--chosen", required=True)
    parser.add_argument("--out", type=pathlib.Path, required=True)
    args = parser.parse_args()
    rows = []
    for item in args.runs:
        name, _, path = item.rpartition("=")
        run = json.loads(pathlib.Path(path).read_text())
        if not run.get("nested") or args.k not in run["summary"]:
            print(f"{path}: not a nested run with k={args.k}", file=sys.stderr)
            return 2
        rows.append(row_for(name, run, args.k))
    record = {"what": args.what, "k": int(args.k), "chosen": args.chosen, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1, allow_nan=False) + "\n")
    for r in rows:
        print(f"{r['name']:<44} {r['word']:<5} right {r['new_word_accuracy']:.3f} "
              f"commands {r['command_accuracy_change_pts']:+.2f} "
              f"false act. {r['false_activation_change_pts']:+.2f} "
              f"worst {r['worst_outer_fold_command_change_pts']:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
