"""Round 2e (README.md here): more and harder negatives, with the relaxed offset, nested.

Two TTS corpora of training-split words by the training voices join the TTS training data;
the shipped recipe is trained once per (outer, inner) fold and scored at every offset of
round 2d. The shipped model's inner counts and outer rows are round 2d's fold files.

    .venv/bin/python experiments/round2/negatives.py --write-lists  # scripts/corpora/
    bash scripts/make_training_corpora.sh                           # the corpora
    .venv/bin/python experiments/round2/negatives.py --outer 0,1,2   # one per core
    .venv/bin/python experiments/round2/negatives.py --outer 3,4
    .venv/bin/python experiments/round2/negatives.py --combine
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import subprocess
import sys
import time
from collections.abc import Sequence

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import levers  # noqa: E402
import nested  # noqa: E402
import relaxed_offset  # noqa: E402
import torch  # noqa: E402
from levers import REPO, RESULTS, ClipSet  # noqa: E402
from relaxed_offset import OFFSETS, train_logits, trajectories  # noqa: E402
from traj_cnn.datasets import word_lists  # noqa: E402
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder  # noqa: E402
from traj_cnn.datasets.synth import UNKNOWN_WORDS, VOCABULARY_WORDS  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import load_set, speaker_folds  # noqa: E402

BROAD_DIR, NEAR_DIR = REPO.parent / "synth_neg_broad", REPO.parent / "synth_neg_near"
BROAD_WORDS, BROAD_MORE = 4000, 8000  # synth_broad's draw, and the next words of its order
SHIPPED = "shipped"  # the candidate name of round 2d's b = 0 model
FA_RISE, TIE = 0.003, 0.005
OUT = RESULTS / "negatives"
WORD_LISTS = REPO / "scripts" / "corpora"  # what make_training_corpora.sh reads
REFERENCE = RESULTS / "relaxed_offset"  # round 2d's fold files: the shipped model's counts


def phonemes(words: Sequence[str]) -> list[tuple[str, ...]]:
    """espeak-ng's en-us phonemes of each word, stress marks dropped."""
    out = subprocess.run(["espeak-ng", "-q", "-x", "--sep=_", "-v", "en-us"],
                         input="\n".join(words), capture_output=True, text=True, check=True)
    lines = [line.strip() for line in out.stdout.splitlines() if line.strip()]
    if len(lines) != len(words):
        raise RuntimeError(f"espeak-ng gave {len(lines)} lines for {len(words)} words")
    return [tuple(p for p in (t.replace("'", "").replace(",", "") for t in line.split("_"))
                  if p) for line in lines]


def broad_more_words(training: Sequence[str]) -> list[str]:
    """The next BROAD_MORE words of synth_broad's own draw order (sample seed 0)."""
    more = set(word_lists.sample_words(training, BROAD_WORDS + BROAD_MORE, 0))
    return sorted(more - broad_words(training))


def broad_words(training: Sequence[str]) -> set[str]:
    """synth_broad's words (make_training_corpora.sh: broad:training:4000, seed 0)."""
    return set(word_lists.sample_words(training, BROAD_WORDS, 0))


def near_words(training: Sequence[str], broad: set[str],
               commands: Sequence[str] = VOCABULARY_WORDS) -> list[str]:
    """Training-split words one phoneme edit from a command or flagged by
    resembles_command; not a command + s/es/ed, not in ``broad`` or UNKNOWN_WORDS."""
    inflected = re.compile(rf"^({'|'.join(commands)})(s|es|ed)$")
    taken = broad | set(UNKNOWN_WORDS)
    pool = [w for w in training if w not in taken and not inflected.match(w)]
    command_sounds = phonemes(list(commands))
    near = [w for w, sound in zip(pool, phonemes(pool), strict=True)
            if any(word_lists.edit_distance(sound, c) <= 1 for c in command_sounds)]
    return sorted(set(near) | {w for w in pool if word_lists.resembles_command(w)})


def write_lists() -> int:
    """Write both word lists; scripts/make_training_corpora.sh synthesises the corpora."""
    training, _heldout = word_lists.split_dictionary()
    for name, words in (("synth_neg_broad", broad_more_words(training)),
                        ("synth_neg_near", near_words(training, broad_words(training)))):
        (WORD_LISTS / f"{name}.txt").write_text("\n".join(words) + "\n")
        print(f"{name}: {len(words)} words", file=sys.stderr)
    return 0


