"""Every common WAV format reads back as the right int16; file lists; pacing; looping."""

from __future__ import annotations

import struct
import time
import wave

import numpy as np
import pytest
import scipy.io.wavfile
from audio_capture.capture_error import AudioCaptureError
from audio_capture.pcm_conversion import to_unit_float, unit_float_to_int16
from audio_capture.wav_source import WavFileSource, resolve_wav_paths
from node_common.wav_file import WavFileError, WavReader

RNG = np.random.default_rng(11)


def write_pcm(path, values: np.ndarray, width: int, rate: int) -> None:
    """stdlib wave writer: ``values`` (frames, channels) as ``width``-byte PCM."""
    if width == 1:
        raw = values.astype(np.uint8).tobytes()
    elif width == 3:
        raw = values.astype("<i4").view(np.uint8).reshape(-1, 4)[:, :3].tobytes()
    else:
        raw = values.astype({2: "<i2", 4: "<i4"}[width]).tobytes()
    with wave.open(str(path), "wb") as w:
        w.setnchannels(values.shape[1])
        w.setsampwidth(width)
        w.setframerate(rate)
        w.writeframes(raw)


def write_extensible(path, raw: bytes, channels: int, rate: int, bits: int, tag: int) -> None:
    """A WAVE_FORMAT_EXTENSIBLE file with an odd-sized chunk before the data."""
    block = channels * bits // 8
    guid = struct.pack("<H", tag) + b"\x00\x00\x00\x00\x10\x00\x80\x00\x00\xaa\x00\x38\x9b\x71"
    fmt = struct.pack("<HHIIHHHHI", 0xFFFE, channels, rate, rate * block, block, bits, 22, bits,
                      (1 << channels) - 1) + guid
    extra = b"LIST" + struct.pack("<I", 3) + b"abc\x00"  # odd size, padded
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt + extra
    body += b"data" + struct.pack("<I", len(raw)) + raw
    path.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)


def read_as_int16(path) -> tuple[np.ndarray, WavReader]:
    reader = WavReader(path)
    out, _ = unit_float_to_int16(to_unit_float(reader.read()))
    return out, reader


def random_ints(bits: int, shape) -> np.ndarray:
    return RNG.integers(-(2 ** (bits - 1)), 2 ** (bits - 1), size=shape, dtype=np.int64)


@pytest.mark.parametrize(("width", "rate", "channels"), [
    (1, 8000, 1), (2, 16000, 1), (2, 44100, 2), (3, 48000, 1), (3, 44100, 2), (4, 48000, 1),
])
def test_pcm_wav_maps_linearly_to_int16(tmp_path, width, rate, channels):
    path = tmp_path / "pcm.wav"
    if width == 1:
        values = RNG.integers(0, 256, size=(500, channels))
        expected = (values - 128) * 256
    else:
        values = random_ints(8 * width, (500, channels))
        expected = values >> (8 * width - 16)
    write_pcm(path, values, width, rate)
    out, reader = read_as_int16(path)
    assert (reader.format.sample_rate, reader.format.channels) == (rate, channels)
    assert reader.format.frames == 500
    assert np.array_equal(out, expected.astype(np.int16))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("channels", [1, 2])
def test_float_wav_maps_linearly_to_int16(tmp_path, dtype, channels):
    path = tmp_path / "float.wav"
    values = RNG.uniform(-1.0, 1.0, size=(400, channels)).astype(dtype)
    scipy.io.wavfile.write(path, 44100, values if channels > 1 else values[:, 0])
    out, reader = read_as_int16(path)
    assert reader.format.encoding == "float" and reader.format.channels == channels
    expected = np.floor(values.astype(np.float64) * 32768).astype(np.int16)
    assert np.array_equal(out.reshape(400, channels), expected)


@pytest.mark.parametrize(("bits", "tag"), [(24, 1), (16, 1), (32, 3)])
def test_extensible_wav_is_read_by_its_subformat(tmp_path, bits, tag):
    path = tmp_path / "ext.wav"
    if tag == 3:
        values = RNG.uniform(-1, 1, size=(300, 2)).astype("<f4")
        raw, expected = values.tobytes(), np.floor(values.astype(np.float64) * 32768)
    else:
        values = random_ints(bits, (300, 2))
        stored = values.astype("<i4").view(np.uint8).reshape(-1, 4)[:, : bits // 8]
        raw, expected = stored.tobytes(), values >> (bits - 16)
    write_extensible(path, raw, 2, 48000, bits, tag)
    out, reader = read_as_int16(path)
    assert reader.format.frames == 300
    assert np.array_equal(out, expected.astype(np.int16))


def test_compressed_and_non_wav_files_are_refused_with_the_fix(tmp_path):
    alaw = tmp_path / "alaw.wav"
    fmt = struct.pack("<HHIIHH", 6, 1, 8000, 8000, 1, 8)
    body = b"WAVE" + b"fmt " + struct.pack("<I", 16) + fmt
    body += b"data" + struct.pack("<I", 4) + b"abcd"
    alaw.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)
    with pytest.raises(WavFileError, match="not linear PCM.*sox"):
        WavReader(alaw)
    text = tmp_path / "notes.wav"
    text.write_text("hello")
    with pytest.raises(AudioCaptureError, match="not a RIFF/WAVE file"):
        WavFileSource(str(text))


