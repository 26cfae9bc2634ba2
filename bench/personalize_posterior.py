"""Measure `speech-hand personalize` on a posterior-head model: a Speech Commands word the
base never heard becomes a new class, learnt from k takes of k different speakers.

The posterior head (round two's default, ``--head posterior --word-network``) scores the
vocabulary's words as classes; the product adds a new word as a new logit row trained on
the takes' codes against a replay of stored codes, every old row frozen
(``posterior_personalization.personalize_posterior``).
experiments/personalize/personalize_new_word.py asks the same question of the older
temporal_conv head; this bench keeps its protocol (folds, takes, the new word's
trajectory) on round two's data and scores with the node's decision as
experiments/round2/levers.py does, so the figures sit beside round two's table.

Per speaker-grouped fold of the four real folders (``speaker_folds`` seed 0 over the
clips capped at 8 per speaker and word, as experiments/round2 does) and per new word:

- the base is round two's recipe (``EmbeddingTrainConfig`` as `speech-hand train --head
  posterior --word-network --max-clips-per-speaker-word 8` builds it, 20 epochs) trained on
  the other folds plus ../synth_commands and ../synth_broad with *every* clip of the new
  word removed, real and TTS, so the base never heard it, not even as a relaxed word;
- its code replay is what ``cli.personalize_posterior.code_replay_from`` builds (seeded
  draw of ``REPLAY_PER_WORD`` codes per vocabulary word and placement and
  ``REPLAY_RELAXED`` relaxed ones), from two pools, each personalised apart (``--replays``):
  ``real``, the real training clips under the evaluation placement + 2 augmented ones
  (what `--data` of the real folders builds, as the shipped model's replay command
  does), and ``real+tts``, those plus the TTS training clips under the one placement the
  base learnt them from (their augmented placements are not cached: 20 more minutes);
- the k takes are one clip of the new word from each of k training-fold speakers (the
  draw personalize_new_word.py makes); they are checked and embedded as the command does
  (``embed_takes`` with 16 augmented placements and ``keep_spans``, the word network on the
  spans, ``head_codes``: the CLI's ``take_codes``), and the word is added at
  [0, 1, 1, 1, 1] with a default ``PosteriorPersonalizeConfig``.

Scored on the held-out fold with ``trajectory_decision.decide`` (max_distance 0.4,
on_uncertain relax): the new word is right when the decision is that word; a moving
command (zero..four, on) when the decision is that command; a false activation is a
published finger above 0.5 on an unknown word other than the new one (on the real folds
every such word is a Speech Commands word; on ../synth_heldout_words the table uses the
everyday words, round two's bar, and the JSON also has every unknown word). Seconds =
reading, checking and embedding the takes (word network included) + training the row.

    python bench/personalize_posterior.py [--words yes stop] [--folds 0 1 2 3 4] [--ks 10]

writes bench/results/personalize_posterior.json and .md. Embedding maps and word vectors
come from the shared cache (~/.cache/speech-hand/embeddings), filled by `speech-hand
train` with the same recipe.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from machine_info import basic_notes
from traj_cnn.cli.personalize_command import MIN_GOOD_TAKES
from traj_cnn.cli.personalize_posterior import REPLAY_PER_WORD, REPLAY_RELAXED, take_codes
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms
from traj_cnn.datasets.synth import SILENCE_FOLDER, SPEECH_COMMANDS_OTHER_WORDS
from traj_cnn.datasets.word_lists import resembles_command
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import Checkpoint
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.heads import PosteriorHead
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.trajectory_decision import decide
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.runtime.word_gate import WordNetwork
from traj_cnn.training.embedding_training import (
    ClipSet,
    EmbeddingTrainConfig,
    LoadedData,
    build_head,
    default_cache_dir,
    load_data,
    predict_set,
    speaker_folds,
    train_head,
)
from traj_cnn.training.personalization import embed_takes
from traj_cnn.training.posterior_personalization import (
    CodeReplay,
    PosteriorPersonalizeConfig,
    head_codes,
    personalize_posterior,
    select_code_replay,
    trunk_fingerprint,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
REAL_DIRS = [SHARED / n for n in ("speech_commands_real", "speech_commands_more",
                                  "audiomnist_digits", "felixchen_digits")]
SYNTH_DIRS = [ROOT.parent / "synth_commands", ROOT.parent / "synth_broad"]
HELDOUT_DIR = ROOT.parent / "synth_heldout_words"
SINGLE_VOICE_CAP = 8  # round two's --max-clips-per-speaker-word
REAL_VARIANTS = 2  # augmented placements per real clip: the recipe's and the replay's
MOVING = ("zero", "one", "two", "three", "four", "on")
MAX_DISTANCE = 0.4  # the node's decision rule, as round two scores it
ON_UNCERTAIN = "relax"
SEED = 0  # the command's --seed default (the replay's draw, the takes' placements)
RESULTS = ROOT / "bench" / "results"


def recipe(threads: int, epochs: int) -> EmbeddingTrainConfig:
    """Round two's chosen recipe as `speech-hand train` builds it (experiments/round2), so
    the base is the model a user would start from and the caches are the train run's."""
    config = EmbeddingTrainConfig(
        data_dirs=[*REAL_DIRS, *SYNTH_DIRS], out_dir=pathlib.Path("unused"),
        heldout_dirs=[HELDOUT_DIR], head="posterior", word_network=True,
        max_clips_per_speaker_word=SINGLE_VOICE_CAP, real_variants=REAL_VARIANTS,
        epochs=epochs, cache_dir=default_cache_dir(), num_threads=threads, progress=False)
    config.validate()
    return config


