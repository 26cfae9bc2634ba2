"""The node on a real PortAudio capture stream: an ALSA `file` PCM fed with a known WAV.

The device (see conftest.FifoMicrophone) delivers silence until the test's subscription
has received a chunk, then the WAV. Where in the stream the WAV starts depends on
process start-up and DDS discovery, so the published audio is aligned to the expected
audio by cross-correlation; after that it must match sample for sample.
"""

from __future__ import annotations

import time
import wave

import numpy as np
from scipy.signal import resample_poly

DEVICE_RATE = 48000
OUTPUT_RATE = 16000
SIGNAL_S = 2.0


def write_known_wav(path, rate: int, seconds: float) -> None:
    """A WAV of sound that never repeats (a chirp over noise), so alignment is unique."""
    rng = np.random.default_rng(7)
    t = np.arange(int(rate * seconds)) / rate
    sound = 0.25 * np.sin(2 * np.pi * (200 * t + 600 * t * t)) + 0.1 * rng.standard_normal(t.size)
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(np.round(sound * 32767).astype("<i2").tobytes())


def read_wav_int16(path) -> np.ndarray:
    with wave.open(str(path), "rb") as w:
        return np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")


def best_offset(needle: np.ndarray, haystack: np.ndarray) -> int:
    """Where ``needle`` starts in ``haystack``, by FFT cross-correlation."""
    n = 1 << int(np.ceil(np.log2(needle.size + haystack.size)))
    corr = np.fft.irfft(np.fft.rfft(haystack.astype(float), n)
                        * np.conj(np.fft.rfft(needle.astype(float), n)), n)
    return int(np.argmax(corr[: haystack.size - needle.size + 1]))


