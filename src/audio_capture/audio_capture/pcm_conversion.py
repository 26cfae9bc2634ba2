"""Any device or file PCM to the paper's input: 16-bit linear integers, mono, one rate.

The paper samples a digital microphone at 16 kHz or more, 16 bits or more, as integers; a
float or fixed-point converter output is mapped *linearly* to int16. This module is that
mapping and nothing else (no ROS, no devices), so it is tested on its own:

- :func:`to_unit_float`: any integer or float dtype to float64 on the [-1, 1) full-scale
  range (signed ``x / 2**(bits-1)``, unsigned offset-binary ``(x - 2**(bits-1)) / ...``).
- :func:`to_mono`: mix all channels down (their mean) or pick one.
- :class:`StreamingResampler`: the exact output of :func:`scipy.signal.resample_poly`
  on the whole signal, computed block by block, so block edges leave no artefacts.
- :func:`unit_float_to_int16`: back to int16 by ``floor(x * 32768)``, saturating, with a
  count of the saturated samples (the "clipped" counter).
- :class:`PcmConverter`: the three in a row for one stream.
"""

from __future__ import annotations

import math

import numpy as np
from node_common.resample import lowpass_taps

from audio_capture.capture_error import AudioCaptureError

INT16_SCALE = 32768.0


def to_unit_float(samples: np.ndarray) -> np.ndarray:
    """Map integer or float samples linearly onto float64 full scale [-1, 1)."""
    kind = samples.dtype.kind
    if kind == "f":
        return samples.astype(np.float64, copy=False)
    if kind == "i":
        return samples.astype(np.float64) / float(2 ** (8 * samples.dtype.itemsize - 1))
    if kind == "u":
        half = float(2 ** (8 * samples.dtype.itemsize - 1))
        return (samples.astype(np.float64) - half) / half
    raise AudioCaptureError(
        f"cannot convert samples of dtype {samples.dtype} to PCM; use an integer or float "
        "sample format"
    )


def unit_float_to_int16(samples: np.ndarray) -> tuple[np.ndarray, int]:
    """Map full-scale floats to int16 by floor(x * 32768); return it and the clipped count.

    Non-finite values (NaN, inf) become 0 and count as clipped. Flooring is what an
    arithmetic right shift does, so 8/16/24/32-bit integer input maps exactly (24-bit
    drops its low byte, 8-bit is shifted up) and int16 passes through unchanged; +1.0 in
    a float source is one step above int16's largest value and counts as clipped.
    """
    scaled = np.floor(samples * INT16_SCALE)
    finite = np.isfinite(scaled)
    if not finite.all():
        scaled = np.where(finite, scaled, 0.0)
    clipped = int(np.count_nonzero((scaled > 32767.0) | (scaled < -32768.0)))
    clipped += int(finite.size - np.count_nonzero(finite))
    return np.clip(scaled, -32768.0, 32767.0).astype(np.int16), clipped


def to_mono(samples: np.ndarray, channel_select: int) -> np.ndarray:
    """Return one channel of (frames, channels) floats: ``channel_select``, or -1 for the mean."""
    if samples.ndim == 1:
        samples = samples[:, np.newaxis]
    channels = samples.shape[1]
    if channel_select < 0:
        return samples[:, 0].copy() if channels == 1 else samples.mean(axis=1)
    if channel_select >= channels:
        raise AudioCaptureError(
            f"channel_select {channel_select} does not exist in a {channels}-channel stream; "
            f"use 0..{channels - 1}, or -1 to mix all channels down"
        )
    return samples[:, channel_select].copy()


