"""Enroll your voice for the speaker gate, so that only you move the hand.

Takes a handful of your utterances (5-10 command words are plenty) either from a folder
of WAV files (--from-folder; e.g. a Speech Commands-layout folder
<word>/<speaker>_nohash_<n>.wav written by `speech-hand record`, where --speaker picks
one speaker's files) or from the microphone (--record N, prompting for each word), and
writes the voice profile (speaker embedding, encoder version, threshold) to --out,
by default ~/.config/speech_hand/voice_profile.json next to your configuration.

Quality check: the mean of the clips' mutual scores (cosines) says how alike they are,
and spread clips reject their own user far more often: below a mean of 0.75 the command
warns, below 0.65 it writes nothing unless --accept-spread. A clip far below the others
is named so you can re-record it. More clips help: it prints the evaluated error rates
for 3, 5 and 10 clips, and --add appends new clips (--record N or --from-folder) to the
profile already at --out. See docs/speaker_gate.md.
"""

from __future__ import annotations

import argparse
import collections
import pathlib
import sys
from typing import Any

import numpy as np

from traj_cnn.datasets.speech_commands import BACKGROUND_NOISE_FOLDER, read_wav, speaker_of
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import SAMPLE_RATE_HZ, to_mono_16k
from traj_cnn.speaker import speaker_gate
from traj_cnn.speaker.speaker_gate import (
    DEFAULT_PROFILE_PATH,
    DEFAULT_WINDOW_SCHEME,
    EXPECTED_RATES,
    MIN_ENROLL_UTTERANCES,
    PRECISIONS,
    WINDOW_SCHEMES,
    NoVoiceError,
    SpeakerEncoder,
    VoiceProfile,
    enrollment_quality,
)

