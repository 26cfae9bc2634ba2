"""Shared fixtures: an ALSA microphone fed by the test, the node as a process, a listener.

The microphone is a real ALSA device for PortAudio: a ``file`` PCM whose ``infile`` is a
FIFO that the test writes in real time (``slave.pcm "null"`` does no pacing of its own:
with a plain file as infile the device would deliver the whole file at once, then
zeros, as fast as the CPU allows). The configuration reaches only the processes given
``ALSA_CONFIG_PATH``; it replaces the global alsa.conf, so it includes that first.
"""

from __future__ import annotations

import array
import fcntl
import os
import random
import shutil
import signal
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

# A fresh DDS domain per run unless the caller chose one, discovery on this host only.
os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

ALSA_CONF = Path("/usr/share/alsa/alsa.conf")
UNPLUG_SHIM_SOURCE = Path(__file__).with_name("unplug_shim.c")


class FifoMicrophone:
    """An ALSA capture device named ``filemic``: silence until :meth:`play`, then the signal.

    The null slave has no clock, so PortAudio reads the FIFO as fast as it is written:
    the feeder is the clock, one ``write_ms`` piece per ``write_ms`` of wall time from
    the device's first read. It never bursts to catch up, so audio is only ever late,
    never lost. After :meth:`play` the next piece starts the signal; silence follows it
    until :meth:`stop`. alsa-lib's file plugin keeps a short read() as a short block (the
    rest of the block would be stale), and PortAudio reads exactly one block per read()
    (strace: read(fd, 1920) for 960-frame blocks), so each piece is a whole number of
    the reader's blocks: 100 ms pieces for 20 ms blocks.
    """

    def __init__(self, folder: Path, sample_rate: int, signal_frames: np.ndarray,
                 write_ms: float = 100.0) -> None:
        self.sample_rate = int(sample_rate)
        frames = np.asarray(signal_frames, dtype="<i2")
        self.signal = frames if frames.ndim == 2 else frames[:, np.newaxis]
        self.channels = self.signal.shape[1]
        self.fifo = folder / "filemic.fifo"
        self.config = folder / "asoundrc"
        os.mkfifo(self.fifo)
        self.config.write_text(
            f"<{ALSA_CONF}>\n"
            "pcm.filemic {\n"
            "    type file\n"
            '    slave.pcm "null"\n'
            '    file "/dev/null"\n'
            f'    infile "{self.fifo}"\n'
            '    format "raw"\n'
            "}\n"
        )
        self.write_frames = max(1, round(self.sample_rate * write_ms / 1000.0))
        self.reading_since: float | None = None
        self.playing_since: float | None = None
        self._play = threading.Event()
        self._quiet = threading.Event()
        self._stop = threading.Event()
        # Read-write, so alsa-lib's open of the FIFO never waits for a writer and our
        # writes never fail for want of a reader; non-blocking, so stop() is prompt.
        self._fd = os.open(self.fifo, os.O_RDWR | os.O_NONBLOCK)
        self._thread = threading.Thread(target=self._feed, daemon=True)

    @property
    def env(self) -> dict[str, str]:
        """What a process needs to see the device."""
        return {"ALSA_CONFIG_PATH": str(self.config)}

    def unpluggable_env(self, shim: Path) -> dict[str, str]:
        """:attr:`env` plus the unplug shim, so :meth:`unplug` and :meth:`replug` work."""
        return {**self.env, "LD_PRELOAD": str(shim), "FAKEMIC_PATH": str(self.fifo),
                "FAKEMIC_UNPLUGGED": str(self.fifo.with_name("unplugged"))}

    def unplug(self) -> None:
        """Pull the device out: reads fail (ENODEV) and it can no longer be opened."""
        self.fifo.with_name("unplugged").touch()

    def replug(self) -> None:
        """Plug it back in."""
        self.fifo.with_name("unplugged").unlink(missing_ok=True)

    def start(self) -> FifoMicrophone:
        """Start feeding."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop feeding and release the FIFO."""
        self._stop.set()
        self._thread.join(timeout=5)
        os.close(self._fd)

    def _unread_bytes(self) -> int:
        buf = array.array("i", [0])
        fcntl.ioctl(self._fd, termios.FIONREAD, buf)
        return buf[0]

    def play(self) -> None:
        """Start the signal with the next piece."""
        self._play.set()

    def go_quiet(self) -> None:
        """Stop writing but keep the FIFO open: reads block, as on a stuck device."""
        self._quiet.set()

    def _feed(self) -> None:
        piece_s = self.write_frames / self.sample_rate
        silence = np.zeros((self.write_frames, self.channels), dtype="<i2")
        self._write_all(silence.tobytes())
        while self._unread_bytes() > 0:
            if self._stop.wait(0.005):
                return
        self.reading_since = time.monotonic()
        due = time.monotonic()
        written = None  # frames of the signal written, once playing
        while not self._stop.is_set():
            if self._quiet.is_set():
                self._stop.wait(0.05)
                continue
            if written is None and self._play.is_set():
                written = 0
                self.playing_since = time.monotonic()
            piece = silence
            if written is not None:
                piece = self.signal[written : written + self.write_frames]
                written += self.write_frames
                if piece.shape[0] < self.write_frames:
                    piece = np.concatenate([piece, silence[: self.write_frames - piece.shape[0]]])
            self._write_all(piece.tobytes())
            due = max(due, time.monotonic()) + piece_s
            self._stop.wait(max(0.0, due - time.monotonic()))

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                view = view[os.write(self._fd, view):]
            except BlockingIOError:
                self._stop.wait(0.005)


