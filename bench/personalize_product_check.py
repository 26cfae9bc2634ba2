"""The product end to end: `speech-hand personalize` on the shipped model, scored on the
testing speakers with the product's own inference (word gates included).

Why: the model card's stages score the personalisation *method* on fresh bases over
5 speaker folds. This runs the command a user runs, on the model a user gets: for each
``--words`` word and draw, 10 takes (one clip each from 10 speakers of the training and
validation splits, the speakers the shipped model and its replay learnt from, a seeded
draw) go through `speech-hand personalize` into a new checkpoint, and both models are
scored on the testing split (speakers neither heard, as `speech-hand eval` scores it):
the new word right (all fingers within 0.25 of its trajectory), the old command words'
accuracy, false activations (clips of other words, a finger above 0.5), the same on
noise and silence clips the gate's negatives do not hold (``unseen_noise``), which arm
the command chose and its wall time. A small check, not a cross-validation: the testing
split holds about 13 clips per word.

    python bench/personalize_product_check.py --words stop yes --draws 3

writes bench/results/personalize_product_check.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder
from traj_cnn.runtime.checkpoint import default_model_path, load_checkpoint
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.training.evaluation import evaluate

ROOT = pathlib.Path(__file__).resolve().parents[1]
TOLERANCE = 0.25
# `speech-hand personalize ARGS` in a fresh process (its start-up counted in the time)
PERSONALIZE = ("import argparse, sys\nfrom traj_cnn.cli import personalize_command as p\n"
               "parser = argparse.ArgumentParser()\np.add_arguments(parser)\n"
               "sys.exit(p.run(parser.parse_args(sys.argv[1:])))")


def take_clips(data: pathlib.Path, word: str, k: int, draw: int) -> list:
    """One clip from each of ``k`` speakers of ``word`` in the training and validation
    splits, a seeded draw."""
    folder = SpeechCommandsFolder(data)
    pool = [c for s in ("training", "validation") for c in folder.split(s) if c.word == word]
    by_speaker: dict[str, object] = {}
    for i in np.random.default_rng([draw, 71]).permutation(len(pool)):
        by_speaker.setdefault(pool[i].speaker, pool[i])
    return list(by_speaker.values())[:k]


def unseen_noise(data: pathlib.Path) -> list[np.ndarray]:
    """1 s noise and silence clips that are not among the gate's negatives: white noise
    from another generator at 8 levels (20 each), and each background recording of
    ``data`` cut 1 s after the negatives' cuts (every 2 s from 1 s), at gains 0.5 and 2."""
    rng = np.random.default_rng(20261220)
    clips = [np.clip(rng.normal(0.0, level, 16000), -32768, 32767)
             for level in (3, 10, 30, 100, 300, 1000, 3000, 10000) for _ in range(20)]
    for recording in SpeechCommandsFolder(data).background_noise():
        for start in range(16000, recording.size - 16000 + 1, 32000):
            clips += [np.clip(recording[start:start + 16000] * gain, -32768, 32767)
                      for gain in (0.5, 2.0)]
    return clips


def scores(model: pathlib.Path | None, data: pathlib.Path, word: str, old_words: list[str],
           trajectory: np.ndarray, noise: list[np.ndarray]) -> dict:
    """The new word right, old commands right, false activations, on the testing split;
    and the noise clips on which a finger goes above 0.5."""
    predictor = TrajectoryPredictor.from_checkpoint(model, num_threads=1)
    noise_out = np.concatenate([predictor.predict_waveforms(np.stack(noise[i:i + 128]))
                                for i in range(0, len(noise), 128)])
    evaluation = evaluate(predictor, [data], "testing")
    words = np.array([c.word for c in evaluation.clips])
    out = evaluation.predictions
    base = load_checkpoint(default_model_path()).vocabulary
    right = np.all(np.abs(out - trajectory) <= TOLERANCE, axis=1)
    command = np.isin(words, old_words)
    old_target = np.stack([base.trajectory(w) for w in words])
    old_right = np.all(np.abs(out - old_target) <= TOLERANCE, axis=1)
    relaxed = ~np.isin(words, list(base.words)) & (words != word)
    return {"word_right": int(right[words == word].sum()),
            "word_clips": int((words == word).sum()),
            "commands_right": int(old_right[command].sum()), "command_clips": int(command.sum()),
            "false_activations": int(np.any(out[relaxed] > 0.5, axis=1).sum()),
            "relaxed_clips": int(relaxed.sum()),
            "noise_activations": int(np.any(noise_out > 0.5, axis=1).sum()),
            "noise_clips": len(noise)}


