"""How much later than usual a stream's audio arrives (no ROS).

A chunk's delay is its arrival time minus the capture time of its last sample (header
stamp + duration). The stream's usual delay is the least over the last ``window_s``: the
transport's few milliseconds live, or a constant offset for a recording replayed with
its original stamps or a sender whose clock is off. What lies above it is lateness: a
backlog this node (or the link) built up, audio no one should act on any more.
"""

from __future__ import annotations

from collections import deque

NS_PER_S = 1_000_000_000


class StreamLateness:
    """Sliding minimum of a stream's delays; ``update`` returns a chunk's lateness."""

    def __init__(self, window_s: float = 30.0) -> None:
        if window_s <= 0:
            raise ValueError("the window must be positive")
        self.window_ns = int(window_s * NS_PER_S)
        self._delays: deque[tuple[int, int]] = deque()  # (arrival, delay), delays rising

    def update(self, arrival_ns: int, capture_end_ns: int) -> float:
        """Lateness (s) of a chunk that arrived at ``arrival_ns`` and ended at
        ``capture_end_ns``, both on the wall clock."""
        delay = arrival_ns - capture_end_ns
        while self._delays and self._delays[-1][1] >= delay:
            self._delays.pop()
        self._delays.append((arrival_ns, delay))
        while self._delays[0][0] < arrival_ns - self.window_ns:
            self._delays.popleft()
        return (delay - self._delays[0][1]) / NS_PER_S

    @property
    def usual_s(self) -> float:
        """The stream's usual delay (s); 0 before the first chunk."""
        return self._delays[0][1] / NS_PER_S if self._delays else 0.0
