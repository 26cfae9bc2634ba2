"""Word-end round 3 (README.md here): an early commit on the shipped span, nested.

At a short-hangover detector's utterance end, the stream so far is followed by noise at
its own floor and judged on the span the model was trained on (250 ms after the speech
the shipped detector sees there); the rules then only read the scores.

    .venv/bin/python experiments/word_end/padded_commit.py --place real      # one per core
    .venv/bin/python experiments/word_end/padded_commit.py --place heldout
    .venv/bin/python experiments/word_end/padded_commit.py                   # folds, combine
    .venv/bin/python experiments/word_end/padded_commit.py --combine
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "round2"))
sys.path.insert(0, str(HERE))

import early_commit  # noqa: E402
import torch  # noqa: E402
from levers import ClipSet, decisions  # noqa: E402
from relaxed_offset import train_logits  # noqa: E402
from traj_cnn.datasets.speech_commands import clip_fingerprint, load_waveforms  # noqa: E402
from traj_cnn.runtime.embedding_feature import (  # noqa: E402
    POST_S,
    PRE_S,
    SAMPLE_RATE_HZ,
    clip_floor_rms,
    decision_instant,
    eval_bed,
    span_ending_at,
)
from traj_cnn.runtime.utterance_detector import DetectorConfig, UtteranceDetector  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import default_cache_dir  # noqa: E402
from two_grid import EVAL, PAIR, outer_data  # noqa: E402

HANGOVERS_MS = (40.0, 80.0, 160.0)
GRIDS = (PAIR, EVAL)  # the node's two grids (grid offsets 0 and 640 samples)
B = 1.5  # the shipped relaxed offset
PS = (0.0, 0.80, 0.90, 0.95)
RULES = [f"pad{h:.0f}(p={p:.2f})" for h, p in itertools.product(HANGOVERS_MS, PS)]
FILL_S, FLOOR_S = 1.5, 2.0
OUT = HERE / "results" / "padded_commit"


def pcm(x: np.ndarray) -> np.ndarray:
    """int16 samples of a float stream, as a microphone gives them."""
    return np.clip(np.rint(x), -32768, 32767).astype(np.int16)


def eval_stream(wave: np.ndarray) -> np.ndarray:
    """The evaluation placement's stream (place_clip without augmentation)."""
    pre = int(PRE_S * SAMPLE_RATE_HZ)
    stream = eval_bed(pre + wave.size + int(POST_S * SAMPLE_RATE_HZ), clip_floor_rms(wave))
    stream[pre:pre + wave.size] += wave
    return stream


def cut(stream: np.ndarray, mark: int, grid_offset: int) -> np.ndarray:
    """The span the model reads when the decision is at ``mark``, as place_clip cuts it."""
    begin, stop = span_ending_at(min(mark, stream.size), 16, grid_offset)
    if begin < 0:
        stream, begin, stop = np.concatenate([np.zeros(-begin), stream]), 0, stop - begin
    return np.clip(stream[begin:stop], -32768, 32767).astype(np.float32)


def padded_spans(wave: np.ndarray, seed: int) -> tuple[list[list[np.ndarray]], np.ndarray,
                                                      np.ndarray]:
    """Per early hangover, the spans (one per grid) judged at its instant; whether there
    was one (speech found); and each instant minus the speech end in ms (NaN: none)."""
    stream = eval_stream(wave)
    shipped = DetectorConfig()
    found = UtteranceDetector(shipped).push(pcm(stream))
    spans, valid, after = [], np.zeros(len(HANGOVERS_MS), bool), np.full(len(HANGOVERS_MS),
                                                                       np.nan)
    final = decision_instant(found[-1], shipped) if found else None
    for k, hang in enumerate(HANGOVERS_MS):
        early = DetectorConfig(hangover_ms=hang)
        first = UtteranceDetector(early).push(pcm(stream)) if found else []
        if not first:
            spans.append([cut(stream, stream.size, g) for g in GRIDS])  # never committed
            continue
        instant = min(final, decision_instant(first[0], early))
        held = stream[:instant]
        floor = clip_floor_rms(held[-int(FLOOR_S * SAMPLE_RATE_HZ):])
        fill = np.random.default_rng(seed).standard_normal(int(FILL_S * SAMPLE_RATE_HZ))
        padded = np.concatenate([held, fill * max(1.0, floor)])
        seen = UtteranceDetector(shipped).push(pcm(padded))
        if not seen:
            spans.append([cut(stream, stream.size, g) for g in GRIDS])
            continue
        mark = decision_instant(seen[-1], shipped)
        spans.append([cut(padded, mark, g) for g in GRIDS])
        valid[k] = True
        after[k] = (instant - found[-1].end) * 1000.0 / SAMPLE_RATE_HZ
    return spans, valid, after