def test_a_folder_or_a_comma_list_names_the_files(tmp_path):
    (tmp_path / "b").mkdir()
    for name in ["b/2.wav", "a.wav", "b/1.WAV"]:
        write_pcm(tmp_path / name, np.zeros((10, 1)), 2, 16000)
    (tmp_path / "readme.txt").write_text("x")
    assert [p.name for p in resolve_wav_paths(str(tmp_path))] == ["a.wav", "1.WAV", "2.wav"]
    listed = resolve_wav_paths(f"{tmp_path / 'b/2.wav'}, {tmp_path / 'a.wav'}")
    assert [p.name for p in listed] == ["2.wav", "a.wav"]
    with pytest.raises(AudioCaptureError, match="'/no/such.wav' does not exist; set file:="):
        resolve_wav_paths("/no/such.wav")
    with pytest.raises(AudioCaptureError, match="no input file given"):
        resolve_wav_paths("")


def test_files_of_a_list_play_back_to_back_with_continuous_stamps(tmp_path):
    write_pcm(tmp_path / "a.wav", np.full((1600, 1), 1), 2, 16000)
    write_pcm(tmp_path / "b.wav", np.full((4410, 2), 2), 2, 44100)
    source = WavFileSource(f"{tmp_path / 'a.wav'},{tmp_path / 'b.wav'}", block_ms=50,
                           realtime=False, clock_ns=lambda: 0)
    blocks = list(source.blocks())
    assert [(b.frames, b.sample_rate, b.channels) for b in blocks] == [
        (800, 16000, 1), (800, 16000, 1), (2205, 44100, 2), (2205, 44100, 2)]
    assert [b.first_sample_ns for b in blocks] == [0, 50_000_000, 100_000_000, 150_000_000]
    assert not any(b.discontinuity for b in blocks)


def test_realtime_replay_takes_as_long_as_the_audio(tmp_path):
    path = tmp_path / "two_seconds.wav"
    write_pcm(path, np.zeros((32000, 1)), 2, 16000)
    source = WavFileSource(str(path), block_ms=100, realtime=True)
    start = time.monotonic()
    blocks = list(source.blocks())
    elapsed = time.monotonic() - start
    assert len(blocks) == 20
    assert 1.6 <= elapsed <= 4.0, f"2 s of audio took {elapsed:.2f} s"
    steps = np.diff([b.first_sample_ns for b in blocks])
    assert set(steps.tolist()) == {100_000_000}


def test_fast_replay_does_not_wait(tmp_path):
    path = tmp_path / "two_seconds.wav"
    write_pcm(path, np.zeros((32000, 1)), 2, 16000)
    start = time.monotonic()
    blocks = list(WavFileSource(str(path), block_ms=100, realtime=False).blocks())
    assert len(blocks) == 20 and time.monotonic() - start < 0.5


def test_loop_repeats_the_file_with_stamps_that_keep_counting(tmp_path):
    path = tmp_path / "ramp.wav"
    write_pcm(path, np.arange(1000)[:, None], 2, 10000)
    source = WavFileSource(str(path), block_ms=50, realtime=False, loop=True, clock_ns=lambda: 0)
    blocks = []
    for block in source.blocks():
        blocks.append(block)
        if len(blocks) == 5:
            break
    assert [int(b.samples[0, 0]) for b in blocks] == [0, 500, 0, 500, 0]
    assert [b.first_sample_ns for b in blocks] == [k * 50_000_000 for k in range(5)]


def test_a_channel_the_files_do_not_have_is_refused_up_front(tmp_path):
    path = tmp_path / "mono.wav"
    write_pcm(path, np.zeros((10, 1)), 2, 16000)
    with pytest.raises(AudioCaptureError, match="channel_select 1 does not exist"):
        WavFileSource(str(path), channel_select=1)