def test_node_publishes_the_device_samples_resampled_to_16k(
        tmp_path, fifo_microphone, start_node, listener):
    write_known_wav(tmp_path / "known.wav", DEVICE_RATE, SIGNAL_S)
    known = read_wav_int16(tmp_path / "known.wav")
    chunks = listener.subscribe_chunks()
    mic = fifo_microphone(DEVICE_RATE, known)
    node = start_node({"device": "filemic", "input_rate": DEVICE_RATE, "block_ms": 20,
                       "on_device_error": "exit"}, env=mic.env)
    assert listener.spin_until(lambda: chunks or node.proc.poll() is not None, 30), node.output()
    assert chunks, node.output()
    mic.play()
    wanted = len(chunks) + int(SIGNAL_S * 10) + 5  # the whole WAV plus half a second
    assert listener.spin_until(lambda: len(chunks) >= wanted, 20), node.output()

    msgs = [m for _, m in chunks]
    seqs = [m.seq for m in msgs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"seq not contiguous: {seqs}"
    assert {(m.sample_rate, m.channels, len(m.samples)) for m in msgs} == {(OUTPUT_RATE, 1, 1600)}
    published = np.concatenate([np.asarray(m.samples, dtype=np.int16) for m in msgs])

    # What the node should publish: the device stream (silence, the WAV, silence)
    # resampled as one signal and mapped to int16 by floor like the node. The silence
    # before the WAV resamples to exact zeros, apart from the filter's pre-ringing, which
    # one chunk of leading zeros in the reference covers.
    stream = np.concatenate([np.zeros(3 * 1600), known / 32768.0, np.zeros(DEVICE_RATE)])
    core = np.clip(np.floor(resample_poly(stream, 1, 3) * 32768.0), -32768, 32767)
    expected = np.concatenate([np.zeros(published.size), core]).astype(np.int16)
    offset = best_offset(published, expected)
    print(f"published {published.size} samples from seq {seqs[0]}; aligned by "
          f"cross-correlation: the WAV starts {published.size + 1600 - offset} samples in")
    diff = np.abs(published.astype(int) - expected[offset : offset + published.size].astype(int))
    assert np.abs(published).max() > 5000, "the WAV never arrived"
    assert diff.max() <= 1, f"{np.count_nonzero(diff > 1)} samples differ by more than 1 LSB"
    assert node.stop() == 0, node.output()


def test_missing_device_exits_1_naming_the_available_devices(
        tmp_path, fifo_microphone, start_node):
    mic = fifo_microphone(DEVICE_RATE, np.zeros(0, dtype=np.int16))
    node = start_node({"device": "usb-mic", "on_device_error": "exit"}, env=mic.env)
    status = node.wait(30)
    out = node.output()
    assert status == 1, out
    assert "device 'usb-mic' not found; available: 0 'filemic'" in out
    assert "Traceback" not in out


def test_missing_device_is_retried_with_one_error_then_quiet_reminders(
        tmp_path, fifo_microphone, start_node):
    mic = fifo_microphone(DEVICE_RATE, np.zeros(0, dtype=np.int16))
    node = start_node({"device": "usb-mic", "retry_interval_s": 0.2}, env=mic.env)
    started = time.monotonic()
    # Wait for the condition, not a fixed time: a busy machine starts the node slowly.
    while "still no audio device" not in node.output() and time.monotonic() - started < 60:
        assert node.wait(0.2) is None, "the node gave up instead of retrying:\n" + node.output()
    elapsed = time.monotonic() - started
    assert node.stop() == 0
    out = node.output()
    errors = [line for line in out.splitlines() if line.startswith("[ERROR]")]
    reminders = [line for line in out.splitlines() if "still no audio device" in line]
    assert len(errors) == 1 and "available: 0 'filemic'" in errors[0], out
    # retries every 0.2 s, reminders at most every 5 s
    assert 1 <= len(reminders) <= 1 + elapsed / 5, out
    assert "Traceback" not in out


def test_a_device_that_stops_delivering_is_reported_and_the_node_exits_1(
        tmp_path, fifo_microphone, start_node, listener):
    # The FIFO device then blocks PortAudio's audio thread in read(), so the stream
    # cannot even be closed: the node must say so and exit rather than hang or retry.
    chunks = listener.subscribe_chunks()
    mic = fifo_microphone(DEVICE_RATE, np.zeros(0, dtype=np.int16))
    node = start_node({"device": "filemic", "stall_timeout_s": 0.5}, env=mic.env)
    assert listener.spin_until(lambda: chunks or node.proc.poll() is not None, 30), node.output()
    mic.go_quiet()
    assert node.wait(15) == 1, node.output()
    out = node.output()
    assert "device 'filemic' delivered no audio for 0." in out
    assert "did not close" in out and "Traceback" not in out


def _audio_capture_status(diagnostics: list):
    """The newest audio_capture DiagnosticStatus received, or None."""
    for array in reversed(diagnostics):
        for status in array.status:
            if status.name.startswith("audio_capture"):
                return status
    return None


def test_a_microphone_that_vanishes_and_returns_is_reopened_and_said_on_diagnostics(
        tmp_path, fifo_microphone, unplug_shim, start_node, listener):
    from diagnostic_msgs.msg import DiagnosticStatus

    chunks = listener.subscribe_chunks()
    diagnostics = listener.subscribe_diagnostics()
    mic = fifo_microphone(DEVICE_RATE, np.zeros(0, dtype=np.int16))
    node = start_node({"device": "filemic", "input_rate": DEVICE_RATE, "retry_interval_s": 0.2,
                       "diagnostics_period_s": 0.2}, env=mic.unpluggable_env(unplug_shim))
    assert listener.spin_until(lambda: chunks or node.proc.poll() is not None, 30), node.output()
    assert chunks, node.output()

    mic.unplug()
    def says_error() -> bool:
        status = _audio_capture_status(diagnostics)
        return status is not None and status.level == DiagnosticStatus.ERROR
    assert listener.spin_until(lambda: says_error() or node.proc.poll() is not None, 30), \
        node.output()
    assert node.proc.poll() is None, "the node exited instead of retrying:\n" + node.output()
    assert "filemic" in _audio_capture_status(diagnostics).message
    # Gone from PortAudio's list too, as an unplugged USB device is, before it returns.
    assert listener.spin_until(lambda: "still no audio device" in node.output(), 30), \
        node.output()
    assert "no audio input device found" in node.output().split("still no audio device")[1]
    last_seq_before = chunks[-1][1].seq
    before = len(chunks)

    mic.replug()
    def capturing_again() -> bool:
        status = _audio_capture_status(diagnostics)
        return (len(chunks) >= before + 10 and status is not None
                and status.level != DiagnosticStatus.ERROR)
    assert listener.spin_until(capturing_again, 30), node.output()
    out = node.output()
    assert out.count("capturing device") >= 2, out
    # The audio lost while unplugged shows as a seq jump, so traj_cnn restarts its buffer.
    resumed = [m.seq for _, m in chunks[before:]]
    assert resumed[0] > last_seq_before + 1, (last_seq_before, resumed[:3])
    assert "Traceback" not in out
    assert node.stop() == 0, out
