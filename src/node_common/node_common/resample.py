"""Rational-rate resampling in numpy, the same filter and output as scipy's ``resample_poly``.

Both audio nodes convert rates, and ``import scipy.signal`` alone costs a node about
1.5 s of CPU at start-up (or a stall at its first resampled chunk when loaded late), so
the Kaiser-windowed lowpass that ``scipy.signal.firwin`` designs for ``resample_poly`` is
written out here. ``test_resample.py`` holds both functions to scipy's results.
"""

from __future__ import annotations

import functools
import math

import numpy as np

KAISER_BETA = 5.0  # resample_poly's default window, ("kaiser", 5.0)


def lowpass_taps(up: int, down: int) -> np.ndarray:
    """``firwin(2 * half + 1, 1 / max(up, down), window=("kaiser", 5.0)) * up``, with
    ``half = 10 * max(up, down)``: resample_poly's anti-aliasing filter for up/down."""
    max_rate = max(up, down)
    numtaps = 2 * 10 * max_rate + 1
    cutoff = 1.0 / max_rate  # relative to the Nyquist rate
    m = np.arange(numtaps) - 0.5 * (numtaps - 1)
    taps = cutoff * np.sinc(cutoff * m) * np.kaiser(numtaps, KAISER_BETA)
    return taps / np.sum(taps) * up  # unit gain at DC, then the upsampling gain


@functools.lru_cache(maxsize=8)
def _phase_taps(up: int, down: int) -> np.ndarray:
    """[p, k] = h[p + (K - 1 - k) * up]: phase p's taps, oldest input first."""
    taps = lowpass_taps(up, down)
    per_phase = -(-taps.size // up)
    padded = np.zeros(per_phase * up)
    padded[:taps.size] = taps
    phase_taps = padded.reshape(per_phase, up).T[:, ::-1].copy()
    phase_taps.flags.writeable = False
    return phase_taps


def resample_poly(x: np.ndarray, up: int, down: int) -> np.ndarray:
    """``x`` (1-D) resampled by ``up / down`` as ``scipy.signal.resample_poly(x, up, down)``
    does it: zero padding at both ends, ``ceil(len(x) * up / down)`` samples, float64."""
    x = np.asarray(x, dtype=np.float64)
    common = math.gcd(int(up), int(down))
    up, down = int(up) // common, int(down) // common
    if up == down:
        return x.copy()
    phase_taps = _phase_taps(up, down)
    per_phase = phase_taps.shape[1]
    n_out = -(-x.size * up // down)
    # output n is centred on upsampled index n * down + half_len (the filter is zero-phase)
    t = np.arange(n_out) * down + 10 * max(up, down)
    padded = np.concatenate([np.zeros(per_phase - 1), x, np.zeros(per_phase + 1)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, per_phase)
    return np.einsum("nk,nk->n", windows[t // up], phase_taps[t % up])
