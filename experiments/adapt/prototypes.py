"""Adapt round 3 (README.md here): the user's takes as word-network prototypes, nested.

Per fold, the shipped recipe is trained once on the other folds; each user's prototypes
then change only the logits of the words they gave, so the grid shares that training.

    .venv/bin/python experiments/adapt/prototypes.py --folds 0,1,2   # one per core
    .venv/bin/python experiments/adapt/prototypes.py --folds 3,4
    .venv/bin/python experiments/adapt/prototypes.py --combine
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import sys
import time
import zlib

import numpy as np

ROUND2 = pathlib.Path(__file__).resolve().parents[1] / "round2"
sys.path.insert(0, str(ROUND2))

import levers  # noqa: E402
import nested  # noqa: E402
import relaxed_offset  # noqa: E402
import torch  # noqa: E402
from levers import MOVING, SHARED, ClipSet  # noqa: E402
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder  # noqa: E402
from traj_cnn.runtime.trajectory_decision import DEFAULT_MAX_DISTANCE  # noqa: E402
from traj_cnn.runtime.vocabulary import load_vocabulary  # noqa: E402
from traj_cnn.training.embedding_training import load_set, speaker_folds  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent / "results" / "prototypes"
TAUS = (0.30, 0.35, 0.40, 0.45)
GAMMAS = (10.0, 20.0, 40.0)
GRID = [f"tau={t:.2f},gamma={g:g}" for t, g in itertools.product(TAUS, GAMMAS)]
KS = (1, 2, 3, 5)
MIN_USER_CLIPS = 4
FA_RISE, ACC_FALL, TIE = 0.005, 0.01, 0.01
SEED = 36


class Decider:
    """The node's rule (``decide``), vectorised over clips; checked against it once."""

    def __init__(self, vocabulary) -> None:
        self.words = list(vocabulary.words)
        self.rows = np.stack([vocabulary.trajectory(w) for w in self.words])
        self.moving_word = np.array([np.any(r > 0) for r in self.rows])

    def __call__(self, outputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per clip: the decided word index (-1 = relaxed) and whether the hand moves."""
        clamped = np.clip(outputs, 0.0, 1.0)
        distance = np.linalg.norm(clamped[:, None, :] - self.rows[None], axis=2)
        nearest = np.argmin(distance, axis=1)
        command = distance[np.arange(len(outputs)), nearest] <= DEFAULT_MAX_DISTANCE
        moves = command & np.any(clamped > 0.5, axis=1)
        return np.where(command, nearest, -1), moves


def fused(logits: np.ndarray, vectors: np.ndarray, prototypes: dict[int, np.ndarray],
          table: np.ndarray, tau: float, gamma: float) -> np.ndarray:
    """Trajectories with each prototype's evidence added to its word's logit."""
    shifted = np.array(logits, np.float64)
    for column, prototype in prototypes.items():
        shifted[:, column] += gamma * np.maximum(0.0, vectors @ prototype - tau)
    return relaxed_offset.trajectories(shifted, table, 0.0)


def unit(vectors: np.ndarray) -> np.ndarray:
    """Rows scaled to length 1."""
    v = np.asarray(vectors, np.float64)
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)


def user_entries(name: str, words: list[str], logits: np.ndarray, vectors: np.ndarray,
                 fold: int, ctx: dict) -> dict:
    """Counts per k and grid point (and the base) for one user."""
    vocabulary, decider, table = ctx["vocabulary"], ctx["decider"], ctx["table"]
    words_arr = np.array(words)
    entries = {}
    for k in KS:
        rng = np.random.default_rng([SEED, fold, zlib.crc32(name.encode()), k])
        takes = {}
        for w in vocabulary.words:
            index = np.flatnonzero(words_arr == w)
            if len(index) >= k + 1:
                takes[w] = rng.permutation(index)[:k]
        if not takes:
            continue
        used = np.concatenate(list(takes.values()))
        scored = np.array([i for i in np.flatnonzero(np.isin(words_arr, list(takes)))
                           if i not in set(used.tolist())])
        others = np.flatnonzero(~np.isin(words_arr, vocabulary.words))
        prototypes = {decider.words.index(w): unit(vectors[i].mean(0, keepdims=True))[0]
                      for w, i in takes.items()}
        by_point = {}
        for point in ["base", *GRID]:
            if point == "base":
                tau, gamma = 1.0, 0.0
            else:
                tau, gamma = (float(p.split("=")[1]) for p in point.split(","))

            def outputs(lg: np.ndarray, vec: np.ndarray, tau=tau, gamma=gamma,
                        prototypes=prototypes) -> np.ndarray:
                return fused(lg, vec, prototypes, table, tau, gamma)

            decided, moves = decider(outputs(logits, vectors))
            right = [(not moves[i]) if not np.any(vocabulary.trajectory(words[i]) > 0)
                     else decided[i] >= 0 and decider.words[decided[i]] == words[i]
                     for i in scored]
            _, tts_moves = decider(outputs(ctx["tts_logits"], ctx["tts_vectors"]))
            o_decided, _ = decider(outputs(ctx["other_logits"][name], ctx["other_vectors"][name]))
            other_truth = ctx["other_words"][name]
            o_right = [o_decided[i] >= 0 and decider.words[o_decided[i]] == w
                       for i, w in enumerate(other_truth) if w in MOVING]
            by_point[point] = {
                "adapted_right": int(sum(right)), "adapted": len(scored),
                "others_fired": int(moves[others].sum()), "others": len(others),
                "tts_fired": int(tts_moves[ctx["everyday"]].sum()),
                "tts": int(ctx["everyday"].sum()),
                "other_speakers_right": int(sum(o_right)), "other_speakers": len(o_right),
                "per_word": {w: [int(sum(r for r, i in zip(right, scored, strict=True)
                                         if words[i] == w)),
                                 int(sum(words[i] == w for i in scored))] for w in takes}}
        entries[str(k)] = {"takes": {w: len(i) for w, i in takes.items()}, "points": by_point}
    return entries


def run_fold(fold: int, data: dict) -> dict:
    """One fold's base and every user's counts."""
    started = time.monotonic()
    real, synth, heldout, felix = data["real"], data["synth"], data["heldout"], data["felix"]
    folds, vocabulary = data["folds"], data["vocabulary"]
    logits_of, table = relaxed_offset.train_logits(
        ClipSet.join([real.subset(np.flatnonzero(folds != fold)), synth]), vocabulary, fold)
    test = real.subset(np.flatnonzero(folds == fold))
    test_logits, test_vectors = logits_of(test), unit(test.word_vectors[0])
    speakers = np.array([c.speaker for c in test.clips])
    decider = Decider(vocabulary)
    check = levers.decisions(relaxed_offset.trajectories(test_logits, table, 0.0),
                             vocabulary)[0]
    mine = decider(relaxed_offset.trajectories(test_logits, table, 0.0))[0]
    if [None if i < 0 or not decider.moving_word[i] else decider.words[i] for i in mine] != [
            None if w is None or not np.any(vocabulary.trajectory(w) > 0) else w
            for w in check]:
        raise RuntimeError("the vectorised decision differs from decide()")
    users = {}
    for speaker in sorted(set(speakers) - {data["felix_speaker"]}):
        own = speakers == speaker
        words = [test.clips[i].word for i in np.flatnonzero(own)]
        if max((words.count(w) for w in vocabulary.words), default=0) >= MIN_USER_CLIPS:
            users[speaker] = (words, test_logits[own], test_vectors[own], ~own)
    if data["felix_speaker"] in set(speakers):
        users[data["felix_speaker"]] = ([c.word for c in felix.clips], logits_of(felix),
                                        unit(felix.word_vectors[0]),
                                        speakers != data["felix_speaker"])
    ctx = {"vocabulary": vocabulary, "decider": decider, "table": table,
           "tts_logits": logits_of(heldout), "tts_vectors": unit(heldout.word_vectors[0]),
           "everyday": data["everyday"], "other_logits": {}, "other_vectors": {},
           "other_words": {}}
    for name, (_w, _l, _v, rest) in users.items():
        ctx["other_logits"][name] = test_logits[rest]
        ctx["other_vectors"][name] = test_vectors[rest]
        ctx["other_words"][name] = [test.clips[i].word for i in np.flatnonzero(rest)]
    out = {"fold": fold, "users": {}}
    for name, (words, lg, vec, _rest) in users.items():
        out["users"][name] = user_entries(name, words, lg, vec, fold, ctx)
        print(f"fold {fold} user {name}: {len(words)} clips", file=sys.stderr, flush=True)
    out["seconds"] = time.monotonic() - started
    return out


KEYS = ("adapted_right", "adapted", "others_fired", "others", "tts_fired", "tts",
        "other_speakers_right", "other_speakers")


def pool(runs: list[dict], k: str, point: str, only=None) -> dict:
    """Counts summed over the users of ``runs`` (``only``: a user filter)."""
    total = dict.fromkeys(KEYS, 0)
    for run in runs:
        for name, entries in run["users"].items():
            if k in entries and (only is None or only(name)):
                for key in KEYS:
                    total[key] += entries[k]["points"][point][key]
    return total


def rates(c: dict) -> dict:
    """The pooled counts as rates."""
    return {"adapted_rate": c["adapted_right"] / max(1, c["adapted"]),
            "user_others_fa": c["others_fired"] / max(1, c["others"]),
            "tts_fa": c["tts_fired"] / max(1, c["tts"]),
            "other_speakers": c["other_speakers_right"] / max(1, c["other_speakers"])}


def choose(runs: list[dict]) -> str:
    """The written rule on the pooled k = 3 counts of ``runs``."""
    base = rates(pool(runs, "3", "base"))
    candidates = {p: rates(pool(runs, "3", p)) for p in GRID}
    passing = [p for p, r in candidates.items()
               if r["user_others_fa"] <= base["user_others_fa"] + FA_RISE
               and r["tts_fa"] <= base["tts_fa"] + FA_RISE
               and r["other_speakers"] >= base["other_speakers"] - ACC_FALL]
    if not passing:
        return "base"
    best = max(candidates[p]["adapted_rate"] for p in passing)
    tied = [p for p in passing if candidates[p]["adapted_rate"] >= best - TIE]
    return sorted(tied, key=lambda p: (-float(p.split(",")[0][4:]),
                                       float(p.split("=")[2])))[0]


def combine() -> int:
    """The nested figures per k, the grid's pooled figures, written as JSON and a table."""
    runs = [json.loads(p.read_text()) for p in sorted(OUT.glob("fold*.json"))]
    if not runs:
        print(f"no fold files in {OUT}", file=sys.stderr)
        return 1
    chosen = {r["fold"]: choose([o for o in runs if o["fold"] != r["fold"]]) for r in runs}
    result = {"folds": [r["fold"] for r in runs], "chosen": chosen, "by_k": {}}
    for k in map(str, KS):
        nested, base = dict.fromkeys(KEYS, 0), dict.fromkeys(KEYS, 0)
        for r in runs:
            for key, value in pool([r], k, chosen[r["fold"]]).items():
                nested[key] += value
            for key, value in pool([r], k, "base").items():
                base[key] += value
        users = sum(k in e for r in runs for e in r["users"].values())
        result["by_k"][k] = {"users": users, "base": {**base, **rates(base)},
                             "nested": {**nested, **rates(nested)}, "grid": {
                                 p: rates(pool(runs, k, p)) for p in GRID}}
    (OUT.parent / "prototypes.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["# Adapt round 3: take prototypes, nested (experiments/adapt/README.md)", "",
             "Chosen per fold (on the other folds' users): " + ", ".join(
                 f"{f}: {p}" for f, p in chosen.items()), "",
             "| k | users | adapted words right, base -> nested | FA user's other words | "
             "FA held-out TTS everyday | other speakers |", "|---|---:|---|---|---|---|"]
    for k, row in result["by_k"].items():
        b, n = row["base"], row["nested"]
        lines.append(
            f"| {k} | {row['users']} | {100 * b['adapted_rate']:.1f} -> "
            f"{100 * n['adapted_rate']:.1f} % "
            f"({b['adapted_right']} -> {n['adapted_right']} of {n['adapted']}) | "
            f"{100 * b['user_others_fa']:.2f} -> {100 * n['user_others_fa']:.2f} % | "
            f"{100 * b['tts_fa']:.2f} -> {100 * n['tts_fa']:.2f} % | "
            f"{100 * b['other_speakers']:.1f} -> {100 * n['other_speakers']:.1f} % |")
    lines += ["", "Every grid point, k = 3, pooled over all users (the record, not a choice):", "",
              "| grid point | adapted words right | FA user's other words | FA held-out TTS "
              "everyday | other speakers |", "|---|---:|---:|---:|---:|"]
    for point, r in result["by_k"]["3"]["grid"].items():
        lines.append(f"| {point} | {100 * r['adapted_rate']:.1f} % | "
                     f"{100 * r['user_others_fa']:.2f} % | {100 * r['tts_fa']:.2f} % | "
                     f"{100 * r['other_speakers']:.1f} % |")
    (OUT.parent / "prototypes.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def main() -> int:
    """Run the named folds (one JSON each) or combine them."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folds", default="0,1,2,3,4")
    parser.add_argument("--combine", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.combine:
        return combine()
    torch.set_num_threads(args.threads)
    real, synth, heldout, cache, network = levers.load_features(True, "end")
    felix_clips = SpeechCommandsFolder(SHARED / "felixchen_digits").split("all")
    vocabulary = load_vocabulary()
    data = {"real": real, "synth": synth, "heldout": heldout, "vocabulary": vocabulary,
            "felix": load_set(cache, felix_clips, 0, False, "felixchen, every clip",
                              network, "end"),
            "felix_speaker": felix_clips[0].speaker,
            "folds": speaker_folds(real.clips, 5, 0),
            "everyday": nested.everyday_mask(heldout.words, vocabulary)}
    OUT.mkdir(parents=True, exist_ok=True)
    for fold in (int(f) for f in args.folds.split(",")):
        (OUT / f"fold{fold}.json").write_text(json.dumps(run_fold(fold, data), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
