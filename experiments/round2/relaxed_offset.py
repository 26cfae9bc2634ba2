"""Round 2d (README.md here): a decision-time offset against the relaxed class, nested.

The shipped recipe is trained once per (outer, inner) fold; every offset ``b`` lowers
the relaxed class's logit of the same model's outputs, so the offsets share a training.

    .venv/bin/python experiments/round2/relaxed_offset.py --outer 0,1,2   # one per core
    .venv/bin/python experiments/round2/relaxed_offset.py --outer 3,4
    .venv/bin/python experiments/round2/relaxed_offset.py --combine
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import levers  # noqa: E402
import nested  # noqa: E402
import torch  # noqa: E402
from levers import RESULTS, ClipSet, score  # noqa: E402
from traj_cnn.runtime.heads import RELAXED_CLASS  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import (  # noqa: E402
    EmbeddingTrainConfig,
    crop,
    speaker_folds,
    train_head,
)

OFFSETS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
FA_RISE, TIE = 0.003, 0.005
RECIPE = "end_dropout4"  # the shipped recipe (MODEL_CARD.md)
OUT = RESULTS / "relaxed_offset"


def shipped_config(overrides: dict | None = None) -> EmbeddingTrainConfig:
    """The shipped recipe's training options, with ``overrides``."""
    fields = {"epochs": 20, "real_variants": levers.REAL_VARIANTS,
              **nested.RECIPES[RECIPE], **(overrides or {})}
    config = EmbeddingTrainConfig(data_dirs=[], out_dir=RESULTS, clips_per_epoch=4000,
                                  progress=False, head="posterior", word_network=True,
                                  **fields)
    config.validate()
    return config


def train_logits(train_set: ClipSet, vocabulary, seed: int, overrides: dict | None = None):
    """The shipped recipe (with ``overrides`` of its training options) trained on
    ``train_set``; returns logits(set) and the table."""
    config = shipped_config(overrides)
    model, normaliser, _ = train_head(train_set, vocabulary, config, seed, lambda _m: None)
    model.eval()
    if model.classes[-1] != RELAXED_CLASS:
        raise RuntimeError("the posterior head's last class is not the relaxed one")

    def logits(clip_set: ClipSet) -> np.ndarray:
        maps = normaliser.apply(np.asarray(crop(clip_set.maps[0], 16), np.float32))
        with torch.inference_mode():
            return model.logits(torch.from_numpy(maps), torch.from_numpy(
                np.asarray(clip_set.word_vectors[0], np.float32))).numpy()

    return logits, model.table.numpy().copy()


def trajectories(logits: np.ndarray, table: np.ndarray, offset: float) -> np.ndarray:
    """softmax(logits - offset on the relaxed class) @ table, clamped as the node does."""
    shifted = np.array(logits, np.float64)
    shifted[:, -1] -= offset
    shifted -= shifted.max(axis=1, keepdims=True)
    posterior = np.exp(shifted)
    posterior /= posterior.sum(axis=1, keepdims=True)
    return np.clip(posterior @ table, 0.0, 1.0).astype(np.float32)


def choose(pooled: dict[str, dict]) -> str:
    """The written rule: FA within 0.3 points of b = 0's, then the best accuracy; a tie
    within 0.5 points goes to the smaller offset."""
    rates = {b: (c["moving_right"] / c["moving"], c["sc_fired"] / max(1, c["sc"]),
                 c["tts_fired"] / max(1, c["tts"])) for b, c in pooled.items()}
    base = rates[str(OFFSETS[0])]
    passing = [str(b) for b in OFFSETS if rates[str(b)][1] <= base[1] + FA_RISE
               and rates[str(b)][2] <= base[2] + FA_RISE]
    best = max(rates[b][0] for b in passing)
    return next(b for b in passing if rates[b][0] >= best - TIE)


