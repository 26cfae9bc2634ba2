"""Plot every nested personalisation setting as (false-activation rise, new word right).

Each selection stage (``results/personalize_stage*_selection.json``, written by
``personalize_selection_table.py``) holds, per setting, the pooled nested figures
of a word ("yes" or "stop", 10 takes). One panel per word: every setting as a point, the
shipped default of each stage marked, and #19's target region (new word >= 85 %, false
activations up by <= 0.5 points) shaded. It shows what a selection table cannot at a
glance: whether a setting moved the trade-off between hearing the new word and firing
on words nobody trained, or only slid along it.

    python experiments/personalize/personalize_frontier_plot.py --label "NAME=TEXT" ...

(the card gives the labels it was drawn with); a star is the row each stage chose.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "personalize" / "results"
TARGET_RIGHT = 0.85
TARGET_FALSE_ACTIVATION_PTS = 0.5
# the stage files the card names, in order (stages 2 and 3 predate the per-row word: "yes")
STAGE_FILES = {"personalize_nested_selection.json": "stage 2",
               "personalize_relaxed_selection.json": "stage 3",
               "personalize_stage4_selection.json": "stage 4",
               "personalize_stage5_selection.json": "stage 5",
               "personalize_stage5b_selection.json": "stage 5b",
               "personalize_stage6_selection.json": "stage 6",
               "personalize_stage7_selection.json": "stage 7",
               "personalize_stage8_selection.json": "stage 8"}


def load_rows(paths: list[pathlib.Path]) -> list[dict]:
    """Every row of the stage files, tagged with its stage file's name; a row that repeats
    an earlier stage's setting (same word and flags: a later stage's baseline) is drawn
    once, as the earlier stage's."""
    rows, seen = [], set()
    for path in paths:
        record = json.loads(path.read_text())
        for row in record["rows"]:
            row = {"word": "yes", **row, "stage": STAGE_FILES.get(path.name, path.stem)}
            key = (row["word"], row.get("flags"))
            if row.get("flags") is not None and key in seen:
                continue
            seen.add(key)
            rows.append(row)
    return rows


def main() -> int:
    """Write the figure; 0 on success, 2 when no stage file has rows."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stages", type=pathlib.Path, nargs="+", default=[
        RESULTS / name for name in STAGE_FILES
        if (RESULTS / name).is_file()])
    parser.add_argument("--label", nargs="*", default=[], metavar="NAME=TEXT",
                        help="short labels for rows, by their name in the stage file")
    parser.add_argument("--star", nargs="*", default=[], metavar="NAME",
                        help="rows a stage chose whose name does not say \"chosen\"")
    parser.add_argument("--out", type=pathlib.Path,
                        default=RESULTS / "personalize_frontier.png")
    args = parser.parse_args()
    rows = load_rows(args.stages)
    labels = dict(item.split("=", 1) for item in args.label)
    if not rows:
        print("no selection rows in the stage files", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    words = [w for w in ("yes", "stop") if any(r["word"] == w for r in rows)]
    figure, axes = plt.subplots(1, len(words), figsize=(6.2 * len(words), 5.0), squeeze=False)
    stages = list(dict.fromkeys(r["stage"] for r in rows))
    colours = dict(zip(stages, plt.cm.viridis([i / max(1, len(stages) - 1)
                                               for i in range(len(stages))]), strict=True))
    for axis, word in zip(axes[0], words, strict=True):
        mine = [r for r in rows if r["word"] == word]
        x_low = min(-0.3, min(r["false_activation_change_pts"] for r in mine) - 0.2)
        x_high = max(2.0, max(r["false_activation_change_pts"] for r in mine) + 0.2)
        y_low = min(0.65, min(r["new_word_accuracy"] for r in mine) - 0.03)
        axis.fill_between([x_low, TARGET_FALSE_ACTIVATION_PTS], TARGET_RIGHT, 1.0,
                          color="tab:green", alpha=0.12, label="#19 target (10 takes)")
        for stage in stages:
            for chosen in (False, True):
                points = [r for r in mine if r["stage"] == stage
                          and ("chosen" in r["name"].lower()
                               or r["name"] in args.star) == chosen]
                if points:
                    axis.scatter([r["false_activation_change_pts"] for r in points],
                                 [r["new_word_accuracy"] for r in points],
                                 s=150 if chosen else 36, marker="*" if chosen else "o",
                                 color=colours[stage], edgecolor="black", linewidth=0.5,
                                 zorder=4 if chosen else 3,
                                 label=f"{stage}, chosen" if chosen else stage)
        for r in mine:
            if r["name"] in labels:
                axis.annotate(labels[r["name"]], (r["false_activation_change_pts"],
                                                  r["new_word_accuracy"]),
                              textcoords="offset points", xytext=(10, -16), fontsize=8,
                              ha="left", arrowprops={"arrowstyle": "-", "lw": 0.5})
        axis.set_xlim(x_low, x_high)
        axis.set_ylim(y_low, 1.0)
        axis.set_xlabel("false activations, rise (points; unseen speakers' unknown words)")
        axis.set_ylabel(f'"{word}" right (share of unseen speakers\' clips)')
        axis.set_title(f'"{word}" added from 10 takes: every nested setting')
        axis.grid(alpha=0.3)
    # one legend for both panels, below them: the settings now spread over every corner
    entries: dict[str, object] = {}
    for axis in axes[0]:
        for handle, label in zip(*axis.get_legend_handles_labels(), strict=True):
            entries.setdefault(label, handle)
    order = ["#19 target (10 takes)"] + [label for stage in stages
                                         for label in (stage, f"{stage}, chosen")]
    labels_shown = [label for label in order if label in entries]
    figure.legend([entries[label] for label in labels_shown], labels_shown, fontsize=8,
                  loc="lower center", ncol=min(7, len(labels_shown)), frameon=False)
    figure.suptitle("Nested selection (5 outer folds x 2 draws; never the scored folds)",
                    fontsize=10)
    rows_of_legend = -(-len(labels_shown) // min(7, len(labels_shown)))
    figure.tight_layout(rect=(0, 0.045 * rows_of_legend + 0.02, 1, 1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=110)
    print(f"wrote {args.out} ({len(rows)} settings)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
