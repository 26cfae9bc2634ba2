"""Record your own training words for fine-tuning, in the Speech Commands layout.

For each word (default: zero one two three four five on off; --words all: every word
of the model's vocabulary, read from --model, default the shipped model) it prompts,
records a take of --seconds from the microphone, finds the word by its energy, and
writes the one second of audio centred on it, 16 kHz 16-bit mono, as
OUT/<word>/<speaker-token>_nohash_<n>.wav, what `speech-hand adapt --takes OUT` reads.

At the keyboard: Enter keeps a take, r + Enter records it again, q + Enter stops;
--no-prompt keeps every take. A rerun records only the takes still missing. --others N
also records N everyday words for `speech-hand adapt --others DIR`, to --others-out
(default: OUT_others).

Exit status: 0 when every wanted take exists (or after q), 1 on a device or recording
error, 2 on a bad argument (one line on stderr), 130 on Ctrl-C. See docs/toolbox.md.
"""

from __future__ import annotations

import argparse
import functools
import getpass
import hashlib
import math
import os
import re
import sys
import time
import wave
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TextIO

import numpy as np

from audio_capture.capture_error import AudioCaptureError
from audio_capture.utterance_trim import centred_clip, find_speech

DEFAULT_WORDS = ("zero", "one", "two", "three", "four", "five", "on", "off")
CLIP_RATE = 16000
CLIP_SAMPLES = CLIP_RATE  # one second, as in Speech Commands
_WORD_PATTERN = re.compile(r"^[a-z0-9_-]+$")
ALL_WORDS = "all"  # --words all: the model's vocabulary
# The level checks of `speech-hand personalize`, copied from
# traj_cnn.training.personalization (QUIET_PEAK_DBFS, CLIPPED_LEVEL, CLIPPED_FRACTION):
# importing that module would import torch. Keep the numbers in step with it.
QUIET_PEAK_DBFS = -30.0  # a take whose loudest sample is below this is too quiet
CLIPPED_LEVEL = 32000  # int16 units: a sample at or above this is at full scale
CLIPPED_FRACTION = 0.002  # share of samples at full scale that means clipping
FULL_SCALE = 32768.0
METER_FLOOR_DBFS = -60.0  # the meter bar's left end
METER_WIDTH = 30  # characters of the meter bar


def speaker_token(speaker: str) -> str:
    """A stable 8-hex-digit id for a speaker name (case and outer spaces ignored)."""
    return hashlib.sha256(speaker.strip().lower().encode("utf-8")).hexdigest()[:8]


def existing_takes(word_dir: Path, token: str) -> list[int]:
    """The take numbers already written for ``token`` in ``word_dir``."""
    pattern = re.compile(rf"^{re.escape(token)}_nohash_(\d+)\.wav$")
    if not word_dir.is_dir():
        return []
    found = (pattern.match(p.name) for p in word_dir.iterdir())
    return sorted(int(m.group(1)) for m in found if m)


def dbfs(level: float) -> float:
    """An int16-scale level in dB relative to full scale (-inf for silence)."""
    return 20.0 * math.log10(level / FULL_SCALE) if level > 0 else -math.inf


def peak_dbfs(samples: np.ndarray) -> float:
    """The loudest sample of ``samples`` (int16 scale) in dBFS."""
    audio = np.asarray(samples, dtype=np.float64)
    return dbfs(float(np.max(np.abs(audio)))) if audio.size else -math.inf


def level_warning(clip: np.ndarray) -> str | None:
    """Why `speech-hand personalize` would refuse this one-second clip, or None."""
    audio = np.asarray(clip, dtype=np.float64)
    peak = peak_dbfs(audio)
    if peak < QUIET_PEAK_DBFS:
        return (f"too quiet: peak {peak:.0f} dBFS, below {QUIET_PEAK_DBFS:.0f}; speak closer "
                "or raise the input gain")
    clipped = float(np.mean(np.abs(audio) >= CLIPPED_LEVEL)) if audio.size else 0.0
    if clipped > CLIPPED_FRACTION:
        return (f"clipped: {100 * clipped:.1f} % of the samples are at full scale; lower the "
                "input gain or move back")
    return None