def load_extra(cache, network, variants: int = 0) -> ClipSet:
    """The two negative corpora's features (end crop), ``variants`` augmented placements."""
    clips = [c for d in (BROAD_DIR, NEAR_DIR) for c in SpeechCommandsFolder(d).split("all")]
    return load_set(cache, clips, variants, True, "negatives", network, "end")


def inner_train_set(real: ClipSet, synth: ClipSet, extra: ClipSet, folds: np.ndarray,
                    groups: np.ndarray, extra_group: np.ndarray, fold: int, inner: int,
                    j: int) -> ClipSet:
    """An inner fold's training set: the real clips of neither ``fold`` nor ``inner``, and
    the TTS clips and extra negatives outside voice group ``j`` (validated on there)."""
    return ClipSet.join([real.subset(np.flatnonzero((folds != fold) & (folds != inner))),
                         synth.subset(np.flatnonzero(groups != j)),
                         extra.subset(np.flatnonzero(extra_group != j))])


def extra_groups(synth: ClipSet, extra: ClipSet, groups: np.ndarray) -> np.ndarray:
    """Each extra clip's inner TTS group: its voice's group in the original corpora, or
    -1 for a voice they lack (never validated on, so always trained on)."""
    of_voice = {c.speaker: int(g) for c, g in zip(synth.clips, groups, strict=True)}
    return np.array([of_voice.get(c.speaker, -1) for c in extra.clips], np.int64)


def choose(pooled: dict[str, dict]) -> str:
    """The written rule: each FA within 0.3 points of the shipped model's, then the best
    accuracy; a tie within 0.5 points goes to the shipped model, then the smaller b."""
    rates = {n: (c["moving_right"] / c["moving"], c["sc_fired"] / max(1, c["sc"]),
                 c["tts_fired"] / max(1, c["tts"])) for n, c in pooled.items()}
    base = rates[SHIPPED]
    order = [SHIPPED, *(str(b) for b in OFFSETS)]
    passing = [n for n in order if rates[n][1] <= base[1] + FA_RISE
               and rates[n][2] <= base[2] + FA_RISE]
    best = max(rates[n][0] for n in passing)
    return next(n for n in passing if rates[n][0] >= best - TIE)


def reference(fold: int) -> dict:
    """Round 2d's fold file of the shipped model (its b = 0 counts and rows)."""
    path = REFERENCE / f"fold{fold}.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} (round 2d's run) is the reference; it is missing")
    return json.loads(path.read_text())


def run_outer(fold: int, real: ClipSet, synth: ClipSet, extra: ClipSet, heldout: ClipSet,
              vocabulary, folds: np.ndarray, groups: np.ndarray, extra_group: np.ndarray
              ) -> dict:
    """One outer fold: the negatives model's inner CV at every offset, the choice against
    the shipped model's counts, every offset's outer row."""
    started = time.monotonic()
    pooled = {str(b): {} for b in OFFSETS}
    inner_ids = [f for f in range(int(folds.max()) + 1) if f != fold]
    for j, inner in enumerate(inner_ids):
        train_set = inner_train_set(real, synth, extra, folds, groups, extra_group, fold,
                                    inner, j)
        val = real.subset(np.flatnonzero(folds == inner))
        tts_val = synth.subset(np.flatnonzero(groups == j))
        logits, table = train_logits(train_set, vocabulary, 100 * fold + j)
        val_logits, tts_logits = logits(val), logits(tts_val)
        for b in OFFSETS:
            counts = nested.inner_counts(trajectories(val_logits, table, b), val,
                                         trajectories(tts_logits, table, b), tts_val,
                                         vocabulary)
            for key, value in counts.items():
                pooled[str(b)][key] = pooled[str(b)].get(key, 0) + value
        print(f"outer {fold} inner {j}: " + ", ".join(
            f"b={b} {pooled[str(b)]['moving_right']}/{pooled[str(b)]['moving']}"
            for b in OFFSETS), file=sys.stderr, flush=True)
    pooled[SHIPPED] = reference(fold)["inner_pooled"]["0.0"]
    chosen = choose(pooled)
    outer = relaxed_offset.outer_rows([real.subset(np.flatnonzero(folds != fold)), synth, extra],
                                      real.subset(np.flatnonzero(folds == fold)), heldout,
                                      vocabulary, fold, chosen)
    return {"fold": fold, "inner_pooled": pooled, "chosen": chosen, "outer": outer,
            "seconds": time.monotonic() - started}


