"""Where a word sits in the embedding map, the same in training and in the node (no ROS).

Why: a model shown words placed unlike the node places them learns the wrong thing. The
node decides when its utterance detector ends an utterance, ``hangover_ms`` after the
speech, with the audio up to that instant in hand; waiting for context after the word
would cost latency, so the model reads the ``embedding_frames`` newest embeddings whose
775 ms windows end at or before that instant (for 16, the 1.98 s that end there).
:func:`place_clip` shows a 1 s training or evaluation clip to the model that way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.speech_embedding import (
    MEL_HOP,
    STEP_SAMPLES,
    STFT_WINDOW,
    WINDOW_FRAMES,
    samples_for_embeddings,
)
from traj_cnn.runtime.utterance_detector import (
    FRAME_MS,
    DetectorConfig,
    Utterance,
    UtteranceDetector,
)

SAMPLE_RATE_HZ = 16000
CLIP_SAMPLES = 16000
PRE_S = 2.25
POST_S = 0.75
EVAL_BED_DBFS = -72.0
FILL_S = 1.5  # room floor appended to judge an utterance early (longer than any hangover)
WINDOW_SPAN = STFT_WINDOW + (WINDOW_FRAMES - 1) * MEL_HOP  # samples one embedding reads


@dataclasses.dataclass(frozen=True)
class WaveAugment:
    """Waveform augmentation of training placements (all off = the evaluation placement)."""

    gain_db: float = 0.0  # +- range, uniform
    noise_prob: float = 0.0  # chance of background noise over the whole stream
    snr_db: tuple[float, float] = (5.0, 30.0)
    speed_prob: float = 0.0
    speed_range: tuple[float, float] = (0.9, 1.1)

    def to_dict(self) -> dict[str, Any]:
        """Plain data for checkpoints."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WaveAugment:
        """Inverse of ``to_dict``."""
        values = dict(data)
        for key in ("snr_db", "speed_range"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


DEFAULT_AUGMENT = WaveAugment(gain_db=10.0, noise_prob=0.5, speed_prob=0.5)


def window_end_of_embedding(start: int) -> int:
    """Absolute index one past the last sample that an embedding starting at ``start``
    reads."""
    return start + WINDOW_SPAN


def span_ending_at(instant: int, embedding_frames: int, grid_offset: int) -> tuple[int, int]:
    """(begin, end) of the audio whose embeddings are the ``embedding_frames`` newest ones
    ending at or before ``instant``, the grid being ``grid_offset`` (0..1279) samples
    early: the last window ends at ``instant - grid_offset``."""
    end = instant - grid_offset
    return end - samples_for_embeddings(embedding_frames), end


def decision_grid_shifts(grids: int) -> tuple[int, ...]:
    """How many samples after the first grid each of a decision's ``grids`` grids
    starts: evenly spread over one 80 ms step."""
    return tuple(k * STEP_SAMPLES // grids for k in range(grids))


def decision_grid_offsets(grids: int) -> tuple[int, ...]:
    """The ``grid_offset`` of each grid of a decision when a clip is placed for
    evaluation: the first at half a step, as :func:`place_clip`, the others shifted as
    :func:`decision_grid_shifts` (a later grid's last window ends nearer the instant)."""
    return tuple((STEP_SAMPLES // 2 - shift) % STEP_SAMPLES
                 for shift in decision_grid_shifts(grids))


def span_audio(get, held_from: int, end: int, embedding_frames: int) -> np.ndarray:
    """The audio (float64, int16 scale) that the ``embedding_frames`` embeddings whose
    last window ends at ``end`` read, as ``place_clip`` gives it to training: ``get(a,
    b)`` returns the stream's samples [a, b), held from ``held_from``; where the stream
    is younger, the start is noise at the held audio's own floor, as in evaluation."""
    span = samples_for_embeddings(embedding_frames)
    held = np.asarray(get(max(held_from, end - span), end), dtype=np.float64)
    if held.size >= span:
        return held
    return np.concatenate([eval_bed(span - held.size, clip_floor_rms(held)), held])


def detection_instant(stream: np.ndarray, detector: DetectorConfig) -> int | None:
    """Sample index at which the node's detector ends the last utterance of ``stream``."""
    found = UtteranceDetector(detector).push(np.clip(np.rint(stream), -32768, 32767)
                                             .astype(np.int16))
    return decision_instant(found[-1], detector) if found else None


def decision_instant(utterance: Utterance, detector: DetectorConfig) -> int:
    """The sample index at which the detector ended ``utterance``: ``hangover_ms`` after
    its speech, or at its end when it was cut at ``max_utterance_ms``."""
    if utterance.truncated:
        return utterance.end
    hang = max(1, int(round(detector.hangover_ms / FRAME_MS))) * detector.frame_len
    return utterance.end + hang


def filled_decision(detector: UtteranceDetector, held_tail: np.ndarray
                    ) -> tuple[int, np.ndarray] | None:
    """Where ``detector`` would end its utterance in progress if the stream went on at the
    room's floor, and that fill: (decision instant, int16 samples from the detector's
    position to it). The floor is that of ``held_tail`` (the newest audio held, about
    2 s), filled as ``eval_bed``; ``detector`` itself is not changed. None when no
    utterance is in progress or it would not end within ``FILL_S``."""
    if not detector.active:
        return None
    twin = detector.fork()
    fill = np.clip(np.rint(eval_bed(int(FILL_S * SAMPLE_RATE_HZ),
                                    clip_floor_rms(np.asarray(held_tail, np.float64)))),
                   -32768, 32767).astype(np.int16)
    step = STEP_SAMPLES  # in 80 ms steps: the word ends within the first few, not 1.5 s
    for first in range(0, fill.size, step):
        ended = [u for u in twin.push(fill[first:first + step])
                 if u.start == detector.active_start]
        if ended:
            instant = decision_instant(ended[0], detector.config)
            return instant, fill[:max(0, instant - detector.position)]
        if not twin.active:
            return None
    return None


def _level(samples: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(samples)))) if samples.size else 0.0


def clip_floor_rms(clip: np.ndarray) -> float:
    """The clip's own noise floor, int16 scale: the 20th percentile of its 50 ms RMS
    levels (a quiet moment, but not a lucky dip in a fluctuating room noise)."""
    frames = clip[: clip.size // 800 * 800].reshape(-1, 800)
    if not frames.size:
        return 0.0
    return float(np.percentile(np.sqrt(np.square(frames).mean(axis=1)), 20))


def eval_bed(length: int, floor_rms: float | None = None) -> np.ndarray:
    """The fixed evaluation background: seeded white noise at the clip's own noise floor
    (``floor_rms``; a room's noise goes on before and after a word, so the detector's
    floor adapts to it), at least 1 LSB; at ``EVAL_BED_DBFS`` when no floor is given."""
    noise = np.random.default_rng(20201).standard_normal(length)
    if floor_rms is None:
        return noise * 32768.0 * 10.0 ** (EVAL_BED_DBFS / 20.0)
    return noise * max(1.0, floor_rms)


def _segment(bank: Sequence[np.ndarray], length: int, rng: np.random.Generator) -> np.ndarray:
    noise = bank[int(rng.integers(len(bank)))]
    if noise.size <= length:
        return np.resize(noise, length)
    start = int(rng.integers(0, noise.size - length))
    return noise[start:start + length]


def training_bed(length: int, floor_rms: float, bank: Sequence[np.ndarray],
                 rng: np.random.Generator) -> np.ndarray:
    """A drawn background: 5 % digital silence, else noise near the clip's own floor."""
    if rng.random() < 0.05 or not bank:
        return np.zeros(length)
    noise = _segment(bank, length, rng)
    if rng.random() < 0.5:
        noise = rng.standard_normal(length)
    target = max(1.0, floor_rms) * 10.0 ** rng.uniform(-0.5, 0.25)
    return noise * (target / max(_level(noise), 1e-9))


def place_clip(clip: np.ndarray, embedding_frames: int, detector: DetectorConfig,
               rng: np.random.Generator | None = None,
               augment: WaveAugment | None = None,
               bank: Sequence[np.ndarray] = (),
               grid_offset: int | None = None) -> tuple[np.ndarray, bool]:
    """The audio span (int16 scale, float32) the model reads for a 1 s ``clip``, and
    whether the detector fired on it. ``rng`` None = the deterministic evaluation
    placement; ``grid_offset`` (0..1279 samples) fixes where the 80 ms grid falls (drawn
    when training, half a step for evaluation when None).

    A training clip is 1 s. To show the model what the node will show it, the clip is put
    into a stream: ``PRE_S`` of background before it, ``POST_S`` after, the same detector
    (default thresholds) is run over that stream, and the map is taken ending at the
    instant it fires. The 80 ms embedding grid falls anywhere relative to that instant in a
    live stream; ``grid_offset`` (0..1279 samples, drawn per clip) places it. A clip in
    which the detector finds nothing (silence, a whisper) is cut at a drawn instant in the
    second after the clip starts.

    The background matters because the detector's floor follows it: a bed far quieter than
    the clip's own noise makes the whole clip look like speech (the detector then runs to
    its 1 s limit). For evaluation it is seeded white noise at the clip's own noise floor
    (the 20th percentile of its 50 ms levels) and the grid offset is half a step, so
    ``speech-hand eval`` is deterministic; for training (``augment``) a drawn bed (rarely
    digital silence, else generated or real background noise near the clip's own floor),
    plus gain, noise mixed into the whole stream and speed perturbation.
    """
    clip = np.asarray(clip, dtype=np.float64)
    if clip.ndim != 1:
        raise TrajCnnError(f"a clip is 1D, got shape {clip.shape}")
    pre = int(PRE_S * SAMPLE_RATE_HZ)
    post = int(POST_S * SAMPLE_RATE_HZ)
    training = rng is not None and augment is not None
    if training and augment.speed_prob and rng.random() < augment.speed_prob:
        import scipy.signal  # training only: the node need not load it

        factor = rng.uniform(*augment.speed_range)
        clip = scipy.signal.resample_poly(clip, 100, max(1, int(round(100 * factor))))
    length = pre + clip.size + post
    if training:
        stream = training_bed(length, clip_floor_rms(clip), bank, rng)
    else:
        stream = eval_bed(length, clip_floor_rms(clip))
    stream[pre:pre + clip.size] += clip
    if training:
        if augment.noise_prob and bank and rng.random() < augment.noise_prob:
            noise = _segment(bank, length, rng)
            speech = max(_level(clip), 1.0)
            snr = rng.uniform(*augment.snr_db)
            stream += noise * (speech / max(_level(noise), 1e-9)) * 10.0 ** (-snr / 20.0)
        if augment.gain_db:
            stream *= 10.0 ** (rng.uniform(-augment.gain_db, augment.gain_db) / 20.0)
    instant = detection_instant(stream, detector)
    fired = instant is not None
    if instant is None:
        base = pre + int(0.5 * SAMPLE_RATE_HZ)
        instant = base + (int(rng.integers(0, SAMPLE_RATE_HZ)) if rng is not None
                          else SAMPLE_RATE_HZ // 2)
    if grid_offset is not None and not 0 <= grid_offset < STEP_SAMPLES:
        raise TrajCnnError(f"grid_offset must be in 0..{STEP_SAMPLES - 1}, not {grid_offset}")
    if grid_offset is not None:
        offset = int(grid_offset)
    else:
        offset = int(rng.integers(0, STEP_SAMPLES)) if rng is not None else STEP_SAMPLES // 2
    begin, end = span_ending_at(min(instant, length), embedding_frames, offset)
    if begin < 0:
        stream = np.concatenate([np.zeros(-begin), stream])
        begin, end = 0, end - begin
    return np.clip(stream[begin:end], -32768, 32767).astype(np.float32), fired