def noise_bank(dirs: Sequence[pathlib.Path]) -> list[np.ndarray]:
    """The folders' background noise, the bank `speech-hand train` augments with (the
    cached augmented placements are keyed by it) and the takes are augmented with."""
    return [n for d in dirs for n in SpeechCommandsFolder(d).background_noise()]


def with_word(base: Vocabulary, word: str, trajectory: Sequence[float]) -> Vocabulary:
    """``base`` plus ``word``; TrajCnnError when it is already there (it would not be new)."""
    if word in base:
        raise TrajCnnError(f"{word!r} is already in the vocabulary; give a new word")
    return Vocabulary({**base.to_dict(), word: list(trajectory)})


def load_or_train_base(train: ClipSet, vocabulary: Vocabulary, config: EmbeddingTrainConfig,
                       seed: int, cache: pathlib.Path | None
                       ) -> tuple[PosteriorHead, FeatureNormaliser, float]:
    """A fold's base, its normaliser and the training seconds (0 when read from
    ``cache``, where a trained one is kept so a rerun scores the same bases)."""
    if cache is not None and cache.is_file():
        stored = torch.load(cache, weights_only=True)
        head = build_head(config, len(vocabulary) + 1, vocabulary)
        head.load_state_dict(stored["head"])
        return head.eval(), FeatureNormaliser.from_dict(stored["normaliser"]), 0.0
    started = time.monotonic()
    head, normaliser, _ = train_head(train, vocabulary, config, seed,
                                     lambda m: print(m, file=sys.stderr, flush=True))
    seconds = time.monotonic() - started
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"head": head.state_dict(), "normaliser": normaliser.to_dict()}, cache)
    return head, normaliser, seconds


def code_replay(model: PosteriorHead, normaliser: FeatureNormaliser,
                sets: Sequence[ClipSet], vocabulary: Vocabulary) -> CodeReplay:
    """The replay ``personalize_posterior.code_replay_from`` builds, from clips already
    loaded: every cached placement of each set (variant-major), pooled, then the product's
    seeded draw of ``REPLAY_PER_WORD`` per word and placement and ``REPLAY_RELAXED``."""
    codes, words = [], []
    for clips in sets:
        for v in range(clips.maps.shape[0]):
            codes.append(head_codes(model, normaliser, clips.maps[v],
                                    None if clips.word_vectors is None
                                    else clips.word_vectors[v]))
            words += clips.words
    return select_code_replay(np.concatenate(codes), words, trunk_fingerprint(model),
                              vocabulary, REPLAY_PER_WORD * (REAL_VARIANTS + 1),
                              REPLAY_RELAXED, SEED)


def decisions(outputs: np.ndarray, vocabulary: Vocabulary
              ) -> tuple[list[str | None], np.ndarray]:
    """Per clip: the decided word (None = relaxed) and the published trajectory
    (experiments/round2/levers.py's helper: the node's rule, not a threshold of ours)."""
    words, published = [], []
    for output in outputs:
        d = decide(output, vocabulary, max_distance=MAX_DISTANCE, on_uncertain=ON_UNCERTAIN)
        words.append(d.nearest_word if d.decision == "command" else None)
        published.append(d.published)
    return words, np.stack(published) if published else np.zeros((0, 5), np.float32)


