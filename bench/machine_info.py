"""What a reader needs to compare timings, without importing torch (a peer's memory
figure must not carry it)."""

from __future__ import annotations

import os
import pathlib
import platform
import subprocess

REPO = pathlib.Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo (platform's guess elsewhere)."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or ""


def git_commit() -> str:
    """The checkout's short commit, empty when git is not there."""
    try:
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return ""


def basic_notes() -> dict[str, object]:
    """CPU, cores, load, Python, platform and commit."""
    return {"cpu": cpu_name(), "logical_cores": os.cpu_count(),
            "load_average_1_5_15": list(os.getloadavg()),
            "python": platform.python_version(), "platform": platform.platform(),
            "git_commit": git_commit()}
