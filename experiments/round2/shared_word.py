"""Round 2j (README.md here): one word vector for both grids of a decision, nested.

The shipped recipe is trained once per (outer, inner) fold as in round 2g; its two-grid
decision is scored with a word vector per grid (``g2``, the reference at b = 1.5) and
with one vector for both (``g2first``: the 40 ms grid's, ``g2newest``: the 0 ms grid's),
at every relaxed offset of round 2d. The rule (a cost round) is in README.md.

    .venv/bin/python experiments/round2/shared_word.py --outer 0,1   # about one per core
    .venv/bin/python experiments/round2/shared_word.py --outer 2,3
    .venv/bin/python experiments/round2/shared_word.py --outer 4
    .venv/bin/python experiments/round2/shared_word.py --combine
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
from levers import RESULTS, ClipSet  # noqa: E402
from relaxed_offset import OFFSETS, train_logits, trajectories  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from two_grid import EVAL, PAIR  # noqa: E402

# each mode: its two (map's grid, word vector's grid) pairs
MODES = {"g2": ((EVAL, EVAL), (PAIR, PAIR)),
         "g2first": ((EVAL, EVAL), (PAIR, EVAL)),
         "g2newest": ((EVAL, PAIR), (PAIR, PAIR))}
CHEAP = ("g2first", "g2newest")
REFERENCE = "g2|1.5"
OUT = RESULTS / "shared_word"


def candidates() -> list[str]:
    """The reference, then every cheap (mode, offset) as "mode|b", in tie order."""
    return [REFERENCE] + [f"{m}|{b}" for m in CHEAP for b in OFFSETS]


def reported() -> list[str]:
    """Every (mode, offset) with an outer row."""
    return [f"{m}|{b}" for m in MODES for b in OFFSETS]


def choose(pooled: dict[str, dict]) -> str:
    """The cost round's rule: the cheap candidates within the reference's false-activation
    bars, then the best accuracy (a tie within 0.5 points to the earlier); the reference
    when none passes."""
    of = {n: variants.rates(pooled[n]) for n in candidates()}
    base = of[REFERENCE]
    passing = [n for n in candidates()[1:] if of[n][1] <= base[1] + variants.FA_RISE
               and of[n][2] <= base[2] + variants.FA_RISE]
    if not passing:
        return REFERENCE
    best = max(of[n][0] for n in passing)
    return next(n for n in passing if of[n][0] >= best - variants.TIE)


def mixed(maps_from: ClipSet, words_from: ClipSet) -> ClipSet:
    """One grid's maps with another grid's word vectors (the same clips)."""
    return ClipSet(maps_from.clips, maps_from.maps[:1], maps_from.synthetic,
                   words_from.word_vectors[:1])


def outputs(logits: dict[tuple[int, int], np.ndarray], table: np.ndarray, mode: str,
            b: float) -> np.ndarray:
    """The mean of the mode's two trajectories."""
    first, second = (trajectories(logits[key], table, b) for key in MODES[mode])
    return (0.5 * (first + second)).astype(np.float32)


def all_logits(model, grids: dict[int, ClipSet]) -> dict[tuple[int, int], np.ndarray]:
    """Logits of every (map grid, word-vector grid) pair any mode reads."""
    keys = {key for pairs in MODES.values() for key in pairs}
    return {(m, w): model(grids[m] if m == w else mixed(grids[m], grids[w]))
            for m, w in keys}


def run_outer(fold: int, real: dict, synth: dict, extra: ClipSet, heldout: dict,
              vocabulary, folds: np.ndarray, groups: np.ndarray, extra_group: np.ndarray
              ) -> dict:
    """One outer fold: the inner CV of every mode at every offset, the choice, the rows."""
    started = time.monotonic()
    pooled: dict[str, dict] = {n: {} for n in reported()}
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]

    def pick(sets: dict, index: np.ndarray) -> dict:
        return {grid: clip_set.subset(index) for grid, clip_set in sets.items()}

    for j, inner in enumerate(inner_ids):
        train_set = negatives.inner_train_set(real[EVAL], synth[EVAL], extra, folds, groups,
                                              extra_group, fold, inner, j)
        model, table = train_logits(train_set, vocabulary, 100 * fold + j)
        del train_set
        val_index, tts_index = np.flatnonzero(folds == inner), np.flatnonzero(groups == j)
        val = all_logits(model, pick(real, val_index))
        tts = all_logits(model, pick(synth, tts_index))
        variants.pool_modes(pooled, MODES, lambda m, b: (outputs(val, table, m, b),  # noqa: B023
                                                         outputs(tts, table, m, b)),  # noqa: B023
                            real[EVAL].subset(val_index), synth[EVAL].subset(tts_index),
                            vocabulary)
        print(f"outer {fold} inner {j}: " + ", ".join(
            f"{m} b=1.5 {pooled[f'{m}|1.5']['moving_right']}/{pooled[f'{m}|1.5']['moving']}"
            for m in MODES), file=sys.stderr, flush=True)
    chosen = choose(pooled)
    test_index = np.flatnonzero(folds == fold)
    model, table = train_logits(ClipSet.join([real[EVAL].subset(np.flatnonzero(folds != fold)),
                                              synth[EVAL], extra]), vocabulary, fold)
    test, held = all_logits(model, pick(real, test_index)), all_logits(model, heldout)
    test_set = real[EVAL].subset(test_index)
    outer = variants.outer_scores(MODES, lambda part, m, b: outputs(
        test if part == "real" else held, table, m, b), test_set, heldout[EVAL], vocabulary)
    return variants.outer_result(fold, pooled, chosen, outer, started)


def combine() -> int:
    """The nested row and every (mode, offset)'s outer row, from the fold files."""

    def what(name: str, out: dict) -> str:
        if name == "nested":
            return "nested, per fold: " + ", ".join(out["chosen"])
        mode, b = name.split("|")
        vectors = {"g2": "a word vector per grid", "g2first": "the 40 ms grid's word vector",
                   "g2newest": "the 0 ms grid's word vector"}[mode]
        return f"shipped recipe, grids at 0 and 40 ms, {vectors}, relaxed logit - {b}"

    return 0 if variants.combine_folds(OUT, reported(), REFERENCE, choose, what) else 1


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    return variants.fold_main(__doc__.splitlines()[0], combine, run_folds)


def run_folds(outer: list[int]) -> None:
    """Load every set once, then run and write each named outer fold."""
    real_set, synth_set, heldout_set, cache, network = levers.load_features(True, "end")
    sets = {}
    for name, clip_set in (("real", real_set), ("synth", synth_set), ("heldout", heldout_set)):
        sets[name] = {EVAL: clip_set,
                      PAIR: levers.phase_sets(clip_set, cache, network, "end", (PAIR,))[PAIR]}
    extra = negatives.load_extra(cache, network)
    vocabulary = load_vocabulary()
    folds, groups, extra_group = variants.fold_groups(real_set, synth_set, extra)
    variants.write_folds(OUT, outer, lambda fold: run_outer(
        fold, sets["real"], sets["synth"], extra, sets["heldout"], vocabulary, folds, groups,
        extra_group))


if __name__ == "__main__":
    sys.exit(main())
