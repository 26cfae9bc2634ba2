"""Start ROS 2 processes for tests and always clean them up.

Every child gets the test run's environment (its ROS_DOMAIN_ID, localhost-only
discovery) and its own process group, so a stuck node cannot outlive the test.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path


class ManagedProcess:
    """A child process whose combined output is kept in a file for failure messages."""

    def __init__(self, argv: Sequence[str], log_dir: Path, name: str,
                 env: dict[str, str] | None = None, stdin: bool = False) -> None:
        """``stdin=True``: the child reads lines that ``send`` writes."""
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            list(argv),
            stdin=subprocess.PIPE if stdin else None,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )

    def output(self) -> str:
        """Everything the process printed so far."""
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def send(self, line: str) -> None:
        """Write one line to the child's stdin (made with ``stdin=True``)."""
        assert self.proc.stdin is not None, f"{self.name} was started without stdin"
        self.proc.stdin.write((line.rstrip("\n") + "\n").encode())
        self.proc.stdin.flush()

    def alive(self) -> bool:
        """Whether the process is still running."""
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> int:
        """Signal the process group, wait, escalate to SIGKILL; return the exit status."""
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)
        self._log.close()
        return self.proc.returncode


def python_process(code: str, log_dir: Path, name: str, **kwargs) -> ManagedProcess:
    """Run ``code`` in a fresh interpreter of this environment."""
    return ManagedProcess([sys.executable, "-u", "-c", code], log_dir, name, **kwargs)


def node_process(package: str, executable: str, log_dir: Path, name: str,
                 ros_args: Sequence[str] = (), **kwargs) -> ManagedProcess:
    """Run an installed node the way `ros2 run` does (via `speech-hand run`)."""
    argv = [sys.executable, "-m", "speech_hand_cli.cli", "run", package, executable]
    if ros_args:
        argv += ["--ros-args", *ros_args]
    return ManagedProcess(argv, log_dir, name, **kwargs)


def wait_for(predicate, timeout_s: float, interval_s: float = 0.05) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())
