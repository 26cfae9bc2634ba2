"""Synthesize a Speech-Commands-layout corpus of 1 s words offline (espeak-ng, flite, festival).

Writes <out>/<word>/<speaker>_nohash_<n>.wav (16 kHz mono int16, 16000 samples) for the
vocabulary words, a broad set of other words (unknown class) and _silence_ noise clips, plus
synth_manifest.csv (every clip's generation parameters), synth_speakers.csv and
synth_info.json. The same --seed gives byte-identical files for any --jobs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from traj_cnn.datasets import synth


def _word_list(text: str) -> tuple[str, ...]:
    """Comma list of words; ``@FILE`` reads one word per line; ``broad:SPLIT:N[:SEED]``
    draws N words of the Debian dictionary's training or heldout split (word_lists)."""
    if text.startswith("@"):
        try:
            lines = Path(text[1:]).read_text(encoding="utf-8").splitlines()
        except OSError as error:
            raise argparse.ArgumentTypeError(
                f"cannot read word file {text[1:]}: {error}") from None
        return tuple(line.strip() for line in lines if line.strip() and not
                     line.startswith("#"))
    if text.startswith("broad:"):
        from traj_cnn.datasets import word_lists

        parts = text.split(":")
        if len(parts) not in (3, 4) or parts[1] not in ("training", "heldout"):
            raise argparse.ArgumentTypeError(
                "use broad:training:N or broad:heldout:N (optionally :SEED)")
        try:
            training, heldout = word_lists.split_dictionary()
            pool = training if parts[1] == "training" else heldout
            return tuple(word_lists.sample_words(pool, int(parts[2]),
                                                 int(parts[3]) if len(parts) == 4 else 0))
        except (ValueError, word_lists.TrajCnnError) as error:
            raise argparse.ArgumentTypeError(str(error)) from None
    if text.strip().lower() in ("", "none"):
        return ()
    return tuple(word.strip() for word in text.split(",") if word.strip())


def _engine_weights(text: str) -> tuple[tuple[str, float], ...]:
    pairs = []
    for item in text.split(","):
        name, _, value = item.partition("=")
        try:
            pairs.append((name.strip(), float(value)))
        except ValueError as error:
            raise argparse.ArgumentTypeError(
                f"--engine-weights item '{item}' must look like espeak=2") from error
    return tuple(pairs)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the synth options (defaults make a ~6,000-clip corpus)."""
    parser.add_argument("--out", type=Path, required=True,
                        help="output folder (new or empty; or an earlier corpus with --overwrite)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    parser.add_argument("--words", type=_word_list, default=synth.VOCABULARY_WORDS,
                        help="comma-separated vocabulary words (default: zero..five,on,off)")
    parser.add_argument("--clips-per-word", type=int, default=200,
                        help="clips per vocabulary word (default 200)")
    parser.add_argument("--unknown-words", type=_word_list, default=synth.UNKNOWN_WORDS,
                        help="comma-separated unknown-class words, or 'none' "
                             f"(default: {len(synth.UNKNOWN_WORDS)} built-in words)")
    parser.add_argument("--unknown-clips-per-word", type=int, default=30,
                        help="clips per unknown word (default 30)")
    parser.add_argument("--silence-clips", type=int, default=200,
                        help=f"noise-only clips in {synth.SILENCE_FOLDER}/ (default 200)")
    parser.add_argument("--engines", type=_word_list, default=synth.ENGINES,
                        help="comma-separated engines from espeak,flite,festival (default all)")
    parser.add_argument("--engine-weights", type=_engine_weights,
                        default=synth.SynthConfig.engine_weights,
                        help="share of clips per engine (default espeak=2,flite=1,festival=1)")
    parser.add_argument("--voices", type=_word_list, default=(),
                        help="comma-separated glob patterns on speaker names, e.g. "
                             "'espeak-en-us-*,flite-slt-*' (default: all installed)")
    parser.add_argument("--max-speakers", type=int, default=None,
                        help="keep at most this many speakers, interleaved over engines")
    parser.add_argument("--timbres-per-voice", type=int, default=8,
                        help="derived timbres t0..tN-1 per flite/festival voice (default 8)")
    parser.add_argument("--noise-dir", type=Path, default=None,
                        help="folder of real noise .wav files (e.g. Speech Commands' "
                             "_background_noise_) mixed in besides white/pink/brown noise")
    parser.add_argument("--noise-prob", type=float, default=synth.Variation.noise_prob,
                        help="share of speech clips with audible noise (default 0.85)")
    parser.add_argument("--snr-db", type=float, nargs=2, metavar=("MIN", "MAX"),
                        default=synth.Variation.snr_db, help="SNR range in dB (default 5 35)")
    parser.add_argument("--reverb-prob", type=float, default=synth.Variation.reverb_prob,
                        help="share of speech clips with room reverb (default 0.35)")
    parser.add_argument("--jobs", type=int, default=synth.default_jobs(),
                        help="worker processes (default: all cores)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier corpus in --out (only its listed files)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> synth.SynthConfig:
    """The corpus configuration the options describe."""
    variation = synth.Variation(noise_prob=args.noise_prob, snr_db=tuple(args.snr_db),
                                reverb_prob=args.reverb_prob)
    for name in ("noise_prob", "reverb_prob"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise synth.SynthError(f"--{name.replace('_', '-')} must be between 0 and 1")
    if args.snr_db[0] > args.snr_db[1]:
        raise synth.SynthError("--snr-db takes MIN then MAX")
    return synth.SynthConfig(
        out_dir=args.out, seed=args.seed, words=tuple(args.words),
        clips_per_word=args.clips_per_word, unknown_words=tuple(args.unknown_words),
        unknown_clips_per_word=args.unknown_clips_per_word, silence_clips=args.silence_clips,
        engines=tuple(args.engines), engine_weights=tuple(args.engine_weights),
        voice_patterns=tuple(args.voices), max_speakers=args.max_speakers,
        timbres_per_voice=args.timbres_per_voice, noise_dir=args.noise_dir,
        variation=variation)


def run(args: argparse.Namespace) -> int:
    """Make the corpus; 0 on success, 2 with a message on a user error."""
    started_s = time.monotonic()
    try:
        config = config_from_args(args)
        summary = synth.synthesize_corpus(config, jobs=args.jobs, overwrite=args.overwrite,
                                          progress=not args.quiet)
    except synth.SynthError as error:
        print(f"speech-hand synth: {error}", file=sys.stderr)
        return 2
    elapsed_s = time.monotonic() - started_s
    categories = ", ".join(f"{n} {c}" for c, n in summary.per_category.items())
    engines = ", ".join(f"{e} {n}" for e, n in summary.per_engine.items())
    print(f"wrote {summary.clips} clips ({categories}) from {summary.speakers} speakers "
          f"to {summary.out_dir} in {elapsed_s:.1f} s with {args.jobs} job(s)")
    print(f"per engine: {engines}; fitted by speed-up {summary.speedups}, "
          f"cropped {summary.crops}")
    if summary.missing_voices:
        print(f"not installed, skipped: {', '.join(summary.missing_voices)}")
    return 0