class LevelMeter:
    """A live one-line peak/RMS meter (dBFS) on ``stream``, drawn only on a terminal.

    ``update(block)`` takes each block of a take as it arrives (int16 scale) and redraws
    the line in place with a carriage return; ``end()`` clears it. On a stream that is
    not a terminal (a log file, a pipe) it writes nothing at all.
    """

    def __init__(self, stream: TextIO | None = None, width: int = METER_WIDTH) -> None:
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.live = bool(isatty and isatty())
        self.width = int(width)
        self._drawn = 0

    def update(self, block: np.ndarray) -> None:
        """Show ``block``'s peak and RMS."""
        audio = np.asarray(block, dtype=np.float64)
        if not self.live or not audio.size:
            return
        peak = peak_dbfs(audio)
        rms = dbfs(float(np.sqrt(np.mean(audio**2))))
        filled = round(self.width * min(max((peak - METER_FLOOR_DBFS) / -METER_FLOOR_DBFS,
                                            0.0), 1.0))
        line = (f"  level |{'#' * filled}{'.' * (self.width - filled)}| "
                f"peak {max(peak, -99.0):5.1f} dBFS  rms {max(rms, -99.0):5.1f} dBFS")
        self.stream.write("\r" + line.ljust(self._drawn))
        self.stream.flush()
        self._drawn = len(line)

    def end(self) -> None:
        """Clear the meter line (the take is over)."""
        if self.live and self._drawn:
            self.stream.write("\r" + " " * self._drawn + "\r")
            self.stream.flush()
        self._drawn = 0