class StreamingResampler:
    """Rational-rate resampling identical to ``resample_poly`` but fed in blocks.

    The same Kaiser-windowed anti-aliasing FIR, applied as a polyphase filter that keeps
    the input it still needs between blocks.

    Output sample ``n`` is the input at time ``n / output_rate``: the filter is centred
    (zero phase), so a chunk's first output sample and the input sample at the same
    instant share a capture time. The price is ``latency_s`` (half the filter) before an
    output sample can be computed; :meth:`flush` emits the rest when a finite signal ends,
    giving exactly ``ceil(n_in * up / down)`` samples like the whole-signal call.
    """

    def __init__(self, input_rate: int, output_rate: int) -> None:
        if input_rate <= 0 or output_rate <= 0:
            raise AudioCaptureError(
                f"sample rates must be positive (got input {input_rate} Hz, output "
                f"{output_rate} Hz); set input_rate / output_rate to a rate such as 16000"
            )
        common = math.gcd(int(input_rate), int(output_rate))
        self.input_rate = int(input_rate)
        self.output_rate = int(output_rate)
        self.up = self.output_rate // common
        self.down = self.input_rate // common
        self.passthrough = self.up == self.down
        max_rate = max(self.up, self.down)
        self.half_len = 0 if self.passthrough else 10 * max_rate
        taps = np.ones(1) if self.passthrough else lowpass_taps(self.up, self.down)
        self.taps_per_phase = -(-taps.size // self.up)
        padded = np.zeros(self.taps_per_phase * self.up)
        padded[: taps.size] = taps
        # phase_taps[p, k] = h[p + k * up]: the taps that meet input i_max - k in phase p.
        self._phase_taps = padded.reshape(self.taps_per_phase, self.up).T.copy()
        self.reset()

    @property
    def latency_s(self) -> float:
        """How far the newest computable output lags the newest input, in seconds."""
        return 0.0 if self.passthrough else self.half_len / self.up / self.input_rate

    def reset(self) -> None:
        """Forget the stream: the next sample is input sample 0 again."""
        self.inputs_received = 0
        self.outputs_emitted = 0
        # Input history, starting at absolute input index _buf_start (negative = zeros
        # before the signal, as resample_poly's zero padding).
        self._buf = np.zeros(self.taps_per_phase)
        self._buf_start = -self.taps_per_phase

    def process(self, block: np.ndarray) -> np.ndarray:
        """Take the next input samples (1-D float), return every output now computable."""
        block = np.asarray(block, dtype=np.float64)
        if self.passthrough:
            self.inputs_received += block.size
            self.outputs_emitted += block.size
            return block.copy()
        self._buf = np.concatenate([self._buf, block])
        self.inputs_received += block.size
        # Output n needs inputs up to (n * down + half_len) // up.
        last = (self.inputs_received * self.up - 1 - self.half_len) // self.down
        return self._emit(max(last + 1, self.outputs_emitted))

    def flush(self) -> np.ndarray:
        """End a finite signal: emit the outputs that need zeros past its end, then reset."""
        if self.passthrough:
            self.reset()
            return np.zeros(0)
        total = -(-self.inputs_received * self.up // self.down)
        if total > self.outputs_emitted:
            last_input = ((total - 1) * self.down + self.half_len) // self.up
            missing = last_input + 1 - (self._buf_start + self._buf.size)
            if missing > 0:
                self._buf = np.concatenate([self._buf, np.zeros(missing)])
        out = self._emit(max(total, self.outputs_emitted))
        self.reset()
        return out

    def _emit(self, end: int) -> np.ndarray:
        n = np.arange(self.outputs_emitted, end)
        if n.size == 0:
            return np.zeros(0)
        m = n * self.down + self.half_len
        newest = m // self.up
        phase = m % self.up
        index = newest[:, None] - np.arange(self.taps_per_phase)[None, :] - self._buf_start
        out = np.einsum("nk,nk->n", self._buf[index], self._phase_taps[phase])
        self.outputs_emitted = end
        oldest_needed = (end * self.down + self.half_len) // self.up - (self.taps_per_phase - 1)
        drop = oldest_needed - self._buf_start
        if drop > 0:
            self._buf = self._buf[drop:]
            self._buf_start += drop
        return out


class PcmConverter:
    """One stream's path from device/file frames to int16 mono at the output rate.

    ``clipped_samples`` accumulates the saturated-sample count over the stream's life
    (:meth:`reset` does not clear it: it is a diagnostics counter).
    """

    def __init__(self, input_rate: int, output_rate: int, channel_select: int = -1) -> None:
        self.channel_select = int(channel_select)
        self.resampler = StreamingResampler(input_rate, output_rate)
        self.clipped_samples = 0

    @property
    def input_rate(self) -> int:
        """The rate the frames arrive at, Hz."""
        return self.resampler.input_rate

    @property
    def output_rate(self) -> int:
        """The rate int16 samples leave at, Hz."""
        return self.resampler.output_rate

    def process(self, samples: np.ndarray) -> np.ndarray:
        """Convert (frames, channels) samples of any dtype; return int16 mono output."""
        mono = to_mono(to_unit_float(samples), self.channel_select)
        return self._to_int16(self.resampler.process(mono))

    def flush(self) -> np.ndarray:
        """End a finite stream (see :meth:`StreamingResampler.flush`)."""
        return self._to_int16(self.resampler.flush())

    def reset(self) -> None:
        """Drop the resampler's history after a discontinuity."""
        self.resampler.reset()

    def _to_int16(self, samples: np.ndarray) -> np.ndarray:
        out, clipped = unit_float_to_int16(samples)
        self.clipped_samples += clipped
        return out
