"""Nested selection of the posterior head's training recipe (README.md here: "Round 2b").

For each outer fold, every candidate recipe is scored by an inner 4-fold speaker-grouped
CV on the outer training speakers (the TTS voices are split 4 ways too, so each inner
fold's everyday-word false activations come from voices it did not train on); the rule
picks one, which is trained on the whole outer training set and scored on the outer fold
and the held-out TTS. Every candidate's outer score is kept too (the CV table's rows).

    .venv/bin/python experiments/round2/nested.py --outer 0,1,2   # one process per core
    .venv/bin/python experiments/round2/nested.py --outer 3,4
    .venv/bin/python experiments/round2/nested.py --combine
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
import torch  # noqa: E402
from levers import MOVING, RESULTS, ClipSet, decisions, score  # noqa: E402
from traj_cnn.datasets.synth import SILENCE_FOLDER, SPEECH_COMMANDS_OTHER_WORDS  # noqa: E402
from traj_cnn.datasets.word_lists import resembles_command  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import (  # noqa: E402
    EmbeddingTrainConfig,
    predict_set,
    speaker_folds,
    train_head,
)


def overrides_of(lever: levers.Lever) -> dict:
    """The training options in which a posterior_both lever differs from round two's."""
    base = levers.LEVERS["posterior_both"]
    return {field: getattr(lever, field)
            for field in ("word_crop", "epochs", "real_weight", "ce_weight", "dropout")
            if getattr(lever, field) != getattr(base, field)}


# Every recipe a nested run may compare (the levers on both networks, defined once in
# levers.py); --candidates picks them, the shipped one first.
RECIPES: dict[str, dict] = {
    "central": overrides_of(levers.LEVERS["posterior_both"]),
    "end": overrides_of(levers.LEVERS["posterior_both_end"]),
    **{name: overrides_of(lever) for name, lever in levers.LEVERS.items()
       if name.startswith("end_") and lever.members == 1},
}
# Round 2b's run. Listed simplest first: a tie (within TIE points) goes to the earlier one.
CANDIDATES: dict[str, dict] = {n: RECIPES[n] for n in ("central", "end")}
FALLBACK = "central"  # the shipped recipe, when no candidate passes
FA_SC_BAR, FA_TTS_BAR, TIE = 0.010, 0.015, 0.005
TTS_RISE = 0.005  # the corrected rule: inner TTS rate at most the shipped recipe's + this
OUT = RESULTS / "nested"


def train(sets: dict[str, ClipSet], vocabulary, overrides: dict, seed: int):
    """A posterior head on both networks with the candidate's overrides, trained on the
    set of its word crop; predict(sets) scores the same crop's set."""
    fields = {"epochs": 20, "real_variants": levers.REAL_VARIANTS, **overrides}
    crop = fields.get("word_crop", "central")
    train_set = sets[crop]
    config = EmbeddingTrainConfig(data_dirs=[], out_dir=RESULTS, clips_per_epoch=4000,
                                  progress=False, head="posterior", word_network=True,
                                  **fields)
    config.validate()
    model, normaliser, _ = train_head(train_set, vocabulary, config, seed, lambda _m: None)
    return lambda by_crop: predict_set(model, normaliser, by_crop[crop], 16)


def everyday_mask(words: list[str], vocabulary) -> np.ndarray:
    """Words outside the vocabulary that are not Speech Commands words, silence or
    resembling a command (the held-out TTS figure's kind)."""
    return np.array([w not in vocabulary and w not in SPEECH_COMMANDS_OTHER_WORDS
                     and w != SILENCE_FOLDER and not resembles_command(w) for w in words])


