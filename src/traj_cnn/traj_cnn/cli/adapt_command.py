"""`speech-hand adapt`: fit the model's own words to one user's voice from a few takes.

``--takes DIR`` holds the user's takes in the Speech Commands layout (``<word>/*.wav``,
what ``speech-hand record --words all`` writes) of any of the model's vocabulary words,
two or more per word given. Each word given gets its class row retrained on the takes'
codes, anchored to its old row, against the model's code replay; the rows of the words
not given stay exactly as they were. The user's takes of other words (``--others DIR``,
same layout) join the replay as relaxed rows, so the adapted rows do not fire on them.

Every take is checked as ``personalize`` checks it and a refused one is named with its
reason. Needs a posterior-head model (the default).

Exit status: 0 written, 1 when a word has too few good takes after the checks, 2 for a
bad folder, model or setting (one line, nothing written). See docs/personalise.md.
"""

from __future__ import annotations

import argparse
import datetime
import getpass
import json
import pathlib
import sys
import time
from typing import Any

MIN_TAKES_PER_WORD = 2
DEFAULT_VARIANTS = 16  # augmented placements per take, as personalize embeds a new word's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command's options."""
    parser.add_argument("--takes", type=pathlib.Path, required=True, metavar="DIR",
                        help="the user's takes of vocabulary words: DIR/<word>/*.wav")
    parser.add_argument("--others", type=pathlib.Path, metavar="DIR",
                        help="the user's takes of other (everyday) words, the negatives: "
                             "DIR/<word>/*.wav")
    parser.add_argument("--out", type=pathlib.Path, required=True, metavar="CKPT",
                        help="the adapted checkpoint to write (its replay beside it)")
    parser.add_argument("--model", type=pathlib.Path, metavar="CKPT",
                        help="the model to adapt (default: the shipped model)")
    parser.add_argument("--user", default=None,
                        help="who the takes are from, recorded in the checkpoint (default: "
                             "this login's name)")
    parser.add_argument("--steps", type=int, default=300, help="training steps (default 300)")
    parser.add_argument("--variants", type=int, default=DEFAULT_VARIANTS,
                        help=f"augmented placements per take (default {DEFAULT_VARIANTS})")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def word_folders(root: pathlib.Path, flag: str) -> dict[str, list[pathlib.Path]]:
    """word -> its WAV files under ``root/<word>/``; TrajCnnError for a folder that holds
    none (or files not in that layout)."""
    from traj_cnn.errors import TrajCnnError

    if not root.is_dir():
        raise TrajCnnError(f"{flag} folder {root} does not exist; record takes with "
                           f"`speech-hand record --words all --takes 3 --out {root}`")
    found = {p.name: sorted(p.glob("*.wav")) for p in sorted(root.iterdir())
             if p.is_dir() and not p.name.startswith((".", "_"))}
    found = {w: files for w, files in found.items() if files}
    if not found:
        loose = sorted(root.glob("*.wav"))
        raise TrajCnnError(
            f"{flag} {root} holds no takes" + (f" in word folders ({len(loose)} WAV files at "
                                                "its top)" if loose else "")
            + f": the layout is {root}/<word>/*.wav")
    return found


def read_folder(files: dict[str, list[pathlib.Path]]) -> tuple[dict, dict, list]:
    """(word -> waves, word -> paths, unreadable takes as TakeProblems)."""
    from traj_cnn.datasets.speech_commands import load_clip
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.training.personalization import TakeProblem

    waves: dict[str, list] = {}
    paths: dict[str, list] = {}
    problems = []
    for word, word_files in files.items():
        for path in word_files:
            try:
                wave = load_clip(path)
            except TrajCnnError as error:
                problems.append(TakeProblem(path, word, f"unreadable: {error}"))
                continue
            waves.setdefault(word, []).append(wave)
            paths.setdefault(word, []).append(path)
    return waves, paths, problems


