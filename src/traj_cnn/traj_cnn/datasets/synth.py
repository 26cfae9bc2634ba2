"""Make a Speech-Commands-layout corpus of one-second spoken words from offline TTS engines.

A new user has no recordings, so the project makes its own: espeak-ng (eight English accents
times ~90 voice variants), flite (kal16, awb, rms, slt) and festival (kal, ked, slt-HTS) say
the vocabulary words, a broad set of other words for the unknown class, and noise-only clips
for silence. Accuracy on *real* speakers is the goal, so every clip is varied the way real
recordings vary: native speaking rate and pitch, a vocal-tract-length warp (resampling that
moves formants and pitch together), onset inside the window, microphone band limits, room
reverb from a synthetic impulse response, additive noise at a random SNR (white, pink, brown,
or segments of real background recordings) and level.

The layout, the files beside the clips and why a run is deterministic:
:func:`synthesize_corpus`. What each clip records of how it was made (a sped-up or cropped
word, the human voice behind a synthetic speaker): docs/model.md#the-synthetic-corpus.
"""

from __future__ import annotations

import csv
import dataclasses
import fnmatch
import hashlib
import json
import math
import multiprocessing
import os
import re
import shutil
import subprocess
import tempfile
import wave
from collections import Counter
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np
from node_common.wav_file import WavFileError
from node_common.wav_file import read_wav as read_wav_frames
from scipy import signal

from traj_cnn.errors import TrajCnnError

SAMPLE_RATE_HZ = 16000
CLIP_SAMPLES = 16000
SILENCE_FOLDER = "_silence_"
MANIFEST_NAME = "synth_manifest.csv"
SPEAKERS_NAME = "synth_speakers.csv"
INFO_NAME = "synth_info.json"

# The default vocabulary's words (they drive the hand); kept here so this module stands alone.
VOCABULARY_WORDS: tuple[str, ...] = ("zero", "one", "two", "three", "four", "five", "on", "off")

# The other 27 Google Speech Commands (v2) words.
SPEECH_COMMANDS_OTHER_WORDS: tuple[str, ...] = (
    "yes", "no", "up", "down", "left", "right", "stop", "go",
    "six", "seven", "eight", "nine",
    "bed", "bird", "cat", "dog", "happy", "house", "marvin", "sheila", "tree", "wow",
    "backward", "forward", "follow", "learn", "visual",
)  # fmt: skip

# Common short words, many of them near the vocabulary (free/three, fine/five, hero/zero,
# own/on, of/off, gone/one). Exact homophones of a vocabulary word (won, to, too, for, fore)
# and "oh" (said for zero) are left out on purpose: the same sound with a different target
# would teach the model nothing but contradiction. test_synth pins this with espeak phonemes.
COMMON_OTHER_WORDS: tuple[str, ...] = (
    "hello", "hand", "open", "close", "water", "help", "hold", "grab", "move", "wait",
    "please", "thanks", "okay", "again", "cancel", "finger", "thumb", "fist", "ready", "start",
    "fine", "free", "fire", "hive", "dive", "wife", "hero", "zoo", "gone", "done",
    "run", "fun", "sun", "want", "toe", "tea", "tool", "tune", "door", "more",
    "floor", "own", "in", "an", "of", "if", "cough", "often", "ten", "twenty",
    "thirty", "fifty", "hundred", "yeah", "hey",
)  # fmt: skip

UNKNOWN_WORDS: tuple[str, ...] = SPEECH_COMMANDS_OTHER_WORDS + COMMON_OTHER_WORDS

# Never unknown words: they sound like (or, for "oh", stand for) a vocabulary word. espeak-ng
# tells "for"/"fore" from "four" (O@ vs o@), but flite/festival's CMU lexicon does not.
VOCABULARY_SOUNDALIKES: tuple[str, ...] = ("won", "to", "too", "for", "fore", "oh")

ENGINES: tuple[str, ...] = ("espeak", "flite", "festival")
ENGINE_BINARIES = {"espeak": "espeak-ng", "flite": "flite", "festival": "festival"}
ENGINE_DEBIAN_PACKAGES = {
    "espeak": "espeak-ng",
    "flite": "flite",
    "festival": "festival festvox-kallpc16k festvox-kdlpc16k festvox-us-slt-hts",
}

# espeak-ng's English accents (``espeak-ng --voices=en``, gmw/ files; the mb-* ones need
# MBROLA, which Debian does not ship in main).
ESPEAK_ENGLISH_VOICES: tuple[str, ...] = (
    "en-us", "en-gb", "en-gb-scotland", "en-gb-x-gbclan", "en-gb-x-rp", "en-gb-x-gbcwmd",
    "en-029", "en-us-nyc",
)  # fmt: skip

# espeak-ng 1.51 voice variants (``espeak-ng --voices=variant``, the name after ``!v/``);
# "" is the accent's own default. Left out: novelty effects that no human speaks like
# (Demonic, announcer, UniRobot, anikaRobot, Tweaky, robosoft*), the fast_test timing
# variant, and "Mr serious" (a space in its file name).
ESPEAK_VARIANTS: tuple[str, ...] = (
    "", "m1", "m2", "m3", "m4", "m5", "m6", "m7", "m8", "f1", "f2", "f3", "f4", "f5",
    "croak", "whisper", "whisperf", "klatt", "klatt2", "klatt3", "klatt4", "klatt5", "klatt6",
    "adam", "Alex", "Alicia", "Andrea", "Andy", "Annie", "AnxiousAndy", "antonio", "aunty",
    "belinda", "benjamin", "boris", "caleb", "david", "Denis", "Diogo", "ed", "edward",
    "edward2", "Gene", "Gene2", "grandma", "grandpa", "gustave", "Henrique", "Hugo", "iven",
    "iven2", "iven3", "iven4", "Jacky", "john", "kaukovalta", "Lee", "linda", "marcelo",
    "Marco", "Mario", "max", "Michael", "michel", "miguel", "Mike", "Nguyen", "norbert",
    "pablo", "paul", "pedro", "quincy", "RicishayMax", "RicishayMax2", "RicishayMax3", "rob",
    "robert", "sandro", "shelby", "steph", "steph2", "steph3", "Storm", "travis", "victor",
    "zac", "anika",
)  # fmt: skip

# flite's built-in voices (``flite -lv``) and the human recorded for each. "kal" (8 kHz) is
# the same speaker as kal16 and awb_time speaks only times of day, so both are left out.
FLITE_VOICES: dict[str, str] = {"kal16": "kal", "awb": "awb", "rms": "rms", "slt": "slt"}
# flite voices whose f0 model follows ``int_f0_target_mean`` (measured: rms and slt ignore it).
FLITE_PITCHABLE = frozenset({"kal16", "awb"})

