"""One table of `experiments/personalize/personalize_new_word.py` scored runs, one row per new word.

Why: "yes" and "stop" alone do not say how the new-word method fares on a word a user
might pick. Every Speech Commands word of ``../shared`` with enough speakers and not in
the vocabulary was added the same way (its own run and JSON); this reads those runs and
prints, per word and for one k, the pooled figures the model card's table shows: the
new word right on unseen speakers, the old words' command and false-activation change
(points, with the worst fold's command change), the reference trained on every
training-fold speaker of the word (when the run had ``--reference``), the time, and
whether #19's targets hold (accuracy, forgetting, false activations, time).

    python experiments/personalize/personalize_words_table.py --k 10 \
        "yes=experiments/personalize/results/personalize_new_word_stage8.json" \
        "stop=experiments/personalize/results/personalize_new_word_stop_stage8.json" ...

Each argument is ``WORD=RUN.json``; ``--reference WORD=RUN.json`` takes a word's
reference from another run. Prints a Markdown table to stdout.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

TARGET_RIGHT = 0.85  # #19: the new word right on >= 85 % of unseen speakers' clips
TARGET_COMMANDS = -0.02  # the old words' command accuracy drops by at most 2 points
TARGET_FALSE = 0.005  # false activations rise by at most 0.5 points
TARGET_SECONDS = 180.0  # under 3 minutes


def chosen(entry: dict, take_recall: float | None) -> dict:
    """The counts a personalisation's choice used (stage 14, a run with
    ``--word-gate-choice``): the gate on the base where its take recall reaches
    ``take_recall``, else the head's own; the head's when ``take_recall`` is None."""
    gate = entry.get("word_gate_on_base")
    if take_recall is None:
        return entry
    if gate is None:
        raise KeyError("--take-recall needs a run with --word-gate-choice")
    return gate if gate["take_recall"] >= take_recall else entry


def choice_summary(run: dict, k: str, take_recall: float) -> dict:
    """``run["summary"][k]``'s pooled figures recomputed from the entries with each
    personalisation's chosen arm (the head's time stays: the gate's fit is not timed)."""
    s = dict(run["summary"][k])
    pairs = [(fold, chosen(e, take_recall)) for fold in run["folds"]
             for e in fold["k"].get(k, [])]
    commands = sum(f["test_command_clips"] for f, _ in pairs)
    relaxed = sum(f["test_relaxed_clips"] for f, _ in pairs)
    s["pooled_new_word_accuracy"] = (sum(c["new_word_right"] for _, c in pairs)
                                     / sum(f["test_new_word_clips"] for f, _ in pairs))
    s["pooled_command_accuracy_change"] = sum(
        c["commands_right"] - f["base"]["command_accuracy"] * f["test_command_clips"]
        for f, c in pairs) / commands
    s["pooled_false_activation_change"] = sum(
        c["false_activations"] - f["base"]["false_activation_rate"] * f["test_relaxed_clips"]
        for f, c in pairs) / relaxed
    s["worst_fold_command_accuracy_change"] = min(
        sum(chosen(e, take_recall)["command_accuracy_change"] for e in f["k"][k])
        / len(f["k"][k]) for f in run["folds"] if f["k"].get(k))
    return s


def row(word: str, run: dict, k: str, take_recall: float | None = None) -> str:
    """One Markdown row for ``word``'s run at ``k`` takes (stage 14's choice at
    ``take_recall`` if given)."""
    summary = run["summary"]
    if k not in summary:
        raise KeyError(f"{word}: the run has no k = {k} (it has {sorted(summary)})")
    s = summary[k] if take_recall is None else choice_summary(run, k, take_recall)
    reference = summary.get("reference")
    per_fold = []
    for fold in run["folds"]:
        entries = fold["k"].get(k, [])
        if entries:
            right = sum(chosen(e, take_recall)["new_word_right"] for e in entries)
            per_fold.append(f"{100 * right / (len(entries) * fold['test_new_word_clips']):.0f}")
    met = (s["pooled_new_word_accuracy"] >= TARGET_RIGHT
           and s["max_seconds_total"] < TARGET_SECONDS
           and s["pooled_command_accuracy_change"] >= TARGET_COMMANDS
           and s["pooled_false_activation_change"] <= TARGET_FALSE)
    ref = (f"{100 * reference['pooled_new_word_accuracy']:.1f} %" if reference else "-")
    return (f"| {word} | {100 * s['pooled_new_word_accuracy']:.1f} %"
            + (f" ({', '.join(per_fold)})" if per_fold else "")
            + f" | {100 * s['pooled_command_accuracy_change']:+.2f} "
            f"(worst fold {100 * s['worst_fold_command_accuracy_change']:+.1f})"
            f" | {100 * s['pooled_false_activation_change']:+.2f} | {ref}"
            f" | {s['mean_seconds_total']:.0f} ({s['max_seconds_total']:.0f})"
            f" | {'yes' if met else 'no'} |")


def _pairs(items: list[str]) -> list[tuple[str, pathlib.Path]]:
    pairs = []
    for item in items:
        word, sep, path = item.partition("=")
        if not sep or not word or not path:
            raise ValueError(f"give WORD=RUN.json, got {item!r}")
        pairs.append((word, pathlib.Path(path)))
    return pairs


def main() -> int:
    """Print the table; exit 2 on a malformed argument or an unreadable run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", default="10", help="the number of takes to tabulate")
    parser.add_argument("--reference", action="append", default=[], metavar="WORD=RUN.json",
                        help="a run with --reference for WORD, when its own run had none")
    parser.add_argument("--take-recall", type=float, metavar="R",
                        help="stage 14 (runs with --word-gate-choice): each personalisation "
                             "takes the word gate on the base where its take recall >= R")
    parser.add_argument("runs", nargs="+", metavar="WORD=RUN.json")
    args = parser.parse_args()
    rows = []
    try:
        references = dict(_pairs(args.reference))
        for word, path in _pairs(args.runs):
            run = json.loads(path.read_text())
            if word in references:
                reference = json.loads(references[word].read_text())["summary"]["reference"]
                run["summary"]["reference"] = reference
            rows.append(row(word, run, args.k, args.take_recall))
    except (OSError, ValueError, KeyError) as error:
        print(f"personalize_words_table: {error}", file=sys.stderr)
        return 2
    print("| new word | right, unseen speakers (per fold) | commands (pts) | false act. (pts) "
          "| reference | s (max) | targets met |")
    print("|---|---:|---:|---:|---:|---:|:---:|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