def inner_counts(outputs: np.ndarray, clip_set: ClipSet, tts_out: np.ndarray,
                 tts_set: ClipSet, vocabulary) -> dict:
    """Counts to pool over inner folds: moving right/total, SC unknown and TTS fired."""
    truth = clip_set.words
    decided, published = decisions(outputs, vocabulary)
    moves = np.any(published > 0.5, axis=1)
    moving = [i for i, w in enumerate(truth) if w in MOVING]
    sc = np.array([w not in vocabulary and w in SPEECH_COMMANDS_OTHER_WORDS for w in truth])
    tts_moves = np.any(decisions(tts_out, vocabulary)[1] > 0.5, axis=1)
    everyday = everyday_mask(tts_set.words, vocabulary)
    return {"moving_right": int(sum(decided[i] == truth[i] for i in moving)),
            "moving": len(moving), "sc_fired": int(moves[sc].sum()), "sc": int(sc.sum()),
            "tts_fired": int(tts_moves[everyday].sum()), "tts": int(everyday.sum())}


def choose(pooled: dict[str, dict], corrected: bool = True) -> str:
    """The rule: pass both false-activation bars, then the highest moving accuracy. The
    corrected rule (README.md) bounds the TTS rate by the shipped recipe's + 0.5 points,
    as the written one's absolute bar failed every recipe on these inner voices."""
    rates = {n: (c["moving_right"] / c["moving"], c["sc_fired"] / max(1, c["sc"]),
                 c["tts_fired"] / max(1, c["tts"])) for n, c in pooled.items()}
    tts_bar = rates[FALLBACK][2] + TTS_RISE if corrected else FA_TTS_BAR
    passing = [n for n in CANDIDATES if rates[n][1] <= FA_SC_BAR and rates[n][2] <= tts_bar]
    if not passing:
        return FALLBACK
    best = max(rates[n][0] for n in passing)
    return next(n for n in passing if rates[n][0] >= best - TIE)


def any_crop(sets: dict[str, ClipSet]) -> ClipSet:
    """One crop's set: the clips, their words and maps are the same in every crop's."""
    return next(iter(sets.values()))


def subset(sets: dict[str, ClipSet], index: np.ndarray) -> dict[str, ClipSet]:
    """The same clips of every crop's set."""
    return {crop: clip_set.subset(index) for crop, clip_set in sets.items()}


def join(*parts: dict[str, ClipSet]) -> dict[str, ClipSet]:
    """Per crop, the parts' sets joined."""
    return {crop: ClipSet.join([part[crop] for part in parts]) for crop in parts[0]}


def run_outer(fold: int, real: dict, synth: dict, heldout: dict, vocabulary,
              folds: np.ndarray, tts_groups: np.ndarray) -> dict:
    """One outer fold: inner CV of every candidate, the choice, every outer score."""
    started = time.monotonic()
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]
    pooled = {n: {} for n in CANDIDATES}
    for j, inner in enumerate(inner_ids):
        train_real = np.flatnonzero((folds != fold) & (folds != inner))
        train_sets = join(subset(real, train_real),
                          subset(synth, np.flatnonzero(tts_groups != j)))
        val = subset(real, np.flatnonzero(folds == inner))
        tts_val = subset(synth, np.flatnonzero(tts_groups == j))
        for name, overrides in CANDIDATES.items():
            predict = train(train_sets, vocabulary, overrides, 100 * fold + j)
            counts = inner_counts(predict(val), any_crop(val), predict(tts_val),
                                  any_crop(tts_val), vocabulary)
            for key, value in counts.items():
                pooled[name][key] = pooled[name].get(key, 0) + value
            print(f"outer {fold} inner {j} {name}: {counts}", file=sys.stderr, flush=True)
    chosen = choose(pooled, corrected=False)
    outer_train = join(subset(real, np.flatnonzero(folds != fold)), synth)
    test = subset(real, np.flatnonzero(folds == fold))
    outer = {}
    for name, overrides in CANDIDATES.items():
        predict = train(outer_train, vocabulary, overrides, fold)
        outputs = predict(test)
        outer[name] = {"real": score(outputs, any_crop(test), vocabulary),
                       "heldout_tts": score(predict(heldout), any_crop(heldout), vocabulary),
                       "decided": decisions(outputs, vocabulary)[0]}
        print(f"outer {fold} {name}: moving {outer[name]['real']['moving_command_accuracy']:.3f}",
              file=sys.stderr, flush=True)
    return {"fold": fold, "inner_pooled": pooled, "chosen": chosen, "outer": outer,
            "truth": any_crop(test).words, "seconds": time.monotonic() - started}


