"""A ring buffer of the most recent audio, addressed by absolute sample index.

The streaming node needs "the second of audio around this utterance", where the
utterance was found by sample index while chunks kept arriving. Absolute indices
(samples since the stream began) make that a slice instead of bookkeeping.
"""

from __future__ import annotations

import numpy as np


class AudioRingBuffer:
    """Keeps the last ``capacity`` mono int16 samples."""

    def __init__(self, capacity: int) -> None:
        if capacity <= 0:
            raise ValueError("capacity must be positive")
        self.capacity = capacity
        self._data = np.zeros(capacity, dtype=np.int16)
        self.end = 0  # absolute index one past the newest sample

    @property
    def start(self) -> int:
        """Absolute index of the oldest sample still held."""
        return max(0, self.end - self.capacity)

    def clear(self) -> None:
        """Forget everything (after a gap in the stream) and restart indices at 0."""
        self._data[:] = 0
        self.end = 0

    def append(self, samples: np.ndarray) -> None:
        """Add samples at the end, overwriting the oldest."""
        samples = np.asarray(samples, dtype=np.int16).ravel()
        n = samples.size
        if n == 0:
            return
        if n >= self.capacity:
            self._data[:] = samples[-self.capacity:]
            self.end += n
            # keep the physical layout consistent with `end`
            self._data = np.roll(self._data, self.end % self.capacity)
            return
        pos = self.end % self.capacity
        first = min(n, self.capacity - pos)
        self._data[pos:pos + first] = samples[:first]
        self._data[:n - first] = samples[first:]
        self.end += n

    def get(self, begin: int, stop: int) -> np.ndarray:
        """Samples ``[begin, stop)`` by absolute index; raises if not (or no longer) held."""
        if begin < self.start or stop > self.end or begin > stop:
            raise IndexError(
                f"samples [{begin}, {stop}) not held; buffer holds [{self.start}, {self.end})"
            )
        n = stop - begin
        pos = begin % self.capacity
        if pos + n <= self.capacity:
            return self._data[pos:pos + n].copy()
        first = self.capacity - pos
        return np.concatenate([self._data[pos:], self._data[:n - first]])

    def latest(self, n: int) -> np.ndarray:
        """The newest ``n`` samples (fewer if the stream is younger)."""
        n = min(n, self.end - self.start)
        return self.get(self.end - n, self.end)
