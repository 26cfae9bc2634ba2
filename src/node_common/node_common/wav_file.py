"""The project's one WAV reader: every node and command opens audio files through it.

It reads the RIFF header itself rather than through the stdlib ``wave`` module (which
refuses IEEE-float and WAVE_FORMAT_EXTENSIBLE files, what editors and 24-bit recorders
write) or ``scipy.io.wavfile`` (which raises ``struct.error`` on a truncated header). It
reads PCM 8-bit (unsigned), 16, 24 and 32-bit (signed, little endian) and float 32/64,
plain or extensible, any rate and channel count. Samples come back in the dtype that
carries their full scale (uint8, int16, int32 with 24-bit data in its high three bytes,
float32, float64), which is also what ``scipy.io.wavfile`` returns. Every unusable file
raises :class:`WavFileError` with one sentence that names the fix.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class WavFileError(Exception):
    """A WAV file that cannot be read; the message says what to do about it."""


WAVE_FORMAT_PCM = 0x0001
WAVE_FORMAT_IEEE_FLOAT = 0x0003
WAVE_FORMAT_EXTENSIBLE = 0xFFFE
_CONVERT_HINT = "convert it to 16-bit PCM, e.g. 'sox IN.wav -b 16 -e signed-integer OUT.wav'"


@dataclass(frozen=True)
class WavFormat:
    """What a WAV header says about the samples that follow."""

    sample_rate: int
    channels: int
    encoding: str  # "pcm" or "float"
    container_bytes: int  # bytes per sample as stored: 1, 2, 3, 4 or 8
    data_offset: int
    frames: int

    @property
    def description(self) -> str:
        """E.g. '24-bit PCM, 2 ch, 48000 Hz'."""
        kind = "float" if self.encoding == "float" else "PCM"
        return f"{8 * self.container_bytes}-bit {kind}, {self.channels} ch, {self.sample_rate} Hz"


def parse_wav_header(path: Path) -> WavFormat:
    """Read the fmt and data chunk headers of ``path``; raise WavFileError if unusable."""
    try:
        with open(path, "rb") as f:
            file_size = f.seek(0, 2)
            f.seek(0)
            riff = f.read(12)
            if len(riff) < 12 or riff[:4] != b"RIFF" or riff[8:12] != b"WAVE":
                raise WavFileError(f"{path} is not a RIFF/WAVE file; {_CONVERT_HINT}")
            fmt: tuple[int, int, int, int, int] | None = None
            while True:
                header = f.read(8)
                if len(header) < 8:
                    raise WavFileError(f"{path} has no data chunk; {_CONVERT_HINT}")
                chunk_id, size = header[:4], struct.unpack("<I", header[4:])[0]
                if chunk_id == b"fmt ":
                    fmt = _parse_fmt(path, f.read(size))
                    f.seek(size % 2, 1)
                elif chunk_id == b"data":
                    if fmt is None:
                        raise WavFileError(
                            f"{path} has its data chunk before the fmt chunk; {_CONVERT_HINT}"
                        )
                    offset = f.tell()
                    # Streamed writers leave the size 0 or 0xFFFFFFFF: read to the end.
                    available = file_size - offset
                    if size == 0 or size > available:
                        size = available
                    break
                else:
                    f.seek(size + size % 2, 1)
    except OSError as err:
        raise WavFileError(f"cannot read {path}: {err.strerror}; check the path") from None
    tag, channels, rate, block_align, bits = fmt
    container = block_align // channels if channels else 0
    encoding = "float" if tag == WAVE_FORMAT_IEEE_FLOAT else "pcm"
    supported = (1, 2, 3, 4) if encoding == "pcm" else (4, 8)
    if container not in supported or container * channels != block_align or bits > 8 * container:
        raise WavFileError(
            f"{path}: {bits}-bit {encoding} in {block_align}-byte frames of {channels} channels "
            f"is not supported (PCM 8/16/24/32-bit or float 32/64-bit); {_CONVERT_HINT}"
        )
    return WavFormat(rate, channels, encoding, container, offset, size // block_align)


def _parse_fmt(path: Path, body: bytes) -> tuple[int, int, int, int, int]:
    if len(body) < 16:
        raise WavFileError(f"{path} has a truncated fmt chunk; {_CONVERT_HINT}")
    tag, channels, rate, _, block_align, bits = struct.unpack("<HHIIHH", body[:16])
    if tag == WAVE_FORMAT_EXTENSIBLE:
        if len(body) < 40:
            raise WavFileError(f"{path} has a truncated extensible fmt; {_CONVERT_HINT}")
        tag = struct.unpack("<H", body[24:26])[0]  # the SubFormat GUID starts with the tag
    if tag not in (WAVE_FORMAT_PCM, WAVE_FORMAT_IEEE_FLOAT):
        raise WavFileError(
            f"{path} uses WAV format tag 0x{tag:04x} (compressed or A/mu-law), which is not "
            f"linear PCM; {_CONVERT_HINT}"
        )
    if channels < 1 or rate < 1:
        raise WavFileError(f"{path} says {channels} channels at {rate} Hz; {_CONVERT_HINT}")
    return tag, channels, rate, block_align, bits


def _decode(raw: bytes, fmt: WavFormat) -> np.ndarray:
    """Little-endian sample bytes to a (frames, channels) array in a full-scale dtype."""
    if fmt.encoding == "float":
        data = np.frombuffer(raw, dtype="<f4" if fmt.container_bytes == 4 else "<f8")
    elif fmt.container_bytes == 3:
        triples = np.frombuffer(raw, dtype=np.uint8).reshape(-1, 3)
        wide = np.zeros((triples.shape[0], 4), dtype=np.uint8)
        wide[:, 1:] = triples  # 24-bit in the high bytes: int32 full scale, exact
        data = wide.view("<i4").reshape(-1)
    else:
        data = np.frombuffer(raw, dtype={1: "u1", 2: "<i2", 4: "<i4"}[fmt.container_bytes])
    return data.astype(data.dtype.newbyteorder("="), copy=False).reshape(-1, fmt.channels)


class WavReader:
    """Random-access reader of one WAV file's frames."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.format = parse_wav_header(self.path)

    def read(self, start_frame: int = 0, frames: int | None = None) -> np.ndarray:
        """Frames [start, start + frames) as a (frames, channels) array."""
        fmt = self.format
        start_frame = min(max(start_frame, 0), fmt.frames)
        count = fmt.frames - start_frame
        if frames is not None:
            count = min(frames, count)
        frame_bytes = fmt.container_bytes * fmt.channels
        with open(self.path, "rb") as f:
            f.seek(fmt.data_offset + start_frame * frame_bytes)
            raw = f.read(max(count, 0) * frame_bytes)
        return _decode(raw[: len(raw) - len(raw) % frame_bytes], fmt)

    def blocks(self, block_frames: int) -> Iterator[np.ndarray]:
        """The whole file in (block_frames, channels) pieces (the last may be shorter)."""
        frame_bytes = self.format.container_bytes * self.format.channels
        with open(self.path, "rb") as f:
            f.seek(self.format.data_offset)
            remaining = self.format.frames
            while remaining > 0:
                count = min(block_frames, remaining)
                raw = f.read(count * frame_bytes)
                raw = raw[: len(raw) - len(raw) % frame_bytes]
                if not raw:
                    return
                remaining -= len(raw) // frame_bytes
                yield _decode(raw, self.format)


def read_wav(path: str | Path, max_seconds: float | None = None) -> tuple[np.ndarray, int]:
    """(frames x channels samples, sample rate) of ``path``, at most ``max_seconds`` of it.

    ``max_seconds`` keeps a caller that needs one second from reading an hour-long file.
    """
    reader = WavReader(path)
    frames = None
    if max_seconds is not None:
        frames = int(np.ceil(max_seconds * reader.format.sample_rate))
    try:
        return reader.read(0, frames), reader.format.sample_rate
    except OSError as err:
        raise WavFileError(f"cannot read {path}: {err.strerror}; check the path") from None
