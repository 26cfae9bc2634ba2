"""`speech-hand topic|node|param` against live nodes (hand_sim + hand_driver, sim backend).

Each command runs as its own process through the installed entry point's module, the way
a user types it, and is checked against what the nodes really do.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy")
from speech_hand_tests.processes import ManagedProcess, node_process, wait_for  # noqa: E402

SIM_RATE_HZ = 50.0


def cli(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run ``speech-hand ARGV`` and return its result."""
    return subprocess.run([sys.executable, "-m", "speech_hand_cli.cli", *argv],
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
    # ros2cli's block layout: rosidl_runtime_py dumps with default_flow_style=False.
    assert "name:\n- thumb\n- index\n- middle\n- ring\n- pinky\n" in result.stdout
    assert result.stdout.startswith("header:\n  stamp:\n    sec: ")


def test_topic_echo_takes_a_positional_type_a_field_and_qos_options(hand):
    """Issue 41, item 7: --field, the positional type and --qos-* were unrecognized."""
    result = cli("topic", "echo", "/hand/joint_states", "sensor_msgs/msg/JointState",
                 "--field", "position", "--once", "--qos-reliability", "reliable",
                 "--qos-depth", "5", "--timeout-s", "30")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) == 6 and lines[-1] == "---", result.stdout
    assert all(0.0 <= float(line[2:]) <= 1.0 for line in lines[:5] if line.startswith("- "))
    bad = cli("topic", "echo", "/hand/joint_states", "--field", "header.nope", "--once",
              "--timeout-s", "30")
    assert bad.returncode == 1 and "header has no field 'nope'" in bad.stderr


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
        sys.executable, "-m", "speech_hand_cli.cli", "topic", "pub", "/hand/trajectory",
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


def _log(proc: ManagedProcess) -> str:
    """All a process printed, also after stop() closed its log."""
    return proc.log_path.read_text(errors="replace")


def _background(tmp_path, name: str, *argv: str) -> ManagedProcess:
    return ManagedProcess([sys.executable, "-u", "-m", "speech_hand_cli.cli", *argv], tmp_path,
                          name)


def test_topic_echo_waits_for_a_topic_that_does_not_exist_yet(hand, tmp_path):
    """Issue 41, item 5: it hung silently; ros2cli says the topic is not published yet."""
    echo = _background(tmp_path, "echo", "topic", "echo", "/late/topic", "--once")
    pub = None
    try:
        assert wait_for(lambda: "does not appear to be published yet" in echo.output(), 60), (
            echo.output())
        pub = _background(tmp_path, "pub", "topic", "pub", "/late/topic",
                          "std_msgs/msg/String", "{data: late}", "--rate", "2")
        assert wait_for(lambda: not echo.alive(), 60), echo.output() + pub.output()
        assert echo.stop() == 0 and "data: late\n---\n" in _log(echo), _log(echo)
    finally:
        echo.stop()
        if pub is not None:
            pub.stop()
    gone = cli("topic", "echo", "/never/there", "--once", "--timeout-s", "3")
    assert gone.returncode == 1 and "could not determine the type of /never/there" in (
        gone.stderr)


