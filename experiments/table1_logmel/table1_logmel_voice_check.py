"""Which words a model gets right for one held-out synthetic voice, as the demo says them.

The demo and the whole-graph tests speak with one synthetic voice
(``hand_bringup.demo_audio.command_sequence``). This script says each word with that
voice inside the demo's quiet noise floor, cuts the 1 s window centred on the word (the
node's ``centred_window``: background around the word, not zero padding), runs
``TrajectoryPredictor.predict`` and reports per word: the output, whether all five
fingers are within 0.25 of the target (gesture right), whether an unknown word moved a
finger past 0.5 (false activation), and what the node's safety rule (``decide``,
max distance 0.4) would publish.

Run from the repo root (after `source env.sh`), e.g.

    python experiments/table1_logmel/table1_logmel_voice_check.py --voice flite:rms:t0 \
        --json experiments/table1_logmel/results/table1_logmel_voice_check.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

DEFAULT_WORDS = ("zero", "one", "two", "three", "four", "five", "on", "off",
                 "banana", "hello", "water", "stop", "yes")
GESTURE_TOLERANCE = 0.25
ACTIVATION_THRESHOLD = 0.5


def check_voice(model: pathlib.Path | None, voice: str, words: list[str],
                noise_dbfs: float, seed: int) -> list[dict[str, object]]:
    """One row per word: target, output, gesture_right, false_activation, node decision."""
    from hand_bringup.demo_audio import RATE_HZ, command_sequence
    from traj_cnn.runtime.inference import TrajectoryPredictor
    from traj_cnn.runtime.trajectory_decision import decide

    predictor = TrajectoryPredictor.from_checkpoint(model, num_threads=1)
    vocabulary = predictor.vocabulary
    samples, spoken = command_sequence(words, voice=voice, gap_s=1.5, lead_s=1.0,
                                       noise_dbfs=noise_dbfs, seed=seed)
    rows = []
    for word in spoken:
        middle = int((word.onset_s + word.duration_s / 2) * RATE_HZ)
        begin = min(max(0, middle - RATE_HZ // 2), samples.size - RATE_HZ)
        window = samples[begin:begin + RATE_HZ]
        output = predictor.predict(window, RATE_HZ)
        target = vocabulary.trajectory(word.word)
        known = word.word in vocabulary
        decision = decide(output, vocabulary)
        rows.append({
            "word": word.word,
            "in_vocabulary": known,
            "target": [round(float(v), 3) for v in target],
            "output": [round(float(v), 3) for v in output],
            "gesture_right": bool(np.all(np.abs(output - target) <= GESTURE_TOLERANCE)),
            "false_activation": (not known) and bool(np.any(output > ACTIVATION_THRESHOLD)),
            "node_decision": decision.decision,
            "node_nearest_word": decision.nearest_word,
            "node_distance": round(float(decision.distance), 3),
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    """Print a table and optionally write JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=pathlib.Path, help="checkpoint (default: shipped)")
    parser.add_argument("--voice", default="flite:rms:t0", help="engine:voice:variant")
    parser.add_argument("--words", default=",".join(DEFAULT_WORDS))
    parser.add_argument("--noise-dbfs", type=float, default=-60.0,
                        help="noise floor around the words (demo default -60)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    rows = check_voice(args.model, args.voice, args.words.split(","), args.noise_dbfs,
                       args.seed)
    print(f"voice {args.voice}, noise floor {args.noise_dbfs} dBFS")
    for row in rows:
        verdict = ("right" if row["gesture_right"] else "wrong") + (
            ", FALSE ACTIVATION" if row["false_activation"] else "")
        print(f"  {row['word']:<8} output {row['output']} -> {verdict}; node: "
              f"{row['node_decision']} ({row['node_nearest_word']}, d={row['node_distance']})")
    if args.json:
        args.json.write_text(json.dumps({"voice": args.voice, "noise_dbfs": args.noise_dbfs,
                                         "words": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
