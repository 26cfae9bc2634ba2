"""Measure adapting the default model's posterior head to ONE user's voice (issue #36).

`speech-hand adapt` keeps the vocabulary and retrains, from k takes per word of one
user, the logit row of every word the user gave (anchored to its old row), every other row
frozen: ``posterior_personalization.personalize_posterior(model, vocab, vocab,
take_codes, replay, config)``. The user's takes of words outside the vocabulary (the
command's ``--others``) are appended to the replay as relaxed rows, exactly as
``cli.personalize_posterior.run_posterior`` does. This bench asks what that buys the
user and what it costs everyone else.

Protocol. The base per fold is bench/personalize_posterior.py's (``recipe()``: round
two's ``--head posterior --word-network`` recipe, 20 epochs, trained on the other folds of
``speaker_folds`` seed 0, 5 folds over the four real folders capped at 8 clips per
speaker and word, plus ../synth_commands and ../synth_broad), nothing removed; its code
replay is that bench's ``real`` replay (``code_replay``). The users are the held-out
fold's speakers with >= 4 clips of some vocabulary word, every clip of theirs counted, not
capped (only felixchen_digits' one speaker has more than 8 of a word: about 100 of each of
one..five; their uncapped clips' maps are embedded once and cached). Per user and k (1, 2,
3, 5), with a seeded draw ([0, fold, crc32(user), k]):

- takes: k clips of each vocabulary word the user has k + 1 clips of or more (the others
  stay to be scored); checked and embedded as the command does (``embed_takes``, 16
  augmented placements, ``keep_spans``, the CLI's ``take_codes``);
- negatives (``--others``): up to 3 k of the user's clips of non-vocabulary words, one per
  word before any word twice, embedded with the takes; none for felixchen (who has none);
- scored: the user's other clips of the adapted words (right: the node's decision, the
  word for a moving word, the relaxed hand for "five"/"off": ``decide`` max_distance 0.4,
  on_uncertain relax); the user's clips of vocabulary words not adapted (too few clips);
  false activations (a published finger > 0.5) on the user's non-vocabulary clips that
  were not negatives and on ../synth_heldout_words' everyday words (bench/
  personalize_posterior.py's ``score``); and the accuracy on every other speaker of the
  held-out fold (capped clips, as the CV scores), for "words the user did not give keep
  their accuracy". The base on the same clips beside it.

The candidates (experiments/adapt/README.md, with the rule that picks one) share the takes,
negatives and replay; only ``PosteriorPersonalizeConfig`` differs. Seconds = reading,
checking and embedding the takes and negatives (word network included) + training. Also
timed, not scored: 8 words x 3 takes (3 held-out-fold clips of each word), the issue's
60 s case. Scores come from the head's codes (only the logit layer changes); the base's
are checked against ``predict_set`` once per fold.

    python bench/adapt_one_user.py --base-cache /tmp/adapt_bases

writes bench/results/adapt_one_user.json and .md (the chosen candidate) and
experiments/adapt/results/adapt_one_user_<candidate>.json and .md (every candidate).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from machine_info import basic_notes
from personalize_posterior import (
    HELDOUT_DIR,
    REAL_DIRS,
    REAL_VARIANTS,
    SEED,
    SYNTH_DIRS,
    code_replay,
    decisions,
    load_or_train_base,
    noise_bank,
    recipe,
    score,
)
from traj_cnn.cli.personalize_posterior import take_codes
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.runtime.checkpoint import Checkpoint
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.runtime.word_gate import WordNetwork
from traj_cnn.training.embedding_training import (
    ClipSet,
    EmbeddingCache,
    default_cache_dir,
    load_data,
    load_set,
    predict_set,
    speaker_folds,
)
from traj_cnn.training.personalization import embed_takes
from traj_cnn.training.posterior_personalization import (
    CodeReplay,
    PosteriorPersonalizeConfig,
    head_codes,
    personalize_posterior,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
VARIANT_RESULTS = ROOT / "experiments" / "adapt" / "results"
MIN_USER_CLIPS = 4  # a user has this many clips of some vocabulary word
NEGATIVES_PER_TAKE = 3  # up to 3 k non-vocabulary clips as --others
CANDIDATES = {
    "a": ("default", {}),
    "b": ("anchor_weight 0", {"anchor_weight": 0.0}),
    "c": ("take_share 0.4", {"take_share": 0.4}),
    # round two (experiments/adapt/README.md): every row learns, anchored
    "d": ("all rows", {"rows": "all"}),
    "e": ("all rows, take_share 0.4", {"rows": "all", "take_share": 0.4}),
}
FA_MARGIN = 0.005  # the rule: FA may rise at most 0.5 points over the base
TIE_MARGIN = 0.01  # ties within 1 point go to (a)


def candidate_config(name: str) -> PosteriorPersonalizeConfig:
    """The candidate's config: the default with its changes, validated."""
    config = dataclasses.replace(PosteriorPersonalizeConfig(), **CANDIDATES[name][1])
    config.validate()
    return config


