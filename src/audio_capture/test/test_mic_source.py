"""Device choice and the callback-to-queue hand-off, with a stand-in for sounddevice."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest
from audio_capture.capture_error import AudioCaptureError
from audio_capture.mic_source import InputDevice, MicSource, resolve_device

DEVICES = [InputDevice(0, "default", 2, 44100.0), InputDevice(1, "filemic", 128, 44100.0),
           InputDevice(3, "USB Audio Device: mic (hw:2,0)", 1, 48000.0)]


class FakeStream:
    """Records how it was opened; the test calls the callback like PortAudio would."""

    def __init__(self, **kwargs):
        self.kwargs = kwargs
        self.active = False

    def start(self):
        self.active = True

    def stop(self):
        self.active = False

    def close(self):
        pass

    def deliver(self, block: np.ndarray, overflow: bool = False, adc_age_s: float | None = None):
        time_info = SimpleNamespace(currentTime=10.0,
                                    inputBufferAdcTime=10.0 - (adc_age_s or 0.0))
        self.kwargs["callback"](block, block.shape[0], time_info,
                                SimpleNamespace(input_overflow=overflow))


class FakeBackend:
    def __init__(self, devices=DEVICES, default_index=0):
        self.devices = devices
        self.default = SimpleNamespace(device=[default_index, -1])
        self.streams: list[FakeStream] = []

    def query_devices(self):
        return [{"index": d.index, "name": d.name, "max_input_channels": d.max_input_channels,
                 "default_samplerate": d.default_samplerate} for d in self.devices]

    def InputStream(self, **kwargs):  # noqa: N802 - sounddevice's name
        stream = FakeStream(**kwargs)
        self.streams.append(stream)
        return stream


def test_devices_are_found_by_index_exact_name_or_unique_substring():
    assert resolve_device("", DEVICES, default_index=1).name == "filemic"
    assert resolve_device("3", DEVICES).index == 3
    assert resolve_device("filemic", DEVICES).index == 1
    assert resolve_device("usb audio", DEVICES).index == 3


def test_a_missing_device_error_names_every_available_device():
    with pytest.raises(AudioCaptureError) as err:
        resolve_device("usb-mic", DEVICES[:2])
    assert str(err.value) == "device 'usb-mic' not found; available: 0 'default', 1 'filemic'"
    with pytest.raises(AudioCaptureError, match="device 7 not found; available: 0 'default'"):
        resolve_device("7", DEVICES)
    with pytest.raises(AudioCaptureError, match="ambiguous: it matches 0 'default', 1 'filemic'"):
        resolve_device("f", DEVICES[:2])
    with pytest.raises(AudioCaptureError, match="no audio input device found"):
        resolve_device("", [])


def test_open_uses_the_device_default_rate_and_block_size():
    backend = FakeBackend()
    mic = MicSource("usb", input_rate=0, channels=1, block_ms=20, backend=backend)
    device = mic.open()
    assert device.index == 3 and mic.sample_rate == 48000
    kwargs = backend.streams[0].kwargs
    assert (kwargs["device"], kwargs["samplerate"], kwargs["blocksize"]) == (3, 48000, 960)
    with pytest.raises(AudioCaptureError, match="has 1 input channels, 2 requested"):
        MicSource("usb", channels=2, backend=backend).open()


def test_callback_blocks_arrive_in_order_with_capture_times():
    backend = FakeBackend()
    now = [5_000_000_000]
    mic = MicSource("filemic", input_rate=16000, block_ms=10, backend=backend,
                    clock_ns=lambda: now[0])
    mic.open()
    stream = backend.streams[0]
    stream.deliver(np.full((160, 1), 1, dtype=np.int16))  # no ADC time: block duration
    stream.deliver(np.full((160, 1), 2, dtype=np.int16), adc_age_s=0.025)
    stop = threading.Event()
    blocks = []
    for block in mic.blocks(stop):
        blocks.append(block)
        if len(blocks) == 2:
            stop.set()
    assert [int(b.samples[0, 0]) for b in blocks] == [1, 2]
    assert [b.first_sample_ns for b in blocks] == [now[0] - 10_000_000, now[0] - 25_000_000]
    assert not any(b.discontinuity for b in blocks)


def test_overflow_and_a_full_queue_are_counted_and_flag_the_next_block():
    backend = FakeBackend()
    mic = MicSource("filemic", input_rate=16000, block_ms=10, queue_ms=20, backend=backend)
    mic.open()
    stream = backend.streams[0]
    block = np.zeros((160, 1), dtype=np.int16)
    stream.deliver(block)
    stream.deliver(block)
    stream.deliver(block)  # queue holds 2: dropped
    assert (mic.dropped_blocks, mic.dropped_frames) == (1, 160)
    assert mic.discard_queued() == 2
    stream.deliver(block, overflow=True)
    stream.deliver(block)
    queued = [mic._queue.get_nowait() for _ in range(2)]
    assert [b.discontinuity for b in queued] == [True, False]
    assert mic.input_overflows == 1


def test_a_device_that_goes_quiet_raises_instead_of_waiting_forever():
    mic = MicSource("filemic", input_rate=16000, stall_timeout_s=0.3, backend=FakeBackend())
    mic.open()
    with pytest.raises(AudioCaptureError, match="delivered no audio for 0.[3-9] s"):
        next(mic.blocks())


def test_bad_settings_are_refused_with_the_fix():
    with pytest.raises(AudioCaptureError, match="sample_format 'int8' is not one of"):
        MicSource(sample_format="int8")
    with pytest.raises(AudioCaptureError, match="channels >= 1"):
        MicSource(channels=0)


def test_a_missing_microphone_error_names_no_option_of_another_command():
    """Issue 15, finding 8: `record` said to use source:=file, an option it does not have;
    the node adds its own alternative (source:=file), each command its own."""
    import pytest
    from audio_capture.capture_error import AudioCaptureError
    from audio_capture.mic_source import resolve_device

    with pytest.raises(AudioCaptureError) as err:
        resolve_device("", [])
    assert "plug in a microphone" in str(err.value) and "source:=" not in str(err.value)
