"""Round 2f (README.md here): more augmented placements per clip, nested.

Four recipes (the shipped one with 2 or 6 augmented placements per real clip, 0 or 1 per
TTS clip) are trained per (outer, inner) fold as in round 2e and scored at every relaxed
offset of round 2d; the reference is the shipped recipe at b = 1, trained in this run.

    .venv/bin/python experiments/round2/variants.py --outer 0,1,2   # one per core
    .venv/bin/python experiments/round2/variants.py --outer 3,4
    .venv/bin/python experiments/round2/variants.py --combine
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
import negatives  # noqa: E402
import nested  # noqa: E402
import relaxed_offset  # noqa: E402
import torch  # noqa: E402
from levers import RESULTS, ClipSet, score  # noqa: E402
from relaxed_offset import OFFSETS, train_logits, trajectories  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import speaker_folds  # noqa: E402

# augmented placements per real clip and per TTS clip; listed in the rule's tie order
RECIPES: dict[str, dict] = {
    "shipped": {"real_variants": 2, "synth_variants": 0},
    "real6": {"real_variants": 6, "synth_variants": 0},
    "synth1": {"real_variants": 2, "synth_variants": 1},
    "real6_synth1": {"real_variants": 6, "synth_variants": 1},
}
REFERENCE = "shipped|1.0"
FA_RISE, TIE = 0.003, 0.005
OUT = RESULTS / "variants"


def candidates() -> list[str]:
    """Every (recipe, offset) as "recipe|b", in the rule's tie order after the reference."""
    return [REFERENCE] + [f"{r}|{b}" for r in RECIPES for b in OFFSETS
                          if f"{r}|{b}" != REFERENCE]


def rates(counts: dict) -> tuple[float, float, float]:
    """Moving-command accuracy and the two false-activation rates of pooled counts."""
    return (counts["moving_right"] / counts["moving"], counts["sc_fired"] / max(1, counts["sc"]),
            counts["tts_fired"] / max(1, counts["tts"]))


def choose(pooled: dict[str, dict], names: list[str] | None = None,
           reference: str = REFERENCE) -> str:
    """The written rule: both FA within 0.3 points of the reference's, then the best
    accuracy; a tie within 0.5 points goes to the earliest of ``names`` (candidates())."""
    of = {n: rates(c) for n, c in pooled.items()}
    base = of[reference]
    passing = [n for n in (names or candidates()) if of[n][1] <= base[1] + FA_RISE
               and of[n][2] <= base[2] + FA_RISE]
    best = max(of[n][0] for n in passing)
    return next(n for n in passing if of[n][0] >= best - TIE)


def run_outer(fold: int, real: ClipSet, synth: ClipSet, extra: ClipSet, heldout: ClipSet,
              vocabulary, folds: np.ndarray, groups: np.ndarray, extra_group: np.ndarray
              ) -> dict:
    """One outer fold: every recipe's inner CV at every offset, the choice, the outer rows."""
    started = time.monotonic()
    pooled: dict[str, dict] = {n: {} for n in candidates()}
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]
    for j, inner in enumerate(inner_ids):
        train_set = negatives.inner_train_set(real, synth, extra, folds, groups, extra_group,
                                              fold, inner, j)
        val = real.subset(np.flatnonzero(folds == inner))
        tts_val = synth.subset(np.flatnonzero(groups == j))
        for recipe, overrides in RECIPES.items():
            logits, table = train_logits(train_set, vocabulary, 100 * fold + j, overrides)
            val_logits, tts_logits = logits(val), logits(tts_val)
            for b in OFFSETS:
                counts = nested.inner_counts(trajectories(val_logits, table, b), val,
                                             trajectories(tts_logits, table, b), tts_val,
                                             vocabulary)
                for key, value in counts.items():
                    entry = pooled[f"{recipe}|{b}"]
                    entry[key] = entry.get(key, 0) + value
            print(f"outer {fold} inner {j} {recipe}: b=1 "
                  f"{pooled[f'{recipe}|1.0']['moving_right']}/{pooled[f'{recipe}|1.0']['moving']}",
                  file=sys.stderr, flush=True)
        del train_set
    chosen = choose(pooled)
    outer_train = [real.subset(np.flatnonzero(folds != fold)), synth, extra]
    test = real.subset(np.flatnonzero(folds == fold))
    outer = {recipe: relaxed_offset.outer_rows(outer_train, test, heldout, vocabulary, fold,
                                               chosen, overrides)
             for recipe, overrides in RECIPES.items()}
    return {"fold": fold, "inner_pooled": pooled, "chosen": chosen, "outer": outer,
            "seconds": time.monotonic() - started}


def pool_modes(pooled: dict[str, dict], modes, outputs_at, val_set: ClipSet,
               tts_set: ClipSet, vocabulary) -> None:
    """Add one inner fold's counts of every "mode|b" to ``pooled``; ``outputs_at(mode, b)``
    gives the (validation, inner TTS) trajectories."""
    for mode in modes:
        for b in OFFSETS:
            val_out, tts_out = outputs_at(mode, b)
            counts = nested.inner_counts(val_out, val_set, tts_out, tts_set, vocabulary)
            entry = pooled[f"{mode}|{b}"]
            for key, value in counts.items():
                entry[key] = entry.get(key, 0) + value


