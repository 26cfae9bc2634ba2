"""The one WAV reader against the files users really hand it, good and bad (issue 37)."""

from __future__ import annotations

import struct
import time
import wave

import numpy as np
import pytest
import scipy.io.wavfile
from node_common.wav_file import WavFileError, WavReader, read_wav

RNG = np.random.default_rng(7)


def write_int16(path, samples: np.ndarray, rate: int = 16000) -> None:
    """stdlib wave writer, (frames, channels) int16."""
    with wave.open(str(path), "wb") as w:
        w.setnchannels(samples.shape[1])
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(samples.astype("<i2").tobytes())


def test_sixteen_bit_mono_reads_as_scipy_reads_it(tmp_path):
    path = tmp_path / "a.wav"
    write_int16(path, RNG.integers(-32768, 32767, (1600, 1)))
    samples, rate = read_wav(path)
    rate_scipy, theirs = scipy.io.wavfile.read(path)
    assert rate == rate_scipy == 16000 and samples.dtype == np.int16
    assert np.array_equal(samples[:, 0], theirs)


@pytest.mark.parametrize(("dtype", "rate", "channels"), [
    (np.float32, 16000, 1), (np.int32, 48000, 1), (np.int16, 44100, 2), (np.int16, 8000, 1),
    (np.uint8, 8000, 1),
])
def test_float_wide_stereo_and_low_rate_files_read_as_scipy_reads_them(tmp_path, dtype, rate,
                                                                        channels):
    path = tmp_path / "b.wav"
    if dtype == np.float32:
        data = RNG.uniform(-1, 1, (rate // 10, channels)).astype(np.float32)
    else:
        info = np.iinfo(dtype)
        data = RNG.integers(info.min, info.max, (rate // 10, channels)).astype(dtype)
    scipy.io.wavfile.write(path, rate, data if channels > 1 else data[:, 0])
    samples, got_rate = read_wav(path)
    assert got_rate == rate and samples.dtype == dtype
    assert np.array_equal(samples, data)


def test_twenty_four_bit_comes_back_in_the_high_bytes_of_int32(tmp_path):
    path = tmp_path / "c.wav"
    values = RNG.integers(-(2 ** 23), 2 ** 23, 500)
    raw = values.astype("<i4").view(np.uint8).reshape(-1, 4)[:, :3].tobytes()
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(3)
        w.setframerate(48000)
        w.writeframes(raw)
    samples, _ = read_wav(path)
    assert samples.dtype == np.int32 and np.array_equal(samples[:, 0], values << 8)


def test_a_very_long_file_is_read_only_as_far_as_asked(tmp_path):
    path = tmp_path / "long.wav"
    write_int16(path, np.zeros((16000 * 600, 1), dtype=np.int16))  # ten minutes
    start = time.monotonic()
    samples, _ = read_wav(path, max_seconds=1.5)
    assert samples.shape == (24000, 1)
    assert time.monotonic() - start < 5.0, "one second must not cost a ten-minute read"
    assert WavReader(path).format.frames == 16000 * 600


def _good_header_and_data(tmp_path) -> bytes:
    path = tmp_path / "whole.wav"
    write_int16(path, np.ones((100, 1), dtype=np.int16))
    return path.read_bytes()


@pytest.mark.parametrize(("name", "make", "message"), [
    ("empty", lambda whole: b"", "not a RIFF/WAVE file"),
    ("text", lambda whole: b"hello, this is a note\n", "not a RIFF/WAVE file"),
    ("riff cut", lambda whole: whole[:10], "not a RIFF/WAVE file"),
    ("fmt cut", lambda whole: whole[:24], "truncated fmt chunk"),
    ("no data header", lambda whole: whole[:36], "has no data chunk"),
    ("data header cut", lambda whole: whole[:40], "has no data chunk"),
    ("a-law", lambda whole: whole[:20] + struct.pack("<H", 6) + whole[22:],
     "not linear PCM"),
    ("zero channels", lambda whole: whole[:22] + struct.pack("<H", 0) + whole[24:],
     "0 channels"),
])
def test_a_bad_file_is_one_sentence_that_names_the_fix(tmp_path, name, make, message):
    path = tmp_path / f"{name.replace(' ', '_')}.wav"
    path.write_bytes(make(_good_header_and_data(tmp_path)))
    with pytest.raises(WavFileError, match=message) as caught:
        read_wav(path)
    text = str(caught.value)
    assert str(path) in text and "\n" not in text
    assert "sox" in text or "check the path" in text


def test_a_missing_file_and_a_folder_are_refused_in_words(tmp_path):
    with pytest.raises(WavFileError, match="No such file.*check the path"):
        read_wav(tmp_path / "nothing.wav")
    with pytest.raises(WavFileError, match="check the path"):
        read_wav(tmp_path)