PROMPT_WORDS = ("zero", "one", "two", "three", "four", "five", "on", "off")
QUIET_PEAK_DBFS = -40.0  # a recording whose loudest 10 ms frame is below this holds no word
FRAME_SAMPLES = SAMPLE_RATE_HZ // 100
MAX_ATTEMPTS_PER_WORD = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the enroll options."""
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--from-folder", type=pathlib.Path, metavar="DIR",
                        help="folder of your WAV files (searched recursively)")
    source.add_argument("--record", type=int, metavar="N",
                        help=f"record N utterances from the microphone (N >= "
                             f"{MIN_ENROLL_UTTERANCES}; 5-10 suggested, more is better)")
    parser.add_argument("--speaker", metavar="HASH",
                        help="with --from-folder: use only <word>/HASH_nohash_<n>.wav files")
    parser.add_argument("--device", default="",
                        help="with --record: input device index or name (default: the "
                             "system default)")
    parser.add_argument("--seconds", type=float, default=2.0,
                        help="with --record: seconds per recording (default 2.0)")
    parser.add_argument("--save-recordings", type=pathlib.Path, metavar="DIR",
                        help="with --record: also write the recordings as "
                             "DIR/<word>/user_nohash_<n>.wav, to enroll again --from-folder")
    parser.add_argument("--out", type=pathlib.Path, default=DEFAULT_PROFILE_PATH,
                        help=f"voice profile to write (default {DEFAULT_PROFILE_PATH})")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing profile at --out")
    parser.add_argument("--add", action="store_true",
                        help="append these clips to the profile at --out (same encoder) "
                             "instead of starting a new one")
    parser.add_argument("--accept-spread", action="store_true",
                        help="write the profile even when its clips are too spread to be "
                             "reliable (not recommended: re-record instead)")
    parser.add_argument("--threshold", type=float, default=None,
                        help="normalised score (AS-norm, cohort standard deviations) an "
                             "utterance needs to pass the gate (default: the evaluated one "
                             "for the encoder and the number of clips, from "
                             "bench/speaker_gate_eval.py)")
    parser.add_argument("--window-scheme", choices=WINDOW_SCHEMES, default=None,
                        help=f"encoder window scheme (default {DEFAULT_WINDOW_SCHEME}, which "
                             "keeps the gate's latency budget, or with --add the profile's; "
                             "'partials' is resemblyzer's own 1.6 s windows: ~1.5x the "
                             "time, about as accurate)")
    parser.add_argument("--precision", choices=PRECISIONS, default=None,
                        help="encoder precision (default auto: bfloat16 where the CPU has "
                             "it, or with --add the profile's)")


def folder_utterances(folder: pathlib.Path, speaker: str | None
                      ) -> tuple[list[np.ndarray], list[pathlib.Path]]:
    """The WAV files of one speaker in ``folder`` as 16 kHz int16 arrays, and their paths."""
    if not folder.is_dir():
        raise TrajCnnError(f"--from-folder {folder} is not a folder; pass the folder of your "
                           "WAV recordings")
    paths = sorted(path for path in folder.rglob("*.wav")
                   if BACKGROUND_NOISE_FOLDER not in path.relative_to(folder).parts)
    if not paths:
        raise TrajCnnError(f"{folder} holds no .wav files; record some with --record N")
    counts = collections.Counter(speaker_of(p.name) for p in paths if "_nohash_" in p.name)
    listing = ", ".join(f"{name} ({n} files)" for name, n in counts.most_common(10))
    if speaker is not None:
        paths = [p for p in paths if speaker_of(p.name) == speaker]
        if not paths:
            raise TrajCnnError(f"{folder} has no files of speaker {speaker!r}; its speakers "
                               f"are: {listing or 'none in the <speaker>_nohash_<n> form'}")
    elif len(counts) > 1:
        raise TrajCnnError(f"{folder} holds {len(counts)} speakers' files; pick yours with "
                           f"--speaker (most files first: {listing})")
    utterances = []
    for path in paths:
        samples, rate = read_wav(path)
        utterances.append(_as_int16(to_mono_16k(samples, rate)))
    return utterances, paths


def _as_int16(int16_scale: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(int16_scale), -32768, 32767).astype(np.int16)


def loudest_second(samples: np.ndarray) -> tuple[np.ndarray, float]:
    """The 1 s of a recording with the most energy (where the word is), and its peak dBFS.

    The gate sees a 1 s window around each detected utterance; enrolling on the same cut
    keeps the two alike.
    """
    frames = len(samples) // FRAME_SAMPLES
    if frames == 0:
        return samples, -np.inf
    levels = np.mean(samples[: frames * FRAME_SAMPLES].astype(np.float64).reshape(
        frames, FRAME_SAMPLES) ** 2, axis=1)
    peak_dbfs = 10.0 * np.log10(max(float(levels.max()), 1e-12) / 32768.0**2)
    window = SAMPLE_RATE_HZ // FRAME_SAMPLES
    if frames <= window:
        return samples, peak_dbfs
    energy = np.convolve(levels, np.ones(window), mode="valid")
    start = int(np.argmax(energy)) * FRAME_SAMPLES
    return samples[start:start + SAMPLE_RATE_HZ], peak_dbfs


def _sounddevice() -> Any:
    try:
        import sounddevice
    except OSError as error:  # libportaudio missing
        raise TrajCnnError(f"PortAudio is not available ({error}); install it (Debian: "
                           "apt-get install libportaudio2) or enroll --from-folder") from None
    return sounddevice


def _device_spec(text: str) -> int | str | None:
    text = text.strip()
    if text == "":
        return None
    return int(text) if text.lstrip("-").isdigit() else text


def record_utterances(count: int, device: str, seconds: float, prompt: Any = None,
                      backend: Any = None) -> tuple[list[np.ndarray], list[str]]:
    """Record ``count`` words from the microphone, prompting for each; 16 kHz int16.

    ``prompt`` (default ``input``) waits for the user; ``backend`` stands in for the
    sounddevice module.
    """
    prompt = prompt or input
    sounddevice = backend or _sounddevice()
    spec = _device_spec(device)
    try:
        info = sounddevice.query_devices(spec, "input")
    except (ValueError, sounddevice.PortAudioError) as error:
        raise TrajCnnError(f"input device {device or 'default'!r} not usable ({error}); pass "
                           "--device with an index or name from `python -m sounddevice`"
                           ) from None
    rate = SAMPLE_RATE_HZ
    try:
        sounddevice.check_input_settings(device=spec, samplerate=rate, channels=1,
                                         dtype="int16")
    except (ValueError, sounddevice.PortAudioError):
        rate = int(info["default_samplerate"])  # resampled to 16 kHz below
    print(f"recording from {info['name']!r} at {rate} Hz, {seconds:.1f} s per word")
    utterances, words = [], []
    for number in range(count):
        word = PROMPT_WORDS[number % len(PROMPT_WORDS)]
        for _attempt in range(MAX_ATTEMPTS_PER_WORD):
            try:
                prompt(f"[{number + 1}/{count}] press Enter, then say '{word}' ")
            except EOFError:
                raise TrajCnnError("--record needs a terminal to prompt you; run it "
                                   "interactively or enroll --from-folder") from None
            audio = sounddevice.rec(int(round(seconds * rate)), samplerate=rate, channels=1,
                                    dtype="int16", device=spec)
            sounddevice.wait()
            clip, peak_dbfs = loudest_second(_as_int16(to_mono_16k(audio, rate)))
            if peak_dbfs >= QUIET_PEAK_DBFS:
                utterances.append(clip)
                words.append(word)
                break
            print(f"  too quiet (peak {peak_dbfs:.0f} dBFS < {QUIET_PEAK_DBFS:.0f}); "
                  "speak closer to the microphone and try again")
        else:
            raise TrajCnnError(f"no word heard in {MAX_ATTEMPTS_PER_WORD} tries; check the "
                               "microphone (--device) and its input level")
    return utterances, words


def save_recordings(folder: pathlib.Path, utterances: list[np.ndarray], words: list[str]
                    ) -> None:
    """Write the recordings in the Speech Commands layout, numbering after existing ones."""
    import scipy.io.wavfile

    for samples, word in zip(utterances, words, strict=True):
        target = folder / word
        target.mkdir(parents=True, exist_ok=True)
        number = 0
        while (target / f"user_nohash_{number}.wav").exists():
            number += 1
        scipy.io.wavfile.write(target / f"user_nohash_{number}.wav", SAMPLE_RATE_HZ, samples)


def run(args: argparse.Namespace) -> int:
    """Enroll; 0 on success, 2 with a message on a user error."""
    try:
        return _enroll(args)
    except TrajCnnError as error:
        print(f"speech-hand enroll: {error}", file=sys.stderr)
        return 2


def _utterances(args: argparse.Namespace, previous: Any) -> tuple[list, list[str], str]:
    """(the new clips, a label for each, where they came from): a folder or the mic."""
    minimum = 1 if previous is not None else MIN_ENROLL_UTTERANCES
    if args.from_folder is not None:
        utterances, paths = folder_utterances(args.from_folder, args.speaker)
        labels = [str(path.relative_to(args.from_folder)) for path in paths]
        source = f"folder {args.from_folder.resolve()}" + (
            f", speaker {args.speaker}" if args.speaker else "")
    else:
        if args.record < minimum:
            raise TrajCnnError(f"--record needs at least {minimum} utterances")
        if args.seconds < 1.0:
            raise TrajCnnError("--seconds must be at least 1.0 (the gate sees 1 s windows)")
        utterances, words = record_utterances(args.record, args.device, args.seconds)
        labels = [f"#{n + 1} '{word}'" for n, word in enumerate(words)]
        source = f"microphone {args.device or 'default'}"
        if args.save_recordings is not None:
            save_recordings(args.save_recordings, utterances, words)
            print(f"saved the recordings under {args.save_recordings}")
    return utterances, labels, source


def _check_spread(embeddings: list, labels: list[str], accept_spread: bool) -> None:
    """Print the clips' agreement and name the outliers; TrajCnnError when too spread."""
    quality = enrollment_quality(embeddings, speaker_gate.SPREAD_WARN_MUTUAL,
                                 speaker_gate.SPREAD_REFUSE_MUTUAL)
    print(f"enrollment: {quality.summary()}")
    median = float(np.median(quality.leave_one_out))
    for label, score in zip(labels, quality.leave_one_out, strict=True):
        if score < median - 0.1:
            print(f"  clip {label} scores {score:.3f} against the others (median {median:.3f});"
                  " if it is not your voice or is noisy, remove or re-record it")
    if quality.verdict == "too_spread":
        message = (f"the clips are too spread to describe one voice (mutual mean "
                   f"{quality.mutual_mean:.3f} < {speaker_gate.SPREAD_REFUSE_MUTUAL}; such "
                   "profiles rejected about half of their own user's words in the "
                   "evaluation); re-record in a quiet room, one speaker, close to the "
                   "microphone")
        if not accept_spread:
            raise TrajCnnError(message + ", or pass --accept-spread to keep them anyway")
        print(f"  warning: {message}; kept because of --accept-spread")
    elif quality.verdict == "spread":
        print(f"  warning: the clips are spread (mutual mean {quality.mutual_mean:.3f} < "
              f"{speaker_gate.SPREAD_WARN_MUTUAL}): such profiles rejected 12-28 % of their "
              "own user's words in the evaluation, against <= 9 % above it; consider "
              "re-recording in a quieter place or adding clips (--add)")