def outputs_of(model: Any, codes: np.ndarray) -> np.ndarray:
    """Clamped trajectories from the head's codes (what ``predict_maps`` gives in eval)."""
    with torch.inference_mode():
        logits = model.logits_layer(torch.from_numpy(np.asarray(codes, np.float32)))
        return (torch.softmax(logits, dim=1) @ model.table).clamp_(0.0, 1.0).numpy()


def right_and_fired(outputs: np.ndarray, truth: Sequence[str], vocabulary: Vocabulary
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per clip: the decision is the word (the relaxed hand for a relaxed word), and a
    published finger is above 0.5."""
    decided, published = decisions(outputs, vocabulary)
    right = []
    for word, got in zip(truth, decided, strict=True):
        if word in vocabulary and not np.any(vocabulary.trajectory(word) > 0):
            right.append(got is None or not np.any(vocabulary.trajectory(got) > 0))
        else:
            right.append(got == word)
    return np.array(right, bool), np.any(published > 0.5, axis=1)


def counts(mask: np.ndarray, hits: np.ndarray) -> dict[str, int]:
    """Clips and hits under a mask."""
    return {"clips": int(mask.sum()), "hits": int((hits & mask).sum())}


def draw(user: str, fold: int, k: int, vocab_clips: dict[str, list[int]],
         other_clips: list[int], words_of: Sequence[str]
         ) -> tuple[dict[str, list[int]], list[int]]:
    """The takes (k per word with k + 1 clips or more) and the negatives (up to 3 k,
    one per non-vocabulary word before any twice) of one user, seeded."""
    rng = np.random.default_rng([SEED, fold, zlib.crc32(user.encode()), k])
    takes = {w: [int(i) for i in rng.permutation(c)[:k]] for w, c in vocab_clips.items()
             if len(c) >= k + 1}
    shuffled = [int(i) for i in rng.permutation(other_clips)] if other_clips else []
    seen: dict[str, int] = {}
    rank = []
    for i in shuffled:
        rank.append(seen.get(words_of[i], 0))
        seen[words_of[i]] = rank[-1] + 1
    order = [i for _, i in sorted(zip(rank, shuffled, strict=True), key=lambda p: p[0])]
    return takes, order[:NEGATIVES_PER_TAKE * k]


def embed(clips: Sequence[Any], groups: dict[str, list[int]], checkpoint: Checkpoint,
          front_end: Any, network: WordNetwork, bank: Sequence[np.ndarray], variants: int
          ) -> tuple[dict[str, np.ndarray], list[list[str]], float]:
    """Read, check and embed the groups' clips as the command does; word -> codes, the
    refused takes and the seconds."""
    started = time.monotonic()
    waves, paths = {}, {}
    for word, index in groups.items():
        chosen = [clips[i] for i in index]
        waves[word] = list(load_waveforms(chosen).astype(np.float64))
        paths[word] = [c.path for c in chosen]
    takes = embed_takes(front_end, waves, paths, checkpoint.model.in_shape[1], variants,
                        checkpoint.normaliser, bank, SEED, keep_spans=True)
    codes = take_codes(checkpoint, takes, network)
    return codes, [[p.path.name, p.reason] for p in takes.problems], time.monotonic() - started


def adapt(model: Any, vocabulary: Vocabulary, codes: dict[str, np.ndarray],
          replay: CodeReplay, config: PosteriorPersonalizeConfig) -> tuple[Any, float]:
    """The command's call: same vocabulary, non-vocabulary takes as relaxed replay rows."""
    started = time.monotonic()
    unknown = [CodeReplay(rows.astype(np.float16), [w] * len(rows), replay.trunk)
               for w, rows in codes.items() if w not in vocabulary]
    new_model, _ = personalize_posterior(model, vocabulary, vocabulary, codes,
                                         CodeReplay.join([replay, *unknown]), config)
    return new_model, time.monotonic() - started


class Fold:
    """One fold's base, replay and codes (the clips to score), and its users' entries."""

    def __init__(self, fold: int, data: Any, folds: np.ndarray, pool: ClipSet,
                 pool_fold: np.ndarray, config: Any, args: argparse.Namespace) -> None:
        self.fold, self.data, self.args = fold, data, args
        vocabulary = self.vocabulary = data.vocabulary
        train_index = np.flatnonzero(folds != fold)
        if args.base_from is not None:  # bench/personalize_posterior.py's bases, one
            cache = args.base_from / (f"posterior-base-{args.base_without}-{fold}-"
                                      f"{args.base_epochs}.pt")  # word never heard
            if not cache.is_file():
                raise FileNotFoundError(cache)
            train_index = train_index[np.array(data.real.words)[train_index]
                                      != args.base_without]
        else:
            cache = (args.base_cache / f"posterior-base-none-{fold}-{args.base_epochs}.pt"
                     if args.base_cache else None)
        train = ClipSet.join([data.real.subset(train_index), data.synth])
        self.model, self.normaliser, base_seconds = load_or_train_base(
            train, vocabulary, config, fold, cache)
        model, normaliser = self.model, self.normaliser
        frames = model.in_shape[1]
        self.checkpoint = Checkpoint(model, FeatureConfig(name="speech_embedding",
                                                          embedding_frames=frames),
                                     normaliser, vocabulary, {}, None, data.front_end)
        self.replay = code_replay(model, normaliser, [data.real.subset(train_index)],
                                  vocabulary)

        def codes_of(clip_set: ClipSet) -> np.ndarray:
            return head_codes(model, normaliser, clip_set.maps[0], clip_set.word_vectors[0])

        self.test = test = data.real.subset(np.flatnonzero(folds == fold))
        self.test_codes = codes_of(test)
        check = np.abs(outputs_of(model, self.test_codes)
                       - predict_set(model, normaliser, test, frames)).max()
        if check > 1e-4:
            raise RuntimeError(f"scores from codes differ from predict_set by {check}")
        self.heldout_codes = codes_of(data.heldout)
        self.users_set = pool.subset(np.flatnonzero(pool_fold == fold))
        self.user_codes = codes_of(self.users_set)
        self.test_speakers = np.array([c.speaker for c in test.clips])
        self.in_vocab = np.array([w in vocabulary for w in test.words])
        self.speakers = np.array([c.speaker for c in self.users_set.clips])
        self.words = np.array(self.users_set.words)
        users = sorted({s for s in self.speakers if any(
            np.sum((self.speakers == s) & (self.words == w)) >= MIN_USER_CLIPS
            for w in vocabulary.words)})
        self.row: dict[str, Any] = {
            "fold": fold, "base": str(cache), "base_training_seconds": base_seconds,
            "base_from_cache": base_seconds == 0.0, "replay_codes": len(self.replay.words),
            "users": []}
        for user in users:
            mine = np.flatnonzero(self.speakers == user)
            vocab_clips = {w: [int(i) for i in mine if self.words[i] == w]
                           for w in vocabulary.words}
            other_clips = [int(i) for i in mine if self.words[i] not in vocabulary
                           and self.words[i] != args.base_without]
            self.row["users"].append({
                "user": user, "clips": {w: len(c) for w, c in vocab_clips.items() if c},
                "non_vocabulary_clips": len(other_clips), "k": {},
                "_vocab": {w: c for w, c in vocab_clips.items() if c}, "_others": other_clips})

    def evaluate(self, head: Any, user: str, scored: np.ndarray, unadapted: np.ndarray,
                 others: np.ndarray) -> dict[str, Any]:
        """Every figure of one head for one user (counts, so users pool by clips)."""
        vocabulary = self.vocabulary
        right, fired = right_and_fired(outputs_of(head, self.user_codes),
                                       self.users_set.words, vocabulary)
        per_word = {}
        for w in vocabulary.words:
            mask = scored & (self.words == w)
            if mask.any():
                per_word[w] = counts(mask, right)
        t_right, _ = right_and_fired(outputs_of(head, self.test_codes), self.test.words,
                                     vocabulary)
        held = score(outputs_of(head, self.heldout_codes), self.data.heldout.words,
                     vocabulary, "")
        return {"adapted_words": counts(scored, right), "per_word": per_word,
                "unadapted_words": counts(unadapted, right),
                "fa_user_others": counts(others, fired),
                "other_speakers": counts(self.in_vocab & (self.test_speakers != user),
                                         t_right),
                "fa_heldout_everyday": {"clips": held["fa_everyday"]["clips"],
                                        "hits": held["fa_everyday"]["fired"]},
                "fa_heldout_unknown": {"clips": held["fa_unknown"]["clips"],
                                       "hits": held["fa_unknown"]["fired"]}}

    def run_k(self, k: int, network: WordNetwork, bank: Sequence[np.ndarray]) -> None:
        """Every user of the fold at one k under every candidate."""
        args, words, fold = self.args, self.words, self.fold
        for entry in self.row["users"]:
            user, vocab_clips, other_clips = entry["user"], entry["_vocab"], entry["_others"]
            takes, negatives = draw(user, fold, k, vocab_clips, other_clips,
                                    self.users_set.words)
            if not takes:
                continue
            used = {i for index in takes.values() for i in index}
            scored = np.zeros(len(words), bool)
            scored[[i for w in takes for i in vocab_clips[w] if i not in used]] = True
            unadapted = np.zeros(len(words), bool)
            unadapted[[i for w, c in vocab_clips.items() if w not in takes for i in c]] = True
            others = np.zeros(len(words), bool)
            others[[i for i in other_clips if i not in set(negatives)]] = True
            groups = dict(takes)
            for i in negatives:
                groups.setdefault(str(words[i]), []).append(i)
            codes, refused, embed_seconds = embed(self.users_set.clips, groups,
                                                  self.checkpoint, self.data.front_end,
                                                  network, bank, args.variants)
            result: dict[str, Any] = {
                "words": sorted(takes), "takes": sum(len(t) for t in takes.values()),
                "negatives": len(negatives), "refused": refused,
                "seconds_embedding": embed_seconds,
                "base": self.evaluate(self.model, user, scored, unadapted, others),
                "candidates": {}}
            for name in args.candidates:
                new_model, train_seconds = adapt(self.model, self.vocabulary, codes,
                                                 self.replay, candidate_config(name))
                result["candidates"][name] = {
                    **self.evaluate(new_model, user, scored, unadapted, others),
                    "seconds_training": train_seconds,
                    "seconds": embed_seconds + train_seconds}
            entry["k"][str(k)] = result
            a = result["candidates"][args.candidates[0]]
            b = result["base"]
            print(f"fold {fold} {user} k={k} {sorted(takes)}: right "
                  f"{b['adapted_words']['hits']} -> {a['adapted_words']['hits']}/"
                  f"{a['adapted_words']['clips']}, FA own {b['fa_user_others']['hits']} -> "
                  f"{a['fa_user_others']['hits']}/{a['fa_user_others']['clips']}, others "
                  f"{b['other_speakers']['hits']} -> {a['other_speakers']['hits']}, "
                  f"{a['seconds']:.1f} s", file=sys.stderr, flush=True)

    def timing(self, network: WordNetwork, bank: Sequence[np.ndarray]) -> None:
        """The issue's timing case: 8 words x 3 takes (held-out fold clips), not scored."""
        rng = np.random.default_rng([SEED, self.fold, 8])
        test_words = np.array(self.test.words)
        groups = {w: [int(i) for i in rng.permutation(np.flatnonzero(test_words == w))[:3]]
                  for w in self.vocabulary.words}
        codes, _, embed_seconds = embed(self.test.clips, groups, self.checkpoint,
                                        self.data.front_end, network, bank,
                                        self.args.variants)
        self.row["timing_8x3"] = {"takes": sum(len(v) for v in groups.values()),
                                  "seconds_embedding": embed_seconds, "candidates": {}}
        for name in self.args.candidates:
            _, train_seconds = adapt(self.model, self.vocabulary, codes, self.replay,
                                     candidate_config(name))
            self.row["timing_8x3"]["candidates"][name] = {
                "seconds_training": train_seconds, "seconds": embed_seconds + train_seconds}


def pooled(parts: Sequence[dict[str, int]]) -> dict[str, Any]:
    """Summed clips and hits, and the share."""
    clips = sum(p["clips"] for p in parts)
    hits = sum(p["hits"] for p in parts)
    return {"clips": clips, "hits": hits, "rate": hits / clips if clips else None}


def summarise(rows: Sequence[dict[str, Any]], name: str, k: int,
              only: str | None = None) -> dict[str, Any] | None:
    """Pooled figures of one candidate at one k (``only``: "felixchen" or "speech_commands"
    users)."""
    runs = [(u["user"], u["k"][str(k)]) for r in rows for u in r["users"] if str(k) in u["k"]
            and (only is None or (u["user"] == "felixchen") == (only == "felixchen"))]
    if not runs:
        return None
    out: dict[str, Any] = {"k": k, "users": len(runs), "folds": sorted(
        {r["fold"] for r in rows if any(str(k) in u["k"] for u in r["users"])}),
                           "adaptations_words": sum(len(e["words"]) for _, e in runs)}
    for key in ("adapted_words", "unadapted_words", "fa_user_others", "other_speakers",
                "fa_heldout_everyday", "fa_heldout_unknown"):
        out[key] = {"base": pooled([e["base"][key] for _, e in runs]),
                    "adapted": pooled([e["candidates"][name][key] for _, e in runs])}
    words = sorted({w for _, e in runs for w in e["base"]["per_word"]})
    out["per_word"] = {w: {"base": pooled([e["base"]["per_word"][w] for _, e in runs
                                           if w in e["base"]["per_word"]]),
                           "adapted": pooled([e["candidates"][name]["per_word"][w]
                                              for _, e in runs
                                              if w in e["candidates"][name]["per_word"]])}
                       for w in words}
    seconds = [e["candidates"][name]["seconds"] for _, e in runs]
    out["seconds"] = {"mean": float(np.mean(seconds)), "max": float(np.max(seconds)),
                      "takes_mean": float(np.mean([e["takes"] + e["negatives"]
                                                   for _, e in runs]))}
    per_user = [e["candidates"][name]["adapted_words"] for _, e in runs]
    out["user_mean_accuracy"] = float(np.mean([p["hits"] / p["clips"] for p in per_user
                                               if p["clips"]]))
    return out


def choose(summaries: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """experiments/adapt/README.md's rule on the pooled k = 3 figures."""
    verdict: dict[str, Any] = {}
    for name, s in summaries.items():
        s3 = next((x for x in s["all"] if x["k"] == 3), None)
        if s3 is None:
            continue
        rises = {key: s3[key]["adapted"]["rate"] - s3[key]["base"]["rate"]
                 for key in ("fa_user_others", "fa_heldout_everyday")}
        verdict[name] = {"accuracy_k3": s3["adapted_words"]["adapted"]["rate"],
                         "fa_rise": rises,
                         "qualifies": all(r <= FA_MARGIN + 1e-12 for r in rises.values())}
    qualifying = {n: v for n, v in verdict.items() if v["qualifies"]}
    chosen = None
    if qualifying:
        best = max(v["accuracy_k3"] for v in qualifying.values())
        chosen = max(qualifying, key=lambda n: qualifying[n]["accuracy_k3"])
        if "a" in qualifying and best - qualifying["a"]["accuracy_k3"] <= TIE_MARGIN:
            chosen = "a"
    return {"candidates": verdict, "chosen": chosen}


def pct(part: dict[str, Any]) -> str:
    """A pooled share in per cent with its counts."""
    if part["rate"] is None:
        return "-"
    return f"{100 * part['rate']:.1f} ({part['hits']}/{part['clips']})"


def both(entry: dict[str, Any]) -> str:
    """Base -> adapted."""
    return f"{pct(entry['base'])} -> {pct(entry['adapted'])}"


def write_markdown(path: pathlib.Path, record: dict[str, Any], name: str) -> None:
    """Table first: k vs accuracy, FA, other speakers, seconds; then per word."""
    machine = record["machine"]
    s_all = record["summary"][name]
    verdict = record["selection"]
    lines = [
        f"# Adapting the default model to one user's voice: candidate ({name}) "
        f"{CANDIDATES[name][0]}",
        "",
        f"    {record['command']}",
        "",
        f"On {machine['cpu']}, {machine['logical_cores']} logical cores, "
        f"{record['threads']} torch thread(s), under `nice -n 10` beside another "
        f"engineer's jobs (1-minute load {record['load_at_start']:.1f} at the start, "
        f"{machine['load_average_1_5_15'][0]:.1f} at the end), commit "
        f"{record['git_commit_at_start']}, {record['seconds'] / 60:.0f} min; folds run: "
        f"{', '.join(map(str, record['folds_run']))}. Protocol: the bench's docstring; the "
        "rule: experiments/adapt/README.md. Pooled by clips over users; base -> adapted, "
        "% (hits/clips). Accuracy = the node's decision (max_distance 0.4, relax) is the "
        "word, the relaxed hand for five/off; FA = a published finger > 0.5.",
        "",
        *([f"**{record['note']}**", ""] if record.get("note") else []),
        *([f"Bases: bench/personalize_posterior.py's per-fold bases ({record['base_from']['dir']}"
           f"), the recipe trained without any clip of "
           f"{record['base_from']['word_never_heard']!r} (a non-vocabulary word), so that "
           "word's clips are left out of the negatives and the scoring; the replay is drawn "
           f"from {record['real_variants_loaded'] + 1} placement(s) of the real training "
           "clips.", ""] if record["base_from"] else []),
        "| k | folds | users | accuracy, adapted words | FA, user's other words | FA, held-out TTS "
        "everyday | other speakers' accuracy | s per adaptation (mean, max) | takes + "
        "negatives (mean) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for s in s_all["all"]:
        lines.append(
            f"| {s['k']} | {' '.join(map(str, s['folds']))} | {s['users']} | "
            f"{both(s['adapted_words'])} | "
            f"{both(s['fa_user_others'])} | {both(s['fa_heldout_everyday'])} | "
            f"{both(s['other_speakers'])} | {s['seconds']['mean']:.1f} "
            f"({s['seconds']['max']:.1f}) | {s['seconds']['takes_mean']:.1f} |")
    timed = [r["timing_8x3"] for r in record["folds"] if "timing_8x3" in r]
    lines += [
        "",
        "8 words x 3 takes (timing only, fold "
        + ", ".join(f"{r['fold']}: {t['candidates'][name]['seconds']:.1f} s, embedding "
                    f"{t['seconds_embedding']:.1f} s of it" for r in record["folds"]
                    if (t := r.get("timing_8x3"))) + ")." if timed else
        "8 words x 3 takes: not timed (the run stopped first).",
        "",
        "Targets (the issue), beside the k = 3 row: accuracy >= 97 %; FA user-others and FA "
        "held-out TTS <= base + 0.5 pt; other speakers >= base - 1 pt; < 60 s for 8 words x "
        "3 takes.",
        "",
        "Split by user: felixchen_digits' one speaker (about 100 clips of each of one..five) "
        "against the Speech Commands users (mostly on/off, 3-8 clips a word):",
        "",
        "| k | users | accuracy, adapted words | FA, user's other words | other speakers' "
        "accuracy | mean per-user accuracy | s (mean) |",
        "|---|---:|---:|---:|---:|---:|---:|"]
    for group in ("felixchen", "speech_commands"):
        for s in s_all[group]:
            lines.append(f"| {s['k']} {group} | {s['users']} | {both(s['adapted_words'])} | "
                         f"{both(s['fa_user_others'])} | {both(s['other_speakers'])} | "
                         f"{100 * s['user_mean_accuracy']:.1f} | {s['seconds']['mean']:.1f} |")
    words = sorted({w for s in s_all["all"] for w in s["per_word"]})
    lines += ["", "Per word (adapted words, all users): base -> adapted", "",
              "| k | " + " | ".join(words) + " |", "|---:|" + "---:|" * len(words)]
    for s in s_all["all"]:
        lines.append(f"| {s['k']} | " + " | ".join(
            both(s["per_word"][w]) if w in s["per_word"] else "" for w in words) + " |")
    lines += ["", "The user's vocabulary words too few to adapt (scored, not trained):", ""]
    for s in s_all["all"]:
        lines.append(f"- k = {s['k']}: {both(s['unadapted_words'])}")
    lines += ["", "Rule (k = 3, pooled): " + "; ".join(
        f"({n}) accuracy {100 * v['accuracy_k3']:.1f} %, FA rise user-others "
        f"{100 * v['fa_rise']['fa_user_others']:+.1f} pt, held-out TTS "
        f"{100 * v['fa_rise']['fa_heldout_everyday']:+.1f} pt, "
        f"{'qualifies' if v['qualifies'] else 'out'}"
        for n, v in verdict["candidates"].items())
        + f". Chosen: {verdict['chosen'] or 'none'}."]
    path.write_text("\n".join(lines).rstrip() + "\n")


def summaries(rows: Sequence[dict[str, Any]], candidates: Sequence[str],
              ks: Sequence[int]) -> dict[str, Any]:
    """Every candidate's summaries: all users, felixchen, the Speech Commands users."""
    return {name: {group: [s for k in ks if (s := summarise(rows, name, k, only))]
                   for group, only in (("all", None), ("felixchen", "felixchen"),
                                       ("speech_commands", "speech_commands"))}
            for name in candidates}


def write_files(record: dict[str, Any], args: argparse.Namespace) -> None:
    """Each candidate's JSON and table, and the chosen one's as the bench's result."""
    args.variant_dir.mkdir(parents=True, exist_ok=True)
    for name in record["candidates"]:
        out = args.variant_dir / f"adapt_one_user_{name}.json"
        out.write_text(json.dumps({**record, "candidate": name}, indent=2,
                                  allow_nan=False) + "\n")
        write_markdown(out.with_suffix(".md"), record, name)
    chosen = record["selection"]["chosen"]
    if chosen is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({**record, "candidate": chosen}, indent=2,
                                       allow_nan=False) + "\n")
        write_markdown(args.out.with_suffix(".md"), record, chosen)


def retabulate(args: argparse.Namespace) -> int:
    """Summaries, rule and files again from a run's JSON (a run stopped between folds)."""
    record = json.loads(args.retabulate.read_text())
    record["summary"] = summaries(record["folds"], list(record["candidates"]), record["ks"])
    record["selection"] = choose(record["summary"])
    record["note"] = args.note
    write_files(record, args)
    print(json.dumps(record["selection"], indent=2))
    return 0


def write_results(rows: Sequence[dict[str, Any]], args: argparse.Namespace,
                  at_start: dict[str, Any], started: float) -> dict[str, Any]:
    """Summaries, the rule's choice and every file, for the folds run so far."""
    summary = summaries(rows, args.candidates, args.ks)
    selection = choose(summary)
    record = {
        "command": " ".join(["nice -n 10 python", "bench/adapt_one_user.py", *sys.argv[1:]]),
        "machine": basic_notes(), "load_at_start": at_start["load_average_1_5_15"][0],
        "git_commit_at_start": at_start["git_commit"], "threads": args.threads,
        "seconds": time.monotonic() - started, "ks": args.ks,
        "folds_run": [r["fold"] for r in rows], "folds_asked": args.folds,
        "variants": args.variants, "base_epochs": args.base_epochs,
        "replay": {"placements": args.real_variants + 1, "source": "real training clips"},
        "candidates": {n: {"label": CANDIDATES[n][0],
                           "config": dataclasses.asdict(candidate_config(n))}
                       for n in args.candidates},
        "decision": {"max_distance": 0.4, "on_uncertain": "relax"},
        "base_from": None if args.base_from is None else {
            "dir": str(args.base_from), "word_never_heard": args.base_without},
        "real_variants_loaded": args.real_variants,
        "selection": selection, "summary": summary,
        "folds": [{**r, "users": [{k: v for k, v in u.items() if not k.startswith("_")}
                                  for u in r["users"]]} for r in rows]}
    write_files(record, args)
    return selection


def main() -> int:
    """Run the measurement; 0 on success, 2 for a bad argument or missing data."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 2, 3, 5])
    parser.add_argument("--candidates", nargs="+", choices=sorted(CANDIDATES),
                        default=sorted(CANDIDATES))
    parser.add_argument("--variants", type=int, default=16,
                        help="augmented placements per take (the command's default)")
    parser.add_argument("--base-epochs", type=int, default=20)
    parser.add_argument("--base-cache", type=pathlib.Path,
                        help="keep the bases here and reuse them on the next run")
    parser.add_argument("--base-from", type=pathlib.Path,
                        help="use bench/personalize_posterior.py's bases in this folder "
                             "(posterior-base-WORD-FOLD-EPOCHS.pt) instead of training")
    parser.add_argument("--base-without", default="yes",
                        help="the word those bases never heard: left out of the scoring")
    parser.add_argument("--real-variants", type=int, default=REAL_VARIANTS,
                        help="augmented placements of the real clips to load (the recipe "
                             "trains on 2; fewer only with --base-from: the replay then "
                             "has fewer placements)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--retabulate", type=pathlib.Path, metavar="JSON",
                        help="only rebuild the summaries, the rule and the files from a run")
    parser.add_argument("--note", help="with --retabulate: a line for the tables")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "adapt_one_user.json")
    parser.add_argument("--variant-dir", type=pathlib.Path, default=VARIANT_RESULTS)
    args = parser.parse_args()
    if args.retabulate is not None:
        return retabulate(args)
    if any(not 0 <= f < 5 for f in args.folds) or min(args.ks) < 1:
        print("--folds must lie in 0..4 and --ks be >= 1", file=sys.stderr)
        return 2
    missing = [d for d in (*REAL_DIRS, *SYNTH_DIRS, HELDOUT_DIR) if not d.is_dir()]
    if missing:
        print(f"missing data: {', '.join(map(str, missing))}", file=sys.stderr)
        return 2
    started = time.monotonic()
    at_start = basic_notes()
    torch.set_num_threads(args.threads)
    if args.base_from is None:
        args.base_without = None
        if args.real_variants != REAL_VARIANTS:
            print("--real-variants other than the recipe's needs --base-from",
                  file=sys.stderr)
            return 2
    config = dataclasses.replace(recipe(args.threads, args.base_epochs),
                                 real_variants=args.real_variants)
    data = load_data(config, lambda m: print(m, file=sys.stderr, flush=True))
    network = WordNetwork(threads=args.threads)
    bank = noise_bank(config.data_dirs)
    folds = speaker_folds(data.real.clips, 5, 0)
    fold_of = {c.speaker: int(f) for c, f in zip(data.real.clips, folds, strict=True)}
    # every clip of every speaker, not capped: the capped ones from the loaded set, the
    # rest (felixchen's beyond 8 a word) embedded once under the evaluation placement
    capped = {c.path.resolve(): i for i, c in enumerate(data.real.clips)}
    every = [c for d in REAL_DIRS for c in SpeechCommandsFolder(d).split("all")]
    extra = [c for c in every if c.path.resolve() not in capped]
    cache = EmbeddingCache(data.front_end, default_cache_dir(), bank, config.seed, False)
    pool = ClipSet.join([
        ClipSet(data.real.clips, data.real.maps[:1], data.real.synthetic,
                data.real.word_vectors[:1]),
        load_set(cache, extra, 0, False, "uncapped users", network)])
    pool_fold = np.array([fold_of[c.speaker] for c in pool.clips])
    print(f"loaded in {time.monotonic() - started:.0f} s: {len(data.real.clips)} capped real "
          f"clips, {len(extra)} more uncapped, {len(data.heldout.clips)} held-out TTS",
          file=sys.stderr, flush=True)
    setups = [Fold(fold, data, folds, pool, pool_fold, config, args) for fold in args.folds]
    selection: dict[str, Any] = {}
    for n, k in enumerate(args.ks):  # k outer: a cut-short run has every fold of the first
        for setup in setups:
            setup.run_k(k, network, bank)
            selection = write_results([s.row for s in setups], args, at_start, started)
        if n == 0:  # the 8 x 3 timing once, on the first fold, after the first k
            setups[0].timing(network, bank)
    print(json.dumps(selection, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
