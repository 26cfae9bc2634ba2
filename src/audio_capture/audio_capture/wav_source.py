"""WAV files as a microphone: read any common WAV, replay it paced by the wall clock.

Files are read by the project's one WAV reader, :mod:`node_common.wav_file`; every
format it reads maps to int16 through :mod:`audio_capture.pcm_conversion`, the same code
as a sound card's samples.

:class:`WavFileSource` yields :class:`~audio_capture.audio_block.AudioBlock` s from a file,
a folder or a list, one after another as one continuous recording, optionally looping.
With ``realtime`` a block is handed over only once the wall clock has passed its last
sample, as a sound card would; stamps are the wall-clock times at which each first
sample "was captured". Without it, blocks come as fast as the consumer takes them and
the stamps are the same virtual capture times counted from the start.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from node_common.wav_file import WavFileError, WavReader

from audio_capture.audio_block import AudioBlock
from audio_capture.capture_error import AudioCaptureError
from audio_capture.chunker import NS_PER_S


def resolve_wav_paths(spec: str) -> list[Path]:
    """``spec`` is a WAV path, a folder (its *.wav, recursively, sorted) or a comma list."""
    paths: list[Path] = []
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        path = Path(item).expanduser()
        if path.is_dir():
            found = sorted(p for p in path.rglob("*") if p.suffix.lower() == ".wav")
            if not found:
                raise AudioCaptureError(f"folder {path} holds no .wav files; point file at WAVs")
            paths += found
        elif path.is_file():
            paths.append(path)
        else:
            raise AudioCaptureError(
                f"file {item!r} does not exist; set file:= to a WAV path, a folder of WAVs or a "
                "comma-separated list"
            )
    if not paths:
        raise AudioCaptureError(
            "no input file given; set file:= to a WAV path, a folder of WAVs or a "
            "comma-separated list (source:=file)"
        )
    return paths


class WavFileSource:
    """Replays WAV files as a stream of AudioBlocks (see the module docstring)."""

    def __init__(
        self,
        spec: str,
        block_ms: float = 20.0,
        realtime: bool = True,
        loop: bool = False,
        channel_select: int = -1,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if block_ms <= 0:
            raise AudioCaptureError(f"block_ms must be positive (got {block_ms}); try 20")
        try:
            self.readers = [WavReader(p) for p in resolve_wav_paths(spec)]
        except WavFileError as err:
            raise AudioCaptureError(str(err)) from None
        if not any(r.format.frames for r in self.readers):
            raise AudioCaptureError(f"the WAV files of {spec!r} hold no samples")
        for reader in self.readers:
            if channel_select >= reader.format.channels:
                raise AudioCaptureError(
                    f"channel_select {channel_select} does not exist in {reader.path} "
                    f"({reader.format.channels} ch); use -1 to mix down"
                )
        self.block_ms = float(block_ms)
        self.realtime = bool(realtime)
        self.loop = bool(loop)
        self._clock_ns = clock_ns
        self.current_path: Path | None = None

    @property
    def duration_s(self) -> float:
        """Length of one pass over all files, in seconds."""
        return sum(r.format.frames / r.format.sample_rate for r in self.readers)

    def blocks(self, stop: threading.Event | None = None) -> Iterator[AudioBlock]:
        """Yield every block of every file (forever with ``loop``) until ``stop`` is set."""
        stop = stop or threading.Event()
        start_ns = self._clock_ns()
        file_start_ns = start_ns  # capture time of the current file's first sample
        while not stop.is_set():
            for reader in self.readers:
                self.current_path = reader.path
                rate = reader.format.sample_rate
                block_frames = max(1, round(rate * self.block_ms / 1000.0))
                done = 0
                for samples in reader.blocks(block_frames):
                    first_ns = file_start_ns + done * NS_PER_S // rate
                    done += samples.shape[0]
                    if self.realtime:
                        due_ns = file_start_ns + done * NS_PER_S // rate
                        wait_s = (due_ns - self._clock_ns()) / NS_PER_S
                        if wait_s > 0 and stop.wait(wait_s):
                            return
                    if stop.is_set():
                        return
                    yield AudioBlock(samples, rate, first_ns)
                file_start_ns += done * NS_PER_S // rate
            if not self.loop:
                return