def fold_groups(real: ClipSet, synth: ClipSet, extra: ClipSet
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Round 2e's split: the real clips' 5 speaker folds, the TTS clips' 4 voice groups
    (inner TTS validation) and the extra negatives' groups by those voices."""
    groups = speaker_folds(synth.clips, 4, 1)
    return (speaker_folds(real.clips, 5, 0), groups,
            negatives.extra_groups(synth, extra, groups))


def outer_scores(modes, outputs_at, test_set: ClipSet, heldout_set: ClipSet,
                 vocabulary) -> dict:
    """Every mode's outer rows at every offset; ``outputs_at(part, mode, b)`` gives the
    test ("real") or the held-out TTS ("heldout_tts") trajectories."""
    sets = {"real": test_set, "heldout_tts": heldout_set}
    return {m: {str(b): {part: score(outputs_at(part, m, b), clips, vocabulary)
                         for part, clips in sets.items()}
                for b in OFFSETS} for m in modes}


def outer_result(fold: int, pooled: dict, chosen: str, outer: dict, started: float,
                 b: str = "1.5", **extra) -> dict:
    """Say one outer fold's choice and each row's accuracy at ``b``; return the fold's
    record (``extra`` fields before its seconds)."""
    print(f"outer {fold}: chose {chosen}; " + ", ".join(
        f"{m} b={float(b):g} {rows[b]['real']['moving_command_accuracy']:.3f}"
        for m, rows in outer.items()), file=sys.stderr, flush=True)
    return {"fold": fold, "inner_pooled": pooled, "chosen": chosen, "outer": outer, **extra,
            "seconds": time.monotonic() - started}


def fold_main(description: str, combine, run_folds) -> int:
    """The round scripts' command line: ``--outer`` folds to run (``run_folds(folds)``),
    or ``--combine`` their files; ``--threads`` for torch."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--outer", default="0,1,2,3,4")
    parser.add_argument("--combine", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.combine:
        return combine()
    torch.set_num_threads(args.threads)
    run_folds([int(f) for f in args.outer.split(",")])
    return 0


def write_folds(out_dir: pathlib.Path, folds: list[int], run_outer) -> None:
    """Run each outer fold and write its result as ``out_dir/foldN.json``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for fold in folds:
        (out_dir / f"fold{fold}.json").write_text(json.dumps(run_outer(fold), indent=1)
                                                   + "\n")


def combine_folds(out_dir: pathlib.Path, names: list[str], reference: str, rule,
                  what, extra=None) -> dict:
    """The nested row and every "first|b" candidate's outer row from ``out_dir``'s fold
    files, written beside it as JSON and a table; ``rule`` chooses on pooled counts,
    ``what(name, result)`` describes a row, ``extra(runs)`` adds fields. {} if no files."""
    runs = [json.loads(p.read_text()) for p in sorted(out_dir.glob("fold*.json"))]
    if not runs:
        print(f"no fold files in {out_dir}", file=sys.stderr)
        return {}

    def row(run: dict, name: str) -> dict:
        first, b = name.split("|")
        return run["outer"][first][b]

    rows = {n: [row(r, n) for r in runs] for n in names}
    rows["nested"] = [row(r, r["chosen"]) for r in runs]
    pooled_all = {n: {k: sum(r["inner_pooled"][n][k] for r in runs)
                      for k in runs[0]["inner_pooled"][n]} for n in names}
    out = {"folds": [r["fold"] for r in runs], "chosen": [r["chosen"] for r in runs],
           **(extra(runs) if extra else {}), "offsets": list(OFFSETS),
           "reference": reference, "shipped_by_the_rule": rule(pooled_all),
           "inner_pooled_all_folds": pooled_all, "rows": {}}
    for name, entries in rows.items():
        out["rows"][name] = {
            "real": {"summary": levers.summary([e["real"] for e in entries])},
            "heldout_tts": {"summary": levers.summary([e["heldout_tts"] for e in entries])}}
    (out_dir.parent / f"{out_dir.name}.json").write_text(json.dumps(out, indent=2) + "\n")
    # "|" would split a Markdown cell
    table = {"levers": {n.replace("|", " b="): {"what": what(n, out), "folds_run": len(runs),
                                                **v} for n, v in out["rows"].items()}}
    levers.write_table(table, out_dir.parent / f"{out_dir.name}.md")
    print((out_dir.parent / f"{out_dir.name}.md").read_text())
    return out


def combine() -> int:
    """The nested row, the reference's and every (recipe, offset)'s outer row."""

    def what(name: str, out: dict) -> str:
        if name == "nested":
            return "nested, per fold: " + ", ".join(out["chosen"])
        recipe, b = name.split("|")
        placements = RECIPES[recipe]
        return (f"negatives_b1 with {placements['real_variants']} real and "
                f"{placements['synth_variants']} TTS augmented placements, relaxed logit - {b}")

    return 0 if combine_folds(OUT, candidates(), REFERENCE, choose, what,
                              lambda _runs: {"recipes": RECIPES}) else 1


def main() -> int:
    """Run the named outer folds (one JSON each) or combine them."""
    return fold_main(__doc__.splitlines()[0], combine, run_folds)


def run_folds(outer: list[int]) -> None:
    """Load every set once, then run and write each named outer fold."""
    real_variants = max(r["real_variants"] for r in RECIPES.values())
    synth_variants = max(r["synth_variants"] for r in RECIPES.values())
    real, synth, heldout, cache, network = levers.load_features(
        True, "end", real_variants=real_variants, synth_variants=synth_variants)
    extra = negatives.load_extra(cache, network, synth_variants)
    vocabulary = load_vocabulary()
    folds, groups, extra_group = fold_groups(real, synth, extra)
    write_folds(OUT, outer, lambda fold: run_outer(
        fold, real, synth, extra, heldout, vocabulary, folds, groups, extra_group))


if __name__ == "__main__":
    sys.exit(main())
