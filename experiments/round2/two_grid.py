"""Round 2g (README.md here): deciding on the mean of two grids 40 ms apart, nested.

The shipped recipe is trained once per (outer, inner) fold as in round 2e; each model is
scored on one grid (40 ms) and on the mean posterior of two (0 and 40 ms), at every
relaxed offset of round 2d. The reference is one grid at b = 1, the shipped model.

    .venv/bin/python experiments/round2/two_grid.py --outer 0,1   # about one per core
    .venv/bin/python experiments/round2/two_grid.py --outer 2,3
    .venv/bin/python experiments/round2/two_grid.py --outer 4
    .venv/bin/python experiments/round2/two_grid.py --combine
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import levers  # noqa: E402
import negatives  # noqa: E402
import variants  # noqa: E402
from levers import RESULTS, ClipSet, decisions  # noqa: E402
from relaxed_offset import OFFSETS, train_logits, trajectories  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402

MODES = ("one", "two")
REFERENCE = "one|1.0"
EVAL, PAIR, SHIFT = 640, 0, 320  # grid offsets in samples: 40 ms, 0 ms, the 20 ms shift
OUT = RESULTS / "two_grid"


def candidates() -> list[str]:
    """Every (mode, offset) as "mode|b", in the rule's tie order after the reference."""
    return [REFERENCE] + [f"{m}|{b}" for m in MODES for b in OFFSETS if f"{m}|{b}" != REFERENCE]


def choose(pooled: dict[str, dict]) -> str:
    """Round 2f's rule (variants.choose) over this round's candidates."""
    return variants.choose(pooled, candidates(), REFERENCE)


def outputs(logits_at: dict[int, np.ndarray], table: np.ndarray, mode: str, b: float,
            grids: tuple[int, int] = (PAIR, EVAL)) -> np.ndarray:
    """Trajectories of one grid (the second of ``grids``) or the mean of both."""
    if mode == "one":
        return trajectories(logits_at[grids[1]], table, b)
    return 0.5 * (trajectories(logits_at[grids[0]], table, b)
                  + trajectories(logits_at[grids[1]], table, b))


def run_outer(fold: int, real: dict[int, ClipSet], synth: dict[int, ClipSet], extra: ClipSet,
              heldout: dict[int, ClipSet], vocabulary, folds: np.ndarray, groups: np.ndarray,
              extra_group: np.ndarray) -> dict:
    """One outer fold: the inner CV of both modes at every offset, the choice, the rows."""
    started = time.monotonic()
    pooled: dict[str, dict] = {n: {} for n in candidates()}
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]
    for j, inner in enumerate(inner_ids):
        train_set = negatives.inner_train_set(real[EVAL], synth[EVAL], extra, folds, groups,
                                              extra_group, fold, inner, j)
        logits, table = train_logits(train_set, vocabulary, 100 * fold + j)
        del train_set
        val_index, tts_index = np.flatnonzero(folds == inner), np.flatnonzero(groups == j)
        val = {o: logits(s.subset(val_index)) for o, s in real.items() if o in (PAIR, EVAL)}
        tts = {o: logits(s.subset(tts_index)) for o, s in synth.items()}
        variants.pool_modes(pooled, MODES, lambda m, b: (outputs(val, table, m, b),  # noqa: B023
                                                         outputs(tts, table, m, b)),  # noqa: B023
                            real[EVAL].subset(val_index), synth[EVAL].subset(tts_index),
                            vocabulary)
        print(f"outer {fold} inner {j}: " + ", ".join(
            f"{m} b=1 {pooled[f'{m}|1.0']['moving_right']}/{pooled[f'{m}|1.0']['moving']}"
            for m in MODES), file=sys.stderr, flush=True)
    chosen = choose(pooled)
    test_index = np.flatnonzero(folds == fold)
    logits, table = train_logits(ClipSet.join([real[EVAL].subset(np.flatnonzero(folds != fold)),
                                               synth[EVAL], extra]), vocabulary, fold)
    test_set = real[EVAL].subset(test_index)
    test = {o: logits(s.subset(test_index)) for o, s in real.items()}
    held = {o: logits(s) for o, s in heldout.items()}
    outer = variants.outer_scores(MODES, lambda part, m, b: outputs(
        test if part == "real" else held, table, m, b), test_set, heldout[EVAL],
        vocabulary)
    moving = [i for i, c in enumerate(test_set.clips) if c.word in levers.MOVING]
    shifted = (PAIR + SHIFT, EVAL + SHIFT)  # the whole stream 20 ms later
    flips = {}
    for mode in MODES:
        before = decisions(outputs(test, table, mode, 1.0), vocabulary)[0]
        after = decisions(outputs(test, table, mode, 1.0, shifted), vocabulary)[0]
        flips[mode] = sum(before[i] != after[i] for i in moving) / max(1, len(moving))
    return variants.outer_result(fold, pooled, chosen, outer, started, "1.0",
                                 shift_20ms_flip_rate_b1=flips)


