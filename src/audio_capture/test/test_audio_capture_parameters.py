"""audio_capture's parameters (issue 15, finding 3): start and run-time fuzz.

Every parameter set to a wrong type, NaN, inf, a negative and an out-of-range value is
refused at start with one sentence naming it (in-process, all of them) and exit status
2 for a process; at run time every set is refused (all are read-only) and the node
keeps publishing.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
import wave
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from audio_capture.audio_capture_node import PARAMETERS, AudioCaptureNode, _spec  # noqa: E402
from audio_capture.capture_error import AudioCaptureError  # noqa: E402
from hand_msgs.msg import AudioChunk  # noqa: E402
from node_common.testing import cases, fuzz_run_time  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
SPECS = {name: _spec(name) for name in PARAMETERS}


@pytest.fixture
def wav(tmp_path) -> Path:
    path = tmp_path / "tone.wav"
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(16000)
        w.writeframes((np.sin(np.arange(8000) / 5) * 3000).astype("<i2").tobytes())
    return path


@pytest.fixture
def ros():
    rclpy.init()
    node = rclpy.create_node("audio_capture_param_probe")
    yield node
    node.destroy_node()
    rclpy.shutdown()


def test_parameter_fuzz_at_start(ros, wav):
    base = {"source": "file", "file": str(wav)}
    problems = []
    for name, label, value, must_refuse in cases(SPECS):
        overrides = [Parameter(k, value=v) for k, v in base.items() if k != name]
        try:
            node = AudioCaptureNode(parameter_overrides=[*overrides, Parameter(name, value=value)])
        except AudioCaptureError as err:
            if name not in str(err) and str(value) not in str(err) or "\n" in str(err):
                problems.append(f"{name} {label}: unclear error {err}")
            continue
        if must_refuse:
            problems.append(f"{name} accepted {label} value {value!r}")
        node.destroy_node()
    assert problems == []


@pytest.mark.parametrize("setting", ["chunk_ms:=0.0", "output_rate:=-5", "block_ms:=.nan",
                                     "channels:=abc", "diagnostics_period_s:=0.0"])
def test_a_bad_start_value_is_one_fatal_line_and_exit_2(setting, wav):
    proc = subprocess.run([sys.executable, "-m", "audio_capture.audio_capture_node",
                           "--ros-args", "-p", "source:=file", "-p", f"file:={wav}",
                           "-p", setting], capture_output=True, text=True, timeout=60)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2 and "Traceback" not in out, out
    fatal = [line for line in out.splitlines() if "FATAL" in line]
    assert len(fatal) == 1 and setting.split(":=")[0] in fatal[0], out


def test_parameter_fuzz_at_run_time_every_set_is_refused(ros, wav):
    chunks = []
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    ros.create_subscription(AudioChunk, "/audio/chunks", chunks.append, qos)
    proc = subprocess.Popen([sys.executable, "-m", "audio_capture.audio_capture_node",
                             "--ros-args", "-p", "source:=file", "-p", f"file:={wav}",
                             "-p", "loop:=true"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    client = AsyncParameterClient(ros, "audio_capture")
    try:
        assert client.wait_for_services(30)
        assert fuzz_run_time(ros, client, SPECS) == []
        seen = len(chunks)
        end = time.monotonic() + 20
        while len(chunks) < seen + 5 and time.monotonic() < end:
            rclpy.spin_once(ros, timeout_sec=0.05)
        assert len(chunks) >= seen + 5 and proc.poll() is None, "the node stopped publishing"
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=10)
    assert "Traceback" not in proc.stdout.read().decode(errors="replace")
