"""Round 2k (README.md here): round 2f's placement recipes decided on two grids, nested.

Three recipes (the shipped one, one augmented placement per TTS clip, and that with six
per real clip) are trained per (outer, inner) fold as in round 2f and scored on the mean
posterior of two grids (0 and 40 ms) at every relaxed offset of round 2d; the reference
is the shipped recipe on two grids at b = 1.5, the default model, trained in this run.

    .venv/bin/python experiments/round2/placements_two_grids.py --outer 0,1,2   # one per core
    .venv/bin/python experiments/round2/placements_two_grids.py --outer 3,4
    .venv/bin/python experiments/round2/placements_two_grids.py --combine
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
from relaxed_offset import OFFSETS, train_logits  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from two_grid import EVAL, PAIR, outputs  # noqa: E402

# augmented placements per real clip and per TTS clip; listed in the rule's tie order
RECIPES: dict[str, dict] = {name: variants.RECIPES[name]
                            for name in ("shipped", "synth1", "real6_synth1")}
REFERENCE = "shipped|1.5"
OUT = RESULTS / "placements_two_grids"


def candidates() -> list[str]:
    """Every (recipe, offset) as "recipe|b", in the rule's tie order after the reference."""
    return [REFERENCE] + [f"{r}|{b}" for r in RECIPES for b in OFFSETS
                          if f"{r}|{b}" != REFERENCE]


def choose(pooled: dict[str, dict]) -> str:
    """Round 2f's rule (variants.choose) over this round's candidates."""
    return variants.choose(pooled, candidates(), REFERENCE)


def both_grids(logits, sets: dict[int, ClipSet], index: np.ndarray | None = None
               ) -> dict[int, np.ndarray]:
    """One model's logits of a set's clips (all, or ``index``) on the two grids."""
    return {o: logits(s if index is None else s.subset(index)) for o, s in sets.items()}


def run_outer(fold: int, real: dict[int, ClipSet], synth: dict[int, ClipSet], extra: ClipSet,
              heldout: dict[int, ClipSet], vocabulary, folds: np.ndarray, groups: np.ndarray,
              extra_group: np.ndarray) -> dict:
    """One outer fold: every recipe's inner CV at every offset, the choice, the outer rows."""
    started = time.monotonic()
    pooled: dict[str, dict] = {n: {} for n in candidates()}
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]
    for j, inner in enumerate(inner_ids):
        train_set = negatives.inner_train_set(real[EVAL], synth[EVAL], extra, folds, groups,
                                              extra_group, fold, inner, j)
        val_index, tts_index = np.flatnonzero(folds == inner), np.flatnonzero(groups == j)
        for recipe, overrides in RECIPES.items():
            logits, table = train_logits(train_set, vocabulary, 100 * fold + j, overrides)
            val, tts = both_grids(logits, real, val_index), both_grids(logits, synth, tts_index)
            variants.pool_modes(pooled, [recipe], lambda _m, b: (  # noqa: B023
                outputs(val, table, "two", b), outputs(tts, table, "two", b)),  # noqa: B023
                real[EVAL].subset(val_index), synth[EVAL].subset(tts_index), vocabulary)
            print(f"outer {fold} inner {j} {recipe}: b=1.5 "
                  f"{pooled[f'{recipe}|1.5']['moving_right']}/{pooled[f'{recipe}|1.5']['moving']}",
                  file=sys.stderr, flush=True)
        del train_set
    chosen = choose(pooled)
    test_index = np.flatnonzero(folds == fold)
    train_parts = ClipSet.join([real[EVAL].subset(np.flatnonzero(folds != fold)), synth[EVAL],
                                extra])
    outer = {}
    for recipe, overrides in RECIPES.items():
        logits, table = train_logits(train_parts, vocabulary, fold, overrides)
        test, held = both_grids(logits, real, test_index), both_grids(logits, heldout)
        outer.update(variants.outer_scores([recipe], lambda part, _m, b: outputs(  # noqa: B023
            test if part == "real" else held, table, "two", b),  # noqa: B023
            real[EVAL].subset(test_index), heldout[EVAL], vocabulary))
    return variants.outer_result(fold, pooled, chosen, outer, started)


def combine() -> int:
    """The nested row, the reference's and every (recipe, offset)'s outer row."""

    def what(name: str, out: dict) -> str:
        if name == "nested":
            return "nested, per fold: " + ", ".join(out["chosen"])
        recipe, b = name.split("|")
        placements = RECIPES[recipe]
        return (f"negatives_b1 with {placements['real_variants']} real and "
                f"{placements['synth_variants']} TTS augmented placements, two grids, "
                f"relaxed logit - {b}")

    return 0 if variants.combine_folds(OUT, candidates(), REFERENCE, choose, what,
                                       lambda _runs: {"recipes": RECIPES}) else 1


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    return variants.fold_main(__doc__.splitlines()[0], combine, run_folds)


def run_folds(outer: list[int]) -> None:
    """Load every set once (six real and one TTS augmented placements, the 0 ms grid's
    evaluation placements), then run and write each named outer fold."""
    real_set, synth_set, heldout_set, cache, network = levers.load_features(
        True, "end", real_variants=6, synth_variants=1)
    real = {**levers.phase_sets(real_set, cache, network, "end", (PAIR,)), EVAL: real_set}
    synth = {**levers.phase_sets(synth_set, cache, network, "end", (PAIR,)), EVAL: synth_set}
    heldout = {**levers.phase_sets(heldout_set, cache, network, "end", (PAIR,)),
               EVAL: heldout_set}
    extra = negatives.load_extra(cache, network, 1)
    vocabulary = load_vocabulary()
    folds, groups, extra_group = variants.fold_groups(real_set, synth_set, extra)
    variants.write_folds(OUT, outer, lambda fold: run_outer(
        fold, real, synth, extra, heldout, vocabulary, folds, groups, extra_group))


if __name__ == "__main__":
    sys.exit(main())