# festival voices (Debian packages in ENGINE_DEBIAN_PACKAGES) and their human.
FESTIVAL_VOICES: dict[str, str] = {
    "kal_diphone": "kal",
    "ked_diphone": "ked",
    "cmu_us_slt_arctic_hts": "slt",
}
FESTIVAL_DIPHONE = frozenset({"kal_diphone", "ked_diphone"})

SILENCE_KINDS_SYNTHETIC: tuple[str, ...] = ("digital", "white", "pink", "brown")
NOISE_KINDS_SYNTHETIC: tuple[str, ...] = ("white", "pink", "brown")
SILENCE_GROUP_CLIPS = 5
UNIT_MAX_CLIPS = 16
MAX_SPEEDUP = 1.35
TTS_TIMEOUT_S = 60.0

_WORD_PATTERN = re.compile(r"^[a-z]+$")
CLIP_PATH = re.compile(r"^(?:[a-z]+|_silence_)/[0-9a-f]{8}_nohash_\d+\.wav$")


class SynthError(TrajCnnError):
    """A user-caused problem with a synthesis request; the message names the fix."""


@dataclasses.dataclass(frozen=True)
class Speaker:
    """One synthetic speaker: an engine, a voice of it and a variant (timbre) of that voice."""

    engine: str
    voice: str
    variant: str
    family: str

    @property
    def name(self) -> str:
        """Readable and unique: ``espeak-en-us-f3``, ``flite-slt-t2``."""
        parts = [self.engine, self.voice] + ([self.variant] if self.variant else [])
        return "-".join(parts)

    @property
    def speaker_id(self) -> str:
        """The token in file names (see speaker_id_for)."""
        return speaker_id_for(self.name)


def speaker_id_for(speaker_name: str) -> str:
    """The 8-hex-digit token used in file names; a digest, so stable and uniform for splits."""
    return hashlib.sha1(speaker_name.encode("utf-8")).hexdigest()[:8]