def combine() -> int:
    """The nested figure and every candidate's outer CV, from the per-fold files."""
    runs = [json.loads(p.read_text()) for p in sorted(OUT.glob("fold*.json"))]
    if not runs:
        print(f"no fold files in {OUT}", file=sys.stderr)
        return 1
    rows = {name: [r["outer"][name] for r in runs] for name in CANDIDATES}
    written = [choose(r["inner_pooled"], corrected=False) for r in runs]
    corrected = [choose(r["inner_pooled"]) for r in runs]
    rows["nested_written_rule"] = [r["outer"][c] for r, c in zip(runs, written, strict=True)]
    rows["nested"] = [r["outer"][c] for r, c in zip(runs, corrected, strict=True)]
    pooled_all = {n: {k: sum(r["inner_pooled"][n][k] for r in runs)
                      for k in runs[0]["inner_pooled"][n]} for n in CANDIDATES}
    out = {"folds": [r["fold"] for r in runs], "chosen_written_rule": written,
           "chosen": corrected, "shipped_by_the_rule": choose(pooled_all),
           "inner_pooled_all_folds": pooled_all, "candidates": CANDIDATES, "rows": {}}
    for name, entries in rows.items():
        out["rows"][name] = {
            "real": {"summary": levers.summary([e["real"] for e in entries])},
            "heldout_tts": {"summary": levers.summary([e["heldout_tts"] for e in entries])}}
    (OUT.parent / f"{OUT.name}.json").write_text(json.dumps(out, indent=2) + "\n")
    what = {"nested": "nested, corrected rule, per fold: " + ", ".join(corrected),
            "nested_written_rule": "nested, rule as written, per fold: " + ", ".join(written)}
    table = {"levers": {n: {"what": what.get(n) or json.dumps(CANDIDATES[n]),
                            "folds_run": len(runs), **v} for n, v in out["rows"].items()}}
    levers.write_table(table, OUT.parent / f"{OUT.name}.md")
    print((OUT.parent / f"{OUT.name}.md").read_text())
    return 0


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    global CANDIDATES, FALLBACK, OUT
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outer", default="0,1,2,3,4")
    parser.add_argument("--combine", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--candidates", default="central,end",
                        help="recipes to compare, the shipped one first (it is the fallback)")
    parser.add_argument("--out", type=pathlib.Path, default=OUT,
                        help="folder of the per-fold files (combine writes beside it)")
    args = parser.parse_args()
    names = [n.strip() for n in args.candidates.split(",") if n.strip()]
    if not names or any(n not in RECIPES for n in names):
        parser.error(f"--candidates from {', '.join(RECIPES)}")
    CANDIDATES, FALLBACK, OUT = {n: RECIPES[n] for n in names}, names[0], args.out
    if args.combine:
        return combine()
    torch.set_num_threads(args.threads)
    real, synth, heldout = {}, {}, {}
    crops = {r.get("word_crop", "central") for r in CANDIDATES.values()}
    for crop in sorted(crops):
        real[crop], synth[crop], heldout[crop], _cache, _network = levers.load_features(
            True, crop)
    vocabulary = load_vocabulary()
    folds = speaker_folds(any_crop(real).clips, 5, 0)
    tts_groups = speaker_folds(any_crop(synth).clips, 4, 1)
    OUT.mkdir(parents=True, exist_ok=True)
    for fold in (int(f) for f in args.outer.split(",")):
        result = run_outer(fold, real, synth, heldout, vocabulary, folds, tts_groups)
        (OUT / f"fold{fold}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
