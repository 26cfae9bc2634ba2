"""Round 2h (README.md here): the word network on the audio ending at the instant, nested.

The shipped recipe is trained once per (outer, inner) fold as in round 2e, but every
placement's word vector (training, validation, test) is of the span that ends at the
detector's instant, not at the grid's newest window. The word vector then does not depend
on the grid phase, so two grids need the word network once. Scored on one grid and on the
mean posterior of two (0 and 40 ms), at every relaxed offset of round 2d; the reference is
the shipped model at b = 1, whose counts are round 2e's fold files (the same recipe, seeds
and folds, reproduced exactly in rounds 2f and 2g).

    .venv/bin/python experiments/round2/instant_span.py --outer 0,1   # about one per core
    .venv/bin/python experiments/round2/instant_span.py --outer 2,3
    .venv/bin/python experiments/round2/instant_span.py --outer 4
    .venv/bin/python experiments/round2/instant_span.py --combine
"""

from __future__ import annotations

import json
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
from traj_cnn.training.embedding_training import EmbeddingCache  # noqa: E402
from two_grid import EVAL, MODES, PAIR, outputs  # noqa: E402

REFERENCE = "shipped|1.0"
OUT = RESULTS / "instant_span"
SHIPPED_FOLDS = RESULTS / "negatives"  # round 2e: the shipped model's counts and rows


class InstantSpans(EmbeddingCache):
    """The cache's placements, each span cut at the detector's instant (grid offset 0);
    the same streams, since the offset is drawn after the stream is built."""

    def _key(self, clips, variant: int) -> str:
        return "instant-" + super()._key(clips, variant)

    def spans(self, clips, variant: int, grid_offset: int | None = None) -> list[np.ndarray]:
        """The parent's spans, always cut at the instant (another offset is refused)."""
        if grid_offset not in (None, 0):
            raise ValueError(f"InstantSpans cut at the instant, not at offset {grid_offset}")
        return super().spans(clips, variant, grid_offset=0)


def with_instant_words(clip_set: ClipSet, spans: InstantSpans, network, what: str) -> ClipSet:
    """``clip_set``'s maps with every placement's word vector at the instant."""
    vectors = np.stack([spans.word_vectors(clip_set.clips, v, what, network, "end")
                        for v in range(clip_set.maps.shape[0])])
    return ClipSet(clip_set.clips, clip_set.maps, clip_set.synthetic, vectors)


def candidates() -> list[str]:
    """The reference, then every (mode, offset) as "mode|b" in the rule's tie order."""
    return [REFERENCE] + [f"{m}|{b}" for m in MODES for b in OFFSETS]


def choose(pooled: dict[str, dict]) -> str:
    """Round 2f's rule (variants.choose) over this round's candidates."""
    return variants.choose(pooled, candidates(), REFERENCE)


def pair_map(clip_set: ClipSet, pair: ClipSet) -> ClipSet:
    """The 0 ms grid's maps with ``clip_set``'s (instant) word vectors: one word vector
    serves both grids."""
    return ClipSet(clip_set.clips, pair.maps[:1], clip_set.synthetic, clip_set.word_vectors[:1])


def run_outer(fold: int, real: ClipSet, real_pair: ClipSet, synth: ClipSet,
              synth_pair: ClipSet, extra: ClipSet, heldout: ClipSet, heldout_pair: ClipSet,
              vocabulary, folds: np.ndarray, groups: np.ndarray, extra_group: np.ndarray
              ) -> dict:
    """One outer fold: the inner CV at every (mode, offset), the choice, the outer rows."""
    started = time.monotonic()
    reference = json.loads((SHIPPED_FOLDS / f"fold{fold}.json").read_text())
    pooled: dict[str, dict] = {n: {} for n in candidates()}
    pooled[REFERENCE] = reference["inner_pooled"]["1.0"]
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]
    for j, inner in enumerate(inner_ids):
        train_set = negatives.inner_train_set(real, synth, extra, folds, groups, extra_group,
                                              fold, inner, j)
        logits, table = train_logits(train_set, vocabulary, 100 * fold + j)
        del train_set
        val_index, tts_index = np.flatnonzero(folds == inner), np.flatnonzero(groups == j)
        val_set, tts_set = real.subset(val_index), synth.subset(tts_index)
        val = {EVAL: logits(val_set), PAIR: logits(pair_map(val_set, real_pair.subset(val_index)))}
        tts = {EVAL: logits(tts_set), PAIR: logits(pair_map(tts_set, synth_pair.subset(tts_index)))}
        variants.pool_modes(pooled, MODES, lambda m, b: (outputs(val, table, m, b),  # noqa: B023
                                                         outputs(tts, table, m, b)),  # noqa: B023
                            val_set, tts_set, vocabulary)
        print(f"outer {fold} inner {j}: " + ", ".join(
            f"{m} b=1 {pooled[f'{m}|1.0']['moving_right']}/{pooled[f'{m}|1.0']['moving']}"
            for m in MODES), file=sys.stderr, flush=True)
    chosen = choose(pooled)
    test_index = np.flatnonzero(folds == fold)
    logits, table = train_logits(ClipSet.join([real.subset(np.flatnonzero(folds != fold)),
                                               synth, extra]), vocabulary, fold)
    test_set = real.subset(test_index)
    test = {EVAL: logits(test_set),
            PAIR: logits(pair_map(test_set, real_pair.subset(test_index)))}
    held = {EVAL: logits(heldout), PAIR: logits(pair_map(heldout, heldout_pair))}
    outer = variants.outer_scores(MODES, lambda part, m, b: outputs(
        test if part == "real" else held, table, m, b), test_set, heldout,
        vocabulary)
    outer["shipped"] = {"1.0": reference["outer"]["1.0"]}
    return variants.outer_result(fold, pooled, chosen, outer, started, "1.0")


def combine() -> int:
    """The nested row, the reference's and every (mode, offset)'s outer row."""

    def what(name: str, out: dict) -> str:
        if name == "nested":
            return "nested, per fold: " + ", ".join(out["chosen"])
        mode, b = name.split("|")
        if mode == "shipped":
            return "the shipped model (round 2e's fold files), one grid, word span at the grid"
        grids = "one grid (40 ms)" if mode == "one" else "mean of two grids (0, 40 ms)"
        return f"negatives_b1, word span at the instant, {grids}, relaxed logit - {b}"

    return 0 if variants.combine_folds(OUT, candidates(), REFERENCE, choose, what) else 1


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    return variants.fold_main(__doc__.splitlines()[0], combine, run_folds)


def run_folds(outer: list[int]) -> None:
    """Load every set once, then run and write each named outer fold."""
    real, synth, heldout, cache, network = levers.load_features(True, "end")
    extra = negatives.load_extra(cache, network)
    spans = InstantSpans(cache.front_end, cache.cache_dir, cache.bank, cache.seed,
                         cache.progress)
    real, synth, extra, heldout = (with_instant_words(s, spans, network, w) for s, w in (
        (real, "real"), (synth, "synthetic"), (extra, "negatives"),
        (heldout, "held-out synthetic")))
    pairs = {name: levers.phase_sets(s, cache, network, "end", (PAIR,))[PAIR]
             for name, s in (("real", real), ("synth", synth), ("heldout", heldout))}
    vocabulary = load_vocabulary()
    folds, groups, extra_group = variants.fold_groups(real, synth, extra)
    variants.write_folds(OUT, outer, lambda fold: run_outer(
        fold, real, pairs["real"], synth, pairs["synth"], extra, heldout, pairs["heldout"],
        vocabulary, folds, groups, extra_group))


if __name__ == "__main__":
    sys.exit(main())
