"""`speech-hand topic|node|param` against live nodes (hand_sim + hand_driver, sim backend).

Each command runs as its own process through the installed entry point's module, the way
a user types it, and is checked against what the nodes really do.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy")
from speech_hand_tests.processes import ManagedProcess, node_process, wait_for  # noqa: E402

SIM_RATE_HZ = 50.0


def cli(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run ``speech-hand ARGV`` and return its result."""
    return subprocess.run([sys.executable, "-m", "hand_bringup.cli", *argv],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def hand(tmp_path_factory):
    """hand_sim at 50 Hz and hand_driver (sim backend), until the module's tests end."""
    logs = tmp_path_factory.mktemp("ros_cli")
    sim = node_process("hand_sim", "hand_sim_node", logs, "hand_sim",
                       ros_args=["-p", f"rate_hz:={SIM_RATE_HZ}"])
    driver = node_process("hand_driver", "hand_driver_node", logs, "hand_driver",
                          ros_args=["-p", "backend:=sim"])
    try:
        assert wait_for(lambda: "/hand_driver" in cli("node", "list").stdout.split(), 60), (
            sim.output() + driver.output())
        yield sim, driver
    finally:
        for proc in (driver, sim):
            proc.stop()


def test_node_list_names_the_running_nodes_and_hides_itself(hand):
    # DDS discovery is incremental: a fresh process may see part of the graph at first.
    out: list[str] = []

    def listed() -> bool:
        out[:] = cli("node", "list").stdout.split()
        return {"/hand_sim", "/hand_driver"} <= set(out)

    assert wait_for(listed, 60), out
    assert not [n for n in out if "speech_hand_cli" in n]
    assert wait_for(lambda: int(cli("node", "list", "--count-nodes").stdout) >= 2, 60)


def test_node_info_shows_the_simulators_topics_and_services(hand):
    result = cli("node", "info", "/hand_sim")
    assert result.returncode == 0, result.stderr
    subs = result.stdout.split("Publishers:")[0]
    assert "/hand/motor_command: std_msgs/msg/Float32MultiArray" in subs
    assert "/hand/joint_states: sensor_msgs/msg/JointState" in result.stdout
    assert "/hand_sim/set_parameters: rcl_interfaces/srv/SetParameters" in result.stdout
    missing = cli("node", "info", "/no_such_node", "--spin-time", "1")
    assert missing.returncode == 1 and "unable to find node '/no_such_node'" in missing.stderr


def test_topic_list_and_info_match_the_graph(hand):
    wanted = {"/hand/joint_states [sensor_msgs/msg/JointState]",
              "/hand/trajectory [std_msgs/msg/Float32MultiArray]"}
    deadline = time.monotonic() + 60  # discovery is slower on a busy machine
    listing: list[str] = []
    while time.monotonic() < deadline and not wanted <= set(listing):
        listing = cli("topic", "list", "-t", "--spin-time", "2").stdout.splitlines()
    assert wanted <= set(listing), listing
    deadline = time.monotonic() + 60  # both ends discovered, on a busy machine too
    while True:
        info = cli("topic", "info", "/hand/motor_command", "-v")
        both = "Publisher count: 1" in info.stdout and "Subscription count: 1" in info.stdout
        if both or time.monotonic() > deadline:
            break
    assert info.returncode == 0, info.stderr
    assert "Type: std_msgs/msg/Float32MultiArray" in info.stdout
    assert "Publisher count: 1" in info.stdout and "Subscription count: 1" in info.stdout
    assert "Node name: hand_driver" in info.stdout and "Node name: hand_sim" in info.stdout
    assert "Reliability: RELIABLE" in info.stdout
    unknown = cli("topic", "info", "/nothing/here", "--spin-time", "1")
    assert unknown.returncode == 1 and "unknown topic '/nothing/here'" in unknown.stderr


def test_topic_hz_is_within_20_percent_of_the_simulators_rate(hand):
    result = cli("topic", "hz", "/hand/joint_states", "--reports", "4", "--window", "100",
                 "--timeout-s", "30")
    assert result.returncode == 0, result.stderr
    rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+)", result.stdout)]
    assert len(rates) == 4
    assert abs(rates[-1] - SIM_RATE_HZ) <= 0.2 * SIM_RATE_HZ, result.stdout


def test_topic_echo_prints_the_joint_states(hand):
    result = cli("topic", "echo", "/hand/joint_states", "--once", "--timeout-s", "30")
    assert result.returncode == 0, result.stderr
    assert "name: [thumb, index, middle, ring, pinky]" in result.stdout


