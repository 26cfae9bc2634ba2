"""Round 2i (README.md here): the shipped recipe and round 2h's decide together, nested.

Per (outer, inner) fold of round 2e, with round 2g's and 2h's seeds, two models are
trained: ``g`` (the word vector of the span ending at the grid, the shipped recipe) and
``i`` (the span ending at the instant, round 2h's). Candidates are means of their
posteriors on the grids at 0 and 40 ms (see ``MODES``), at every relaxed offset of round
2d; the reference is the shipped model, ``g2`` at b = 1.5.

    .venv/bin/python experiments/round2/span_ensemble.py --outer 0,1   # about one per core
    .venv/bin/python experiments/round2/span_ensemble.py --outer 2,3
    .venv/bin/python experiments/round2/span_ensemble.py --outer 4
    .venv/bin/python experiments/round2/span_ensemble.py --combine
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
from instant_span import InstantSpans, pair_map, with_instant_words  # noqa: E402
from levers import RESULTS, ClipSet  # noqa: E402
from relaxed_offset import OFFSETS, train_logits, trajectories  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from two_grid import EVAL, PAIR  # noqa: E402

# each mode: the (model, grid) posteriors it averages
MODES = {"g2": (("g", EVAL), ("g", PAIR)),
         "ens1": (("g", EVAL), ("i", PAIR)),
         "ens2": (("g", EVAL), ("g", PAIR), ("i", EVAL), ("i", PAIR))}
REFERENCE = "g2|1.5"
OUT = RESULTS / "span_ensemble"


def candidates() -> list[str]:
    """Every (mode, offset) as "mode|b", in the rule's tie order after the reference."""
    return [REFERENCE] + [f"{m}|{b}" for m in MODES for b in OFFSETS
                          if f"{m}|{b}" != REFERENCE]


def choose(pooled: dict[str, dict]) -> str:
    """Round 2f's rule (variants.choose) over this round's candidates."""
    return variants.choose(pooled, candidates(), REFERENCE)


def outputs(logits: dict[tuple[str, int], np.ndarray], table: np.ndarray, mode: str,
            b: float) -> np.ndarray:
    """The mean of the mode's (model, grid) trajectories."""
    parts = [trajectories(logits[key], table, b) for key in MODES[mode]]
    return (sum(parts) / len(parts)).astype(np.float32)


def both_logits(model_g, model_i, grid_set: ClipSet, grid_pair: ClipSet,
                instant_set: ClipSet, instant_pair: ClipSet) -> dict:
    """Each (model, grid)'s logits of the same clips."""
    return {("g", EVAL): model_g(grid_set), ("g", PAIR): model_g(grid_pair),
            ("i", EVAL): model_i(instant_set),
            ("i", PAIR): model_i(pair_map(instant_set, instant_pair))}


def run_outer(fold: int, sets: dict, vocabulary, folds: np.ndarray, groups: np.ndarray,
              extra_group: np.ndarray) -> dict:
    """One outer fold: the inner CV of every mode at every offset, the choice, the rows."""
    started = time.monotonic()
    pooled: dict[str, dict] = {n: {} for n in candidates()}
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]

    def train(real_index, synth_index, extra_index, seed):
        models = {}
        for kind in ("g", "i"):
            train_set = ClipSet.join([sets["real", kind].subset(real_index),
                                      sets["synth", kind].subset(synth_index),
                                      sets["extra", kind].subset(extra_index)])
            models[kind], table = train_logits(train_set, vocabulary, seed)
        return models["g"], models["i"], table

    def logits_of(model_g, model_i, name, index=None):
        def pick(s):
            return s if index is None else s.subset(index)
        return both_logits(model_g, model_i, pick(sets[name, "g"]), pick(sets[name, "pair"]),
                           pick(sets[name, "i"]), pick(sets[name, "pair"]))

    for j, inner in enumerate(inner_ids):
        model_g, model_i, table = train(np.flatnonzero((folds != fold) & (folds != inner)),
                                        np.flatnonzero(groups != j),
                                        np.flatnonzero(extra_group != j), 100 * fold + j)
        val_index, tts_index = np.flatnonzero(folds == inner), np.flatnonzero(groups == j)
        val = logits_of(model_g, model_i, "real", val_index)
        tts = logits_of(model_g, model_i, "synth", tts_index)
        val_set, tts_set = sets["real", "g"].subset(val_index), sets["synth", "g"].subset(
            tts_index)
        variants.pool_modes(pooled, MODES, lambda m, b: (outputs(val, table, m, b),  # noqa: B023
                                                         outputs(tts, table, m, b)),  # noqa: B023
                            val_set, tts_set, vocabulary)
        print(f"outer {fold} inner {j}: " + ", ".join(
            f"{m} b=1.5 {pooled[f'{m}|1.5']['moving_right']}/{pooled[f'{m}|1.5']['moving']}"
            for m in MODES), file=sys.stderr, flush=True)
    chosen = choose(pooled)
    test_index = np.flatnonzero(folds == fold)
    everything = np.arange(len(sets["synth", "g"].clips))
    model_g, model_i, table = train(np.flatnonzero(folds != fold), everything,
                                    np.arange(len(sets["extra", "g"].clips)), fold)
    test = logits_of(model_g, model_i, "real", test_index)
    held = logits_of(model_g, model_i, "heldout")
    test_set = sets["real", "g"].subset(test_index)
    outer = variants.outer_scores(MODES, lambda part, m, b: outputs(
        test if part == "real" else held, table, m, b), test_set, sets["heldout", "g"], vocabulary)
    return variants.outer_result(fold, pooled, chosen, outer, started)


def combine() -> int:
    """The nested row and every (mode, offset)'s outer row, from the fold files."""

    def what(name: str, out: dict) -> str:
        if name == "nested":
            return "nested, per fold: " + ", ".join(out["chosen"])
        mode, b = name.split("|")
        parts = " + ".join(f"{k} at {grid // 16} ms" for k, grid in MODES[mode])
        return f"mean posterior of {parts}, relaxed logit - {b}"

    return 0 if variants.combine_folds(OUT, candidates(), REFERENCE, choose, what) else 1


def load_sets() -> dict:
    """Every set the candidates read: grid and instant word vectors, both grids."""
    real, synth, heldout, cache, network = levers.load_features(True, "end")
    extra = negatives.load_extra(cache, network)
    spans = InstantSpans(cache.front_end, cache.cache_dir, cache.bank, cache.seed,
                         cache.progress)
    sets = {}
    for name, clip_set, what in (("real", real, "real"), ("synth", synth, "synthetic"),
                                 ("extra", extra, "negatives"),
                                 ("heldout", heldout, "held-out synthetic")):
        sets[name, "g"] = clip_set
        sets[name, "i"] = with_instant_words(clip_set, spans, network, what)
        if name != "extra":  # the extra negatives are only trained on
            sets[name, "pair"] = levers.phase_sets(clip_set, cache, network, "end",
                                                   (PAIR,))[PAIR]
    return sets


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    return variants.fold_main(__doc__.splitlines()[0], combine, run_folds)


def run_folds(outer: list[int]) -> None:
    """Load every set once, then run and write each named outer fold."""
    sets = load_sets()
    vocabulary = load_vocabulary()
    folds, groups, extra_group = variants.fold_groups(sets["real", "g"], sets["synth", "g"],
                                                      sets["extra", "g"])
    variants.write_folds(OUT, outer, lambda fold: run_outer(
        fold, sets, vocabulary, folds, groups, extra_group))


if __name__ == "__main__":
    sys.exit(main())