def _enroll(args: argparse.Namespace) -> int:
    out = args.out.expanduser()
    previous = None
    if args.add:
        previous = VoiceProfile.load(out)  # TrajCnnError naming the fix when missing
        if previous.enrollment is None:
            raise TrajCnnError(f"{out} is a format-1 profile without its clips' embeddings; "
                               "enroll anew with --overwrite instead of --add")
    elif out.exists() and not args.overwrite:
        raise TrajCnnError(f"{out} exists; pass --overwrite to replace it, --add to add "
                           "clips to it, or --out elsewhere")
    if args.speaker is not None and args.from_folder is None:
        raise TrajCnnError("--speaker goes with --from-folder")
    scheme, precision = args.window_scheme, args.precision
    if previous is not None:  # --add: the profile's encoder unless told otherwise
        _, old_scheme, old_precision = (previous.encoder_name.split("/") + ["", ""])[:3]
        scheme, precision = scheme or old_scheme, precision or old_precision
    encoder = SpeakerEncoder(scheme or DEFAULT_WINDOW_SCHEME, precision or "auto")
    if previous is not None and (previous.encoder_name, previous.encoder_version) != (
            encoder.name, encoder.version):
        raise TrajCnnError(f"{out} was made with {previous.encoder_name} "
                           f"{previous.encoder_version}, these options give {encoder.name} "
                           f"{encoder.version}; use the same --window-scheme/--precision or "
                           "--overwrite")
    utterances, labels, source = _utterances(args, previous)
    embeddings = []
    for label, samples in zip(labels, utterances, strict=True):
        try:
            embeddings.append(encoder.embed(samples))
        except NoVoiceError as error:
            raise TrajCnnError(f"enrollment clip {label} holds no voice ({error}); re-record "
                               "or remove it") from None
    if previous is not None:
        labels = [f"#{n + 1} of the profile" for n in range(previous.n_utterances)] + labels
        embeddings = [*previous.enrollment, *embeddings]
        source = f"{previous.source}; added {source}"
    if len(embeddings) < MIN_ENROLL_UTTERANCES:
        raise TrajCnnError(f"enrollment needs at least {MIN_ENROLL_UTTERANCES} utterances, got "
                           f"{len(embeddings)}; record or pass more")
    _check_spread(embeddings, labels, args.accept_spread)
    profile = VoiceProfile.from_embeddings(encoder, embeddings, args.threshold, source)
    written = profile.save(out)
    print(f"wrote voice profile {written}: {profile.n_utterances} utterances, encoder "
          f"{profile.encoder_name} {profile.encoder_version}, threshold {profile.threshold} "
          "(normalised)")
    rates = EXPECTED_RATES.get(profile.encoder_name.partition("/")[2], {})
    if rates:
        print("evaluated on speakers the gate never met (bench/results/speaker_gate.json): "
              + "; ".join(f"{k} clips: {fa:.1%} of impostor words pass, {fr:.1%} of yours "
                          "are rejected" for k, (fa, fr) in sorted(rates.items())))
        if profile.n_utterances < max(rates):
            where = "" if out == DEFAULT_PROFILE_PATH.expanduser() else f" --out {out}"
            print(f"  more clips help: `speech-hand enroll --add --record "
                  f"{max(rates) - profile.n_utterances}{where}` brings this profile to "
                  f"{max(rates)}")
    return 0
