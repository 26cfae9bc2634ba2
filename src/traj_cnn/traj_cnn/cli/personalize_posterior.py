"""`speech-hand personalize` for a model with the posterior head (the default since round two).

Its head scores the vocabulary's words as classes and mixes their trajectories, so a new
trajectory is a table edit, a removed word keeps its class as a relaxed alias, and a new
word is a new class learnt from the takes' codes against a replay of stored codes
(:mod:`traj_cnn.training.posterior_personalization`). The widening settings of the
temporal_conv head (``--train``, ``--expand-channels``, ``--distill``, ``--negatives``,
the take-row transforms, the word gate) do not apply and are refused, not ignored.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

REPLAY_PER_WORD = 384  # codes per vocabulary word kept in a replay built from --data
REPLAY_RELAXED = 3000  # relaxed codes (unknown words, silence) kept, a seeded draw
DEFAULT_LEARNING_RATE = 1e-2
DEFAULT_TAKE_SHARE = 0.2
DEFAULT_EXPAND_CHANNELS = 32  # personalize_command's default, to tell it was given


def refused_flags(args: argparse.Namespace) -> list[str]:
    """The temporal_conv-only settings this run was given."""
    given = (("--train", args.train != "auto"),
             ("--expand-channels", args.expand_channels != DEFAULT_EXPAND_CHANNELS),
             ("--distill", args.distill is not None), ("--negatives", bool(args.negatives)),
             ("--relaxed-weight", args.relaxed_weight is not None),
             ("--hard-negatives", args.hard_negatives is not None),
             ("--take-masking", args.take_masking is not None),
             ("--take-shift", args.take_shift is not None),
             ("--take-shift-scale", args.take_shift_scale is not None),
             ("--word-gate off", args.word_gate == "off"),
             ("--gate-negatives", args.gate_negatives is not None),
             ("--write-gate-negatives", args.write_gate_negatives is not None))
    return [flag for flag, was_given in given if was_given]


def code_replay_from(checkpoint: Any, args: argparse.Namespace, network: Any) -> Any:
    """A code replay of the model's words from the --data folders' --data-splits, each
    clip under --replay-placements placements (maps and word vectors from the cache)."""
    import numpy as np

    from traj_cnn.cli.personalize_command import load_replay_clips
    from traj_cnn.training.posterior_personalization import (
        head_codes,
        select_code_replay,
        trunk_fingerprint,
    )

    loaded = load_replay_clips(checkpoint, args, network)
    model = checkpoint.model
    codes = np.concatenate([head_codes(model, checkpoint.normaliser, loaded.maps[v],
                                       None if loaded.word_vectors is None
                                       else loaded.word_vectors[v])
                            for v in range(loaded.maps.shape[0])])
    words = loaded.words * loaded.maps.shape[0]
    relaxed = REPLAY_RELAXED if args.replay_relaxed is None else args.replay_relaxed
    return select_code_replay(codes, words, trunk_fingerprint(model), checkpoint.vocabulary,
                              REPLAY_PER_WORD * args.replay_placements, relaxed, args.seed)


def take_codes(checkpoint: Any, takes: Any, network: Any) -> dict:
    """word -> codes (rows, width) of every placement of its accepted takes."""
    from traj_cnn.training.posterior_personalization import head_codes

    out = {}
    for word, maps in takes.maps.items():
        if not maps.shape[1]:
            continue
        flat = maps.reshape(-1, *maps.shape[2:])  # variant-major, the spans' order
        vectors = (None if network is None
                   else network.embed(takes.spans[word], checkpoint.model.word_crop))
        out[word] = head_codes(checkpoint.model, checkpoint.normaliser, flat, vectors)
    return out


def share_right(head: Any, rows: Any, words: list, vocabulary: Any) -> float:
    """Share of code rows whose trajectory is within 0.25 of their word's on every finger
    (a word outside ``vocabulary`` is right when relaxed)."""
    import numpy as np
    import torch

    if not words:
        return float("nan")
    with torch.inference_mode():
        logits = head.logits_layer(torch.from_numpy(np.asarray(rows, np.float32)))
        out = head.trajectory_from_logits(logits).numpy()  # as the node decides
    target = np.stack([vocabulary.trajectory(w) if w in vocabulary else np.zeros(5)
                       for w in words])
    return float(np.mean(np.all(np.abs(out - target) <= 0.25, axis=1)))


def matching_word_network(checkpoint: Any, model_path: Any) -> Any:
    """The installed word network when the model reads one (None otherwise); refused
    when it is not the file the model was trained on."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.word_gate import WordNetwork

    if not checkpoint.model.uses_word_network:
        return None
    network = WordNetwork()
    if network.sha256 != checkpoint.word_network_sha256:
        raise TrajCnnError(f"the installed word network ({network.path}) is not the file "
                           f"{model_path} was trained on (SHA-256 differs); reinstall it "
                           "with `make setup`")
    return network