def combine() -> int:
    """The nested row, the shipped row and every offset's outer row, from the fold files;
    each fold's choice is made again against REFERENCE's counts (round 2d's by default)."""
    runs = [json.loads(p.read_text()) for p in sorted(OUT.glob("fold*.json"))]
    if not runs:
        print(f"no fold files in {OUT}", file=sys.stderr)
        return 1
    references = [reference(r["fold"]) for r in runs]
    for run, ref in zip(runs, references, strict=True):
        run["inner_pooled"][SHIPPED] = ref["inner_pooled"]["0.0"]
        run["chosen"] = choose(run["inner_pooled"])
    shipped = [ref["outer"]["0.0"] for ref in references]
    rows = {SHIPPED: shipped, **{f"b={b}": [r["outer"][str(b)] for r in runs]
                                  for b in OFFSETS}}
    rows["nested"] = [s if r["chosen"] == SHIPPED else r["outer"][r["chosen"]]
                      for r, s in zip(runs, shipped, strict=True)]
    pooled_all = {n: {k: sum(r["inner_pooled"][n][k] for r in runs)
                      for k in runs[0]["inner_pooled"][n]} for n in runs[0]["inner_pooled"]}
    out = {"folds": [r["fold"] for r in runs], "chosen": [r["chosen"] for r in runs],
           "reference": str(REFERENCE.relative_to(RESULTS)),
           "shipped_by_the_rule": choose(pooled_all), "inner_pooled_all_folds": pooled_all,
           "offsets": list(OFFSETS), "rows": {}}
    for name, entries in rows.items():
        out["rows"][name] = {
            "real": {"summary": levers.summary([e["real"] for e in entries])},
            "heldout_tts": {"summary": levers.summary([e["heldout_tts"] for e in entries])}}
    name = OUT.name if REFERENCE.name == "relaxed_offset" else f"{OUT.name}_vs_{REFERENCE.name}"
    (OUT.parent / f"{name}.json").write_text(json.dumps(out, indent=2) + "\n")
    what = {SHIPPED: f"{relaxed_offset.RECIPE}, b = 0 ({out['reference']}'s fold files)",
            "nested": "nested, per fold: " + ", ".join(out["chosen"])}
    table = {"levers": {n: {"what": what.get(n, f"{relaxed_offset.RECIPE} + negatives, "
                                                f"relaxed logit - {n[2:]}"),
                            "folds_run": len(runs), **v} for n, v in out["rows"].items()}}
    levers.write_table(table, OUT.parent / f"{name}.md")
    print((OUT.parent / f"{name}.md").read_text())
    return 0


def main() -> int:
    """Write the word lists, run the named outer folds (one JSON each), or combine them."""
    global REFERENCE
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write-lists", action="store_true")
    parser.add_argument("--outer", default="0,1,2,3,4")
    parser.add_argument("--combine", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--reference", type=pathlib.Path, default=REFERENCE,
                        help="--combine: the fold files of the shipped model to choose "
                             "against (default: round 2d's)")
    args = parser.parse_args()
    REFERENCE = args.reference.resolve()
    if args.write_lists:
        return write_lists()
    if args.combine:
        return combine()
    missing = [str(d) for d in (BROAD_DIR, NEAR_DIR) if not d.is_dir()]
    if missing:
        parser.error(f"no corpus at {', '.join(missing)}: run "
                     "scripts/make_training_corpora.sh first")
    torch.set_num_threads(args.threads)
    real, synth, heldout, cache, network = levers.load_features(True, "end")
    extra = load_extra(cache, network)
    vocabulary = load_vocabulary()
    folds = speaker_folds(real.clips, 5, 0)
    groups = speaker_folds(synth.clips, 4, 1)
    extra_group = extra_groups(synth, extra, groups)
    OUT.mkdir(parents=True, exist_ok=True)
    for fold in (int(f) for f in args.outer.split(",")):
        result = run_outer(fold, real, synth, extra, heldout, vocabulary, folds, groups,
                           extra_group)
        (OUT / f"fold{fold}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
