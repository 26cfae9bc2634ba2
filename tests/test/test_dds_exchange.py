"""Two separate processes exchange the graph's message types over real DDS."""

from __future__ import annotations

import subprocess
import sys

import pytest
from speech_hand_tests.processes import python_process, wait_for

TALKER = r"""
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from hand_msgs.msg import AudioChunk
from std_msgs.msg import Float32MultiArray
rclpy.init()
node = rclpy.create_node("test_talker")
audio = node.create_publisher(AudioChunk, "/audio/chunks",
                              QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
traj = node.create_publisher(Float32MultiArray, "/hand/trajectory", 10)
seq = 0
def tick():
    global seq
    chunk = AudioChunk()
    chunk.header.stamp = node.get_clock().now().to_msg()
    chunk.seq = seq
    chunk.sample_rate = 16000
    chunk.channels = 1
    chunk.samples = [(seq * 7 + i) % 30000 - 15000 for i in range(1600)]
    audio.publish(chunk)
    traj.publish(Float32MultiArray(data=[1.0, 0.0, 1.0, 1.0, 0.25]))
    seq += 1
node.create_timer(0.05, tick)
try:
    rclpy.spin(node)
except KeyboardInterrupt:
    pass
"""

LISTENER = r"""
import sys
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from hand_msgs.msg import AudioChunk
from std_msgs.msg import Float32MultiArray
rclpy.init()
node = rclpy.create_node("test_listener")
chunks, trajs = [], []
node.create_subscription(AudioChunk, "/audio/chunks", chunks.append,
                         QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
node.create_subscription(Float32MultiArray, "/hand/trajectory", trajs.append, 10)
while len(chunks) < 10 or len(trajs) < 10:
    rclpy.spin_once(node, timeout_sec=0.1)
seqs = [c.seq for c in chunks]
first = chunks[0]
expected = [(first.seq * 7 + i) % 30000 - 15000 for i in range(1600)]
assert list(first.samples) == expected, "samples changed in transit"
assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"seq not contiguous: {seqs}"
assert first.sample_rate == 16000 and first.channels == 1
print("TRAJ", [round(v, 3) for v in trajs[-1].data])
print("OK", len(chunks), len(trajs))
"""


def test_audio_chunks_and_trajectories_cross_processes(tmp_path):
    talker = python_process(TALKER, tmp_path, "talker")
    listener = python_process(LISTENER, tmp_path, "listener")
    try:
        finished = wait_for(lambda: not listener.alive(), timeout_s=60)
        assert finished, "listener got nothing in 60 s:\n" + listener.output()
        assert listener.proc.returncode == 0, listener.output()
        out = listener.output()
        assert "OK" in out
        assert "TRAJ [1.0, 0.0, 1.0, 1.0, 0.25]" in out
    finally:
        listener.stop()
        talker.stop()


def test_echo_prints_a_published_trajectory(tmp_path):
    talker = python_process(TALKER, tmp_path, "talker")
    try:
        result = subprocess.run(
            [sys.executable, "-m", "speech_hand_cli.cli", "echo", "/hand/trajectory",
             "--once", "--timeout-s", "60"],
            capture_output=True, text=True, timeout=90,
        )
    finally:
        talker.stop()
    assert result.returncode == 0, result.stderr
    assert "data:\n- 1.0\n- 0.0\n- 1.0\n- 1.0\n- 0.25\n" in result.stdout  # ros2cli's block layout
    assert result.stdout.rstrip().endswith("---")


def test_echo_reports_a_missing_topic_clearly():
    result = subprocess.run(
        [sys.executable, "-m", "speech_hand_cli.cli", "echo", "/no/such/topic", "--timeout-s", "1"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 1
    assert "could not determine the type of /no/such/topic" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("type_name", ["std_msgs/msg/Nope", "bad"])
def test_echo_rejects_an_unknown_type(type_name):
    result = subprocess.run(
        [sys.executable, "-m", "speech_hand_cli.cli", "echo", "/x", "--type", type_name,
         "--timeout-s", "1"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 1
    assert type_name in result.stderr