def run_outer(fold: int, real: ClipSet, synth: ClipSet, heldout: ClipSet, vocabulary,
              folds: np.ndarray, tts_groups: np.ndarray) -> dict:
    """One outer fold: the inner CV of every offset, the choice, every offset's outer row."""
    started = time.monotonic()
    pooled = {str(b): {} for b in OFFSETS}
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]
    for j, inner in enumerate(inner_ids):
        train_set = ClipSet.join([real.subset(np.flatnonzero((folds != fold) & (folds != inner))),
                                  synth.subset(np.flatnonzero(tts_groups != j))])
        val = real.subset(np.flatnonzero(folds == inner))
        tts_val = synth.subset(np.flatnonzero(tts_groups == j))
        logits, table = train_logits(train_set, vocabulary, 100 * fold + j)
        val_logits, tts_logits = logits(val), logits(tts_val)
        for b in OFFSETS:
            c = nested.inner_counts(trajectories(val_logits, table, b), val,
                                    trajectories(tts_logits, table, b), tts_val, vocabulary)
            for key, value in c.items():
                pooled[str(b)][key] = pooled[str(b)].get(key, 0) + value
        print(f"outer {fold} inner {j}: " + ", ".join(
            f"b={b} {pooled[str(b)]['moving_right']}/{pooled[str(b)]['moving']}"
            for b in OFFSETS), file=sys.stderr, flush=True)
    chosen = choose(pooled)
    outer = outer_rows([real.subset(np.flatnonzero(folds != fold)), synth],
                       real.subset(np.flatnonzero(folds == fold)), heldout, vocabulary, fold,
                       f"b={chosen}")
    return {"fold": fold, "inner_pooled": pooled, "chosen": chosen, "outer": outer,
            "seconds": time.monotonic() - started}


def outer_rows(train_parts: list[ClipSet], test: ClipSet, heldout: ClipSet, vocabulary,
               fold: int, chosen: str, overrides: dict | None = None) -> dict[str, dict]:
    """The recipe trained on the outer training parts, scored at every offset."""
    logits, table = train_logits(ClipSet.join(train_parts), vocabulary, fold, overrides)
    test_logits, heldout_logits = logits(test), logits(heldout)
    outer = {str(b): {"real": score(trajectories(test_logits, table, b), test, vocabulary),
                      "heldout_tts": score(trajectories(heldout_logits, table, b), heldout,
                                           vocabulary)} for b in OFFSETS}
    print(f"outer {fold}: chose {chosen}; " + ", ".join(
        f"b={b} {outer[str(b)]['real']['moving_command_accuracy']:.3f}" for b in OFFSETS),
        file=sys.stderr, flush=True)
    return outer


def combine() -> int:
    """The nested row and every offset's outer CV row, from the per-fold files."""
    runs = [json.loads(p.read_text()) for p in sorted(OUT.glob("fold*.json"))]
    if not runs:
        print(f"no fold files in {OUT}", file=sys.stderr)
        return 1
    rows = {f"b={b}": [r["outer"][str(b)] for r in runs] for b in OFFSETS}
    rows["nested"] = [r["outer"][r["chosen"]] for r in runs]
    out = {"folds": [r["fold"] for r in runs], "chosen": [r["chosen"] for r in runs],
           "recipe": RECIPE, "offsets": list(OFFSETS), "inner_pooled": {
               r["fold"]: r["inner_pooled"] for r in runs}, "rows": {}}
    for name, entries in rows.items():
        out["rows"][name] = {
            "real": {"summary": levers.summary([e["real"] for e in entries])},
            "heldout_tts": {"summary": levers.summary([e["heldout_tts"] for e in entries])}}
    (OUT.parent / f"{OUT.name}.json").write_text(json.dumps(out, indent=2) + "\n")
    what = {"nested": "nested, per fold: b = " + ", ".join(out["chosen"])}
    table = {"levers": {n: {"what": what.get(n, f"{RECIPE}, relaxed logit - {n[2:]}"),
                            "folds_run": len(runs), **v} for n, v in out["rows"].items()}}
    levers.write_table(table, OUT.parent / f"{OUT.name}.md")
    print((OUT.parent / f"{OUT.name}.md").read_text())
    return 0


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    global OUT
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outer", default="0,1,2,3,4")
    parser.add_argument("--combine", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=pathlib.Path, default=OUT,
                        help="folder of the per-fold files (combine writes beside it)")
    args = parser.parse_args()
    OUT = args.out
    if args.combine:
        return combine()
    torch.set_num_threads(args.threads)
    real, synth, heldout, _cache, _network = levers.load_features(True, "end")
    vocabulary = load_vocabulary()
    folds = speaker_folds(real.clips, 5, 0)
    tts_groups = speaker_folds(synth.clips, 4, 1)
    OUT.mkdir(parents=True, exist_ok=True)
    for fold in (int(f) for f in args.outer.split(",")):
        result = run_outer(fold, real, synth, heldout, vocabulary, folds, tts_groups)
        (OUT / f"fold{fold}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
