"""What the streaming node publishes for a model output: the safety rule (no ROS).

The regressor always produces five numbers, also for a cough, a word it never heard or
another person's speech. Publishing them blindly would move a person's hand on noise, so
an output is acted on only when it is *confidently a vocabulary gesture*:

    confident  <=>  ||y - t(w*)||_2 <= max_distance,   w* = argmin_w ||y - t(w)||_2

with ``t(w)`` the vocabulary trajectories (the relaxed hand among them: "five", "off").
The default ``max_distance`` 0.4 admits e.g. every finger 0.18 off its target, or one
finger 0.4 off; an output half-way between two gestures (distance >= 0.5 to both) is
rejected. A rejected output publishes the all-zero relaxed trajectory
(``on_uncertain="relax"``, the default: when unsure, open the hand) or nothing
(``"ignore"``: hold the last command). Outputs are clamped to [0, 1] and a non-finite
output is always rejected, so NaN/inf never leave the node.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.vocabulary import Vocabulary

RELAXED = np.zeros(5, dtype=np.float32)
ON_UNCERTAIN = ("relax", "ignore")
# The rule's defaults, in one place so `speech-hand eval` judges clips as the node does.
DEFAULT_MAX_DISTANCE = 0.4
DEFAULT_ON_UNCERTAIN = "relax"


@dataclass
class Decision:
    """The outcome for one output: what to publish (None = nothing) and why."""

    decision: str  # "command" | "uncertain_relaxed" | "uncertain_ignored"
    output: np.ndarray  # clamped, finite (zeros when the model gave non-finite values)
    published: np.ndarray | None
    nearest_word: str
    distance: float


def decide(
    output: np.ndarray,
    vocabulary: Vocabulary,
    max_distance: float = DEFAULT_MAX_DISTANCE,
    on_uncertain: str = DEFAULT_ON_UNCERTAIN,
    snap_to_vocabulary: bool = False,
) -> Decision:
    """Apply the safety rule to a raw model output."""
    if on_uncertain not in ON_UNCERTAIN:
        raise TrajCnnError(f"on_uncertain must be one of {ON_UNCERTAIN}, not {on_uncertain!r}")
    raw = np.asarray(output, dtype=np.float32).reshape(-1)
    if raw.shape != (5,):
        raise TrajCnnError(f"a trajectory has 5 values, got {raw.size}")
    finite = bool(np.all(np.isfinite(raw)))
    clamped = np.clip(np.nan_to_num(raw, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    word, distance = vocabulary.nearest(clamped)
    if finite and distance <= max_distance:
        published = vocabulary.trajectory(word) if snap_to_vocabulary else clamped
        return Decision("command", clamped, published.astype(np.float32), word, distance)
    if on_uncertain == "relax":
        return Decision("uncertain_relaxed", clamped, RELAXED.copy(), word, distance)
    return Decision("uncertain_ignored", clamped, None, word, distance)


class TrajectorySmoother:
    """Smooths continuous-mode outputs: running median of the last N, or exponential."""

    def __init__(self, method: str = "median", window: int = 5, alpha: float = 0.3) -> None:
        if method not in ("median", "exponential", "none"):
            raise TrajCnnError(
                f"smoothing must be 'median', 'exponential' or 'none', not {method!r}")
        if window < 1 or not 0.0 < alpha <= 1.0:
            raise TrajCnnError("smoothing_window must be >= 1 and smoothing_alpha in (0, 1]")
        self.method = method
        self.alpha = alpha
        self._history: deque[np.ndarray] = deque(maxlen=window)
        self._state: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the history (after a stream gap)."""
        self._history.clear()
        self._state = None

    def __call__(self, output: np.ndarray) -> np.ndarray:
        """Add one finite, clamped output and return the smoothed trajectory."""
        y = np.asarray(output, dtype=np.float32)
        if self.method == "none":
            return y
        if self.method == "median":
            self._history.append(y)
            return np.median(np.stack(self._history), axis=0).astype(np.float32)
        self._state = y if self._state is None else (
            self.alpha * y + (1.0 - self.alpha) * self._state)
        return self._state.astype(np.float32)


class LatencyStats:
    """Percentiles over the most recent samples (ms), for /diagnostics."""

    def __init__(self, keep: int = 1000) -> None:
        self._values: deque[float] = deque(maxlen=keep)

    def add(self, value_ms: float) -> None:
        """Record one measurement."""
        self._values.append(float(value_ms))

    def __len__(self) -> int:
        return len(self._values)

    def percentile(self, q: float) -> float:
        """The q-th percentile, NaN when empty."""
        if not self._values:
            return float("nan")
        return float(np.percentile(np.fromiter(self._values, float), q))
