"""Score a model on speech clips: `speech-hand eval --data DIR [--model CKPT] [--json OUT]`.

Prints, and writes as JSON with --json, RMSE (eq. 4 of the paper), MAE, the maximum
absolute finger error, per-word RMSE (`other` = words not in the vocabulary), gesture
accuracy (all fingers within 0.25), command accuracy (the same over the clips of words
that move the hand), the false-activation rate (unknown words and silence with any
finger above 0.5), the paper-weighted RMSE (comparable with the paper's 0.119), the
clip count, and every figure for the all-zero output as baseline_*. Each clip is also
judged by the node's own decision rule (--max-distance, --on-uncertain, as the node's
parameters): the decision_* figures; --per-clip writes each clip's row.

The split defaults to `testing`, using the split percentages the model was trained
with; use `--split all` for a folder of speakers the model never saw. Without --model
the shipped default model is used. See docs/model.md#how-speech-hand-eval-judges-a-clip.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

from traj_cnn.runtime.trajectory_decision import (
    DEFAULT_MAX_DISTANCE,
    DEFAULT_ON_UNCERTAIN,
    ON_UNCERTAIN,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `eval`'s arguments (kept import-light: torch loads in ``run``)."""
    parser.add_argument("--data", action="append", required=True, type=pathlib.Path,
                        metavar="DIR", help="folder in the Speech Commands layout (repeatable)")
    parser.add_argument("--model", type=pathlib.Path, metavar="CKPT",
                        help="checkpoint (default: the packaged default model)")
    parser.add_argument("--json", type=pathlib.Path, metavar="OUT", help="write the report here")
    parser.add_argument("--split", choices=("training", "validation", "testing", "all"),
                        default="testing", help="which clips to score (default testing)")
    parser.add_argument("--vocabulary", type=pathlib.Path, metavar="YAML",
                        help="score against this vocabulary (default: the model's own)")
    parser.add_argument("--validation-percent", type=float,
                        help="speaker-hash split share (default: the model's training value)")
    parser.add_argument("--testing-percent", type=float,
                        help="speaker-hash split share (default: the model's training value)")
    parser.add_argument("--per-clip", type=pathlib.Path, metavar="CSV",
                        help="also write every clip's targets, predictions and the node's "
                             "decision")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--max-distance", type=float, default=DEFAULT_MAX_DISTANCE, metavar="D",
                        help="the node's safety rule: an output within D of its nearest "
                             "vocabulary trajectory commands that word, else it is uncertain "
                             "(default %(default)s, the node's)")
    parser.add_argument("--on-uncertain", choices=ON_UNCERTAIN, default=DEFAULT_ON_UNCERTAIN,
                        help="what the node publishes for an uncertain output: 'relax' the "
                             "all-zero hand, 'ignore' nothing (default %(default)s, the node's)")


def check_max_distance(value: float) -> None:
    """Refuse a rule that would treat every output as uncertain (or none as comparable)."""
    from traj_cnn.errors import TrajCnnError

    if not (math.isfinite(value) and value > 0):
        raise TrajCnnError(f"--max-distance must be a finite number > 0, not {value!r}; "
                           f"the node's default is {DEFAULT_MAX_DISTANCE}")


def run(args: argparse.Namespace) -> int:
    """Evaluate and report. Exit 0, or 2 with a message for a user error."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.inference import TrajectoryPredictor
    from traj_cnn.runtime.vocabulary import load_vocabulary
    from traj_cnn.training.evaluation import evaluate, format_report, write_per_clip_csv

    try:
        check_max_distance(args.max_distance)  # before loading anything: a typo costs nothing
        predictor = TrajectoryPredictor.from_checkpoint(args.model, num_threads=args.threads)
        vocabulary = load_vocabulary(args.vocabulary) if args.vocabulary else None
        evaluation = evaluate(predictor, args.data, args.split, vocabulary,
                              args.validation_percent, args.testing_percent,
                              max_distance=args.max_distance, on_uncertain=args.on_uncertain)
    except TrajCnnError as error:
        print(f"speech-hand eval: {error}", file=sys.stderr)
        return 2
    if not evaluation.clips:
        print(f"speech-hand eval: the {args.split} split of {', '.join(map(str, args.data))} "
              "is empty; choose another --split", file=sys.stderr)
        return 2
    if evaluation.missing_groups:
        print(f"note: no clips of {', '.join(evaluation.missing_groups)}; the paper-weighted "
              "RMSE averages the groups present", file=sys.stderr)
    print(f"model {predictor.checkpoint.path}, {args.split} split of "
          f"{', '.join(map(str, args.data))}")
    print(format_report(evaluation.report))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(evaluation.report, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.per_clip:
        write_per_clip_csv(evaluation, args.per_clip)
        print(f"wrote {args.per_clip}")
    return 0