def check_folders(takes: dict[str, list[pathlib.Path]],
                  others: dict[str, list[pathlib.Path]], vocabulary: Any,
                  takes_dir: pathlib.Path) -> None:
    """TrajCnnError for a takes folder of a word outside the vocabulary, a word with too
    few takes, or an others folder of a vocabulary word."""
    from traj_cnn.errors import TrajCnnError

    words = ", ".join(vocabulary.words)
    unknown = [w for w in takes if w not in vocabulary]
    if unknown:
        raise TrajCnnError(
            f"{takes_dir}/{unknown[0]}: {unknown[0]!r} is not a word of the model "
            f"({words}); takes of other words are negatives: put them under --others DIR")
    few = {w: len(f) for w, f in takes.items() if len(f) < MIN_TAKES_PER_WORD}
    if few:
        word, count = next(iter(few.items()))
        raise TrajCnnError(f"{word!r} has {count} take in {takes_dir}/{word}; adapt needs "
                           f"{MIN_TAKES_PER_WORD} or more of each word given")
    known = [w for w in others if w in vocabulary]
    if known:
        raise TrajCnnError(f"--others holds {known[0]!r}, a word of the model; its takes "
                           "belong under --takes")


def embed_folder(checkpoint: Any, waves: dict, paths: dict, variants: int, network: Any,
                 seed: int, progress: bool, what: str) -> tuple[dict, list]:
    """(word -> head codes of every placement, refused takes) of one folder's takes."""
    from tqdm import tqdm

    from traj_cnn.cli.personalize_command import _noise_bank
    from traj_cnn.cli.personalize_posterior import take_codes
    from traj_cnn.training.personalization import embed_takes

    total = sum(len(w) for w in waves.values()) * (variants + 1)
    bar = tqdm(total=total, desc=f"embedding {what}", unit="map", disable=not progress,
               file=sys.stderr, leave=False)
    takes = embed_takes(checkpoint.front_end, waves, paths, checkpoint.model.in_shape[1],
                        variants, checkpoint.normaliser, _noise_bank(None), seed, bar.update,
                        keep_spans=network is not None)
    bar.close()
    return take_codes(checkpoint, takes, network), takes.problems


def adaptation_record(user: str, takes: dict[str, int], others: int, refused: int,
                      model_path: pathlib.Path, seconds: float) -> dict[str, Any]:
    """What the checkpoint keeps of one adaptation (the node logs it at start)."""
    return {"user": user, "when": datetime.datetime.now(datetime.UTC)
            .isoformat(timespec="seconds"), "takes": takes, "others": others,
            "refused_takes": refused, "from_model": str(model_path),
            "seconds": round(seconds, 1)}


def run(args: argparse.Namespace) -> int:
    """Adapt and write the checkpoint; 0 written, 1 too few good takes, 2 user error."""
    from traj_cnn.errors import TrajCnnError

    try:
        return _run(args)
    except TrajCnnError as error:
        print(f"speech-hand adapt: {error}", file=sys.stderr)
        return 2


