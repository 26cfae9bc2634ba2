"""hand_sim's parameters (issue 15, findings 2 and 3): start and run-time fuzz.

Every declared parameter set to a wrong type, NaN, inf, a negative and an out-of-range
value: refused in one sentence at start (in-process, all of them; one FATAL line and
exit 2 for a process), refused with a reason or applied at run time, the node alive.
"""

from __future__ import annotations

import os
import random
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from hand_sim.errors import HandSimError  # noqa: E402
from hand_sim.hand_sim_node import PARAMETERS, HandSimNode  # noqa: E402
from node_common.testing import fuzz_run_time, fuzz_start, set_remote, start_node, stop_node  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float32MultiArray  # noqa: E402

os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture
def ros():
    rclpy.init()
    node = rclpy.create_node("hand_sim_param_probe")
    yield node
    node.destroy_node()
    rclpy.shutdown()


def test_parameter_fuzz_at_start(ros):
    problems = fuzz_start(lambda o: HandSimNode(parameter_overrides=o), PARAMETERS,
                          (HandSimError,))
    assert problems == []


@pytest.mark.parametrize("setting", ["rate_hz:=0.0", "gain:=abc", "tau_s:=.nan",
                                     "adc_bits:=99", "gain:=0.5", "gian:=0.5"])
def test_a_bad_start_value_is_one_fatal_line_and_exit_2(setting):
    proc = start_node("hand_sim.hand_sim_node", setting)
    try:
        rc = proc.wait(timeout=60)
    finally:
        out = stop_node(proc)
    assert rc == 2 and "Traceback" not in out, out
    assert len([line for line in out.splitlines() if "FATAL" in line]) == 1, out


def test_parameter_fuzz_at_run_time_and_a_live_timeout_acts(ros):
    states: list[JointState] = []
    ros.create_subscription(JointState, "/hand/joint_states", states.append, 10)
    pub = ros.create_publisher(Float32MultiArray, "/hand/motor_command", 1)
    proc = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    client = AsyncParameterClient(ros, "hand_sim")
    try:
        assert client.wait_for_services(30)
        assert fuzz_run_time(ros, client, PARAMETERS) == []
        # command_timeout_s is live: with 5 s, one command keeps driving for seconds
        assert set_remote(ros, client, "command_timeout_s", 5.0).successful
        end = time.monotonic() + 30
        while pub.get_subscription_count() < 1 and time.monotonic() < end:
            rclpy.spin_once(ros, timeout_sec=0.05)
        pub.publish(Float32MultiArray(data=[1.0] * 5))
        end = time.monotonic() + 20
        while time.monotonic() < end and not (states and min(states[-1].position) > 0.9):
            rclpy.spin_once(ros, timeout_sec=0.02)
        assert states and min(states[-1].position) > 0.9, "a single command stopped early"
        assert proc.poll() is None
    finally:
        log = stop_node(proc)
    assert "Traceback" not in log
