"""A PortAudio capture stream (through sounddevice) as a stream of AudioBlocks.

The PortAudio callback runs on the audio thread with a hard deadline, so it does three
things only: note the wall-clock time, copy the block into a bounded thread-safe queue,
and count what went wrong (PortAudio's input-overflow flag; a full queue, whose block is
then dropped). It never waits, logs, converts or touches ROS. The consumer thread takes
blocks from the queue with :meth:`MicSource.blocks`; a block that follows lost audio is
flagged ``discontinuity`` so the chunker marks the gap with a seq jump.

Devices are named by index or by name: an exact name first, else a case-insensitive
substring that matches exactly one input device; a retry re-initialises PortAudio
(:func:`rescan_devices`) to see a device plugged in since. How a block's capture time
is estimated: see :class:`MicSource`.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from audio_capture.audio_block import AudioBlock
from audio_capture.capture_error import AudioCaptureError
from audio_capture.chunker import NS_PER_S

SAMPLE_FORMATS = ("int16", "int32", "float32")


@dataclass(frozen=True)
class InputDevice:
    """A capture device as PortAudio lists it."""

    index: int
    name: str
    max_input_channels: int
    default_samplerate: float


def _sounddevice() -> Any:
    try:
        import sounddevice
    except OSError as err:  # sounddevice raises OSError when libportaudio is missing
        raise AudioCaptureError(
            f"PortAudio is not available ({err}); install it (Debian: apt-get install "
            "libportaudio2)"
        ) from None
    return sounddevice


def list_input_devices(backend: Any = None) -> list[InputDevice]:
    """Every device with at least one input channel."""
    backend = backend or _sounddevice()
    return [
        InputDevice(
            int(info.get("index", i)),
            str(info["name"]),
            int(info["max_input_channels"]),
            float(info["default_samplerate"]),
        )
        for i, info in enumerate(backend.query_devices())
        if int(info["max_input_channels"]) > 0
    ]


def describe_devices(devices: list[InputDevice]) -> str:
    """``0 'default', 1 'filemic'``: the list an error message names."""
    return ", ".join(f"{d.index} {d.name!r}" for d in devices) or "none"


def default_input_device(backend: Any = None) -> int | None:
    """PortAudio's default input device index, or None when it has none."""
    backend = backend or _sounddevice()
    default = backend.default.device
    index = default[0] if isinstance(default, (list, tuple)) else default
    try:
        index = int(index)
    except (TypeError, ValueError):
        return None
    return index if index >= 0 else None


def resolve_device(spec: str, devices: list[InputDevice], default_index: int | None = None
                   ) -> InputDevice:
    """Find the input device ``spec`` names ('' = the default); raise naming the choices."""
    spec = str(spec).strip()
    available = describe_devices(devices)
    if not devices:
        raise AudioCaptureError(
            "no audio input device found; plug in a microphone (check 'arecord -L')"
        )
    if spec == "":
        for device in devices:
            if device.index == default_index:
                return device
        if default_index is None:
            return devices[0]
        raise AudioCaptureError(
            f"the default input device ({default_index}) has no inputs; set device:= to one "
            f"of: {available}"
        )
    if spec.lstrip("-").isdigit():
        for device in devices:
            if device.index == int(spec):
                return device
        raise AudioCaptureError(f"device {spec} not found; available: {available}")
    exact = [d for d in devices if d.name == spec]
    if exact:
        return exact[0]
    partial = [d for d in devices if spec.lower() in d.name.lower()]
    if len(partial) == 1:
        return partial[0]
    if partial:
        raise AudioCaptureError(
            f"device {spec!r} is ambiguous: it matches {describe_devices(partial)}; give the "
            "index or the full name"
        )
    raise AudioCaptureError(f"device {spec!r} not found; available: {available}")


def rescan_devices(backend: Any = None) -> None:
    """Re-initialise PortAudio so devices plugged in since start-up are listed.

    sounddevice exposes this only as the private ``_terminate`` / ``_initialize`` pair
    (its documentation recommends them for exactly this); every stream must be closed.
    """
    backend = backend or _sounddevice()
    terminate = getattr(backend, "_terminate", None)
    initialize = getattr(backend, "_initialize", None)
    if terminate is not None and initialize is not None:
        terminate()
        initialize()