def write_wav_atomically(path: Path, samples: np.ndarray, sample_rate: int = CLIP_RATE) -> None:
    """Write 16-bit mono ``samples`` to ``path`` so it is either complete or absent."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            with wave.open(f, "wb") as w:
                w.setnchannels(1)
                w.setsampwidth(2)
                w.setframerate(sample_rate)
                w.writeframes(np.asarray(samples, dtype="<i2").tobytes())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class RecordingSession:
    """Prompt, capture, trim and write the missing takes of each word.

    ``capture(seconds)`` returns that many seconds of 16 kHz int16 mono audio, or None
    when audio was lost during the take; ``prompt(text)`` waits for the speaker to be
    ready; ``say(text)`` tells them something; ``ask(text)``, when given, reads the
    verdict on each take (a line: '' keeps it, 'r' records it again, 'q' stops) and
    without it every take is kept. ``meter``, when given, is begun and ended around each
    capture (the capture feeds it blocks). All are injected, so the session is the same
    with a microphone, a test fixture or a file.
    """

    def __init__(
        self,
        out_dir: Path,
        speaker: str,
        words: Sequence[str],
        takes: int,
        capture: Callable[[float], np.ndarray | None],
        seconds: float = 2.0,
        prompt: Callable[[str], None] = print,
        say: Callable[[str], None] = print,
        max_attempts: int = 3,
        ask: Callable[[str], str] | None = None,
        meter: LevelMeter | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.token = speaker_token(speaker)
        self.words = list(words)
        self.takes = int(takes)
        self.capture = capture
        self.seconds = float(seconds)
        self.prompt = prompt
        self.say = say
        self.max_attempts = int(max_attempts)
        self.ask = ask
        self.meter = meter
        self.written: list[Path] = []
        self.skipped: list[str] = []
        self.stopped = False  # q was answered: the speaker ended the session

    def run(self) -> list[Path]:
        """Record every missing take; return the files written (KeyboardInterrupt passes)."""
        for word in self.words:
            word_dir = self.out_dir / word
            done = existing_takes(word_dir, self.token)
            have = len(done)
            while have < self.takes:
                number = (max(done) + 1) if done else 0
                path = word_dir / f"{self.token}_nohash_{number}.wav"
                outcome = self._record_take(word, have + 1, path)
                if outcome == "stopped":
                    self.stopped = True
                    return self.written
                if outcome == "skipped":
                    self.skipped.append(word)
                    break
                done.append(number)
                have += 1
        return self.written

    def _record_take(self, word: str, take: int, path: Path) -> str:
        """'written', 'skipped' (no usable take in max_attempts) or 'stopped' (q)."""
        attempt = 0
        while attempt < self.max_attempts:
            attempt += 1
            again = f" (attempt {attempt}/{self.max_attempts})" if attempt > 1 else ""
            self.prompt(f"[{word}] take {take}/{self.takes}{again}: say '{word}'")
            audio = self._capture()
            if audio is None:
                self.say("  audio was lost during the take (the computer was busy); again")
                continue
            span = find_speech(audio, CLIP_RATE)
            if span is None:
                self.say("  no word heard (too quiet, or nothing above the room noise); again")
                continue
            if span.length > CLIP_SAMPLES:
                self.say(f"  the word lasted {span.length / CLIP_RATE:.2f} s; the middle second"
                         " is kept (say it a little faster)")
            clip = centred_clip(audio, span, CLIP_SAMPLES)
            self.say(f"  peak {peak_dbfs(clip):.1f} dBFS (word {span.length / CLIP_RATE:.2f} s, "
                     f"{span.snr_db:.0f} dB above the noise)")
            warning = level_warning(clip)
            if warning:
                self.say(f"  warning: {warning}")
            verdict = self._verdict()
            if verdict == "again":
                self.say("  recording it again")
                attempt = 0  # the speaker's choice is not a failed attempt
                continue
            if verdict == "stop":
                self.say("  stopping; the takes kept so far stay")
                return "stopped"
            write_wav_atomically(path, clip)
            self.written.append(path)
            self.say(f"  saved {path}")
            return "written"
        self.say(f"  skipping '{word}' after {self.max_attempts} attempts")
        return "skipped"

    def _capture(self) -> np.ndarray | None:
        if self.meter is None:
            return self.capture(self.seconds)
        try:
            return self.capture(self.seconds)
        finally:
            self.meter.end()

    def _verdict(self) -> str:
        """'keep', 'again' or 'stop' from ``ask`` (always 'keep' without it)."""
        if self.ask is None:
            return "keep"
        question = "  Enter keeps it, r + Enter records it again, q + Enter stops: "
        while True:
            answer = self.ask(question).strip().lower()
            if answer == "":
                return "keep"
            if answer == "r":
                return "again"
            if answer == "q":
                return "stop"
            question = f"  {answer!r}? press Enter to keep, r to record again, q to stop: "


def microphone_capture(device: str, input_rate: int, channels: int, channel_select: int,
                       on_block: Callable[[np.ndarray], None] | None = None,
                       ) -> tuple[Callable[[float], np.ndarray | None], Callable[[], bool], str]:
    """Open the microphone; return (capture, close, description); close() False = hung.

    ``on_block``, when given, sees each block of a take as it arrives (16 kHz int16),
    for the level meter."""
    from audio_capture.mic_source import MicSource
    from audio_capture.pcm_conversion import PcmConverter

    mic = MicSource(device, input_rate, channels, block_ms=20.0, queue_ms=10000.0)
    opened = mic.open()
    description = f"{opened.index} {opened.name!r} at {mic.sample_rate} Hz"

    def capture(seconds: float) -> np.ndarray | None:
        mic.discard_queued()
        converter = PcmConverter(mic.sample_rate, CLIP_RATE, channel_select)
        wanted = round(seconds * mic.sample_rate)
        parts: list[np.ndarray] = []
        got = 0
        lost = False
        for block in mic.blocks():
            # The first block's flag is about audio dropped while nobody was recording.
            lost = lost or (block.discontinuity and got > 0)
            parts.append(converter.process(block.samples))
            if on_block is not None:
                on_block(parts[-1])
            got += block.frames
            if got >= wanted:
                break
        parts.append(converter.flush())
        if lost:
            return None
        return np.concatenate(parts)[: round(seconds * CLIP_RATE)]

    return capture, mic.close, description


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `record`'s arguments."""
    parser.add_argument("--out", type=Path, default=Path("my_words"),
                        help="dataset folder to add to (default: ./my_words)")
    parser.add_argument("--speaker", default=None,
                        help="your name; hashed into the file names (default: login name)")
    parser.add_argument("--words", default=",".join(DEFAULT_WORDS),
                        help="comma-separated words to record, or 'all' for every word of "
                             "--model's vocabulary (default: %(default)s)")
    parser.add_argument("--model", type=Path, default=None,
                        help="with --words all, the checkpoint whose vocabulary is recorded "
                             "(default: the shipped default model)")
    parser.add_argument("--takes", type=int, default=5, help="takes wanted per word")
    parser.add_argument("--others", type=int, default=0, metavar="N",
                        help="also record N everyday words that are not commands, for "
                             "`speech-hand adapt --others` (default: 0)")
    parser.add_argument("--others-out", type=Path, default=None, metavar="DIR",
                        help="folder for the --others takes (default: OUT_others beside OUT)")
    parser.add_argument("--others-takes", type=int, default=None, metavar="N",
                        help="takes per everyday word (default: --takes)")
    parser.add_argument("--others-seed", type=int, default=0, metavar="SEED",
                        help="seed that draws the everyday words (default: 0)")
    parser.add_argument("--seconds", type=float, default=2.0,
                        help="length of each recording window; the word must fit in it")
    parser.add_argument("--device", default="", help="input device name or index ('' = default)")
    parser.add_argument("--input-rate", type=int, default=0,
                        help="device sample rate in Hz (0 = the device's default)")
    parser.add_argument("--channels", type=int, default=1, help="channels to capture")
    parser.add_argument("--channel-select", type=int, default=-1,
                        help="channel to keep (0-based); -1 = mix all down")
    parser.add_argument("--no-prompt", action="store_true",
                        help="do not wait for Enter: record each take right after its prompt "
                             "and keep it (no r/q keys)")
    parser.add_argument("--pause-s", type=float, default=0.5,
                        help="with --no-prompt, the pause between prompt and recording")


