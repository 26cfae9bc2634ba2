"""Energy-based utterance detection for the streaming node (no ROS).

Why energy and not a learned VAD: a spoken command to the hand is short, close to the
microphone and much louder than the background; an adaptive noise floor with
hysteresis finds it in microseconds per frame, and every decision is explainable in
the debug topic (frame level, floor, thresholds). The rule is :class:`UtteranceDetector`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FRAME_MS = 10


@dataclass
class DetectorConfig:
    """Thresholds of the detector; the defaults suit a close-talking microphone."""

    sample_rate: int = 16000
    start_db: float = 12.0
    end_db: float = 6.0
    min_level_dbfs: float = -50.0
    start_frames: int = 3
    hangover_ms: float = 250.0
    min_utterance_ms: float = 120.0
    max_utterance_ms: float = 1000.0
    floor_rise_per_s_db: float = 6.0  # how fast the floor may follow a louder background
    steady_spread_db: float = 3.0  # a max-length sound this flat is noise, not a word

    @property
    def frame_len(self) -> int:
        """Samples per analysis frame."""
        return self.sample_rate * FRAME_MS // 1000


@dataclass
class Utterance:
    """A detected utterance, by absolute sample index of the stream."""

    start: int
    end: int
    peak_dbfs: float
    mean_dbfs: float
    floor_dbfs: float
    truncated: bool  # ended because it reached max_utterance_ms


def frame_level_dbfs(frame: np.ndarray) -> float:
    """RMS level of an int16 frame in dB relative to full scale."""
    x = frame.astype(np.float64) / 32768.0
    rms = float(np.sqrt(np.mean(x * x))) if x.size else 0.0
    return 20.0 * np.log10(max(rms, 1e-7))


class UtteranceDetector:
    """Feed samples with :meth:`push`; it returns the utterances that ended.

    The rule, per 10 ms frame of RMS level L (dBFS):
    - the noise floor F starts at the first frame's level and follows L while no speech is
      active: at once when L is lower, at ``floor_rise_per_s_db`` when higher;
    - speech starts after ``start_frames`` consecutive frames with L > max(F + start_db,
      min_level_dbfs);
    - it ends after ``hangover_ms`` of frames with L < F + end_db, or when it reaches
      ``max_utterance_ms`` (the model sees 1 s);
    - utterances shorter than ``min_utterance_ms`` are discarded as clicks;
    - a sound that reaches ``max_utterance_ms`` with its frame levels within
      ``steady_spread_db`` of each other is steady noise (a fan, a hum, full-scale hiss), not
      a word: it is discarded and becomes the new floor at once, so it triggers nothing
      afterwards either. Speech moves by far more than a few dB from frame to frame.
    """

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        self.reset()

    def reset(self) -> None:
        """Forget all state (after a stream gap)."""
        self.floor_dbfs: float | None = None
        self._pending = np.zeros(0, dtype=np.int16)
        self._index = 0  # absolute index of the first sample of _pending
        self._above = 0
        self._below = 0
        self._active_start: int | None = None
        self._levels: list[float] = []
        self.last_level_dbfs = -140.0

    @property
    def active(self) -> bool:
        """Whether speech is in progress."""
        return self._active_start is not None

    @property
    def active_start(self) -> int | None:
        """Absolute index where the utterance in progress started (None: no speech)."""
        return self._active_start

    @property
    def position(self) -> int:
        """Absolute index of the next sample :meth:`push` will be given."""
        return self._index + self._pending.size

    def fork(self) -> UtteranceDetector:
        """An independent copy in the same state: what it would do on audio to come can be
        asked without disturbing this one."""
        twin = UtteranceDetector(self.config)
        twin.__dict__.update(self.__dict__)
        twin._pending = self._pending.copy()
        twin._levels = list(self._levels)
        return twin

    def push(self, samples: np.ndarray) -> list[Utterance]:
        """Process new mono int16 samples; return utterances that ended in them."""
        cfg = self.config
        frame_len = cfg.frame_len
        data = np.concatenate([self._pending, np.asarray(samples, dtype=np.int16).ravel()])
        n_frames = data.size // frame_len
        done: list[Utterance] = []
        hang_frames = max(1, int(round(cfg.hangover_ms / FRAME_MS)))
        max_frames = int(cfg.max_utterance_ms / FRAME_MS)
        rise_per_frame = cfg.floor_rise_per_s_db * FRAME_MS / 1000.0
        for k in range(n_frames):
            frame_start = self._index + k * frame_len
            level = frame_level_dbfs(data[k * frame_len:(k + 1) * frame_len])
            self.last_level_dbfs = level
            if self.floor_dbfs is None:
                self.floor_dbfs = level
            if self._active_start is None:
                start_threshold = max(self.floor_dbfs + cfg.start_db, cfg.min_level_dbfs)
                if level > start_threshold:
                    self._above += 1
                    self._levels.append(level)
                    if self._above >= cfg.start_frames:
                        self._active_start = frame_start - (self._above - 1) * frame_len
                        self._below = 0
                else:
                    self._above = 0
                    self._levels.clear()
                    # fast down, slow up: a quiet moment lowers the floor at once
                    if level < self.floor_dbfs:
                        self.floor_dbfs = level
                    else:
                        self.floor_dbfs = min(level, self.floor_dbfs + rise_per_frame)
                continue
            self._levels.append(level)
            frames_so_far = (frame_start + frame_len - self._active_start) // frame_len
            if level < self.floor_dbfs + cfg.end_db:
                self._below += 1
            else:
                self._below = 0
            ended = self._below >= hang_frames
            truncated = not ended and frames_so_far >= max_frames
            if ended or truncated:
                end = frame_start + frame_len - (self._below * frame_len if ended else 0)
                start = self._active_start
                voiced = self._levels[: max(1, len(self._levels) - self._below)]
                utt = Utterance(
                    start=start,
                    end=end,
                    peak_dbfs=float(max(voiced)),
                    mean_dbfs=float(np.mean(voiced)),
                    floor_dbfs=float(self.floor_dbfs),
                    truncated=truncated,
                )
                steady = truncated and max(voiced) - min(voiced) < cfg.steady_spread_db
                if steady:  # steady noise: adopt it as the background, publish nothing
                    self.floor_dbfs = float(min(voiced))
                elif (end - start) * 1000.0 / cfg.sample_rate >= cfg.min_utterance_ms:
                    done.append(utt)
                self._active_start = None
                self._above = 0
                self._below = 0
                self._levels.clear()
        consumed = n_frames * frame_len
        self._pending = data[consumed:].copy()
        self._index += consumed
        return done


def centred_window(
    ring_get, utt: Utterance, available_end: int, available_start: int,
    window: int, background: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Cut ``window`` samples centred on the utterance, as the training clips are.

    ``ring_get(begin, stop)`` returns samples by absolute index. Where the centred window
    reaches past the newest sample, the rest is filled with background audio from just
    before the utterance (not zeros: log(S + 1e-10) of digital silence is an artefact the
    model never saw next to speech). Returns the window and the absolute index of its
    last real sample + 1 (the latency reference).
    """
    mid = (utt.start + utt.end) // 2
    begin = max(mid - window // 2, available_start)
    stop = min(begin + window, available_end)
    begin = max(available_start, min(begin, stop - window))
    audio = ring_get(begin, stop)
    if audio.size < window:
        need = window - audio.size
        if background is None or background.size == 0:
            background = np.zeros(1, dtype=np.int16)
        reps = int(np.ceil(need / background.size))
        audio = np.concatenate([audio, np.tile(background, reps)[:need]])
    return audio.astype(np.int16), stop