def score(outputs: np.ndarray, truth: Sequence[str], vocabulary: Vocabulary,
          new_word: str) -> dict[str, Any]:
    """Clip counts (so folds pool by clips) of the new word, the moving commands and the
    false activations by kind of unknown word, under ``vocabulary``'s decisions."""
    decided, published = decisions(outputs, vocabulary)
    moves = np.any(published > 0.5, axis=1)
    truth = list(truth)
    new = [i for i, w in enumerate(truth) if w == new_word]
    moving = [i for i, w in enumerate(truth) if w in MOVING]
    unknown = np.array([w not in vocabulary and w != new_word for w in truth], dtype=bool)
    sc = unknown & np.array([w in SPEECH_COMMANDS_OTHER_WORDS for w in truth], dtype=bool)
    silence = np.array([w == SILENCE_FOLDER for w in truth], dtype=bool)
    resembling = np.array([resembles_command(w) for w in truth], dtype=bool)
    everyday = unknown & ~sc & ~silence & ~resembling

    def fired(mask: np.ndarray) -> dict[str, int]:
        return {"clips": int(mask.sum()), "fired": int((moves & mask).sum())}

    return {
        "new_word": {"clips": len(new), "right": sum(decided[i] == new_word for i in new),
                     "fired": int(moves[new].sum()) if new else 0},
        "commands": {"clips": len(moving),
                     "right": sum(decided[i] == truth[i] for i in moving),
                     "taken_by_new_word": sum(decided[i] == new_word for i in moving)},
        "per_command": {w: [sum(truth[i] == w for i in moving),
                            sum(truth[i] == w and decided[i] == w for i in moving)]
                        for w in MOVING},
        "fa_unknown": fired(unknown), "fa_speech_commands": fired(sc),
        "fa_everyday": fired(everyday), "fa_resembling": fired(unknown & resembling),
        "fired_on": sorted({truth[i] for i in np.flatnonzero(moves & unknown)}),
    }


def draw_takes(clips: ClipSet, candidates: np.ndarray, k: int, fold: int) -> list[int] | None:
    """One clip per training-fold speaker of the new word, the speakers in a seeded
    order (personalize_new_word.py's draw 0); None when fewer than ``k`` speakers."""
    rng = np.random.default_rng([fold, 5])
    by_speaker: dict[str, int] = {}
    for i in rng.permutation(candidates):
        by_speaker.setdefault(clips.clips[int(i)].speaker, int(i))
    chosen = list(by_speaker.values())
    return chosen[:k] if len(chosen) >= k else None


def rate(counts: dict[str, int], key: str = "fired") -> float | None:
    """A count's share of its clips; None (JSON null) when there are no clips."""
    return counts[key] / counts["clips"] if counts["clips"] else None


