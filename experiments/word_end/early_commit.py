"""Word-end round 2 (README.md here): an early commit on the shipped model, nested.

Every real clip (out of fold) and held-out TTS clip is scored at three instants: the
first utterance end of an 80 ms and of a 160 ms hangover detector, and the 250 ms
detector's decision instant (the shipped placement); the rules then only read them.

    .venv/bin/python experiments/word_end/early_commit.py            # folds, then combine
    .venv/bin/python experiments/word_end/early_commit.py --combine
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

import levers  # noqa: E402
import nested  # noqa: E402
import relaxed_offset  # noqa: E402
import torch  # noqa: E402
from levers import MOVING, ClipSet  # noqa: E402
from traj_cnn.datasets.speech_commands import clip_fingerprint, load_waveforms  # noqa: E402
from traj_cnn.datasets.synth import SPEECH_COMMANDS_OTHER_WORDS  # noqa: E402
from traj_cnn.runtime.embedding_feature import (  # noqa: E402
    POST_S,
    PRE_S,
    SAMPLE_RATE_HZ,
    clip_floor_rms,
    decision_instant,
    eval_bed,
    place_clip,
    span_ending_at,
)
from traj_cnn.runtime.speech_embedding import STEP_SAMPLES  # noqa: E402
from traj_cnn.runtime.utterance_detector import DetectorConfig, UtteranceDetector  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import default_cache_dir, speaker_folds  # noqa: E402

EARLY_HANGOVERS_MS = (80.0, 160.0)
COMPUTE_MS = 41.0  # the decision's p95 (experiments/round2/results/decision_latency_candidate.json)
PS = (0.80, 0.90, 0.95, 0.98)
RULES = [f"{name}(p={p:.2f})" for name, p in itertools.product(("early80", "early80_160"), PS)]
FIXED = ["at80", "at160"]  # reported, not candidates: every clip decided at that instant
ACC_FALL, TIE_MS = 0.01, 10.0
OUT = HERE / "results" / "early_commit"


def instants(wave: np.ndarray) -> tuple[list[int], int | None]:
    """The stream's [80 ms, 160 ms, 250 ms] decision instants and the word's speech end
    (None when the shipped detector finds nothing: every instant is then the same)."""
    pre, post = int(PRE_S * SAMPLE_RATE_HZ), int(POST_S * SAMPLE_RATE_HZ)
    stream = eval_bed(pre + wave.size + post, clip_floor_rms(wave))
    stream[pre:pre + wave.size] += wave
    pcm = np.clip(np.rint(stream), -32768, 32767).astype(np.int16)
    shipped = DetectorConfig()
    found = UtteranceDetector(shipped).push(pcm)
    if not found:
        fixed = pre + int(0.5 * SAMPLE_RATE_HZ) + SAMPLE_RATE_HZ // 2  # as place_clip
        return [fixed] * 3, None
    final = decision_instant(found[-1], shipped)
    out = []
    for hang in EARLY_HANGOVERS_MS:
        early = DetectorConfig(hangover_ms=hang)
        first = UtteranceDetector(early).push(pcm)
        out.append(min(final, decision_instant(first[0], early)) if first else final)
    return [*out, final], found[-1].end


def span_at(wave: np.ndarray, mark: int) -> np.ndarray:
    """The evaluation placement's stream cut to end at ``mark``, as ``place_clip`` cuts it."""
    pre = int(PRE_S * SAMPLE_RATE_HZ)
    stream = eval_bed(pre + wave.size + int(POST_S * SAMPLE_RATE_HZ), clip_floor_rms(wave))
    stream[pre:pre + wave.size] += wave
    begin, stop = span_ending_at(min(mark, stream.size), 16, STEP_SAMPLES // 2)
    if begin < 0:
        stream, begin, stop = np.concatenate([np.zeros(-begin), stream]), 0, stop - begin
    return np.clip(stream[begin:stop], -32768, 32767).astype(np.float32)


def spans_at(clip_set: ClipSet, what: str, cache, network) -> tuple[list[ClipSet], np.ndarray]:
    """Per instant, the set's clips placed to end there (maps and word vectors; the 250 ms
    instant is the set's own evaluation placement), and each clip's instants minus its
    speech end in ms (NaN: no speech found). Cached."""
    digest = hashlib.sha256(f"early|{EARLY_HANGOVERS_MS}|{cache._digest}|{network.sha256}"
                            .encode())
    for clip in clip_set.clips:
        digest.update(f"\n{clip_fingerprint(clip)}".encode())
    path = default_cache_dir() / f"early-{digest.hexdigest()[:24]}.npz"
    if path.is_file():
        stored = np.load(path)
        maps, vectors, after_end = stored["maps"], stored["vectors"], stored["after_end"]
    else:
        waves = load_waveforms(clip_set.clips).astype(np.float64)
        spans = [[], []]
        after_end = np.full((len(waves), 3), np.nan)
        for c, wave in enumerate(waves):
            marks, end = instants(wave)
            if c < 20:  # the 250 ms instant is the shipped placement's
                np.testing.assert_array_equal(span_at(wave, marks[2]), place_clip(
                    wave, 16, DetectorConfig())[0])
            for i in range(2):
                spans[i].append(span_at(wave, marks[i]))
            if end is not None:
                after_end[c] = [(m - end) * 1000.0 / SAMPLE_RATE_HZ for m in marks]
        maps = np.stack([np.concatenate([cache.front_end.embed_numpy(np.stack(s[j:j + 64]))
                                         for j in range(0, len(s), 64)]) for s in spans])
        vectors = np.stack([network.embed(s, "end") for s in spans])
        print(f"placed {what} at the early instants", file=sys.stderr, flush=True)
        np.savez(path, maps=maps.astype(np.float16), vectors=vectors.astype(np.float16),
                 after_end=after_end)
    early = [ClipSet(clip_set.clips, maps[i][None], clip_set.synthetic, vectors[i][None])
             for i in range(2)]
    return [*early, clip_set.subset(np.arange(len(clip_set.clips)))], after_end


def run_folds(folds_to_run: list[int]) -> None:
    """Out-of-fold logits of the real clips and every fold's of the held-out TTS."""
    real, synth, heldout, cache, network = levers.load_features(True, "end")
    vocabulary = load_vocabulary()
    folds = speaker_folds(real.clips, 5, 0)
    real_at, real_after = spans_at(real, "real", cache, network)
    tts_at, tts_after = spans_at(heldout, "held-out TTS", cache, network)
    OUT.mkdir(parents=True, exist_ok=True)
    for fold in folds_to_run:
        logits_of, table = relaxed_offset.train_logits(
            ClipSet.join([real.subset(np.flatnonzero(folds != fold)), synth]), vocabulary,
            fold)
        index = np.flatnonzero(folds == fold)
        np.savez(OUT / f"fold{fold}.npz", index=index, table=table,
                 real=np.stack([logits_of(s.subset(index)) for s in real_at]),
                 tts=np.stack([logits_of(s) for s in tts_at]),
                 real_after=real_after[index], tts_after=tts_after,
                 real_words=np.array(real.words)[index], tts_words=np.array(heldout.words))
        print(f"fold {fold} scored", file=sys.stderr, flush=True)


def apply_rule(rule: str, logits: np.ndarray, after: np.ndarray, table: np.ndarray,
               vocabulary) -> tuple[list[str | None], np.ndarray, np.ndarray]:
    """Per clip: the decided word (None = relaxed), whether the hand moves and the commit
    instant after the speech end (ms; NaN when no speech was found)."""
    fixed = EARLY_HANGOVERS_MS.index(float(rule[2:])) if rule in FIXED else 2
    checks = [] if rule == "base" or rule in FIXED else (
        [0] if rule.startswith("early80(") else [0, 1])
    p = 1.0 if checks == [] else float(rule.split("p=")[1].rstrip(")"))
    per_instant = []
    for i in range(3):
        out = relaxed_offset.trajectories(logits[i], table, 0.0)
        shifted = logits[i] - logits[i].max(axis=1, keepdims=True)
        confidence = (np.exp(shifted) / np.exp(shifted).sum(axis=1, keepdims=True)).max(axis=1)
        decided, published = levers.decisions(out, vocabulary)
        per_instant.append((decided, np.any(published > 0.5, axis=1), confidence))
    chosen = []
    for c in range(logits.shape[1]):
        chosen.append(next((i for i in checks if per_instant[i][0][c] is not None
                            and per_instant[i][2][c] >= p), fixed))
    return gathered(per_instant, chosen, after)


def gathered(per_instant: list[tuple], chosen: list[int], after: np.ndarray
             ) -> tuple[list[str | None], np.ndarray, np.ndarray]:
    """Each clip's (word, moves, instant) from the instant chosen for it."""
    words = [per_instant[k][0][c] for c, k in enumerate(chosen)]
    moves = np.array([per_instant[k][1][c] for c, k in enumerate(chosen)])
    return words, moves, np.array([after[c, k] for c, k in enumerate(chosen)])


def counts(run: dict, rule: str, vocabulary) -> dict:
    """One fold's counts under ``rule``: moving right, SC and TTS fired, latencies."""
    words, moves, when = apply_rule(rule, run["real"], run["real_after"], run["table"],
                                    vocabulary)
    _, tts_moves, _ = apply_rule(rule, run["tts"], run["tts_after"], run["table"], vocabulary)
    return tally(run, words, moves, when, tts_moves, vocabulary)


def tally(run: dict, words: list[str | None], moves: np.ndarray, when: np.ndarray,
          tts_moves: np.ndarray, vocabulary) -> dict:
    """A fold's counts from its decided words, moves and commit instants (real clips) and
    the held-out TTS clips' moves."""
    truth = list(run["real_words"])
    moving = [i for i, w in enumerate(truth) if w in MOVING]
    sc = np.array([w not in vocabulary and w in SPEECH_COMMANDS_OTHER_WORDS for w in truth])
    everyday = nested.everyday_mask(list(run["tts_words"]), vocabulary)
    published = [float(when[i]) + COMPUTE_MS for i in range(len(truth))
                 if words[i] is not None and moves[i] and np.isfinite(when[i])]
    return {"moving_right": int(sum(words[i] == truth[i] for i in moving)),
            "moving": len(moving), "sc_fired": int(moves[sc].sum()), "sc": int(sc.sum()),
            "tts_fired": int(tts_moves[everyday].sum()), "tts": int(everyday.sum()),
            "latency_ms": published,
            "early": int(sum(1 for i in range(len(truth)) if np.isfinite(when[i])
                             and words[i] is not None and moves[i] and when[i] < 200.0))}


def row_cells(r: dict) -> str:
    """A pooled row's table cells after the accuracy: rates, counts and latencies."""
    return (f"{100 * r['fa_sc']:.2f} % | {100 * r['fa_tts']:.2f} % | {r['published']} | "
            f"{r['early']} | {r['p50_ms']:.0f} / {r['p95_ms']:.0f} / {r['p99_ms']:.0f} |")


def pooled(entries: list[dict]) -> dict:
    """Counts summed (latencies joined) with the rates."""
    total = {k: sum(e[k] for e in entries) for k in entries[0] if k != "latency_ms"}
    latency = [x for e in entries for x in e["latency_ms"]]
    total.update(accuracy=total["moving_right"] / max(1, total["moving"]),
                 fa_sc=total["sc_fired"] / max(1, total["sc"]),
                 fa_tts=total["tts_fired"] / max(1, total["tts"]),
                 published=len(latency),
                 p50_ms=float(np.percentile(latency, 50)), p95_ms=float(np.percentile(latency, 95)),
                 p99_ms=float(np.percentile(latency, 99)))
    return total


def choose(by_rule: dict[str, dict]) -> str:
    """The written rule on pooled counts of the other folds."""
    base = by_rule["base"]
    passing = [r for r in RULES if by_rule[r]["accuracy"] >= base["accuracy"] - ACC_FALL
               and by_rule[r]["fa_sc"] <= base["fa_sc"] and by_rule[r]["fa_tts"] <= base["fa_tts"]]
    if not passing:
        return "base"
    best = min(by_rule[r]["p95_ms"] for r in passing)
    tied = [r for r in passing if by_rule[r]["p95_ms"] <= best + TIE_MS]
    return sorted(tied, key=lambda r: (-float(r.split("p=")[1].rstrip(")")),
                                       r.startswith("early80_160")))[0]


def combine() -> int:
    """Nested choice per fold, every rule's pooled row, written as JSON and a table."""
    vocabulary = load_vocabulary()
    runs = {int(p.stem[4:]): dict(np.load(p)) for p in sorted(OUT.glob("fold*.npz"))}
    if not runs:
        print(f"no fold files in {OUT}", file=sys.stderr)
        return 1
    per = {f: {r: counts(run, r, vocabulary) for r in ["base", *RULES, *FIXED]}
           for f, run in runs.items()}
    chosen = {f: choose({r: pooled([per[g][r] for g in per if g != f]) for r in ["base", *RULES]})
              for f in per}
    rows = {r: pooled([per[f][r] for f in per]) for r in ["base", *RULES, *FIXED]}
    rows["nested"] = pooled([per[f][chosen[f]] for f in per])
    result = {"folds": sorted(per), "chosen": chosen, "rows": rows}
    (OUT.parent / "early_commit.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["# Word-end round 2: early commit (experiments/word_end/README.md)", "",
             "Chosen per fold: " + ", ".join(f"{f}: {r}" for f, r in chosen.items()), "",
             "| rule | moving commands right | FA SC unknown | FA held-out TTS everyday | "
             "published commands | committed early | speech end -> trajectory p50 / p95 / "
             "p99 ms |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {100 * r['accuracy']:.1f} % | {row_cells(r)}")
    (OUT.parent / "early_commit.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def main() -> int:
    """Score the folds (one file each), then combine."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folds", default="0,1,2,3,4")
    parser.add_argument("--combine", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if not args.combine:
        torch.set_num_threads(args.threads)
        run_folds([int(f) for f in args.folds.split(",")])
    return combine()


if __name__ == "__main__":
    sys.exit(main())
