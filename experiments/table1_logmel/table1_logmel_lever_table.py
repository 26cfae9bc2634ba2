"""Collect the lever runs' eval JSONs into one table (markdown) and one JSON.

Each run folder holds what `speech-hand train` wrote plus three `speech-hand eval`
reports: ``real_validation.json`` and ``real_testing.json`` (the real Speech Commands
subset's speaker-hash splits) and ``synth_heldout.json`` (held-out synthetic voice
families, split all). Usage:

    python experiments/table1_logmel/table1_logmel_lever_table.py RUN_DIR... \
        --json experiments/table1_logmel/results/table1_logmel_levers.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

FIGURES = (("real_validation", "paper_weighted_rmse"), ("real_validation", "false_activation_rate"),
           ("real_testing", "rmse"), ("real_testing", "paper_weighted_rmse"),
           ("real_testing", "command_accuracy"), ("real_testing", "false_activation_rate"),
           ("synth_heldout", "paper_weighted_rmse"), ("synth_heldout", "command_accuracy"),
           ("synth_heldout", "false_activation_rate"))


def run_row(run: pathlib.Path) -> dict[str, object]:
    """The figures of one run folder, with the all-zero baseline of each."""
    row: dict[str, object] = {"run": run.name}
    summary = json.loads((run / "train_summary.json").read_text())
    row["best_epoch"] = summary["best_epoch"]
    row["epochs_run"] = summary["epochs_run"]
    row["training_seconds"] = round(summary["training_seconds"])
    row["argv"] = summary.get("argv", "")
    for report_name, key in FIGURES:
        report = json.loads((run / f"{report_name}.json").read_text())
        row[f"{report_name}.{key}"] = report[key]
        row[f"{report_name}.baseline_{key}"] = report[f"baseline_{key}"]
    return row


def markdown(rows: list[dict[str, object]]) -> str:
    """One line per run: model figure (all-zero figure in the header row)."""
    header = "| run | epoch kept / run | s | " + " | ".join(
        f"{name.replace('real_', '').replace('synth_heldout', 'synth h/o')} {key}"
        for name, key in FIGURES) + " |"
    lines = [header, "|" + "---|" * (3 + len(FIGURES))]
    if rows:
        lines.append("| all-zero output | | | " + " | ".join(
            f"{rows[0][f'{name}.baseline_{key}']:.4f}" for name, key in FIGURES) + " |")
    for row in rows:
        lines.append(f"| {row['run']} | {row['best_epoch']} / {row['epochs_run']} | "
                     f"{row['training_seconds']} | " + " | ".join(
                         f"{row[f'{name}.{key}']:.4f}" for name, key in FIGURES) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print the markdown table; write the rows as JSON with --json."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=pathlib.Path)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    rows = [run_row(run) for run in args.runs]
    print(markdown(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