def personalise_fold(data: LoadedData, folds: np.ndarray, fold: int, word: str,
                     vocabulary: Vocabulary, ks: Sequence[int], args: argparse.Namespace,
                     config: EmbeddingTrainConfig, network: WordNetwork,
                     bank: Sequence[np.ndarray]) -> dict[str, Any]:
    """One fold and one new word: the base, its replay, then each k's personalisation,
    every figure before and after (see the module docstring)."""
    base_vocabulary = data.vocabulary
    real_words = np.array(data.real.words)
    train_index = np.flatnonzero((folds != fold) & (real_words != word))
    test = data.real.subset(np.flatnonzero(folds == fold))
    synth = data.synth.subset(np.flatnonzero(np.array(data.synth.words) != word))
    train = ClipSet.join([data.real.subset(train_index), synth])
    cache = (args.base_cache / f"posterior-base-{word}-{fold}-{args.base_epochs}.pt"
             if args.base_cache else None)
    model, normaliser, base_seconds = load_or_train_base(train, base_vocabulary, config,
                                                         fold, cache)
    frames = model.in_shape[1]
    checkpoint = Checkpoint(model, FeatureConfig(name="speech_embedding",
                                                 embedding_frames=frames),
                            normaliser, base_vocabulary, {}, None, data.front_end)
    # "real": what `--data` of the real folders builds; "real+tts": the TTS training
    # clips too, under the one placement the base learnt them from (synth_variants 0)
    sources = {"real": [data.real.subset(train_index)],
               "real+tts": [data.real.subset(train_index), synth]}
    replays, replay_notes = {}, {}
    for name in args.replays:
        started = time.monotonic()
        replays[name] = code_replay(model, normaliser, sources[name], base_vocabulary)
        replay_notes[name] = {
            "codes": len(replays[name].words), "kib": replays[name].size_bytes / 1024,
            "relaxed_codes": sum(w not in base_vocabulary for w in replays[name].words),
            "seconds": time.monotonic() - started}
    before_real = score(predict_set(model, normaliser, test, frames), test.words,
                        base_vocabulary, word)
    before_heldout = score(predict_set(model, normaliser, data.heldout, frames),
                           data.heldout.words, base_vocabulary, word)
    row: dict[str, Any] = {
        "fold": fold, "word": word,
        "test_speakers": len({c.speaker for c in test.clips}),
        "train_real_clips": int(train_index.size), "train_tts_clips": len(synth.clips),
        "base_training_seconds": base_seconds, "base_from_cache": base_seconds == 0.0,
        "replays": replay_notes,
        "before": {"real": before_real, "heldout_tts": before_heldout}, "k": {}}
    candidates = np.flatnonzero((folds != fold) & (real_words == word))
    for k in ks:
        picked = draw_takes(data.real, candidates, k, fold)
        if picked is None:
            print(f"fold {fold}: fewer than {k} speakers of {word!r}; k={k} skipped",
                  file=sys.stderr)
            continue
        chosen = [data.real.clips[i] for i in picked]
        started = time.monotonic()
        waves = load_waveforms(chosen).astype(np.float64)
        takes = embed_takes(data.front_end, {word: list(waves)}, {word: [c.path for c in chosen]},
                            frames, args.variants, normaliser, bank, SEED,
                            keep_spans=True)
        codes = take_codes(checkpoint, takes, network)
        embed_seconds = time.monotonic() - started
        used = takes.maps[word].shape[1]
        entry: dict[str, Any] = {
            "takes_used": used, "take_speakers": [c.speaker for c in chosen],
            "takes_refused": [[p.path.name, p.reason] for p in takes.problems],
            "seconds_embedding_takes": embed_seconds, "replays": {}}
        row["k"][str(k)] = entry
        if used < MIN_GOOD_TAKES:  # the command refuses the run; so does the bench
            entry["refused"] = f"fewer than {MIN_GOOD_TAKES} good takes"
            continue
        for name, replay in replays.items():
            trained = time.monotonic()
            new_model, summary = personalize_posterior(model, base_vocabulary, vocabulary,
                                                       codes, replay,
                                                       personalize_config(args))
            training_seconds = time.monotonic() - trained
            after = {"real": score(predict_set(new_model, normaliser, test, frames),
                                   test.words, vocabulary, word),
                     "heldout_tts": score(predict_set(new_model, normaliser, data.heldout,
                                                      frames),
                                          data.heldout.words, vocabulary, word)}
            entry["replays"][name] = {
                "seconds": embed_seconds + training_seconds,
                "seconds_training": training_seconds,
                "final_train_rmse": summary["final_train_rmse"], "after": after}
            print(f"{word} fold {fold} k={k} replay {name}: new word "
                  f"{after['real']['new_word']['right']}/{after['real']['new_word']['clips']}"
                  f", commands {before_real['commands']['right']} -> "
                  f"{after['real']['commands']['right']}/{after['real']['commands']['clips']}"
                  f", FA real {before_real['fa_unknown']['fired']} -> "
                  f"{after['real']['fa_unknown']['fired']}/{after['real']['fa_unknown']['clips']}"
                  f", FA held-out everyday {before_heldout['fa_everyday']['fired']} -> "
                  f"{after['heldout_tts']['fa_everyday']['fired']}, "
                  f"{entry['replays'][name]['seconds']:.1f} s", file=sys.stderr, flush=True)
    return row


def mean_std(values: Sequence[float | None]) -> dict[str, float | None]:
    """Fold mean and (population) std of the values that exist, as round two's table."""
    known = [v for v in values if v is not None]
    if not known:
        return {"mean": None, "std": None}
    return {"mean": float(np.mean(known)), "std": float(np.std(known))}