@pytest.fixture
def fifo_microphone(tmp_path) -> Iterator[Callable[..., FifoMicrophone]]:
    """Factory: ``fifo_microphone(rate, frames)`` -> a started FifoMicrophone."""
    made: list[FifoMicrophone] = []

    def make(sample_rate: int, frames: np.ndarray) -> FifoMicrophone:
        mic = FifoMicrophone(tmp_path, sample_rate, frames)
        made.append(mic)
        return mic.start()

    yield make
    for mic in made:
        mic.stop()


@pytest.fixture(scope="session")
def unplug_shim(tmp_path_factory) -> Path:
    """unplug_shim.c built for this run (an LD_PRELOAD library); skip without a compiler."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler (cc) to build the unplug shim")
    library = tmp_path_factory.mktemp("shim") / "unplug_shim.so"
    subprocess.run([compiler, "-shared", "-fPIC", "-O2", "-o", str(library),
                    str(UNPLUG_SHIM_SOURCE), "-ldl"], check=True, capture_output=True)
    return library


def node_executable() -> Path:
    """The installed audio_capture_node, as `ros2 run` finds it."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix("audio_capture"))
    except PackageNotFoundError:
        pytest.fail("audio_capture is not installed: build it and 'source env.sh' first")
    return prefix / "lib" / "audio_capture" / "audio_capture_node"


class NodeProcess:
    """audio_capture_node in its own process group, output kept in a file."""

    def __init__(self, log_path: Path, params: dict[str, object],
                 env: dict[str, str] | None = None) -> None:
        argv = [sys.executable, str(node_executable()), "--ros-args"]
        for name, value in params.items():
            text = str(value).lower() if isinstance(value, bool) else str(value)
            argv += ["-p", f"{name}:={text}"]
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT,
                                     env={**os.environ, **(env or {})},
                                     start_new_session=True)

    def output(self) -> str:
        """Everything the node printed so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait(self, timeout_s: float) -> int | None:
        """Exit status, or None when still running after ``timeout_s``."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM (rclpy's handler shuts down cleanly), then SIGKILL; return the status."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            if self.wait(timeout_s) is None:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode


@pytest.fixture
def start_node(tmp_path) -> Iterator[Callable[..., NodeProcess]]:
    """Factory: ``start_node(params, env=None)``; every node is stopped afterwards."""
    started: list[NodeProcess] = []

    def start(params: dict[str, object], env: dict[str, str] | None = None) -> NodeProcess:
        node = NodeProcess(tmp_path / f"node{len(started)}.log", params, env)
        started.append(node)
        return node

    yield start
    for node in started:
        node.stop()


class Listener:
    """An rclpy node in the test process that records what arrives on topics."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("audio_capture_test_listener", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def subscribe_chunks(self) -> list:
        """Collect AudioChunks from /audio/chunks with the node's QoS, with arrival times."""
        from hand_msgs.msg import AudioChunk
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        received: list = []
        self.node.create_subscription(
            AudioChunk, "/audio/chunks",
            lambda msg: received.append((time.monotonic(), msg)),
            QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE),
        )
        return received

    def subscribe_diagnostics(self) -> list:
        """Collect DiagnosticArrays from /diagnostics."""
        from diagnostic_msgs.msg import DiagnosticArray

        received: list = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", received.append, 50)
        return received

    def publishers(self, topic: str) -> int:
        """Publishers of ``topic`` this node's graph knows (DDS discovery takes seconds)."""
        return self.node.count_publishers(topic)

    def spin_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Spin until ``predicate()`` or the timeout; return whether it came true."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def close(self) -> None:
        """Tear the node and context down."""
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def listener() -> Iterator[Listener]:
    """A fresh listener node per test (subscriptions do not leak between tests)."""
    made = Listener()
    yield made
    made.close()