def main() -> int:
    """Run the check; 0 on success, 2 on bad arguments or missing data."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=pathlib.Path,
                        default=ROOT.parent / "shared" / "data" / "speech_commands_real")
    parser.add_argument("--words", nargs="+", default=["stop", "yes"])
    parser.add_argument("--trajectory", default="0,1,1,1,1")
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--out", type=pathlib.Path,
                        default=ROOT / "bench" / "results" / "personalize_product_check.json")
    args = parser.parse_args()
    base = load_checkpoint(default_model_path()).vocabulary
    try:
        trajectory = np.array([float(v) for v in args.trajectory.split(",")], np.float32)
    except ValueError:
        trajectory = np.zeros(0)
    problems = []
    if trajectory.shape != (5,) or np.any(trajectory < 0) or np.any(trajectory > 1):
        problems.append("--trajectory must be 5 comma-separated values in [0, 1]")
    if args.k < 3 or args.draws < 1:
        problems.append("--k must be >= 3 and --draws >= 1")
    known = [w for w in args.words if w in base]
    if known:
        problems.append(f"{', '.join(known)} already in the shipped vocabulary")
    if not args.data.is_dir():
        problems.append(f"no data at {args.data}; pass --data DIR")
    if problems:
        print("; ".join(problems), file=sys.stderr)
        return 2
    old_words = [w for w in base.words if np.any(base.trajectory(w) > 0)]
    noise = unseen_noise(args.data)
    started = time.monotonic()
    rows = []
    before = {}
    with tempfile.TemporaryDirectory() as scratch:
        work = pathlib.Path(scratch)
        for word in args.words:
            before[word] = scores(None, args.data, word, old_words, trajectory, noise)
            (work / f"{word}.yaml").write_text(
                f'words:\n  "{word}": [{", ".join(f"{v:g}" for v in trajectory)}]\n')
            for draw in range(args.draws):
                takes = work / f"takes_{word}_{draw}"
                (takes / word).mkdir(parents=True)
                chosen = take_clips(args.data, word, args.k, draw)
                for clip in chosen:
                    shutil.copy(clip.path, takes / word / pathlib.Path(clip.path).name)
                out = work / f"{word}_{draw}" / "model.pt"
                t0 = time.monotonic()
                run = subprocess.run(
                    [sys.executable, "-c", PERSONALIZE, "--vocabulary",
                     str(work / f"{word}.yaml"), "--takes", str(takes), "--out", str(out),
                     "--no-progress"], capture_output=True, text=True)
                seconds = time.monotonic() - t0
                if run.returncode != 0:
                    print(run.stdout, run.stderr, file=sys.stderr)
                    return 1
                summary = load_checkpoint(out).metrics["personalization"]
                row = {"word": word, "draw": draw, "takes": [c.path.name for c in chosen],
                       "seconds": seconds, "arm": summary["trained"],
                       "take_recall": summary["word_gate"]["take_recall"].get(word),
                       "refused_takes": summary["refused_takes"],
                       **scores(out, args.data, word, old_words, trajectory, noise)}
                rows.append(row)
                print(f"{word} draw {draw}: {row['arm']}, take recall {row['take_recall']}, "
                      f"{row['word_right']}/{row['word_clips']} right, commands "
                      f"{row['commands_right']}/{row['command_clips']}, false activations "
                      f"{row['false_activations']}/{row['relaxed_clips']}, noise "
                      f"{row['noise_activations']}/{row['noise_clips']}, {seconds:.0f} s",
                      file=sys.stderr, flush=True)
    summary = {}
    for word in args.words:
        mine = [r for r in rows if r["word"] == word]
        b = before[word]
        summary[word] = {
            "word_right": sum(r["word_right"] for r in mine) / sum(r["word_clips"] for r in mine),
            "commands_change_points": 100 * (
                sum(r["commands_right"] for r in mine) / sum(r["command_clips"] for r in mine)
                - b["commands_right"] / b["command_clips"]),
            "false_activation_change_points": 100 * (
                sum(r["false_activations"] for r in mine) / sum(r["relaxed_clips"] for r in mine)
                - b["false_activations"] / b["relaxed_clips"]),
            "gated": sum(r["arm"].startswith("word gate") for r in mine),
            "noise_activations": sum(r["noise_activations"] for r in mine),
            "noise_clips": sum(r["noise_clips"] for r in mine),
            "noise_activations_before": b["noise_activations"],
            "max_seconds": max(r["seconds"] for r in mine)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "command": "python bench/personalize_product_check.py " + " ".join(sys.argv[1:]),
        "words": args.words, "k": args.k, "draws": args.draws,
        "trajectory": trajectory.tolist(), "before": before, "rows": rows,
        "summary": summary, "seconds": time.monotonic() - started}, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
