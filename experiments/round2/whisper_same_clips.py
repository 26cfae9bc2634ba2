"""The shipped recipe against the Whisper tiny.en peer on the same clips (issue 35).

`bench/whisper_peer.py` transcribed a subset of the real folders and the held-out TTS
words (`bench/results/whisper_peer.json` keeps every transcript). Here each real clip of
that subset is decided by the CV fold model that never heard its speaker, and each
held-out TTS clip by all five fold models (pooled). Whisper's decisions come from its
stored transcripts by the bench's own rule, so both are scored by the same `summarise`.

    .venv/bin/python experiments/round2/whisper_same_clips.py [--lever negatives_b1]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import levers  # noqa: E402
from levers import REPO, RESULTS, decisions  # noqa: E402

sys.path.insert(0, str(REPO / "bench"))
import torch  # noqa: E402
import whisper_peer  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import speaker_folds  # noqa: E402

PEER = REPO / "bench" / "results" / "whisper_peer.json"
HELDOUT_SOURCE = "heldout_tts"


def clip_key(path: pathlib.Path) -> tuple[str, str]:
    """(folder, word/file): how the peer's transcripts name a clip."""
    return path.parent.parent.name, f"{path.parent.name}/{path.name}"


def bench_clip(source: str, relative: str) -> whisper_peer.BenchClip:
    """The bench's record of a clip, its kind from the word folder."""
    word = relative.split("/")[0]
    return whisper_peer.BenchClip(source, word, pathlib.Path(relative),
                                  whisper_peer.kind_of(word, source == HELDOUT_SOURCE))


def main() -> int:
    """CV decisions on the peer's clips; both summaries side by side."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lever", default="negatives_b1", choices=sorted(levers.LEVERS))
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "whisper_same_clips.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    lever = levers.LEVERS[args.lever]
    peer = json.loads(PEER.read_text())
    transcripts = {(s, r): (a, b) for s, r, a, b in peer["transcripts"]}
    real, synth, heldout, _cache, _network = levers.load_features(
        lever.use_word, lever.word_crop, None, lever.extra_synth)
    vocabulary = load_vocabulary()
    folds = speaker_folds(real.clips, 5, 0)
    real_index = {clip_key(c.path): i for i, c in enumerate(real.clips)}
    heldout_index = {(HELDOUT_SOURCE, clip_key(c.path)[1]): i for i, c in enumerate(heldout.clips)}
    ours: dict[tuple[str, str], list[str | None]] = {}
    for fold in range(5):
        predict = levers.train_lever(levers.ClipSet.join(
            [real.subset(np.flatnonzero(folds != fold)), synth]), vocabulary, lever, fold)
        test_index = np.flatnonzero(folds == fold)
        decided = decisions(predict(real.subset(test_index)), vocabulary)[0]
        for i, word in zip(test_index, decided, strict=True):
            ours.setdefault(clip_key(real.clips[i].path), []).append(word)
        for key, word in zip(heldout_index, decisions(predict(heldout), vocabulary)[0],
                             strict=True):
            ours.setdefault(key, []).append(word)
        print(f"fold {fold + 1}/5 done", file=sys.stderr, flush=True)
    shared = [k for k in transcripts if k in real_index or k in heldout_index]
    missing = sorted(k for k in transcripts if k not in shared)
    out = {"lever": args.lever, "peer": str(PEER.relative_to(REPO)),
           "clips_shared": len(shared), "clips_not_in_the_cv_sets": len(missing),
           "not_in_the_cv_sets_example": missing[:5], "sets": {}}
    for name, keys in (("real", [k for k in shared if k[0] != HELDOUT_SOURCE]),
                       ("heldout_tts", [k for k in shared if k[0] == HELDOUT_SOURCE])):
        clips = [bench_clip(*k) for k in keys]
        pooled = [bench_clip(*k) for k in keys for _ in ours[k]]
        out["sets"][name] = {
            "ours": whisper_peer.summarise(pooled, [w for k in keys for w in ours[k]]),
            **{variant: whisper_peer.summarise(clips, [whisper_peer.decide(transcripts[k][i])
                                                       for k in keys])
               for i, variant in enumerate(("whisper_no_prompt", "whisper_prompt"))}}
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(table(out))
    print(table(out))
    return 0


def table(out: dict) -> str:
    """One row per (set, system): moving accuracy, per word, false activations."""
    lines = [f"The shipped recipe (`{out['lever']}`, CV decisions) against Whisper tiny.en "
             f"on the clips of `{out['peer']}` ({out['clips_shared']} clips; "
             f"{out['clips_not_in_the_cv_sets']} of the peer's clips are not in the CV sets). "
             "Held-out TTS clips are decided by all five fold models, pooled.", "",
             "| set | system | moving acc. (n) | " + " | ".join(levers.MOVING)
             + " | five/off relaxed | FA SC unknown (n) | FA everyday (n) |",
             "|---|---|---:|" + "---:|" * len(levers.MOVING) + "---:|---:|---:|"]

    def pct(value: float | None) -> str:
        return "n/a" if value is None else f"{100 * value:.1f} %"

    for name, systems in out["sets"].items():
        for system, s in systems.items():
            five_off = [s["five_off"][w] for w in ("five", "off")]
            relaxed = sum(f["relaxed"] for f in five_off)
            n_relaxed = sum(f["n"] for f in five_off)
            fa = {k: (pct(s[k]["false_activation_rate"]) + f" ({s[k]['n']})" if k in s
                      else "n/a") for k in ("sc_unknown", "everyday")}
            lines.append(f"| {name} | {system} | {pct(s['moving']['accuracy'])} "
                         f"({s['moving']['n']}) | " + " | ".join(
                             pct(s["moving"]["per_word"][w]["accuracy"]) for w in levers.MOVING)
                         + f" | {pct(relaxed / n_relaxed if n_relaxed else None)} | "
                         f"{fa['sc_unknown']} | {fa['everyday']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