def test_topic_echo_hears_a_latched_message(hand, tmp_path):
    """Issue 41, item 6: echo's subscription was volatile, so it missed what was latched."""
    pub = _background(tmp_path, "latched", "topic", "pub", "/latched/words",
                      "std_msgs/msg/String", "{data: latched}", "--qos-durability",
                      "transient_local", "-w", "0", "--times", "1", "--keep-alive", "600")
    try:
        assert wait_for(lambda: "publishing #1" in pub.output(), 60), pub.output()
        result = cli("topic", "echo", "/latched/words", "--once", "--timeout-s", "30")
        assert result.returncode == 0, result.stderr + pub.output()
        assert result.stdout == "data: latched\n---\n"
        # Asked for volatile explicitly, it gets nothing: the adaptation is what helped.
        volatile = cli("topic", "echo", "/latched/words", "--once", "--timeout-s", "4",
                       "--qos-durability", "volatile")
        assert volatile.returncode == 1 and "no message on /latched/words" in volatile.stderr
    finally:
        pub.stop()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize(("argv", "running"), [
    (["topic", "hz", "/hand/joint_states"], "average rate: "),
    (["topic", "echo", "/hand/joint_states"], "---"),
    (["topic", "pub", "/signals/pub", "std_msgs/msg/String", "{data: x}", "-r", "20"],
     "publishing #3:"),
], ids=["hz", "echo", "pub"])
def test_a_signal_ends_the_command_with_status_0_and_no_traceback(hand, tmp_path, argv,
                                                                   running, sig):
    """Issue 41, item 3: SIGTERM raised ExternalShutdownException or RCLError."""
    proc = _background(tmp_path, argv[1], *argv)
    try:
        assert wait_for(lambda: running in proc.output(), 60), proc.output()
    finally:
        status = proc.stop(sig, timeout_s=30)
    assert status == 0, _log(proc)[-3000:]
    assert "Traceback" not in _log(proc) and "Error" not in _log(proc), _log(proc)


def test_param_get_of_an_unknown_name_says_parameter_not_set(hand):
    """Issue 41, item 2: it was an IndexError."""
    result = cli("param", "get", "/hand_sim", "nope")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith("speech-hand param get: Parameter not set: ")


def test_param_set_types_values_as_ros2cli_and_the_node_judges_them(hand):
    """Issue 41, item 2: a mapping or a date was a TypeError, a huge int a SystemError."""
    for text in ("{a: 1}", "2020-01-01"):  # sent as strings, refused by a double parameter
        result = cli("param", "set", "/hand_sim", "command_timeout_s", text)
        assert result.returncode == 1 and "Traceback" not in result.stderr, result
        assert result.stdout.startswith("Setting parameter failed: Wrong parameter type") and (
            "STRING" in result.stdout), result.stdout
    huge = cli("param", "set", "/hand_sim", "command_timeout_s", "99999999999999999999")
    assert huge.returncode == 1 and "out of range: an integer parameter is 64-bit" in (
        huge.stderr) and huge.stderr.count("\n") == 1


def test_param_load_sets_a_dump_and_delete_keeps_the_nodes_refusal(hand, tmp_path):
    """`param load` applies a --params-file; read-only parameters keep the node's reason."""
    import yaml

    dump = cli("param", "dump", "/hand_sim")
    assert dump.returncode == 0, dump.stderr
    data = yaml.safe_load(dump.stdout)
    before = data["/hand_sim"]["ros__parameters"]["command_timeout_s"]
    data["/hand_sim"]["ros__parameters"]["command_timeout_s"] = round(before + 0.05, 4)
    path = tmp_path / "hand_sim.yaml"
    path.write_text(yaml.safe_dump(data))
    try:
        result = cli("param", "load", "/hand_sim", str(path))
        assert "Set parameter command_timeout_s successful" in result.stdout, result
        # rate_hz is read-only: refused with the node's own reason, so the status is 1.
        assert "Set parameter rate_hz failed: Trying to set a read-only parameter" in (
            result.stderr) and result.returncode == 1, result
        got = cli("param", "get", "/hand_sim", "command_timeout_s", "--hide-type").stdout
        assert float(got) == round(before + 0.05, 4)
    finally:
        cli("param", "set", "/hand_sim", "command_timeout_s", str(before))
    deleted = cli("param", "delete", "/hand_sim", "rate_hz")
    assert deleted.returncode == 1, deleted
    assert deleted.stdout.startswith("Deleting parameter failed: Trying to set a read-only")
    assert cli("param", "get", "/hand_sim", "rate_hz", "--hide-type").stdout.strip() == str(
        SIM_RATE_HZ)