@dataclasses.dataclass(frozen=True)
class Variation:
    """Ranges of the per-clip variation (drawn uniformly; probabilities in [0, 1])."""

    noise_prob: float = 0.85  # the rest get a quiet floor only (see render_speech)
    snr_db: tuple[float, float] = (5.0, 35.0)
    real_noise_share: float = 0.5
    reverb_prob: float = 0.35
    rt60_s: tuple[float, float] = (0.15, 0.8)
    drr_db: tuple[float, float] = (-2.0, 12.0)
    peak_dbfs: tuple[float, float] = (-30.0, -1.0)
    highpass_prob: float = 0.5
    highpass_hz: tuple[float, float] = (60.0, 300.0)
    lowpass_prob: float = 0.4
    lowpass_hz: tuple[float, float] = (3400.0, 7600.0)
    warp_jitter: tuple[float, float] = (0.97, 1.03)
    rate_jitter: tuple[float, float] = (0.85, 1.15)


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Everything that determines a corpus; two equal configs make byte-identical corpora."""

    out_dir: Path
    seed: int = 0
    words: tuple[str, ...] = VOCABULARY_WORDS
    clips_per_word: int = 200
    unknown_words: tuple[str, ...] = UNKNOWN_WORDS
    unknown_clips_per_word: int = 30
    silence_clips: int = 200
    engines: tuple[str, ...] = ENGINES
    engine_weights: tuple[tuple[str, float], ...] = (("espeak", 2.0), ("flite", 1.0),
                                                     ("festival", 1.0))
    voice_patterns: tuple[str, ...] = ()
    max_speakers: int | None = None
    timbres_per_voice: int = 8
    noise_dir: Path | None = None
    variation: Variation = Variation()


@dataclasses.dataclass(frozen=True)
class ClipSpec:
    """One clip to make: what is said (or which noise), by whom, and its repetition index."""

    word: str
    category: str  # "vocabulary", "unknown" or "silence"
    speaker: Speaker
    repetition: int

    @property
    def relpath(self) -> str:
        """``<word>/<speaker_id>_nohash_<n>.wav``, the Speech Commands layout."""
        return f"{self.word}/{self.speaker.speaker_id}_nohash_{self.repetition}.wav"


@dataclasses.dataclass(frozen=True)
class CorpusSummary:
    """What a run made, for the command to print and the info file to keep."""

    out_dir: Path
    clips: int
    speakers: int
    per_category: dict[str, int]
    per_engine: dict[str, int]
    speedups: int
    crops: int
    missing_voices: tuple[str, ...]


# --------------------------------------------------------------------------------------------
# Speakers


def speaker_catalogue(engines: Sequence[str], timbres_per_voice: int) -> list[Speaker]:
    """Every speaker this module knows for the engines, before checking what is installed."""
    speakers: list[Speaker] = []
    for engine in engines:
        if engine == "espeak":
            speakers += [Speaker("espeak", voice, variant, f"espeak-{variant or 'default'}")
                         for voice in ESPEAK_ENGLISH_VOICES for variant in ESPEAK_VARIANTS]
        elif engine == "flite":
            speakers += [Speaker("flite", voice, f"t{t}", family)
                         for voice, family in FLITE_VOICES.items()
                         for t in range(timbres_per_voice)]
        elif engine == "festival":
            speakers += [Speaker("festival", voice, f"t{t}", family)
                         for voice, family in FESTIVAL_VOICES.items()
                         for t in range(timbres_per_voice)]
        else:
            raise SynthError(f"unknown engine '{engine}'; choose from {', '.join(ENGINES)}")
    return speakers


def _run_text(argv: Sequence[str]) -> str:
    result = subprocess.run(list(argv), capture_output=True, text=True, timeout=TTS_TIMEOUT_S,
                            check=False)
    return result.stdout + result.stderr


def missing_engine_binaries(engines: Iterable[str]) -> list[str]:
    """The engines whose program is not on PATH (tests skip on these)."""
    return [e for e in engines if shutil.which(ENGINE_BINARIES[e]) is None]


def installed_voices(engine: str) -> set[str]:
    """Voice (and, for espeak, variant) names the installed engine really has.

    Asked of the engine itself because espeak-ng silently falls back to its default voice
    for an unknown variant, which would give two "speakers" one voice.
    """
    if engine == "espeak":
        accents = set(re.findall(r"^\s*\d+\s+(\S+)", _run_text(["espeak-ng", "--voices=en"]),
                                 flags=re.MULTILINE))
        variants = set(re.findall(r"!v/(\S+)", _run_text(["espeak-ng", "--voices=variant"])))
        return {f"voice:{a}" for a in accents} | {f"variant:{v}" for v in variants}
    if engine == "flite":
        listing = _run_text(["flite", "-lv"])
        return set(listing.split(":", 1)[-1].split())
    if engine == "festival":
        listing = _run_text(["festival", "-b", "(print (voice.list))"])
        return set(listing.replace("(", " ").replace(")", " ").split())
    raise SynthError(f"unknown engine '{engine}'; choose from {', '.join(ENGINES)}")


def available_speakers(engines: Sequence[str], timbres_per_voice: int
                       ) -> tuple[list[Speaker], list[str]]:
    """The catalogue filtered to what is installed, and the names of what was missing."""
    missing_bins = missing_engine_binaries(engines)
    if missing_bins:
        packages = " ".join(ENGINE_DEBIAN_PACKAGES[e] for e in missing_bins)
        raise SynthError(f"engine(s) {', '.join(missing_bins)} not installed; "
                         f"run 'apt-get install {packages}' or drop them from --engines")
    have = {engine: installed_voices(engine) for engine in engines}
    kept: list[Speaker] = []
    missing: set[str] = set()
    for speaker in speaker_catalogue(engines, timbres_per_voice):
        names = have[speaker.engine]
        if speaker.engine == "espeak":
            wanted = [f"voice:{speaker.voice}"] + (
                [f"variant:{speaker.variant}"] if speaker.variant else [])
        else:
            wanted = [speaker.voice]
        absent = [w for w in wanted if w not in names]
        if absent:
            missing.update(f"{speaker.engine}:{w}" for w in absent)
        else:
            kept.append(speaker)
    return kept, sorted(missing)


def _stream_seed(seed: int, *key: str) -> np.random.SeedSequence:
    digest = hashlib.sha256("\x1f".join(key).encode("utf-8")).digest()
    words = [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4)]
    return np.random.SeedSequence(entropy=seed, spawn_key=tuple(words))


def _rng(seed: int, *key: str) -> np.random.Generator:
    return np.random.default_rng(_stream_seed(seed, *key))


def _weighted_round_robin(weights: dict[str, float], count: int) -> list[str]:
    """Smooth weighted round-robin: an even, deterministic interleaving in proportion."""
    total = sum(weights.values())
    current = {name: 0.0 for name in weights}
    order: list[str] = []
    for _ in range(count):
        for name, weight in weights.items():
            current[name] += weight
        pick = max(weights, key=lambda name: current[name])
        current[pick] -= total
        order.append(pick)
    return order


def select_speakers(config: SynthConfig, available: Sequence[Speaker]) -> list[Speaker]:
    """Apply --voices patterns and --max-speakers, keeping every engine represented."""
    pool = list(available)
    if config.voice_patterns:
        pool = [s for s in pool if any(fnmatch.fnmatchcase(s.name, p)
                                       for p in config.voice_patterns)]
        if not pool:
            examples = ", ".join(s.name for s in list(available)[:3])
            patterns = ",".join(config.voice_patterns)
            raise SynthError(f"no installed speaker matches --voices {patterns}; "
                             f"names look like {examples}")
    if config.max_speakers is None or config.max_speakers >= len(pool):
        return pool
    if config.max_speakers < 1:
        raise SynthError("--max-speakers must be at least 1")
    by_engine: dict[str, list[Speaker]] = {}
    for speaker in pool:
        by_engine.setdefault(speaker.engine, []).append(speaker)
    for engine, speakers in by_engine.items():
        order = _rng(config.seed, "speakers", engine).permutation(len(speakers))
        by_engine[engine] = [speakers[i] for i in order]
    weights = {e: w for e, w in _engine_weights(config).items() if e in by_engine}
    if not weights:
        raise SynthError("every selected engine has weight 0; fix --engine-weights")
    chosen: list[Speaker] = []
    taken = Counter[str]()
    credit = dict.fromkeys(weights, 0.0)
    while len(chosen) < config.max_speakers:
        live = {e: w for e, w in weights.items() if taken[e] < len(by_engine[e]) and w > 0}
        if not live:
            break
        for engine, weight in live.items():
            credit[engine] += weight
        engine = max(live, key=lambda name: credit[name])
        credit[engine] -= sum(live.values())
        chosen.append(by_engine[engine][taken[engine]])
        taken[engine] += 1
    return chosen


def _engine_weights(config: SynthConfig) -> dict[str, float]:
    given = dict(config.engine_weights)
    return {engine: float(given.get(engine, 1.0)) for engine in config.engines}


# --------------------------------------------------------------------------------------------
# Planning


def _check_words(words: Iterable[str], what: str) -> None:
    for word in words:
        if not _WORD_PATTERN.match(word):
            raise SynthError(f"{what} word '{word}' must be lower-case letters a-z only")


def plan_clips(config: SynthConfig, speakers: Sequence[Speaker]) -> list[ClipSpec]:
    """Deal each word's clips across engines (by weight) and, within an engine, across its
    speakers in a per-word shuffled cycle, so every speaker says many words, like a person."""
    _check_words(config.words, "vocabulary")
    _check_words(config.unknown_words, "unknown")
    overlap = set(config.words) & set(config.unknown_words)
    if overlap:
        raise SynthError(f"word(s) {', '.join(sorted(overlap))} are both vocabulary and unknown;"
                         " drop them from --unknown-words")
    if not speakers:
        raise SynthError("no speakers to synthesize with; check --engines and --voices")
    by_engine: dict[str, list[Speaker]] = {}
    for speaker in speakers:
        by_engine.setdefault(speaker.engine, []).append(speaker)
    weights = {e: w for e, w in _engine_weights(config).items() if e in by_engine and w > 0}
    if not weights:
        raise SynthError("every selected engine has weight 0; fix --engine-weights")
    specs: list[ClipSpec] = []
    jobs = [(w, "vocabulary", config.clips_per_word) for w in config.words]
    jobs += [(w, "unknown", config.unknown_clips_per_word) for w in config.unknown_words]
    for word, category, count in jobs:
        if count <= 0:
            continue
        rng = _rng(config.seed, "deal", word)
        cycles = {e: [by_engine[e][i] for i in rng.permutation(len(by_engine[e]))]
                  for e in sorted(by_engine)}
        dealt = Counter[str]()
        # Start each word's round-robin at a drawn phase, so that words with few clips
        # (one each, for a broad vocabulary) are still spread over the engines.
        period = min(16, int(round(sum(weights.values()) / min(weights.values()))))
        skip = int(rng.integers(0, max(1, period)))
        for engine in _weighted_round_robin(weights, count + skip)[skip:]:
            k = dealt[engine]
            dealt[engine] += 1
            cycle = cycles[engine]
            specs.append(ClipSpec(word, category, cycle[k % len(cycle)], k // len(cycle)))
    specs += plan_silence(config)
    paths = Counter(spec.relpath for spec in specs)
    if len(paths) != len(specs):  # a logic error, not a user's: the layout must be one-to-one
        raise AssertionError(f"clip paths collide: {[p for p, n in paths.items() if n > 1][:3]}")
    return specs


def silence_kinds(config: SynthConfig) -> tuple[str, ...]:
    """Noise kinds of the silence clips; real recordings only when a noise folder is given."""
    return SILENCE_KINDS_SYNTHETIC + (("real",) if config.noise_dir is not None else ())


def plan_silence(config: SynthConfig) -> list[ClipSpec]:
    """Silence clips cycle over the noise kinds; each "speaker" is a group of five clips of
    one kind, so a speaker-disjoint split still puts every kind on both sides."""
    kinds = silence_kinds(config)
    specs = []
    for i in range(config.silence_clips):
        kind = kinds[i % len(kinds)]
        within = i // len(kinds)
        speaker = Speaker("noise", kind, f"g{within // SILENCE_GROUP_CLIPS}", "noise")
        specs.append(ClipSpec(SILENCE_FOLDER, "silence", speaker, within % SILENCE_GROUP_CLIPS))
    return specs


# --------------------------------------------------------------------------------------------
# TTS


@dataclasses.dataclass(frozen=True)
class TtsRequest:
    """Engine-native parameters of one utterance (speed > 1 is faster than the voice's own)."""

    word: str
    speed: float
    pitch: float | None  # espeak 0-99; flite/festival target f0 mean in Hz; None: voice's own
    warp: float


def speaker_traits(speaker: Speaker) -> dict[str, float | None]:
    """A speaker's fixed timbre, derived from its name only (not the run seed) so that a
    speaker id always means the same voice. Timbre t0 of flite/festival is the voice as
    shipped; t1.. are vocal-tract-length (warp), rate and, where the engine can, pitch
    variations of it."""
    rng = _rng(0, "traits", speaker.name)
    warp = float(rng.uniform(0.86, 1.16))
    speed = float(rng.uniform(0.85, 1.18))
    f0_hz = float(rng.uniform(85.0, 170.0))
    if speaker.engine == "espeak":
        return {"warp": float(rng.uniform(0.92, 1.08)), "speed": speed,
                "pitch": float(rng.uniform(25.0, 75.0))}
    if speaker.variant == "t0":
        return {"warp": 1.0, "speed": 1.0, "pitch": None}
    pitchable = (speaker.engine == "flite" and speaker.voice in FLITE_PITCHABLE) or (
        speaker.engine == "festival" and speaker.voice in FESTIVAL_DIPHONE)
    return {"warp": warp, "speed": speed, "pitch": f0_hz if pitchable else None}


def draw_tts_request(spec: ClipSpec, rng: np.random.Generator, variation: Variation
                     ) -> TtsRequest:
    """The speaker's traits jittered for this clip (rate, pitch where native, warp)."""
    traits = speaker_traits(spec.speaker)
    speed = float(traits["speed"]) * float(rng.uniform(*variation.rate_jitter))
    warp = float(traits["warp"]) * float(rng.uniform(*variation.warp_jitter))
    pitch_jitter = float(rng.uniform(-1.0, 1.0))
    base_pitch = traits["pitch"]
    pitch: float | None
    if base_pitch is None:
        pitch = None
    elif spec.speaker.engine == "espeak":
        pitch = float(np.clip(round(base_pitch + 10.0 * pitch_jitter), 0, 99))
    else:
        pitch = round(base_pitch * (1.0 + 0.07 * pitch_jitter), 1)
    if spec.speaker.engine == "espeak":
        speed = round(175.0 * speed) / 175.0  # espeak takes whole words per minute
    return TtsRequest(spec.word, round(speed, 4), pitch, warp)


def read_wav(path: Path) -> tuple[np.ndarray, int]:
    """Mono 16-bit PCM WAV as float64 in [-1, 1] and its sample rate."""
    try:
        frames, rate = read_wav_frames(path)
    except WavFileError as error:
        raise SynthError(str(error)) from None
    if frames.dtype != np.int16:
        raise SynthError(f"{path} is not 16-bit PCM; convert it with sox first")
    samples = frames.astype(np.float64) / 32768.0
    return (samples[:, 0] if samples.shape[1] == 1 else samples.mean(axis=1)), rate


def write_wav(path: Path, samples: np.ndarray) -> None:
    """16 kHz mono int16 WAV with the plain 44-byte header Speech Commands files have."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with wave.open(str(path), "wb") as wav:
        wav.setnchannels(1)
        wav.setsampwidth(2)
        wav.setframerate(SAMPLE_RATE_HZ)
        wav.writeframes(np.asarray(samples, dtype="<i2").tobytes())


def _check_call(argv: Sequence[str], what: str) -> None:
    result = subprocess.run(list(argv), capture_output=True, text=True, timeout=TTS_TIMEOUT_S,
                            check=False)
    if result.returncode != 0:
        raise SynthError(f"{what} failed (exit {result.returncode}): {result.stderr.strip()[:300]};"
                         " check the engine with the same command by hand")


def synthesize_tts(speaker: Speaker, requests: Sequence[TtsRequest], work_dir: Path
                   ) -> list[tuple[np.ndarray, int]]:
    """Raw engine output for each request (festival says a whole batch in one process,
    since its start-up costs ten utterances)."""
    paths = [work_dir / f"tts_{i}.wav" for i in range(len(requests))]
    if speaker.engine == "espeak":
        voice = speaker.voice + (f"+{speaker.variant}" if speaker.variant else "")
        for request, path in zip(requests, paths, strict=True):
            argv = ["espeak-ng", "-v", voice, "-s", str(round(175.0 * request.speed)),
                    "-p", str(int(request.pitch if request.pitch is not None else 50)),
                    "-w", str(path), request.word]
            _check_call(argv, f"espeak-ng voice {voice}")
    elif speaker.engine == "flite":
        for request, path in zip(requests, paths, strict=True):
            argv = ["flite", "-voice", speaker.voice,
                    "--setf", f"duration_stretch={1.0 / request.speed:.4f}"]
            if request.pitch is not None:
                argv += ["--setf", f"int_f0_target_mean={request.pitch:.1f}"]
            argv += ["-t", request.word, "-o", str(path)]
            _check_call(argv, f"flite voice {speaker.voice}")
    elif speaker.engine == "festival":
        script = [f"(voice_{speaker.voice})"]
        for request, path in zip(requests, paths, strict=True):
            if speaker.voice in FESTIVAL_DIPHONE:
                script.append(f"(Parameter.set 'Duration_Stretch {1.0 / request.speed:.4f})")
                if request.pitch is not None:
                    script.append(
                        f"(set! int_lr_params '((target_f0_mean {request.pitch:.1f}) "
                        f"(target_f0_std {0.14 * request.pitch:.1f}) (model_f0_mean 170) "
                        "(model_f0_std 34)))")
            else:  # HTS ignores Duration_Stretch; its engine takes a speed factor "-r"
                script.append(
                    f"(set! hts_engine_params (append {speaker.voice}::hts_engine_params "
                    f"(list '(\"-r\" {request.speed:.4f}))))")
            script.append(f"(utt.save.wave (utt.synth (Utterance Text \"{request.word}\")) "
                          f"\"{path}\" 'riff)")
        script_path = work_dir / "batch.scm"
        script_path.write_text("\n".join(script) + "\n", encoding="utf-8")
        _check_call(["festival", "-b", str(script_path)], f"festival voice {speaker.voice}")
    else:
        raise SynthError(f"unknown engine '{speaker.engine}'")
    outputs = []
    for request, path in zip(requests, paths, strict=True):
        if not path.exists():
            raise SynthError(f"{speaker.name} wrote no audio for '{request.word}'; run the "
                             "engine by hand to see why")
        outputs.append(read_wav(path))
    return outputs


# --------------------------------------------------------------------------------------------
# Signal processing


def trim_silence(samples: np.ndarray, rate_hz: int, floor_db: float = -40.0,
                 pad_ms: float = 20.0) -> np.ndarray:
    """Cut the engine's leading/trailing silence: keep from the first to the last 10 ms frame
    within floor_db of the loudest, plus pad_ms each side, so onset placement is ours."""
    frame = max(1, int(rate_hz * 0.01))
    count = len(samples) // frame
    if count == 0 or np.max(np.abs(samples)) < 1e-4:
        raise SynthError("the engine produced silence; run it by hand to check the voice")
    frames = samples[:count * frame].reshape(count, frame)
    rms = np.sqrt(np.mean(frames ** 2, axis=1))
    active = np.flatnonzero(rms >= rms.max() * 10.0 ** (floor_db / 20.0))
    pad = int(rate_hz * pad_ms / 1000.0)
    start = max(0, active[0] * frame - pad)
    stop = min(len(samples), (active[-1] + 1) * frame + pad)
    return samples[start:stop]


def _ratio(value: float) -> Fraction:
    return Fraction(value).limit_denominator(1000)


def warp_resample(samples: np.ndarray, rate_hz: int, warp: float) -> tuple[np.ndarray, float]:
    """Resample to 16 kHz as if the source had been recorded at rate_hz * warp: every
    frequency (formants and pitch) scales by warp and the duration by 1/warp, which is the
    vocal-tract-length / speed perturbation of speech recognition. Returns the audio and
    the warp actually applied (the rational resampling ratio rounds it)."""
    ratio = _ratio(SAMPLE_RATE_HZ / (rate_hz * warp))
    out = signal.resample_poly(samples, ratio.numerator, ratio.denominator)
    return out, SAMPLE_RATE_HZ / (rate_hz * float(ratio))


def fit_to_window(samples: np.ndarray, window: int = CLIP_SAMPLES
                  ) -> tuple[np.ndarray, str, float, float]:
    """Make a word fit the 1 s window: speed it up by resampling up to MAX_SPEEDUP, and crop
    the end (with a 10 ms fade) beyond that. Returns audio, "none"/"speedup"/"speedup+crop",
    the speed-up factor and the cropped milliseconds, all recorded in the manifest."""
    if len(samples) <= window:
        return samples, "none", 1.0, 0.0
    wanted = len(samples) / window
    ratio = _ratio(1.0 / min(wanted, MAX_SPEEDUP))
    out = signal.resample_poly(samples, ratio.numerator, ratio.denominator)
    factor = 1.0 / float(ratio)
    if len(out) <= window:
        return out, "speedup", factor, 0.0
    cropped_ms = 1000.0 * (len(out) - window) / SAMPLE_RATE_HZ
    out = out[:window].copy()
    fade = int(0.01 * SAMPLE_RATE_HZ)
    out[-fade:] *= np.linspace(1.0, 0.0, fade)
    return out, "speedup+crop", factor, cropped_ms


def synthetic_rir(rng: np.random.Generator, rt60_s: float, drr_db: float) -> np.ndarray:
    """A room impulse response: the direct path, then exponentially decaying noise (60 dB
    over rt60_s) after a 2-15 ms pre-delay, its energy drr_db below the direct path."""
    length = int(rt60_s * SAMPLE_RATE_HZ) + 1
    t_s = np.arange(length) / SAMPLE_RATE_HZ
    tail = rng.standard_normal(length) * np.exp(-6.908 * t_s / rt60_s)
    predelay = int(rng.uniform(0.002, 0.015) * SAMPLE_RATE_HZ)
    tail[:predelay] = 0.0
    tail *= math.sqrt(10.0 ** (-drr_db / 10.0) / max(float(np.sum(tail ** 2)), 1e-12))
    tail[0] = 1.0
    return tail


def colored_noise(rng: np.random.Generator, kind: str, count: int) -> np.ndarray:
    """Unit-RMS white, pink (1/f power) or brown (1/f^2 power) noise."""
    white = rng.standard_normal(count)
    if kind == "white":
        noise = white
    else:
        spectrum = np.fft.rfft(white)
        freqs = np.fft.rfftfreq(count, 1.0 / SAMPLE_RATE_HZ)
        freqs[0] = freqs[1]
        exponent = {"pink": 0.5, "brown": 1.0}[kind]
        noise = np.fft.irfft(spectrum / freqs ** exponent, n=count)
    return noise / max(float(np.sqrt(np.mean(noise ** 2))), 1e-12)


_NOISE_BANK: dict[str, list[tuple[str, np.ndarray]]] = {}


def noise_bank(noise_dir: Path) -> list[tuple[str, np.ndarray]]:
    """The folder's WAVs at 16 kHz, sorted by name (cached per process)."""
    key = str(noise_dir)
    if key not in _NOISE_BANK:
        bank = []
        for path in sorted(noise_dir.glob("*.wav")):
            samples, rate = read_wav(path)
            if rate != SAMPLE_RATE_HZ:
                ratio = _ratio(SAMPLE_RATE_HZ / rate)
                samples = signal.resample_poly(samples, ratio.numerator, ratio.denominator)
            if len(samples) > 0 and np.max(np.abs(samples)) > 0:
                bank.append((path.name, samples))
        if not bank:
            raise SynthError(f"--noise-dir {noise_dir} holds no usable .wav files; point it at "
                             "a folder of noise recordings (e.g. Speech Commands' "
                             "_background_noise_) or leave it out")
        _NOISE_BANK[key] = bank
    return _NOISE_BANK[key]


def real_noise(rng: np.random.Generator, noise_dir: Path, count: int
               ) -> tuple[np.ndarray, str, float]:
    """A unit-RMS segment of a real recording, its file name and offset in seconds."""
    bank = noise_bank(noise_dir)
    name, samples = bank[int(rng.integers(len(bank)))]
    if len(samples) < count:
        samples = np.tile(samples, count // len(samples) + 1)
    offset = int(rng.integers(0, len(samples) - count + 1))
    segment = samples[offset:offset + count]
    rms = float(np.sqrt(np.mean(segment ** 2)))
    if rms < 1e-9:
        segment = rng.standard_normal(count)
        rms = float(np.sqrt(np.mean(segment ** 2)))
    return segment / rms, name, offset / SAMPLE_RATE_HZ


def _microphone(rng: np.random.Generator, audio: np.ndarray, variation: Variation,
                row: dict[str, str]) -> np.ndarray:
    """Band limits of cheap microphones and phone-like channels."""
    row["highpass_hz"] = row["lowpass_hz"] = ""
    if rng.uniform() < variation.highpass_prob:
        cutoff = float(rng.uniform(*variation.highpass_hz))
        sos = signal.butter(2, cutoff, btype="highpass", fs=SAMPLE_RATE_HZ, output="sos")
        audio = signal.sosfilt(sos, audio)
        row["highpass_hz"] = f"{cutoff:.0f}"
    if rng.uniform() < variation.lowpass_prob:
        cutoff = float(rng.uniform(*variation.lowpass_hz))
        sos = signal.butter(4, cutoff, btype="lowpass", fs=SAMPLE_RATE_HZ, output="sos")
        audio = signal.sosfilt(sos, audio)
        row["lowpass_hz"] = f"{cutoff:.0f}"
    return audio


def _to_int16(rng: np.random.Generator, audio: np.ndarray, peak_dbfs: tuple[float, float],
              row: dict[str, str]) -> np.ndarray:
    level_dbfs = float(rng.uniform(*peak_dbfs))
    peak = float(np.max(np.abs(audio)))
    scale = 10.0 ** (level_dbfs / 20.0) * 32767.0 / max(peak, 1e-12)
    row["peak_dbfs"] = f"{level_dbfs:.2f}"
    return np.clip(np.round(audio * scale), -32768, 32767).astype(np.int16)


MANIFEST_FIELDS: tuple[str, ...] = (
    "path", "word", "category", "speaker_id", "speaker", "engine", "voice", "variant",
    "voice_family", "repetition", "native_speed", "native_pitch", "tts_rate_hz", "tts_ms",
    "trimmed_ms", "warp", "fit", "fit_speedup", "cropped_ms", "speech_ms", "onset_ms",
    "reverb_rt60_s", "reverb_drr_db", "highpass_hz", "lowpass_hz", "noise_kind", "noise_file",
    "noise_offset_s", "snr_db", "peak_dbfs",
)  # fmt: skip


def _base_row(spec: ClipSpec) -> dict[str, str]:
    row = dict.fromkeys(MANIFEST_FIELDS, "")
    row.update(path=spec.relpath, word=spec.word, category=spec.category,
               speaker_id=spec.speaker.speaker_id, speaker=spec.speaker.name,
               engine=spec.speaker.engine, voice=spec.speaker.voice,
               variant=spec.speaker.variant, voice_family=spec.speaker.family,
               repetition=str(spec.repetition))
    return row


def render_speech(spec: ClipSpec, request: TtsRequest, raw: np.ndarray, raw_rate_hz: int,
                  rng: np.random.Generator, config: SynthConfig
                  ) -> tuple[np.ndarray, dict[str, str]]:
    """Engine output -> the finished 1 s int16 clip and its manifest row."""
    variation = config.variation
    row = _base_row(spec)
    row.update(native_speed=f"{request.speed:.4f}",
               native_pitch="" if request.pitch is None else f"{request.pitch:g}",
               tts_rate_hz=str(raw_rate_hz), tts_ms=f"{1000.0 * len(raw) / raw_rate_hz:.1f}")
    trimmed = trim_silence(raw, raw_rate_hz)
    row["trimmed_ms"] = f"{1000.0 * (len(raw) - len(trimmed)) / raw_rate_hz:.1f}"
    speech, warp = warp_resample(trimmed, raw_rate_hz, request.warp)
    speech, fit, speedup, cropped_ms = fit_to_window(speech)
    row.update(warp=f"{warp:.4f}", fit=fit, fit_speedup=f"{speedup:.4f}",
               cropped_ms=f"{cropped_ms:.1f}",
               speech_ms=f"{1000.0 * len(speech) / SAMPLE_RATE_HZ:.1f}")
    onset = int(rng.integers(0, CLIP_SAMPLES - len(speech) + 1))
    row["onset_ms"] = f"{1000.0 * onset / SAMPLE_RATE_HZ:.1f}"
    fade = min(len(speech) // 4, int(0.005 * SAMPLE_RATE_HZ))
    if fade > 0:  # no clicks where the engine's own floor was cut
        ramp = np.linspace(0.0, 1.0, fade)
        speech = speech.copy()
        speech[:fade] *= ramp
        speech[-fade:] *= ramp[::-1]
    audio = np.zeros(CLIP_SAMPLES)
    audio[onset:onset + len(speech)] = speech / max(float(np.max(np.abs(speech))), 1e-12)
    if rng.uniform() < variation.reverb_prob:
        rt60_s = float(rng.uniform(*variation.rt60_s))
        drr_db = float(rng.uniform(*variation.drr_db))
        audio = signal.fftconvolve(audio, synthetic_rir(rng, rt60_s, drr_db))[:CLIP_SAMPLES]
        row.update(reverb_rt60_s=f"{rt60_s:.3f}", reverb_drr_db=f"{drr_db:.2f}")
    audio = _microphone(rng, audio, variation, row)
    # Every clip gets noise: without it the window outside the word would be digital zeros,
    # which no microphone makes and a model could learn as a "synthetic" cue. The "floor"
    # kind is a quiet white floor 30-42 dB under the speech: no quieter, because the engines'
    # own residual floor inside the word is about 40 dB down, and a floor below it would
    # leave a box around the word in the spectrogram that real recordings never show.
    if rng.uniform() < variation.noise_prob:
        snr_db = float(rng.uniform(*variation.snr_db))
        if config.noise_dir is not None and rng.uniform() < variation.real_noise_share:
            noise, name, offset_s = real_noise(rng, config.noise_dir, CLIP_SAMPLES)
            row.update(noise_kind="real", noise_file=name, noise_offset_s=f"{offset_s:.3f}")
        else:
            kind = NOISE_KINDS_SYNTHETIC[int(rng.integers(len(NOISE_KINDS_SYNTHETIC)))]
            noise = colored_noise(rng, kind, CLIP_SAMPLES)
            row["noise_kind"] = kind
    else:
        snr_db = float(rng.uniform(30.0, 42.0))
        noise = colored_noise(rng, "white", CLIP_SAMPLES)
        row["noise_kind"] = "floor"
    active = audio[onset:onset + len(speech)]
    speech_rms = float(np.sqrt(np.mean(active ** 2)))
    audio = audio + noise * speech_rms * 10.0 ** (-snr_db / 20.0)
    row["snr_db"] = f"{snr_db:.2f}"
    return _to_int16(rng, audio, variation.peak_dbfs, row), row


def render_silence(spec: ClipSpec, rng: np.random.Generator, config: SynthConfig
                   ) -> tuple[np.ndarray, dict[str, str]]:
    """A noise-only clip: near-digital silence, coloured noise or a real recording."""
    row = _base_row(spec)
    kind = spec.speaker.voice
    row["noise_kind"] = kind
    if kind == "digital":
        level_dbfs = float(rng.uniform(-90.0, -70.0))
        audio = rng.standard_normal(CLIP_SAMPLES) * 10.0 ** (level_dbfs / 20.0) * 32767.0
        row["peak_dbfs"] = f"{level_dbfs:.2f}"
        return np.clip(np.round(audio), -32768, 32767).astype(np.int16), row
    if kind == "real":
        if config.noise_dir is None:
            raise SynthError("a 'real' silence clip needs --noise-dir")
        audio, name, offset_s = real_noise(rng, config.noise_dir, CLIP_SAMPLES)
        row.update(noise_file=name, noise_offset_s=f"{offset_s:.3f}")
        peak = (-45.0, -3.0)
    else:
        audio = colored_noise(rng, kind, CLIP_SAMPLES)
        peak = (-60.0, -10.0)
    audio = _microphone(rng, audio, config.variation, row)
    return _to_int16(rng, audio, peak, row), row


def render_unit(config: SynthConfig, specs: Sequence[ClipSpec]) -> list[dict[str, str]]:
    """Make and write a batch of clips of one speaker; returns their manifest rows."""
    rngs = [_rng(config.seed, "clip", spec.relpath) for spec in specs]
    rows = []
    speaker = specs[0].speaker
    if speaker.engine == "noise":
        for spec, rng in zip(specs, rngs, strict=True):
            clip, row = render_silence(spec, rng, config)
            write_wav(config.out_dir / spec.relpath, clip)
            rows.append(row)
        return rows
    requests = [draw_tts_request(spec, rng, config.variation)
                for spec, rng in zip(specs, rngs, strict=True)]
    with tempfile.TemporaryDirectory(prefix="speech-hand-synth-") as work:
        raws = synthesize_tts(speaker, requests, Path(work))
    for spec, request, (raw, rate), rng in zip(specs, requests, raws, rngs, strict=True):
        try:
            clip, row = render_speech(spec, request, raw, rate, rng, config)
        except SynthError as error:
            raise SynthError(f"{spec.speaker.name} saying '{spec.word}': {error}") from error
        write_wav(config.out_dir / spec.relpath, clip)
        rows.append(row)
    return rows


def _render_unit_job(job: tuple[SynthConfig, list[ClipSpec]]) -> list[dict[str, str]]:
    return render_unit(*job)


def make_units(specs: Sequence[ClipSpec]) -> list[list[ClipSpec]]:
    """Batches of one speaker's clips (festival says each batch in one process)."""
    by_speaker: dict[Speaker, list[ClipSpec]] = {}
    for spec in specs:
        by_speaker.setdefault(spec.speaker, []).append(spec)
    units = []
    for speaker_specs in by_speaker.values():
        for start in range(0, len(speaker_specs), UNIT_MAX_CLIPS):
            units.append(speaker_specs[start:start + UNIT_MAX_CLIPS])
    return units


# --------------------------------------------------------------------------------------------
# The corpus


def prepare_out_dir(out_dir: Path, overwrite: bool) -> None:
    """Refuse to mix corpora or to delete anything that is not a corpus made here."""
    if out_dir.exists() and not out_dir.is_dir():
        raise SynthError(f"--out {out_dir} is a file; give a folder")
    if not out_dir.exists() or not any(out_dir.iterdir()):
        out_dir.mkdir(parents=True, exist_ok=True)
        return
    manifest = out_dir / MANIFEST_NAME
    if not manifest.exists():
        raise SynthError(f"{out_dir} is not empty and holds no {MANIFEST_NAME}; choose an "
                         "empty or new --out folder (a run that failed midway leaves clips "
                         "without a manifest: delete that folder by hand)")
    if not overwrite:
        raise SynthError(f"{out_dir} already holds a corpus; pass --overwrite to replace it or "
                         "choose another --out")
    with manifest.open(newline="", encoding="utf-8") as handle:
        for row in csv.DictReader(handle):
            if CLIP_PATH.match(row.get("path") or ""):  # never follow a path out of the corpus
                (out_dir / row["path"]).unlink(missing_ok=True)
    for name in (MANIFEST_NAME, SPEAKERS_NAME, INFO_NAME):
        (out_dir / name).unlink(missing_ok=True)
    for folder in sorted(out_dir.iterdir()):
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def engine_versions(engines: Iterable[str]) -> dict[str, str]:
    """The engines' own version lines, kept in synth_info.json: output depends on them."""
    argv = {"espeak": ["espeak-ng", "--version"], "flite": ["flite", "--version"],
            "festival": ["festival", "--version"]}
    versions = {}
    for engine in engines:
        text = _run_text(argv[engine]).strip().splitlines()
        versions[engine] = next((line.strip() for line in text if "ersion" in line or ":" in line),
                                "unknown")
    return versions


def _config_dict(config: SynthConfig) -> dict[str, object]:
    data = dataclasses.asdict(config)
    del data["out_dir"]  # where the corpus lies is not part of it: moved copies stay identical
    data["noise_dir"] = None if config.noise_dir is None else str(config.noise_dir)
    return data


def synthesize_corpus(config: SynthConfig, jobs: int = 1, overwrite: bool = False,
                      progress: bool = False) -> CorpusSummary:
    """Make the whole corpus under config.out_dir.

    Layout (the Speech Commands one, so its speaker-disjoint split applies):
    ``<out>/<word>/<speaker_id>_nohash_<n>.wav``, 16 kHz mono int16, exactly 16000
    samples. A speaker is engine + voice + variant (``espeak-en-us-f3``, ``flite-slt-t2``);
    its id is the first 8 hex digits of the SHA-1 of that name, so it is stable across
    runs, seeds and machines. Noise-only clips live in ``<out>/_silence_/`` (speaker
    ``noise-<kind>-g<k>``: groups of five clips, so a split spreads them). The trainer
    must treat ``_silence_`` as a non-vocabulary folder (target: relaxed hand), not skip
    it as Speech Commands loaders skip ``_background_noise_``.

    Beside the clips: ``synth_manifest.csv`` (one row per clip with every generation
    parameter), ``synth_speakers.csv`` (speaker id -> name, engine, voice, variant, voice
    family) and ``synth_info.json`` (the configuration, engine versions and counts).

    Determinism: each clip draws its parameters from its own generator, seeded from the
    run seed and the clip's path, and the TTS engines are deterministic, so the same seed
    gives byte-identical files whatever the number of worker processes.
    """
    if jobs < 1:
        raise SynthError("--jobs must be at least 1")
    _check_config(config)
    available, missing = available_speakers(config.engines, config.timbres_per_voice)
    speakers = select_speakers(config, available)
    ids = Counter(s.speaker_id for s in speakers)
    clash = [i for i, n in ids.items() if n > 1]
    if clash:
        raise SynthError(f"speaker id clash on {clash}; rename a speaker")
    specs = plan_clips(config, speakers)
    prepare_out_dir(config.out_dir, overwrite)
    rows = _render_all(config, make_units(specs), len(specs), jobs, progress)
    rows.sort(key=lambda row: row["path"])
    write_manifest(config.out_dir / MANIFEST_NAME, rows)
    _write_speakers(config.out_dir / SPEAKERS_NAME, {spec.speaker for spec in specs}, rows)
    summary = CorpusSummary(
        out_dir=config.out_dir, clips=len(rows),
        speakers=len({row["speaker"] for row in rows if row["category"] != "silence"}),
        per_category=dict(sorted(Counter(row["category"] for row in rows).items())),
        per_engine=dict(sorted(Counter(row["engine"] for row in rows).items())),
        speedups=sum(row["fit"] == "speedup" for row in rows),
        crops=sum(row["fit"] == "speedup+crop" for row in rows),
        missing_voices=tuple(missing))
    info = {"config": _config_dict(config), "engine_versions": engine_versions(config.engines),
            "debian_packages": {e: ENGINE_DEBIAN_PACKAGES[e] for e in config.engines},
            "clips": summary.clips, "speakers": summary.speakers,
            "per_category": summary.per_category, "per_engine": summary.per_engine,
            "per_word": dict(sorted(Counter(row["word"] for row in rows).items())),
            "fit_speedup": summary.speedups, "fit_crop": summary.crops,
            "missing_voices": list(missing)}
    (config.out_dir / INFO_NAME).write_text(json.dumps(info, indent=2, sort_keys=True) + "\n",
                                            encoding="utf-8")
    return summary


def _check_config(config: SynthConfig) -> None:
    """Refuse unknown engines, negative counts and a bad noise folder before any work."""
    unknown = [e for e in config.engines if e not in ENGINES]
    if unknown or not config.engines:
        raise SynthError(f"unknown or no engine(s) {', '.join(unknown)}; choose from "
                         f"{','.join(ENGINES)}")
    for name, count in (("--clips-per-word", config.clips_per_word),
                        ("--unknown-clips-per-word", config.unknown_clips_per_word),
                        ("--silence-clips", config.silence_clips)):
        if count < 0:
            raise SynthError(f"{name} must be 0 or more")
    if config.noise_dir is not None:
        noise_bank(config.noise_dir)  # fail early, in this process, on a bad folder


def _render_all(config: SynthConfig, units: list, total: int, jobs: int,
                progress: bool) -> list[dict[str, str]]:
    """Every unit's manifest rows, rendered here or by ``jobs`` worker processes."""
    from tqdm import tqdm

    rows: list[dict[str, str]] = []
    bar = tqdm(total=total, unit="clip", disable=not progress, desc="synth")
    if jobs == 1:
        for unit in units:
            rows += render_unit(config, unit)
            bar.update(len(unit))
    else:
        context = multiprocessing.get_context("spawn")
        with context.Pool(jobs) as pool:
            for unit_rows in pool.imap_unordered(_render_unit_job,
                                                 [(config, unit) for unit in units]):
                rows += unit_rows
                bar.update(len(unit_rows))
    bar.close()
    return rows


def _write_speakers(path: Path, speakers: set, rows: list[dict[str, str]]) -> None:
    """``synth_speakers.csv``: each speaker's id, name, engine, voice and clip count."""
    clips_per_speaker = Counter(row["speaker"] for row in rows)
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(["speaker_id", "speaker", "engine", "voice", "variant", "voice_family",
                         "clips"])
        for speaker in sorted(speakers, key=lambda s: s.speaker_id):
            writer.writerow([speaker.speaker_id, speaker.name, speaker.engine, speaker.voice,
                             speaker.variant, speaker.family, clips_per_speaker[speaker.name]])


def write_manifest(path: Path, rows: Sequence[dict[str, str]]) -> None:
    """One CSV row per clip, sorted by path, with every generation parameter."""
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=MANIFEST_FIELDS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


def default_jobs() -> int:
    """The cores this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))