def before_after(old: Any, new: Any, codes: dict, variants: int, vocabulary: Any,
                 what: str = "takes of", judged: str = " used, right") -> list[str]:
    """One line per word: how many of its takes each head gets right (or relaxed)."""
    lines = []
    for word, rows in codes.items():
        clean = rows[:len(rows) // (variants + 1)]  # the evaluation placements come first
        said = [word] * len(clean)
        lines.append(f"  {what} {word!r}: {len(clean)}{judged} "
                     f"{share_right(old, clean, said, vocabulary):.0%} before, "
                     f"{share_right(new, clean, said, vocabulary):.0%} after")
    return lines


def save_with_replay(out: Any, new_model: Any, checkpoint: Any, vocabulary: Any,
                     metrics: dict, replay: Any, codes: dict, gates: Any = None) -> tuple:
    """Write the new checkpoint and, beside it, the replay grown by this run's codes;
    (checkpoint path, replay path)."""
    import numpy as np

    from traj_cnn.runtime.checkpoint import save_checkpoint
    from traj_cnn.training.personalization import replay_path_for
    from traj_cnn.training.posterior_personalization import CodeReplay, trunk_fingerprint

    path = save_checkpoint(out, new_model, checkpoint.feature_config,
                           checkpoint.normaliser, vocabulary, metrics,
                           front_end=checkpoint.front_end,
                           word_gates=checkpoint.word_gates if gates is None else gates,
                           word_network_sha256=checkpoint.word_network_sha256)
    trunk = trunk_fingerprint(checkpoint.model)
    extra = [CodeReplay(rows.astype(np.float16), [w] * len(rows), trunk)
             for w, rows in codes.items() if len(rows)]
    return path, CodeReplay.join([replay, *extra]).save(replay_path_for(path))


def _posterior_config(args: argparse.Namespace, model_path: pathlib.Path):
    """The run's PosteriorPersonalizeConfig; the temporal_conv-only flags are refused."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.posterior_personalization import PosteriorPersonalizeConfig

    refused = refused_flags(args)
    if refused:
        raise TrajCnnError(
            f"{', '.join(refused)} tune(s) the temporal_conv head's widening; {model_path} has "
            "a posterior head, which learns a new word as a new class (leave them out, or "
            "give --model a temporal_conv model)")
    config = PosteriorPersonalizeConfig(
        steps=args.steps, learning_rate=args.learning_rate or DEFAULT_LEARNING_RATE,
        take_share=DEFAULT_TAKE_SHARE if args.take_share is None else args.take_share,
        seed=args.seed)
    config.validate()
    return config


def _takes_as_codes(args: argparse.Namespace, checkpoint: Any, vocabulary, variants: int,
                    network) -> tuple[dict, list]:
    """The takes' head inputs per word, and the takes refused with their reasons."""
    from traj_cnn.cli.personalize_command import embed_user_takes

    takes, problems = embed_user_takes(args, checkpoint, vocabulary, checkpoint.model.in_shape[1],
                                       variants, keep_spans=network is not None)
    return ({} if takes is None else take_codes(checkpoint, takes, network)), problems


def _words_short_of_takes(args: argparse.Namespace, model: Any, change, codes: dict,
                          variants: int) -> bool:
    """Say so and return True when a new word has too few good takes."""
    from traj_cnn.cli.personalize_command import MIN_GOOD_TAKES
    from traj_cnn.training.posterior_personalization import alias_word

    # a word an earlier run removed comes back from its alias's row, without takes
    restorable = {alias_word(c) for c in model.classes}
    counts = {w: len(codes[w]) // (variants + 1) if w in codes else 0 for w in change.added
              if w not in restorable}
    short = [w for w, n in counts.items() if n < MIN_GOOD_TAKES]
    if short:
        print(f"speech-hand personalize: new word(s) need at least {MIN_GOOD_TAKES} good takes "
              f"each, have {({w: counts[w] for w in short})}; record more with `speech-hand "
              f"record --words {','.join(short)} --takes 10 --out {args.takes or 'DIR'}` and "
              "run again", file=sys.stderr)
    return bool(short)


def _replay_accuracy_line(model: Any, new_model: Any, replay, change, vocabulary) -> str:
    """How often the unchanged words' replay is right before and after."""
    import numpy as np

    kept = [i for i, w in enumerate(replay.words) if w not in change.changed + change.added]
    kept_words = [replay.words[i] for i in kept]
    kept_codes = np.asarray(replay.codes[kept], np.float32)
    return (f"  replay of unchanged words: right "
            f"{share_right(model, kept_codes, kept_words, vocabulary):.0%} before, "
            f"{share_right(new_model, kept_codes, kept_words, vocabulary):.0%} after")


def run_posterior(args: argparse.Namespace, checkpoint: Any, model_path: pathlib.Path,
                  variants: int, started: float) -> int:
    """The posterior branch of ``personalize_command._run`` (same exit codes)."""
    import numpy as np
    import torch
    from tqdm import tqdm

    from traj_cnn.cli.personalize_command import new_vocabulary
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.personalization import replay_path_for
    from traj_cnn.training.posterior_personalization import CodeReplay, personalize_posterior

    config = _posterior_config(args, model_path)
    model = checkpoint.model
    network = matching_word_network(checkpoint, model_path)
    if args.write_replay is not None:
        if not args.data:
            raise TrajCnnError("--write-replay builds from --data DIR; give it")
        replay = code_replay_from(checkpoint, args, network)
        replay.save(args.write_replay)
        print(f"wrote {args.write_replay}: {len(replay.words)} codes "
              f"({args.write_replay.stat().st_size / 1024:.0f} KiB on disk)")
        return 0
    vocabulary, change = new_vocabulary(args, checkpoint, model_path)
    replay = (code_replay_from(checkpoint, args, network) if args.data
              else CodeReplay.load(args.replay or replay_path_for(model_path)))
    replay.check(model)
    print(f"replay: {len(replay.words)} codes of the old words "
          f"({replay.size_bytes / 1024:.0f} KiB)")
    codes, problems = _takes_as_codes(args, checkpoint, vocabulary, variants, network)
    for problem in problems:
        print(f"refused take {problem.path}: {problem.reason}", file=sys.stderr)
    if _words_short_of_takes(args, model, change, codes, variants):
        return 1
    torch.set_num_threads(args.threads)
    bar = tqdm(total=config.steps, desc="training classes", unit="step",
               disable=args.no_progress, file=sys.stderr, leave=False)
    # takes of words outside the vocabulary are relaxed rows of this run's replay
    unknown = [CodeReplay(rows.astype(np.float16), [w] * len(rows), replay.trunk)
               for w, rows in codes.items() if w not in vocabulary]
    new_model, summary = personalize_posterior(model, checkpoint.vocabulary, vocabulary,
                                               codes, CodeReplay.join([replay, *unknown]),
                                               config, bar.update)
    bar.close()

    lines = before_after(model, new_model, codes, variants, vocabulary)
    lines.append(_replay_accuracy_line(model, new_model, replay, change, vocabulary))
    print("\n".join(lines))
    metrics = dict(checkpoint.metrics)
    metrics["personalization"] = {**summary, "from_model": str(model_path),
                                  "refused_takes": [[str(p.path), p.reason] for p in problems],
                                  "seconds": time.monotonic() - started}
    gates = [g for g in checkpoint.word_gates if g.word in vocabulary]
    path, replay_out = save_with_replay(args.out, new_model, checkpoint, vocabulary, metrics,
                                        replay, codes, gates)
    print(f"{summary['trained']}: {summary['steps']} steps in "
          f"{time.monotonic() - started:.0f} s; wrote {path} and {replay_out}")
    print(json.dumps({"added": change.added, "changed": change.changed,
                      "removed": change.removed, "refused_takes": len(problems)}))
    return 0