def base_after(wave: np.ndarray) -> float:
    """The 250 ms decision instant minus the speech end in ms (NaN: no speech)."""
    shipped = DetectorConfig()
    found = UtteranceDetector(shipped).push(pcm(eval_stream(wave)))
    if not found:
        return float("nan")
    return (decision_instant(found[-1], shipped) - found[-1].end) * 1000.0 / SAMPLE_RATE_HZ


def place(clip_set: ClipSet, cache, network) -> dict[str, np.ndarray]:
    """The set's padded spans embedded (maps, word vectors: hangover x grid x clip),
    validity and latencies. Cached by the clips, the front end and the word network."""
    digest = hashlib.sha256(f"padded|{HANGOVERS_MS}|{GRIDS}|{FILL_S}|{FLOOR_S}|"
                            f"{cache._digest}|{network.sha256}".encode())
    for clip in clip_set.clips:
        digest.update(f"\n{clip_fingerprint(clip)}".encode())
    path = default_cache_dir() / f"padded-{digest.hexdigest()[:24]}.npz"
    if path.is_file():
        return dict(np.load(path))
    waves = load_waveforms(clip_set.clips).astype(np.float64)
    spans = [[[] for _ in GRIDS] for _ in HANGOVERS_MS]
    valid = np.zeros((len(waves), len(HANGOVERS_MS)), bool)
    after = np.full((len(waves), len(HANGOVERS_MS) + 1), np.nan)
    for c, wave in enumerate(waves):
        per_hang, valid[c], after[c, :-1] = padded_spans(wave, c)
        after[c, -1] = base_after(wave)
        for k, g in itertools.product(range(len(HANGOVERS_MS)), range(len(GRIDS))):
            spans[k][g].append(per_hang[k][g])
    maps = np.stack([np.stack([np.concatenate([
        cache.front_end.embed_numpy(np.stack(s[j:j + 64])) for j in range(0, len(s), 64)])
        for s in row]) for row in spans])
    vectors = np.stack([np.stack([network.embed(s, "end") for s in row]) for row in spans])
    stored = {"maps": maps.astype(np.float16), "vectors": vectors.astype(np.float16),
              "valid": valid, "after": after}
    np.savez(path, **stored)
    print(f"placed {len(waves)} clips at the padded instants", file=sys.stderr, flush=True)
    return stored


def as_sets(clip_set: ClipSet, placed: dict[str, np.ndarray]) -> list[dict[int, ClipSet]]:
    """Per early hangover, {grid offset: ClipSet} of its padded spans."""
    return [{g: ClipSet(clip_set.clips, placed["maps"][k, j][None], clip_set.synthetic,
                        placed["vectors"][k, j][None]) for j, g in enumerate(GRIDS)}
            for k in range(len(HANGOVERS_MS))]


def run_folds(folds_to_run: list[int]) -> None:
    """Per outer fold, the two grids' logits at the 250 ms instant and each padded one."""
    real, synth, extra, heldout, vocabulary, folds, cache, network = outer_data()
    real_placed, tts_placed = place(real[EVAL], cache, network), place(heldout[EVAL], cache,
                                                                       network)
    real_pad, tts_pad = as_sets(real[EVAL], real_placed), as_sets(heldout[EVAL], tts_placed)
    OUT.mkdir(parents=True, exist_ok=True)
    for fold in folds_to_run:
        train = np.flatnonzero(folds != fold)
        logits, table = train_logits(ClipSet.join([real[EVAL].subset(train), synth, extra]),
                                     vocabulary, fold)
        index = np.flatnonzero(folds == fold)

        def both(sets: dict[int, ClipSet], subset: np.ndarray | None,
                 logits=logits) -> np.ndarray:
            return np.stack([logits(sets[g] if subset is None else sets[g].subset(subset))
                             for g in GRIDS])

        np.savez(OUT / f"fold{fold}.npz", index=index, table=table,
                 real=np.stack([*(both(s, index) for s in real_pad), both(real, index)]),
                 tts=np.stack([*(both(s, None) for s in tts_pad), both(heldout, None)]),
                 real_valid=real_placed["valid"][index], tts_valid=tts_placed["valid"],
                 real_after=real_placed["after"][index], tts_after=tts_placed["after"],
                 real_words=np.array(real[EVAL].words)[index],
                 tts_words=np.array(heldout[EVAL].words))
        print(f"fold {fold} scored", file=sys.stderr, flush=True)


def judged(logits: np.ndarray, table: np.ndarray, vocabulary
           ) -> tuple[list[str | None], np.ndarray, np.ndarray]:
    """Two grids' logits -> decided word (None = relaxed), moves, top posterior."""
    shifted = np.array(logits, np.float64)
    shifted[..., -1] -= B
    shifted -= shifted.max(axis=-1, keepdims=True)
    posterior = np.exp(shifted)
    posterior = (posterior / posterior.sum(axis=-1, keepdims=True)).mean(axis=0)
    decided, published = decisions(np.clip(posterior @ table, 0.0, 1.0).astype(np.float32),
                                   vocabulary)
    return decided, np.any(published > 0.5, axis=1), posterior.max(axis=1)


