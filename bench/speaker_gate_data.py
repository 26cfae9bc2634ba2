"""The speaker-gate evaluation's data: speaker split, simulated room, embedding cache.

Shared by bench/speaker_cohort.py (which builds the cohort shipped in the package) and
bench/speaker_gate_eval.py (which must never score a cohort speaker), so that both use
the one split.

Split (fixed by SPLIT_SEED, independent of any evaluation seed): every speaker of the
folder with fewer than MIN_ENROLL_CLIPS clips cannot be enrolled with k = 5 and a held-out
trial, so goes to the cohort; of the others, COHORT_ENROLLABLE_SPEAKERS drawn at random go
to the cohort too (their voices make the cohort less thin), and the rest are dealt
alternately into the evaluation sets A and B (thresholds are chosen on one, reported on
the other). No speaker is in two of the three.

Simulated room (``--condition room``): every clip, user's and impostor's alike, is
convolved with one synthetic room impulse response (RT60 0.4 s, fixed seed), passed
through one band-limited "microphone" (2nd-order Butterworth 150 Hz - 6 kHz) and mixed
with the dataset's ``doing_the_dishes`` recording at 20 dB SNR (a random stretch per
clip, fixed seed). Crowd-sourced speakers each recorded on their own phone or laptop, so
the channel is part of what tells them apart; this takes that cue away.

Embeddings are cached per file, encoder and condition under --cache (default
~/.cache/speech_hand/speaker_gate, outside the repository) so a rerun costs seconds.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
try:
    import traj_cnn  # noqa: F401
except ImportError:  # run from a checkout without the colcon install sourced
    sys.path.insert(0, str(REPO / "src" / "traj_cnn"))

from traj_cnn.datasets.speech_commands import (  # noqa: E402
    SpeechCommandsFolder,
    load_waveforms,
    read_wav,
)

SPLIT_SEED = 18
MIN_ENROLL_CLIPS = 6
COHORT_ENROLLABLE_SPEAKERS = 30
COHORT_MAX_CLIPS = 10
CONDITIONS = ("clean", "room")
DEFAULT_CACHE = pathlib.Path("~/.cache/speech_hand/speaker_gate").expanduser()
ROOM_RT60_S = 0.4
ROOM_SNR_DB = 20.0
ROOM_NOISE = "doing_the_dishes.wav"
ROOM_BAND_HZ = (150.0, 6000.0)
RATE_HZ = 16000


def speaker_split(folder: SpeechCommandsFolder) -> dict[str, list[str]]:
    """{"cohort": [...], "A": [...], "B": [...]} speaker hashes, disjoint, sorted."""
    counts = collections.Counter(clip.speaker for clip in folder.clips)
    few = sorted(s for s, n in counts.items() if n < MIN_ENROLL_CLIPS)
    enrollable = sorted(s for s, n in counts.items() if n >= MIN_ENROLL_CLIPS)
    order = list(np.random.default_rng(SPLIT_SEED).permutation(enrollable))
    cohort = few + order[:COHORT_ENROLLABLE_SPEAKERS]
    rest = order[COHORT_ENROLLABLE_SPEAKERS:]
    return {"cohort": sorted(cohort), "A": sorted(rest[0::2]), "B": sorted(rest[1::2])}


@dataclasses.dataclass(frozen=True)
class Room:
    """One simulated room, microphone and noise (see the module docstring)."""

    rt60_s: float = ROOM_RT60_S
    band_hz: tuple[float, float] = ROOM_BAND_HZ
    noise: str = ROOM_NOISE
    snr_db: float = ROOM_SNR_DB
    rir_seed: int = 0
    noise_seed: int = 1


# The evaluation's room: every clip of the "room" condition goes through it.
TEST_ROOM = Room()
# Rooms for the cohort's augmented copies: other reverberation, microphones, noises and
# levels, and never the test room's noise recording or impulse response, so that a better
# same-room figure cannot come from having met the test room itself.
COHORT_ROOMS = (
    Room(0.25, (100.0, 7000.0), "running_tap.wav", 15.0, rir_seed=11, noise_seed=21),
    Room(0.6, (200.0, 5000.0), "exercise_bike.wav", 20.0, rir_seed=12, noise_seed=22),
    Room(0.35, (300.0, 3400.0), "pink_noise.wav", 25.0, rir_seed=13, noise_seed=23),
    Room(0.8, (120.0, 6500.0), "dude_miaowing.wav", 18.0, rir_seed=14, noise_seed=24),
    Room(0.45, (250.0, 7500.0), "white_noise.wav", 30.0, rir_seed=15, noise_seed=25),
    Room(0.3, (80.0, 4500.0), "running_tap.wav", 10.0, rir_seed=16, noise_seed=26),
)


def cohort_rows(clips: list, members: set[str], max_clips: int = COHORT_MAX_CLIPS
                ) -> list[int]:
    """Rows of ``clips`` (sorted by file name) that make the cohort: each member speaker's
    first ``max_clips``, so that no talkative speaker dominates the top-k."""
    taken: collections.Counter = collections.Counter()
    rows = []
    for row, clip in enumerate(clips):
        if clip.speaker in members and taken[clip.speaker] < max_clips:
            taken[clip.speaker] += 1
            rows.append(row)
    return rows


def cohort_matrix(clean: np.ndarray, rooms: np.ndarray | None) -> np.ndarray:
    """The cohort clips clean, then each clip once more through room (clip number % rooms).

    ``rooms``: rooms x clips x 256 (speaker_gate_data.cohort_room_embeddings), or None
    for the clean cohort alone.
    """
    if rooms is None:
        return clean
    turn = np.arange(len(clean))
    return np.concatenate([clean, rooms[turn % len(rooms), turn]])


def room_impulse_response(rt60_s: float = ROOM_RT60_S, seed: int = 0) -> np.ndarray:
    """A synthetic RIR: a direct path, then exponentially decaying noise (-60 dB at rt60)."""
    rng = np.random.default_rng(seed)
    n = int(rt60_s * RATE_HZ)
    t = np.arange(n) / RATE_HZ
    tail = rng.normal(0.0, 1.0, n) * 10.0 ** (-3.0 * t / rt60_s)
    tail[: int(0.003 * RATE_HZ)] = 0.0  # first reflections arrive after ~1 m of travel
    rir = 0.25 * tail / np.sqrt(np.sum(tail**2))
    rir[0] = 1.0
    return rir / np.sqrt(np.sum(rir**2))


def simulate_room(waveforms: np.ndarray, noise_folder: pathlib.Path, room: Room = TEST_ROOM
                  ) -> np.ndarray:
    """Every clip through the same room, microphone and noise (int16, same length)."""
    from scipy.signal import butter, fftconvolve, sosfilt

    rir = room_impulse_response(room.rt60_s, room.rir_seed)
    sos = butter(2, room.band_hz, btype="bandpass", fs=RATE_HZ, output="sos")
    noise_path = noise_folder / room.noise
    noise, rate = read_wav(noise_path)
    if rate != RATE_HZ:
        raise ValueError(f"{noise_path} is at {rate} Hz, expected {RATE_HZ}")
    noise = sosfilt(sos, noise.astype(np.float64))
    rng = np.random.default_rng(room.noise_seed)
    out = np.zeros_like(waveforms)
    length = waveforms.shape[1]
    for row, clip in enumerate(waveforms.astype(np.float64)):
        wet = sosfilt(sos, fftconvolve(clip, rir)[:length])
        start = int(rng.integers(0, noise.size - length))
        stretch = noise[start:start + length]
        # SNR against the speech's loud frames (the clip's 10 ms frames above its median).
        frames = wet.reshape(-1, 160)
        power = np.mean(frames**2, axis=1)
        speech_power = float(np.mean(power[power >= np.median(power)])) or 1.0
        noise_power = float(np.mean(stretch**2)) or 1.0
        mixed = wet + stretch * np.sqrt(speech_power / noise_power / 10 ** (room.snr_db / 10))
        out[row] = np.clip(np.rint(mixed), -32768, 32767)
    return out


def cached_embeddings(folder: SpeechCommandsFolder, setting: str, condition: str,
                      cache: pathlib.Path = DEFAULT_CACHE) -> tuple[list, np.ndarray, dict]:
    """(clips, embeddings clips x 256, encoder info) of every clip for SCHEME/PRECISION.

    Computed once per (data folder, setting, condition) and kept in ``cache``.
    """
    from traj_cnn.speaker.speaker_gate import SpeakerEncoder

    clips = sorted(folder.clips, key=lambda clip: clip.relative_name)
    names = [clip.relative_name for clip in clips]
    recipe = [str(folder.root.resolve()), *names]
    if condition == "room":  # a changed room is another cache entry
        recipe.append(repr((ROOM_RT60_S, ROOM_SNR_DB, ROOM_NOISE, ROOM_BAND_HZ)))
    key = hashlib.sha256("\n".join(recipe).encode()).hexdigest()[:12]
    scheme, _, precision = setting.partition("/")
    encoder = SpeakerEncoder(scheme, precision or "float32")
    path = cache / f"embeddings_{key}_{scheme}_{encoder.precision}_{condition}.npz"
    if path.is_file():
        stored = np.load(path)
        if list(stored["names"]) == names and str(stored["version"]) == encoder.version:
            return clips, stored["embeddings"], {"name": encoder.name,
                                                 "version": encoder.version}
    waveforms = load_waveforms(clips)
    if condition == "room":
        waveforms = simulate_room(waveforms, folder.root / "_background_noise_")
    elif condition != "clean":
        raise ValueError(f"condition must be one of {CONDITIONS}")
    embeddings = np.zeros((len(clips), 256), dtype=np.float32)
    encoder.load()
    for row, samples in enumerate(waveforms):
        embeddings[row] = encoder.embed(samples)
    cache.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".tmp.npz")
    np.savez(temporary, names=np.array(names), embeddings=embeddings,
             version=np.array(encoder.version))
    temporary.replace(path)
    return clips, embeddings, {"name": encoder.name, "version": encoder.version}



def cohort_room_embeddings(folder: SpeechCommandsFolder, clips: list, setting: str,
                           cache: pathlib.Path = DEFAULT_CACHE) -> np.ndarray:
    """Embeddings of ``clips`` through each of COHORT_ROOMS: rooms x clips x 256 (cached)."""
    from traj_cnn.speaker.speaker_gate import SpeakerEncoder

    scheme, _, precision = setting.partition("/")
    encoder = SpeakerEncoder(scheme, precision or "float32")
    names = [clip.relative_name for clip in clips]
    out = np.zeros((len(COHORT_ROOMS), len(clips), 256), dtype=np.float32)
    waveforms = None
    for index, room in enumerate(COHORT_ROOMS):
        recipe = [str(folder.root.resolve()), *names, repr(room)]
        key = hashlib.sha256("\n".join(recipe).encode()).hexdigest()[:12]
        path = cache / f"cohort_room_{key}_{scheme}_{encoder.precision}.npz"
        if path.is_file():
            stored = np.load(path)
            if list(stored["names"]) == names and str(stored["version"]) == encoder.version:
                out[index] = stored["embeddings"]
                continue
        if waveforms is None:
            waveforms = load_waveforms(clips)
            encoder.load()
        wet = simulate_room(waveforms, folder.root / "_background_noise_", room)
        for row, samples in enumerate(wet):
            out[index, row] = encoder.embed(samples)
        cache.mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(".tmp.npz")
        np.savez(temporary, names=np.array(names), embeddings=out[index],
                 version=np.array(encoder.version))
        temporary.replace(path)
    return out