def _words(text: str) -> list[str]:
    words = [w.strip().lower() for w in text.split(",") if w.strip()]
    bad = [w for w in words if not _WORD_PATTERN.match(w)]
    if not words or bad:
        raise AudioCaptureError(
            f"--words {text!r}: give comma-separated words of letters, digits, '-' or '_'"
        )
    return words


def _traj_cnn_missing(option: str, err: ImportError) -> AudioCaptureError:
    return AudioCaptureError(
        f"{option} needs traj_cnn, which cannot be imported here ({err}); build it with "
        "`make setup` and `source env.sh`, or do without " + option
    )


def vocabulary_words(model: Path | None) -> list[str]:
    """The vocabulary words of checkpoint ``model`` (None: the shipped default model).

    Imports traj_cnn (and so torch) only when called."""
    try:
        from traj_cnn.errors import TrajCnnError
        from traj_cnn.runtime.checkpoint import default_model_path, load_checkpoint
    except ImportError as err:
        raise _traj_cnn_missing("--words all", err) from None
    path = model if model is not None else default_model_path()
    try:
        words = list(load_checkpoint(path).vocabulary.words)
    except TrajCnnError as err:
        raise AudioCaptureError(f"--words all --model {path}: {err}") from None
    bad = [w for w in words if not _WORD_PATTERN.match(w)]
    if bad:
        raise AudioCaptureError(f"--model {path}: its words {bad} cannot be folder names; "
                                "give --words w1,w2,... instead")
    return words