def combine() -> int:
    """The nested row and every (mode, offset)'s outer row, from the fold files."""

    def what(name: str, out: dict) -> str:
        if name == "nested":
            return "nested, per fold: " + ", ".join(out["chosen"])
        mode, b = name.split("|")
        grids = "one grid (40 ms)" if mode == "one" else "mean of two grids (0, 40 ms)"
        return f"negatives_b1, {grids}, relaxed logit - {b}"

    def flips(runs: list[dict]) -> dict:
        return {"shift_20ms_flip_rate_b1": {m: float(np.mean(
            [r["shift_20ms_flip_rate_b1"][m] for r in runs])) for m in MODES}}

    out = variants.combine_folds(OUT, candidates(), REFERENCE, choose, what, flips)
    if out:
        print(f"20 ms shift, decisions changed at b = 1: {out['shift_20ms_flip_rate_b1']}")
    return 0 if out else 1


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    return variants.fold_main(__doc__.splitlines()[0], combine, run_folds)


def run_folds(outer: list[int]) -> None:
    """Load every set once, then run and write each named outer fold."""
    real_set, synth_set, heldout_set, cache, network = levers.load_features(True, "end")
    real = {**levers.phase_sets(real_set, cache, network, "end"), EVAL: real_set}
    synth = {**levers.phase_sets(synth_set, cache, network, "end", (PAIR,)), EVAL: synth_set}
    heldout = {**levers.phase_sets(heldout_set, cache, network, "end", (PAIR,)),
               EVAL: heldout_set}
    extra = negatives.load_extra(cache, network)
    vocabulary = load_vocabulary()
    folds, groups, extra_group = variants.fold_groups(real_set, synth_set, extra)
    variants.write_folds(OUT, outer, lambda fold: run_outer(
        fold, real, synth, extra, heldout, vocabulary, folds, groups, extra_group))


def outer_data() -> tuple[dict[int, ClipSet], ClipSet, ClipSet, dict[int, ClipSet], object,
                          np.ndarray, object, object]:
    """What a round that scores outer folds only on two grids needs: the real and held-out
    sets on both grids, the TTS set, the negatives, the vocabulary, the real folds, the
    cache and the word network."""
    real_set, synth, heldout_set, cache, network = levers.load_features(True, "end")
    real = {**levers.phase_sets(real_set, cache, network, "end", (PAIR,)), EVAL: real_set}
    heldout = {**levers.phase_sets(heldout_set, cache, network, "end", (PAIR,)),
               EVAL: heldout_set}
    extra = negatives.load_extra(cache, network)
    folds, _groups, _extra_group = variants.fold_groups(real_set, synth, extra)
    return real, synth, extra, heldout, load_vocabulary(), folds, cache, network


if __name__ == "__main__":
    sys.exit(main())