def test_topic_pub_moves_the_simulated_hand(hand, tmp_path):
    """A trajectory published by hand reaches the fingers through hand_driver and hand_sim.

    hand_driver's /hand/trajectory subscription asks for AUTOMATIC liveliness with a 1 s
    lease (how it notices a dead traj_cnn), so the publisher offers exactly that.
    """
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    target = [0.2, 0.9, 0.9, 0.9, 0.9]
    pub = ManagedProcess([
        sys.executable, "-m", "hand_bringup.cli", "topic", "pub", "/hand/trajectory",
        "std_msgs/msg/Float32MultiArray", f"{{data: {target}}}", "--rate", "5",
        "--times", "200", "--qos-depth", "10", "--qos-liveliness", "automatic",
        "--qos-liveliness-lease-duration-seconds", "1"], tmp_path, "pub")
    rclpy.init()
    node = rclpy.create_node("test_pub_watcher", start_parameter_services=False)
    latest: list[list[float]] = []
    node.create_subscription(JointState, "/hand/joint_states",
                             lambda m: latest.append(list(m.position)),
                             QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    try:
        def reached() -> bool:
            rclpy.spin_once(node, timeout_sec=0.05)
            return bool(latest) and all(
                abs(p - t) <= 0.05 for p, t in zip(latest[-1], target, strict=True))

        assert wait_for(reached, 60, interval_s=0.0), (
            f"last joint state {latest[-1:]}\n{pub.output()}\n{hand[1].output()[-2000:]}")
        assert "publisher: beginning loop" in pub.output()
    finally:
        pub.stop()
        node.destroy_node()
        rclpy.try_shutdown()


def test_topic_pub_rejects_a_bad_message_with_a_clear_error(hand):
    result = cli("topic", "pub", "/hand/trajectory", "std_msgs/msg/Float32MultiArray",
                 "{dat: [1]}", "--once")
    assert result.returncode == 1
    assert "has no field 'dat'; fields: layout, data" in result.stderr
    result = cli("topic", "pub", "/x", "std_msgs/msg/Float32MultiArray", "{data: [a]}")
    assert result.returncode == 1 and "expected a number" in result.stderr


def test_param_get_set_describe_round_trip(hand):
    """Find a writable double of hand_sim, set it, read it back, describe it, dump it."""
    names = cli("param", "list", "/hand_sim", "--param-type").stdout.splitlines()
    doubles = [line.split()[0] for line in names if "(type: double)" in line]
    assert "rate_hz" in doubles
    described = cli("param", "describe", "/hand_sim", *doubles)
    assert described.returncode == 0, described.stderr
    blocks = described.stdout.split("Parameter name: ")[1:]
    assert "Type: double" in blocks[doubles.index("rate_hz")]
    assert "Description: " in blocks[doubles.index("rate_hz")]
    writable = [n for n, b in zip(doubles, blocks, strict=True) if "Read only: true" not in b
                and n != "rate_hz"]
    assert writable, described.stdout
    name = "command_timeout_s" if "command_timeout_s" in writable else writable[0]
    before = float(cli("param", "get", "/hand_sim", name, "--hide-type").stdout)
    new = round(before * 1.5, 4) or 0.5
    block = blocks[doubles.index(name)]
    bounds = re.search(r"Min value: ([-0-9.e]+)\s+Max value: ([-0-9.e]+)", block)
    if bounds:  # stay inside a declared range: halfway to its top
        new = round(before + (float(bounds.group(2)) - before) / 2, 4)
    result = cli("param", "set", "/hand_sim", name, str(new))
    assert result.returncode == 0 and "Set parameter successful" in result.stdout, result
    assert cli("param", "get", "/hand_sim", name).stdout.strip() == f"Double value is: {new}"
    dump = cli("param", "dump", "/hand_sim")
    assert f"    {name}: {new}" in dump.stdout and dump.stdout.startswith("/hand_sim:\n")
    cli("param", "set", "/hand_sim", name, str(before))


def test_param_set_of_a_wrong_type_is_refused_by_the_node(hand):
    result = cli("param", "set", "/hand_sim", "rate_hz", "fast")
    assert result.returncode == 1 and "Setting parameter failed" in result.stdout
    assert cli("param", "get", "/hand_sim", "rate_hz", "--hide-type").stdout.strip() == str(
        SIM_RATE_HZ)


def test_param_commands_name_a_missing_node(hand):
    result = cli("param", "get", "/no_such_node", "x", "--timeout", "1")
    assert result.returncode == 1
    assert "'/no_such_node' offers no parameter services" in result.stderr
    assert "running: " in result.stderr