def everyday_words(count: int, seed: int, commands: Iterable[str]) -> list[str]:
    """``count`` everyday words drawn by ``seed``: none of ``commands`` (nor the default
    vocabulary) and none that sounds like one (``word_lists.resembles_command``).

    The pool is the training share of traj_cnn's dictionary list (its held-out words
    stay unheard, for measuring false activations); the draw is ``sample_words``'s
    seeded hash order, filtered lazily (checking all 30 000 words takes seconds)."""
    if count <= 0:
        return []
    try:
        from traj_cnn.datasets.word_lists import resembles_command
    except ImportError as err:
        raise _traj_cnn_missing("--others", err) from None
    pool = _dictionary_training_words()
    avoid = sorted(set(commands))
    keyed = sorted(pool, key=lambda w: hashlib.sha1(f"{seed}:{w}".encode()).hexdigest())
    drawn: list[str] = []
    for word in keyed:
        if (word not in avoid and not resembles_command(word)
                and not resembles_command(word, avoid)):
            drawn.append(word)
            if len(drawn) == count:
                return sorted(drawn)
    raise AudioCaptureError(f"--others {count}: only {len(drawn)} everyday words are left "
                            "after removing the commands; ask for fewer")


@functools.cache
def _dictionary_training_words() -> tuple[str, ...]:
    from traj_cnn.datasets.word_lists import split_dictionary
    from traj_cnn.errors import TrajCnnError

    try:
        return tuple(split_dictionary()[0])
    except TrajCnnError as err:
        raise AudioCaptureError(f"--others: {err}") from None


def others_folder(out: Path, others_out: Path | None) -> Path:
    """Where the everyday words go: ``others_out``, else OUT_others beside OUT."""
    if others_out is not None:
        return others_out
    base = out if out.name not in ("", ".", "..") else Path(os.path.abspath(out))
    return base.with_name(base.name + "_others")


def _inside(a: Path, b: Path) -> bool:
    a, b = Path(os.path.abspath(a)), Path(os.path.abspath(b))
    return a == b or b in a.parents


def _plan(args: argparse.Namespace) -> tuple[list[str], str, list[str], Path, int]:
    """Check the arguments; (words, speaker, everyday words, their folder, their takes)."""
    others_takes = args.others_takes if args.others_takes is not None else args.takes
    if args.takes < 1 or args.seconds < 1.0:
        raise AudioCaptureError("--takes must be >= 1 and --seconds >= 1.0 (a clip is one "
                                f"second); got --takes {args.takes} --seconds {args.seconds}")
    if args.others < 0 or others_takes < 1:
        raise AudioCaptureError(f"--others must be >= 0 and --others-takes >= 1; got --others "
                                f"{args.others} --others-takes {others_takes}")
    if args.model is not None and args.words.strip().lower() != ALL_WORDS:
        raise AudioCaptureError("--model only chooses the vocabulary of --words all; give "
                                "--words all or leave --model out")
    speaker = args.speaker if args.speaker is not None else _login_name()
    if not speaker.strip():
        raise AudioCaptureError("--speaker must not be empty")
    if args.words.strip().lower() == ALL_WORDS:
        words = vocabulary_words(args.model)
    else:
        words = _words(args.words)
    others_dir = others_folder(args.out, args.others_out)
    others: list[str] = []
    if args.others:
        if _inside(others_dir, args.out) or _inside(args.out, others_dir):
            raise AudioCaptureError(
                f"--others-out {others_dir} and --out {args.out} must be separate folders "
                "(adapt would read one's words as the other's)")
        others = everyday_words(args.others, args.others_seed, words)
    return words, speaker, others, others_dir, others_takes