class MicSource:
    """One capture device opened as a callback stream; see the module docstring.

    Capture time of a block's first sample: the callback's wall-clock time minus
    PortAudio's ``currentTime - inputBufferAdcTime`` (how long ago the first frame was
    sampled), or minus the block duration when the host API does not report a usable ADC
    time (ALSA plugins report none). It carries the callback's scheduling jitter, a few
    milliseconds. PortAudio scans devices only when it is initialised, hence the
    re-initialisation on a retry after a missing or vanished device.
    """

    def __init__(
        self,
        device: str = "",
        input_rate: int = 0,
        channels: int = 1,
        block_ms: float = 20.0,
        sample_format: str = "int16",
        queue_ms: float = 2000.0,
        stall_timeout_s: float = 2.0,
        backend: Any = None,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if sample_format not in SAMPLE_FORMATS:
            raise AudioCaptureError(
                f"sample_format {sample_format!r} is not one of {', '.join(SAMPLE_FORMATS)}"
            )
        if block_ms <= 0 or channels < 1 or input_rate < 0:
            raise AudioCaptureError(
                f"block_ms must be > 0, channels >= 1 and input_rate >= 0 (got {block_ms}, "
                f"{channels}, {input_rate}); e.g. block_ms:=20 channels:=1 input_rate:=0"
            )
        self.device_spec = str(device)
        self.requested_rate = int(input_rate)
        self.channels = int(channels)
        self.block_ms = float(block_ms)
        self.sample_format = sample_format
        self.queue_ms = float(queue_ms)
        self.stall_timeout_s = float(stall_timeout_s)
        self._backend = backend
        self._clock_ns = clock_ns
        self.device: InputDevice | None = None
        self.sample_rate = 0
        self.block_frames = 0
        self._stream: Any = None
        self.hung = False
        self._queue: queue.Queue[AudioBlock] = queue.Queue()
        self._gap = False
        # Counters, written only by the audio callback.
        self.input_overflows = 0
        self.dropped_blocks = 0
        self.dropped_frames = 0
        self.blocks_captured = 0

    @property
    def backend(self) -> Any:
        """The sounddevice module, or the stand-in a test passed."""
        if self._backend is None:
            self._backend = _sounddevice()
        return self._backend

    @property
    def queued_blocks(self) -> int:
        """Blocks captured but not yet taken by the consumer."""
        return self._queue.qsize()

    def open(self) -> InputDevice:
        """Resolve the device and start capturing; raise AudioCaptureError if it cannot."""
        self.close()
        backend = self.backend
        device = resolve_device(
            self.device_spec, list_input_devices(backend), default_input_device(backend)
        )
        if self.channels > device.max_input_channels:
            raise AudioCaptureError(
                f"device {device.index} {device.name!r} has {device.max_input_channels} input "
                f"channels, {self.channels} requested; set channels:= 1.."
                f"{device.max_input_channels}"
            )
        rate = self.requested_rate or int(round(device.default_samplerate))
        self.block_frames = max(1, round(rate * self.block_ms / 1000.0))
        depth = max(2, math.ceil(self.queue_ms / self.block_ms))
        self._queue = queue.Queue(maxsize=depth)
        self._gap = False
        self.sample_rate = rate  # before start(): the callback reads it
        try:
            stream = backend.InputStream(
                device=device.index,
                samplerate=rate,
                channels=self.channels,
                dtype=self.sample_format,
                blocksize=self.block_frames,
                callback=self._callback,
            )
            stream.start()
        except Exception as err:  # PortAudioError, ValueError: both mean "cannot open"
            raise AudioCaptureError(
                f"cannot open device {device.index} {device.name!r} at {rate} Hz, "
                f"{self.channels} ch, {self.sample_format}: {err}; check input_rate "
                f"(device default {device.default_samplerate:g} Hz), channels and "
                "sample_format"
            ) from None
        self._stream = stream
        self.device = device
        self.sample_rate = rate
        return device

    def close(self, timeout_s: float = 3.0) -> bool:
        """Stop and close the stream (safe to call twice); False if the device hung.

        PortAudio's stop waits for its audio thread, which a stuck driver can keep in a
        blocking read forever (abort waits too). The close runs on a helper thread; if
        it has not returned after ``timeout_s`` the stream is abandoned and ``hung`` set:
        PortAudio cannot be used again in this process (re-initialising it would hang on
        the same stream), so the caller should exit and be restarted.
        """
        stream, self._stream = self._stream, None
        if stream is None:
            return not self.hung

        def stop_and_close() -> None:
            with contextlib.suppress(Exception):  # a failed stream may refuse to stop
                stream.stop()
            with contextlib.suppress(Exception):
                stream.close()

        closer = threading.Thread(target=stop_and_close, name="close_input", daemon=True)
        closer.start()
        closer.join(timeout_s)
        if closer.is_alive():
            self.hung = True
        return not self.hung

    def blocks(self, stop: threading.Event | None = None, poll_s: float = 0.1
               ) -> Iterator[AudioBlock]:
        """Yield captured blocks until ``stop`` is set; raise if the device goes quiet."""
        stop = stop or threading.Event()
        last_block = time.monotonic()
        while not stop.is_set():
            try:
                block = self._queue.get(timeout=poll_s)
            except queue.Empty:
                block = None
            if block is None:
                if self._stream is None:
                    return
                name = self.device.name if self.device else self.device_spec
                if not getattr(self._stream, "active", True):
                    raise AudioCaptureError(
                        f"device {name!r} stopped capturing (unplugged?); check the device or "
                        "set device:="
                    )
                quiet_s = time.monotonic() - last_block
                if quiet_s > self.stall_timeout_s:
                    raise AudioCaptureError(
                        f"device {name!r} delivered no audio for {quiet_s:.1f} s (unplugged or "
                        "taken by another program?); check the device or set device:="
                    )
                continue
            last_block = time.monotonic()
            yield block

    def discard_queued(self) -> int:
        """Throw away blocks captured so far (e.g. before a recording take); return count."""
        count = 0
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                return count
            count += 1

    def _callback(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        now_ns = self._clock_ns()
        if getattr(status, "input_overflow", False):
            self.input_overflows += 1
            self._gap = True
        age_s = frames / self.sample_rate if self.sample_rate else 0.0
        try:
            adc_age_s = float(time_info.currentTime - time_info.inputBufferAdcTime)
        except (AttributeError, TypeError):
            adc_age_s = 0.0
        if age_s <= adc_age_s < 1.0:
            age_s = adc_age_s
        block = AudioBlock(
            np.array(indata, copy=True),
            self.sample_rate,
            now_ns - round(age_s * NS_PER_S),
            discontinuity=self._gap,
        )
        try:
            self._queue.put_nowait(block)
        except queue.Full:
            self.dropped_blocks += 1
            self.dropped_frames += frames
            self._gap = True
            return
        self._gap = False
        self.blocks_captured += 1