def summarise(rows: Sequence[dict[str, Any]], word: str, k: int, replay: str
              ) -> dict[str, Any] | None:
    """Fold means (± std) and pooled clip counts of one word at one k with one replay."""
    pairs = [(r, r["k"][str(k)]["replays"][replay]) for r in rows
             if r["word"] == word and replay in r["k"].get(str(k), {}).get("replays", {})]
    if not pairs:
        return None

    def per_fold(part: str, key: str, sub: str, when: str) -> list[float | None]:
        return [rate((r["before"] if when == "before" else e["after"])[part][key], sub)
                for r, e in pairs]

    def pooled(part: str, key: str, sub: str, when: str) -> float | None:
        counts = [(r["before"] if when == "before" else e["after"])[part][key]
                  for r, e in pairs]
        clips = sum(c["clips"] for c in counts)
        return sum(c[sub] for c in counts) / clips if clips else None

    out: dict[str, Any] = {"word": word, "k": k, "replay": replay,
                           "folds": [r["fold"] for r, _ in pairs]}
    for name, part, key, sub in (
            ("new_word_accuracy", "real", "new_word", "right"),
            ("commands", "real", "commands", "right"),
            ("fa_real", "real", "fa_unknown", "fired"),
            ("fa_heldout_everyday", "heldout_tts", "fa_everyday", "fired"),
            ("fa_heldout_all_unknown", "heldout_tts", "fa_unknown", "fired"),
            ("heldout_commands", "heldout_tts", "commands", "right")):
        whens = ("after",) if name == "new_word_accuracy" else ("before", "after")
        out[name] = {when: {**mean_std(per_fold(part, key, sub, when)),
                            "per_fold": per_fold(part, key, sub, when),
                            "pooled": pooled(part, key, sub, when)} for when in whens}
    out["new_word_fired_before"] = pooled("real", "new_word", "fired", "before")
    out["commands_taken_by_new_word"] = sum(e["after"]["real"]["commands"]
                                            ["taken_by_new_word"] for _, e in pairs)
    seconds = [e["seconds"] for _, e in pairs]
    out["seconds"] = {"mean": float(np.mean(seconds)), "max": float(np.max(seconds)),
                      "embedding_takes_mean": float(np.mean(
                          [r["k"][str(k)]["seconds_embedding_takes"] for r, _ in pairs])),
                      "training_mean": float(np.mean([e["seconds_training"]
                                                      for _, e in pairs]))}
    out["new_false_activations_real"] = sorted({w for _, e in pairs
                                                for w in e["after"]["real"]["fired_on"]})
    return out


def pct(entry: dict[str, Any]) -> str:
    """A fold mean ± std in per cent."""
    if entry["mean"] is None:
        return "-"
    return f"{100 * entry['mean']:.1f} ± {100 * entry['std']:.1f}"