def _record_all(sessions: list[RecordingSession], others_dir: Path | None) -> int:
    """Run the sessions in turn (a q stops them all); the exit status so far."""
    code = 0
    try:
        for part in sessions:
            if part is not sessions[0]:
                print(f"everyday words for `speech-hand adapt --others {others_dir}`",
                      flush=True)
            part.run()
            if part.stopped:
                break
    except KeyboardInterrupt:
        print("\ninterrupted; every finished take is kept, run again to continue",
              file=sys.stderr)
        code = 130
    except EOFError:
        print("\nspeech-hand record: standard input closed; use --no-prompt to record "
              "without a keyboard", file=sys.stderr)
        code = 1
    except AudioCaptureError as err:
        print(f"speech-hand record: {err}", file=sys.stderr)
        code = 1
    return code


def _summarise(sessions: list[RecordingSession], out: Path, others_dir: Path | None,
               code: int) -> int:
    """Say what was written and what is missing; 1 when a word got no take."""
    session = sessions[0]
    print(f"{len(session.written)} takes written under {out}/<word>/"
          f"{session.token}_nohash_<n>.wav", flush=True)
    if len(sessions) > 1:
        print(f"{len(sessions[1].written)} everyday-word takes written under {others_dir}/"
              f"<word>/{session.token}_nohash_<n>.wav", flush=True)
    if any(part.stopped for part in sessions):
        print("stopped with q; run the same command again to record the takes still missing",
              flush=True)
    skipped = [word for part in sessions for word in part.skipped]
    if skipped and code == 0:
        print(f"no take recorded for: {', '.join(skipped)}", file=sys.stderr)
        code = 1
    return code


def run(args: argparse.Namespace,
        open_capture: Callable[..., tuple[Callable[[float], np.ndarray | None],
                                          Callable[[], bool], str]] = microphone_capture,
        ask: Callable[[str], str] = input,
        meter_stream: TextIO | None = None) -> int:
    """Record the session; 0 when every wanted take exists (or the speaker stopped it with
    q), 2 on a bad argument, 1 on other errors, 130 on Ctrl-C.

    ``open_capture`` (the microphone), ``ask`` (the keyboard) and ``meter_stream`` (the
    meter's terminal, default stderr) are parameters so the command can be tested
    without either."""
    try:
        words, speaker, others, others_dir, others_takes = _plan(args)
    except AudioCaptureError as err:
        print(f"speech-hand record: {err}", file=sys.stderr)
        return 2
    meter = LevelMeter(meter_stream)
    try:
        capture, close, description = open_capture(
            args.device, args.input_rate, args.channels, args.channel_select,
            on_block=meter.update,
        )
    except AudioCaptureError as err:
        print(f"speech-hand record: {err}", file=sys.stderr)
        return 1

    def prompt(text: str) -> None:
        if args.no_prompt:
            print(text + " now", flush=True)
            time.sleep(max(args.pause_s, 0.0))
        else:
            ask(text + " -- press Enter, then speak: ")
        print("  recording...", flush=True)

    def say(text: str) -> None:
        print(text, flush=True)

    verdict = None if args.no_prompt else ask
    session = RecordingSession(args.out, speaker, words, args.takes, capture,
                               args.seconds, prompt, say, ask=verdict, meter=meter)
    sessions = [session]
    print(f"recording from device {description}; speaker {speaker!r} -> "
          f"{session.token}; {args.takes} takes of: {' '.join(words)}", flush=True)
    if others:
        sessions.append(RecordingSession(others_dir, speaker, others, others_takes, capture,
                                         args.seconds, prompt, say, ask=verdict, meter=meter))
        print(f"then {others_takes} takes of {len(others)} everyday words (not commands) "
              f"into {others_dir}/: {' '.join(others)}", flush=True)
    code = _record_all(sessions, others_dir)
    closed = close()
    code = _summarise(sessions, args.out, others_dir, code)
    if not closed:
        print("speech-hand record: the input device did not close (its driver is stuck); "
              "exiting without waiting for it", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(code or 1)  # PortAudio's exit handler would wait for the stuck stream
    return code


def _login_name() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no USER/LOGNAME and no passwd entry (containers)
        raise AudioCaptureError("cannot tell who is speaking; give --speaker NAME") from None