def apply_rule(rule: str, logits: np.ndarray, valid: np.ndarray, after: np.ndarray,
               table: np.ndarray, vocabulary) -> tuple[list[str | None], np.ndarray, np.ndarray]:
    """Per clip under ``rule``: decided word, whether the hand moves, the commit instant
    after the speech end (ms)."""
    base = len(HANGOVERS_MS)
    per_instant = [judged(logits[i], table, vocabulary) for i in range(base + 1)]
    k, p = base, 2.0
    if rule != "base":
        k = HANGOVERS_MS.index(float(rule[3:].split("(")[0]))
        p = float(rule.split("p=")[1].rstrip(")"))
    decided, _, confidence = per_instant[k]
    chosen = [k if k < base and valid[c, k] and decided[c] is not None and confidence[c] >= p
              else base for c in range(logits.shape[2])]
    return early_commit.gathered(per_instant, chosen, after)


def counts(run: dict, rule: str, vocabulary) -> dict:
    """One fold's counts under ``rule`` (early_commit.counts' fields)."""
    words, moves, when = apply_rule(rule, run["real"], run["real_valid"], run["real_after"],
                                    run["table"], vocabulary)
    _, tts_moves, _ = apply_rule(rule, run["tts"], run["tts_valid"], run["tts_after"],
                                 run["table"], vocabulary)
    return early_commit.tally(run, words, moves, when, tts_moves, vocabulary)


def choose(by_rule: dict[str, dict]) -> str:
    """The written rule on pooled counts of the other folds."""
    base = by_rule["base"]
    passing = [r for r in RULES
               if by_rule[r]["accuracy"] >= base["accuracy"] - early_commit.ACC_FALL
               and by_rule[r]["fa_sc"] <= base["fa_sc"] and by_rule[r]["fa_tts"] <= base["fa_tts"]]
    if not passing:
        return "base"
    best = min(by_rule[r]["p95_ms"] for r in passing)
    tied = [r for r in passing if by_rule[r]["p95_ms"] <= best + early_commit.TIE_MS]
    return sorted(tied, key=lambda r: (-float(r.split("p=")[1].rstrip(")")),
                                       -float(r[3:].split("(")[0])))[0]


def combine() -> int:
    """Nested choice per fold and every rule's pooled row, as JSON and a table."""
    vocabulary = load_vocabulary()
    runs = {int(p.stem[4:]): dict(np.load(p)) for p in sorted(OUT.glob("fold*.npz"))}
    if not runs:
        print(f"no fold files in {OUT}", file=sys.stderr)
        return 1
    names = ["base", *RULES]
    per = {f: {r: counts(run, r, vocabulary) for r in names} for f, run in runs.items()}
    chosen = {f: choose({r: early_commit.pooled([per[g][r] for g in per if g != f])
                         for r in names}) for f in per}
    rows = {r: early_commit.pooled([per[f][r] for f in per]) for r in names}
    rows["nested"] = early_commit.pooled([per[f][chosen[f]] for f in per])
    fold_accuracy = {r: [per[f][r]["moving_right"] / max(1, per[f][r]["moving"]) for f in per]
                     for r in names}
    result = {"folds": sorted(per), "chosen": chosen, "rows": rows,
              "fold_moving_accuracy": fold_accuracy}
    (OUT.parent / "padded_commit.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["# Word-end round 3: early commit on the padded span (experiments/word_end/"
             "README.md)", "",
             "Chosen per fold: " + ", ".join(f"{f}: {r}" for f, r in chosen.items()), "",
             "| rule | moving commands right (pooled) | fold mean ± std | FA SC unknown | "
             "FA held-out TTS everyday | published commands | committed early | "
             "speech end -> trajectory p50 / p95 / p99 ms |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        spread = (f"{100 * np.mean(fold_accuracy[name]):.1f} ± "
                  f"{100 * np.std(fold_accuracy[name]):.1f}" if name in fold_accuracy else "")
        lines.append(f"| {name} | {100 * r['accuracy']:.1f} % | {spread} | "
                     f"{early_commit.row_cells(r)}")
    (OUT.parent / "padded_commit.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def main() -> int:
    """Place one set (to run beside the other), or score the folds, then combine."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folds", default="0,1,2,3,4")
    parser.add_argument("--place", choices=("real", "heldout"))
    parser.add_argument("--combine", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.place:
        real, _synth, _extra, heldout, *_rest, cache, network = outer_data()
        place((real if args.place == "real" else heldout)[EVAL], cache, network)
        return 0
    if not args.combine:
        run_folds([int(f) for f in args.folds.split(",")])
    return combine()


if __name__ == "__main__":
    sys.exit(main())
