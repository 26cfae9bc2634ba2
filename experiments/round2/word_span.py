"""Where the node's word span ends, against where training's does (README.md: round 2g).

Training and `speech-hand eval` give the word network the span whose last embedding window
ends ``grid_offset`` before the detector's instant; the node gives it the audio ending at
the instant itself. This scores round 2e's five outer-fold models (the shipped recipe, its
seeds and folds) both ways at b = 1: the map at the evaluation grid (40 ms), the word
vector of the span ending at the grid (training) or at the instant (the node).

    .venv/bin/python experiments/round2/word_span.py --outer 0,1,2   # one per core
    .venv/bin/python experiments/round2/word_span.py --outer 3,4
    .venv/bin/python experiments/round2/word_span.py --combine
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import levers  # noqa: E402
import negatives  # noqa: E402
import torch  # noqa: E402
from levers import RESULTS, ClipSet, score  # noqa: E402
from relaxed_offset import train_logits, trajectories  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import speaker_folds  # noqa: E402

OUT = RESULTS / "word_span"
SPANS = ("training", "node")


def node_like(clip_set: ClipSet, at_instant: ClipSet) -> ClipSet:
    """``clip_set``'s maps with the word vectors of the spans ending at the instant."""
    return ClipSet(clip_set.clips, clip_set.maps[:1], clip_set.synthetic,
                   at_instant.word_vectors[:1])


def combine() -> int:
    """Fold means of both ways, from the per-fold files."""
    runs = [json.loads(p.read_text()) for p in sorted(OUT.glob("fold*.json"))]
    if not runs:
        print(f"no fold files in {OUT}", file=sys.stderr)
        return 1
    out = {"folds": [r["fold"] for r in runs], "rows": {
        span: {"real": {"summary": levers.summary([r[span]["real"] for r in runs])},
               "heldout_tts": {"summary": levers.summary([r[span]["heldout_tts"]
                                                          for r in runs])}}
        for span in SPANS}}
    (OUT.parent / f"{OUT.name}.json").write_text(json.dumps(out, indent=2) + "\n")
    table = {"levers": {f"word span ends at the {'grid' if s == 'training' else 'instant'}": {
        "what": "round 2e's model, b = 1" + (" (training, eval)" if s == "training"
                                              else " (the node)"),
        "folds_run": len(runs), **v} for s, v in out["rows"].items()}}
    levers.write_table(table, OUT.parent / f"{OUT.name}.md")
    print((OUT.parent / f"{OUT.name}.md").read_text())
    return 0


def main() -> int:
    """Score the named outer folds (one JSON each) or combine them."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outer", default="0,1,2,3,4")
    parser.add_argument("--combine", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.combine:
        return combine()
    torch.set_num_threads(args.threads)
    real, synth, heldout, cache, network = levers.load_features(True, "end")
    real_at_instant = levers.phase_sets(real, cache, network, "end", (0,))[0]
    heldout_at_instant = levers.phase_sets(heldout, cache, network, "end", (0,))[0]
    extra = negatives.load_extra(cache, network)
    vocabulary = load_vocabulary()
    folds = speaker_folds(real.clips, 5, 0)
    OUT.mkdir(parents=True, exist_ok=True)
    for fold in (int(f) for f in args.outer.split(",")):
        logits, table = train_logits(ClipSet.join(
            [real.subset(np.flatnonzero(folds != fold)), synth, extra]), vocabulary, fold)
        index = np.flatnonzero(folds == fold)
        test = real.subset(index)
        sets = {"training": (test, heldout),
                "node": (node_like(test, real_at_instant.subset(index)),
                         node_like(heldout, heldout_at_instant))}
        result = {"fold": fold}
        for span, (real_part, held_part) in sets.items():
            result[span] = {
                "real": score(trajectories(logits(real_part), table, 1.0), test, vocabulary),
                "heldout_tts": score(trajectories(logits(held_part), table, 1.0), heldout,
                                     vocabulary)}
        print(f"fold {fold}: " + ", ".join(
            f"{s} {result[s]['real']['moving_command_accuracy']:.3f}" for s in SPANS),
            file=sys.stderr, flush=True)
        (OUT / f"fold{fold}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
