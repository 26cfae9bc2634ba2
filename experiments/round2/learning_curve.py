"""Round 2m (README.md here): the shipped recipe's accuracy against its real training data.

A measurement, not a choice. Per outer fold the shipped recipe is trained as round 2g's
outer model (seed = the fold, all TTS corpora and negatives), but on a share of the
other folds' real speakers: 25, 50, 75 or 100 % of them, nested subsets drawn by a hash
of the speaker, and scored on the fold on two grids at every relaxed offset. The 100 %
row is round 2g's reference.

    .venv/bin/python experiments/round2/learning_curve.py --outer 0,1,2   # one per core
    .venv/bin/python experiments/round2/learning_curve.py --outer 3,4
    .venv/bin/python experiments/round2/learning_curve.py --combine        # table, plot
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import variants  # noqa: E402
from levers import RESULTS, ClipSet  # noqa: E402
from relaxed_offset import OFFSETS, train_logits  # noqa: E402
from two_grid import EVAL, outer_data, outputs  # noqa: E402

SHARES = (0.25, 0.5, 0.75, 1.0)
REFERENCE = "share1.0|1.5"
OUT = RESULTS / "learning_curve"


def names() -> list[str]:
    """Every row "shareS|b", the full share at the shipped offset first."""
    return [REFERENCE] + [f"share{s}|{b}" for s in SHARES for b in OFFSETS
                          if f"share{s}|{b}" != REFERENCE]


def kept_speakers(speakers: list[str], share: float) -> set[str]:
    """The first ``share`` of ``speakers`` in a fixed hash order, so that a smaller share's
    speakers are always inside a larger one's."""
    order = sorted(set(speakers), key=lambda s: hashlib.sha256(f"curve:{s}".encode()).digest())
    return set(order[:int(round(share * len(order)))])


def run_outer(fold: int, real: dict[int, ClipSet], synth: ClipSet, extra: ClipSet,
              heldout: dict[int, ClipSet], vocabulary, folds: np.ndarray) -> dict:
    """One outer fold: the recipe trained on each share of the real speakers, scored."""
    started = time.monotonic()
    test_index = np.flatnonzero(folds == fold)
    test = {o: s.subset(test_index) for o, s in real.items()}
    train_index = np.flatnonzero(folds != fold)
    speakers = [real[EVAL].clips[i].speaker for i in train_index]
    rows, sizes = {}, {}
    for share in SHARES:
        kept = kept_speakers(speakers, share)
        index = np.array([i for i in train_index if real[EVAL].clips[i].speaker in kept])
        logits, table = train_logits(ClipSet.join([real[EVAL].subset(index), synth, extra]),
                                     vocabulary, fold)
        test_logits = {o: logits(s) for o, s in test.items()}
        held_logits = {o: logits(s) for o, s in heldout.items()}
        rows[f"share{share}"] = variants.outer_scores(
            ("two",), lambda part, m, b: outputs(  # noqa: B023
                test_logits if part == "real" else held_logits, table, m, b),  # noqa: B023
            test[EVAL], heldout[EVAL], vocabulary)["two"]
        sizes[str(share)] = {"speakers": len(kept), "clips": int(index.size)}
    return variants.outer_result(fold, {n: {} for n in names()}, REFERENCE, rows, started,
                                 real_training=sizes)


def plot(out: dict, path: pathlib.Path) -> None:
    """Accuracy and false activations at b = 1.5 against the real training clips."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clips = [out["real_training"][str(s)]["clips"] for s in SHARES]
    rows = [out["rows"][f"share{s}|1.5"] for s in SHARES]
    accuracy = [r["real"]["summary"]["moving_command_accuracy"] for r in rows]
    sc = [r["real"]["summary"]["false_activation_speech_commands"] for r in rows]
    tts = [r["heldout_tts"]["summary"]["false_activation_everyday"] for r in rows]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 6.0), sharex=True)
    top.errorbar(clips, [100 * a["mean"] for a in accuracy],
                 yerr=[100 * a["std"] for a in accuracy], marker="o", capsize=4,
                 label="moving commands right (mean ± std over 5 folds)")
    top.axhline(92, color="grey", linestyle="--", label="issue 35's target (92 %)")
    top.set_ylabel("%")
    top.legend(loc="lower right", fontsize=8)
    top.set_title("The shipped recipe against its real training data (b = 1.5, two grids)",
                  fontsize=10)
    bottom.plot(clips, [100 * a["mean"] for a in sc], marker="o",
                label="false activations, Speech Commands unknown words")
    bottom.plot(clips, [100 * a["mean"] for a in tts], marker="s",
                label="false activations, held-out everyday TTS words")
    bottom.set_ylabel("%")
    bottom.set_xlabel("real training clips (speakers) per fold, mean, log scale;\n"
                      "the TTS corpora are always all in", fontsize=9)
    bottom.legend(loc="lower right", fontsize=8)
    bottom.set_ylim(0, 1.5 * 100 * max(a["mean"] for a in sc + tts))
    speakers = [out["real_training"][str(s)]["speakers"] for s in SHARES]
    bottom.set_xscale("log")
    bottom.set_xticks(clips, [f"{c:.0f}\n({n:.0f})" for c, n in zip(clips, speakers,
                                                                     strict=True)])
    bottom.minorticks_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def combine() -> int:
    """Every share's outer rows from the fold files, the table and the plot."""

    def what(name: str, _out: dict) -> str:
        if name == "nested":
            return "the full share at b = 1.5 (round 2g's reference)"
        share, b = name.split("|")
        return (f"the shipped recipe on {float(share[5:]):.0%} of the real training speakers,"
                f" two grids, relaxed logit - {b}")

    def sizes(runs: list[dict]) -> dict:
        return {"real_training": {str(s): {k: float(np.mean([r["real_training"][str(s)][k]
                                                             for r in runs]))
                                           for k in ("speakers", "clips")} for s in SHARES}}

    out = variants.combine_folds(OUT, names(), REFERENCE, lambda _pooled: REFERENCE, what,
                                 sizes)
    if not out:
        return 1
    plot(out, OUT.parent / "learning_curve.png")
    print(json.dumps(out["real_training"]))
    return 0


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    return variants.fold_main(__doc__.splitlines()[0], combine, run_folds)


def run_folds(outer: list[int]) -> None:
    """Load every set once, then run and write each named outer fold."""
    real, synth, extra, heldout, vocabulary, folds, cache, network = outer_data()
    variants.write_folds(OUT, outer, lambda fold: run_outer(
        fold, real, synth, extra, heldout, vocabulary, folds))


if __name__ == "__main__":
    sys.exit(main())