def _checked_model_path(args: argparse.Namespace) -> pathlib.Path:
    """The model to adapt, once the options make sense (TrajCnnError otherwise)."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.checkpoint import default_model_path

    if args.steps < 1 or args.variants < 0 or args.threads < 1:
        raise TrajCnnError("--steps and --threads must be >= 1, --variants >= 0")
    if not args.out.parent.is_dir():
        raise TrajCnnError(f"--out: folder {args.out.parent} does not exist")
    model_path = pathlib.Path(args.model or default_model_path())
    if args.out.resolve() == model_path.resolve():
        raise TrajCnnError("--out is the model being adapted; write a new file")
    return model_path


def _posterior_checkpoint(model_path: pathlib.Path) -> Any:
    """The checkpoint, refused unless its head is the posterior head adapt fits."""
    from traj_cnn.errors import TrajCnnError
    from traj_cnn.runtime.checkpoint import load_checkpoint
    from traj_cnn.runtime.heads import PosteriorHead

    checkpoint = load_checkpoint(model_path)
    if not isinstance(checkpoint.model, PosteriorHead):
        raise TrajCnnError(f"{model_path} has a {type(checkpoint.model).__name__}; adapt fits "
                           "the posterior head's class rows (the default model's); "
                           "personalize it with `speech-hand personalize` instead")
    return checkpoint


def _run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from traj_cnn.cli.personalize_posterior import (
        before_after,
        matching_word_network,
        save_with_replay,
    )
    from traj_cnn.runtime.checkpoint import (
        describe_adaptations,
    )
    from traj_cnn.training.personalization import replay_path_for
    from traj_cnn.training.posterior_personalization import (
        CodeReplay,
        PosteriorPersonalizeConfig,
        personalize_posterior,
    )

    started = time.monotonic()
    model_path = _checked_model_path(args)
    take_files = word_folders(args.takes, "--takes")
    other_files = word_folders(args.others, "--others") if args.others else {}
    checkpoint = _posterior_checkpoint(model_path)
    model = checkpoint.model
    vocabulary = checkpoint.vocabulary
    check_folders(take_files, other_files, vocabulary, args.takes)
    config = PosteriorPersonalizeConfig(steps=args.steps, seed=args.seed)
    config.validate()
    network = matching_word_network(checkpoint, model_path)
    replay = CodeReplay.load(replay_path_for(model_path))
    replay.check(model)
    torch.set_num_threads(args.threads)

    waves, paths, problems = read_folder(take_files)
    codes, refused = embed_folder(checkpoint, waves, paths, args.variants, network,
                                  args.seed, not args.no_progress, "takes")
    problems += refused
    negatives: dict = {}
    if other_files:
        o_waves, o_paths, o_problems = read_folder(other_files)
        negatives, o_refused = embed_folder(checkpoint, o_waves, o_paths, args.variants,
                                            network, args.seed, not args.no_progress,
                                            "other words")
        problems += o_problems + o_refused
    for problem in problems:
        print(f"refused take {problem.path}: {problem.reason}", file=sys.stderr)
    good = {w: len(codes.get(w, ())) // (args.variants + 1) for w in take_files}
    short = {w: n for w, n in good.items() if n < MIN_TAKES_PER_WORD}
    if short:
        print(f"speech-hand adapt: each word needs {MIN_TAKES_PER_WORD} good takes, have "
              f"{short}; record more with `speech-hand record --words {','.join(short)} "
              f"--takes 3 --out {args.takes}` and run again", file=sys.stderr)
        return 1

    others = [CodeReplay(rows.astype(np.float16), [w] * len(rows), replay.trunk)
              for w, rows in negatives.items() if len(rows)]
    new_model, summary = personalize_posterior(model, vocabulary, vocabulary, codes,
                                               CodeReplay.join([replay, *others]), config)
    print("\n".join(
        before_after(model, new_model, codes, args.variants, vocabulary)
        + before_after(model, new_model, negatives, args.variants, vocabulary,
                       "takes of other word", ", left relaxed")))
    seconds = time.monotonic() - started
    user = args.user or getpass.getuser()
    metrics = dict(checkpoint.metrics)
    record = adaptation_record(user, good, sum(len(r) // (args.variants + 1)
                                               for r in negatives.values()),
                               len(problems), pathlib.Path(model_path), seconds)
    record["trained"] = summary["trained"]
    metrics["adaptations"] = [*(metrics.get("adaptations") or []), record]
    path, replay_out = save_with_replay(args.out, new_model, checkpoint, vocabulary, metrics,
                                        replay, {**codes, **negatives})
    print(f"{describe_adaptations(metrics)[-1]}; {summary['steps']} steps, {seconds:.0f} s; "
          f"wrote {path} and {replay_out}")
    print(json.dumps({"adapted": sorted(good), "others": sorted(negatives),
                      "refused_takes": len(problems)}))
    return 0