def write_markdown(path: pathlib.Path, record: dict[str, Any]) -> None:
    """The table the model card cites: one row per word and k, then one per fold."""
    machine = record["machine"]
    lines = [
        "# Personalising a posterior-head model: a new word as a new class",
        "",
        f"Made by `{record['command']}` on {machine['cpu']}, {machine['logical_cores']} "
        f"logical cores, {record['threads']} torch thread(s) (1-minute load average "
        f"{record['load_at_start']:.1f} at the start, "
        f"{machine['load_average_1_5_15'][0]:.1f} at the end), commit "
        f"{record['git_commit_at_start']}, in {record['seconds'] / 60:.0f} min. Protocol: the "
        "bench's docstring. Per fold: a round-two base (`--head posterior --word-network`) "
        "that never heard the word, its code replay (`real`: the real training clips under 3 "
        "placements; `real+tts`: and the TTS training clips under 1), k takes of k "
        "training-fold speakers, the word added at [0, 1, 1, 1, 1] with "
        f"{changed_settings(record['personalize'])}; scored on the held-out fold's speakers "
        "with the node's "
        "decision (max_distance 0.4, on_uncertain relax). Fold mean ± std (population) over "
        "folds; "
        f"folds run: {', '.join(str(f) for f in record['folds_run'])}.",
        "",
        "| word | k | replay | folds | new word right % | old moving commands % before -> "
        "after | FA real unknown words % before -> after | FA held-out TTS everyday % before "
        "-> after | held-out TTS moving commands % before -> after | s per personalisation "
        "(mean, max) |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for s in record["summary"]:
        lines.append(
            f"| {s['word']} | {s['k']} | {s['replay']} | {len(s['folds'])} | "
            f"{pct(s['new_word_accuracy']['after'])} | {pct(s['commands']['before'])} -> "
            f"{pct(s['commands']['after'])} | {pct(s['fa_real']['before'])} -> "
            f"{pct(s['fa_real']['after'])} | {pct(s['fa_heldout_everyday']['before'])} -> "
            f"{pct(s['fa_heldout_everyday']['after'])} | "
            f"{pct(s['heldout_commands']['before'])} -> {pct(s['heldout_commands']['after'])} | "
            f"{s['seconds']['mean']:.1f} "
            f"({s['seconds']['max']:.1f}) |")
    lines += ["", "Per fold (clips right or fired / clips):", "",
              "| word | k | replay | fold | new word | commands before -> after | FA real "
              "before -> after | FA held-out everyday before -> after | FA held-out, every "
              "unknown word, before -> after | s |",
              "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in record["folds"]:
        for k, taken in r["k"].items():
            if "refused" in taken:
                lines.append(f"| {r['word']} | {k} | | {r['fold']} | {taken['refused']} "
                             "| | | | | |")
            for name, e in taken["replays"].items():
                b, a = r["before"], e["after"]
                lines.append(
                    f"| {r['word']} | {k} | {name} | {r['fold']} | "
                    f"{a['real']['new_word']['right']}/"
                    f"{a['real']['new_word']['clips']} | {b['real']['commands']['right']} -> "
                    f"{a['real']['commands']['right']}/{a['real']['commands']['clips']} | "
                    f"{b['real']['fa_unknown']['fired']} -> {a['real']['fa_unknown']['fired']}/"
                    f"{a['real']['fa_unknown']['clips']} | "
                    f"{b['heldout_tts']['fa_everyday']['fired']} -> "
                    f"{a['heldout_tts']['fa_everyday']['fired']}/"
                    f"{a['heldout_tts']['fa_everyday']['clips']} | "
                    f"{b['heldout_tts']['fa_unknown']['fired']} -> "
                    f"{a['heldout_tts']['fa_unknown']['fired']}/"
                    f"{a['heldout_tts']['fa_unknown']['clips']} | {e['seconds']:.1f} |")
    path.write_text("\n".join(lines).rstrip() + "\n")


def changed_settings(config: dict) -> str:
    """"the default `PosteriorPersonalizeConfig`", or the fields a run changed."""
    default = dataclasses.asdict(PosteriorPersonalizeConfig())
    changed = [f"{k}={v}" for k, v in config.items() if default.get(k) != v]
    if not changed:
        return "the default `PosteriorPersonalizeConfig`"
    return f"`PosteriorPersonalizeConfig` changed by {', '.join(changed)}"


def personalize_config(args: argparse.Namespace) -> PosteriorPersonalizeConfig:
    """The default config with ``--set FIELD=VALUE`` applied (floats), validated."""
    fields = {f.name for f in dataclasses.fields(PosteriorPersonalizeConfig)}
    changes = {}
    for item in args.set or []:
        name, _, value = item.partition("=")
        if name not in fields or not value:
            raise TrajCnnError(f"--set {item}: give FIELD=VALUE, FIELD one of "
                               f"{', '.join(sorted(fields))}")
        changes[name] = int(value) if name in ("steps", "batch_size", "seed") else float(value)
    config = dataclasses.replace(PosteriorPersonalizeConfig(), **changes)
    config.validate()
    return config


def main() -> int:
    """Run the measurement; 0 on success, 2 for a bad argument or missing data."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--words", nargs="+", default=["yes", "stop"])
    parser.add_argument("--trajectory", type=float, nargs=5, default=[0, 1, 1, 1, 1],
                        metavar="POS", help="the new words' five positions")
    parser.add_argument("--folds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--cv-folds", type=int, default=5)
    parser.add_argument("--ks", type=int, nargs="+", default=[10])
    parser.add_argument("--variants", type=int, default=16,
                        help="augmented placements per take (the command's default)")
    parser.add_argument("--base-epochs", type=int, default=20)
    parser.add_argument("--base-cache", type=pathlib.Path,
                        help="keep the bases here and reuse them on the next run")
    parser.add_argument("--replays", nargs="+", choices=("real", "real+tts"),
                        default=["real", "real+tts"],
                        help="what the code replay is drawn from: the real training clips "
                             "(3 placements), and also the TTS training clips (1 placement)")
    parser.add_argument("--set", action="append", metavar="FIELD=VALUE",
                        help="a PosteriorPersonalizeConfig field for every personalisation "
                             "(e.g. take_shift=1.0); repeatable")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=pathlib.Path,
                        default=RESULTS / "personalize_posterior.json")
    args = parser.parse_args()
    if any(not 0 <= f < args.cv_folds for f in args.folds) or min(args.ks) < MIN_GOOD_TAKES:
        print(f"--folds must lie in 0..{args.cv_folds - 1} and --ks be >= {MIN_GOOD_TAKES}",
              file=sys.stderr)
        return 2
    missing = [d for d in (*REAL_DIRS, *SYNTH_DIRS, HELDOUT_DIR) if not d.is_dir()]
    if missing:
        print(f"missing data: {', '.join(map(str, missing))} (scripts/"
              "make_training_corpora.sh writes the TTS corpora)", file=sys.stderr)
        return 2
    try:
        personalize_config(args)
    except TrajCnnError as error:
        print(error, file=sys.stderr)
        return 2
    started = time.monotonic()
    at_start = basic_notes()  # the commit whose product code the run imports
    torch.set_num_threads(args.threads)
    config = recipe(args.threads, args.base_epochs)
    data = load_data(config, lambda m: print(m, file=sys.stderr, flush=True))
    try:
        vocabularies = {w: with_word(data.vocabulary, w, args.trajectory) for w in args.words}
    except TrajCnnError as error:
        print(error, file=sys.stderr)
        return 2
    network = WordNetwork(threads=args.threads)
    bank = noise_bank(config.data_dirs)
    folds = speaker_folds(data.real.clips, args.cv_folds, 0)
    print(f"loaded in {time.monotonic() - started:.0f} s: {len(data.real.clips)} real clips, "
          f"{len(data.synth.clips)} TTS, {len(data.heldout.clips)} held-out TTS",
          file=sys.stderr, flush=True)
    rows = []
    for word in args.words:
        for fold in args.folds:
            rows.append(personalise_fold(data, folds, fold, word, vocabularies[word], args.ks,
                                         args, config, network, bank))
    summary = [s for w in args.words for k in args.ks for r in args.replays
               if (s := summarise(rows, w, k, r))]
    record = {
        "command": " ".join(["python", "bench/personalize_posterior.py", *sys.argv[1:]]),
        "machine": basic_notes(), "load_at_start": at_start["load_average_1_5_15"][0],
        "git_commit_at_start": at_start["git_commit"], "threads": args.threads,
        "seconds": time.monotonic() - started,
        "words": args.words, "trajectory": args.trajectory, "ks": args.ks,
        "folds_run": args.folds, "cv_folds": args.cv_folds, "variants": args.variants,
        "base": {k: (str(v) if isinstance(v, pathlib.Path) else v)
                 for k, v in dataclasses.asdict(config).items()
                 if k not in ("data_dirs", "heldout_dirs", "out_dir", "cache_dir", "augment")},
        "data": {"real": [str(d) for d in REAL_DIRS], "tts": [str(d) for d in SYNTH_DIRS],
                 "heldout_tts": str(HELDOUT_DIR), "real_clips": len(data.real.clips),
                 "tts_clips": len(data.synth.clips), "heldout_clips": len(data.heldout.clips)},
        "replay": {"per_word_and_placement": REPLAY_PER_WORD, "relaxed": REPLAY_RELAXED,
                   "placements": {"real": REAL_VARIANTS + 1, "tts": 1},
                   "variants": args.replays},
        "personalize": dataclasses.asdict(personalize_config(args)),
        "decision": {"max_distance": MAX_DISTANCE, "on_uncertain": ON_UNCERTAIN},
        "summary": summary, "folds": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2, allow_nan=False) + "\n")
    write_markdown(args.out.with_suffix(".md"), record)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
