"""hand_driver's parameters (issue 15, findings 2 and 3) and its trajectory QoS (finding 4).

Start: every declared parameter set to a wrong type, NaN, inf, a negative and an
out-of-range value is refused in one sentence (in-process, all of them), and the
process prints one FATAL line and exits 2 without a traceback (a sample per kind).
Run time: every such set is refused with a reason or, when legal, visibly applied, and
the node is alive afterwards; limits and gains act on the running hand.
"""

from __future__ import annotations

import math
import os
import random
import signal
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from driver_testing import lease_publisher_script, refused_start  # noqa: E402
from hand_driver.errors import HandDriverError  # noqa: E402
from hand_driver.hand_driver_node import PARAMETERS, HandDriverNode  # noqa: E402
from hand_msgs.msg import FingerControllerState  # noqa: E402
from node_common.parameters import ParameterError  # noqa: E402
from node_common.testing import (  # noqa: E402
    cases,
    fuzz_run_time,
    get_remote,
    set_remote,
    start_node,
    stop_node,
)
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float32MultiArray  # noqa: E402

os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# What `ros2 topic pub` and a plain rclpy publisher offer: no liveliness lease.
DEFAULT_QOS = QoSProfile(depth=10)


@pytest.fixture
def ros():
    rclpy.init()
    node = rclpy.create_node("hand_driver_param_probe")
    yield node
    node.destroy_node()
    rclpy.shutdown()


def spin_until(node, predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not predicate():
        rclpy.spin_once(node, timeout_sec=0.02)
    return predicate()


def test_every_bad_start_value_is_refused_in_one_sentence(ros):
    refused = 0
    for name, label, value, must_refuse in cases(PARAMETERS):
        try:
            node = HandDriverNode(parameter_overrides=[Parameter(name, value=value)])
        except ParameterError as err:
            assert name in str(err) and "\n" not in str(err), (name, label, str(err))
            refused += 1
            continue
        except HandDriverError as err:  # legal alone, impossible together (min < max ...)
            assert not must_refuse, (name, label, value)
            assert "\n" not in str(err)
            refused += 1
            continue
        assert not must_refuse, f"{name} accepted {label} value {value!r} at start"
        node.destroy_node()
    assert refused > 4 * len(PARAMETERS)


@pytest.mark.parametrize("setting", [
    "rate_hz:=0.0", "rate_hz:=-5.0", "gains.default.p:=abc", "gains.default.p:=.nan",
    "measurement_timeout_s:=-1.0", "diagnostics_period_s:=0.0", "backend:=xyz",
    "limits.max:=[0.3,0.3]", "profile.max_velocity_per_s:=.inf",
    "gains.default.output_max:=-1.0",
])
def test_a_bad_start_value_is_one_fatal_line_and_exit_2(setting):
    fatal, out = refused_start(setting)
    assert len(fatal) == 1, out
    assert setting.split(":=")[0] in fatal[0] or "PID" in fatal[0], out


def test_every_bad_run_time_set_is_refused_or_applied_and_the_node_lives(ros):
    driver = start_node("hand_driver.hand_driver_node")
    client = AsyncParameterClient(ros, "hand_driver")
    try:
        assert client.wait_for_services(30), "hand_driver parameter services never came"
        assert fuzz_run_time(ros, client, PARAMETERS) == []
        assert driver.poll() is None, "hand_driver died during the fuzz"
        assert get_remote(ros, client, "rate_hz") == 100.0
    finally:
        log = stop_node(driver)
    assert "Traceback" not in log, log


def test_run_time_limits_and_gains_act_on_the_hand_and_bad_ones_are_refused(ros):
    joints: list[list[float]] = []
    states: list[FingerControllerState] = []
    ros.create_subscription(JointState, "/hand/joint_states",
                            lambda m: joints.append(list(m.position)), 10)
    ros.create_subscription(FingerControllerState, "/hand/controller_state", states.append, 10)
    pub = ros.create_publisher(Float32MultiArray, "/hand/trajectory", DEFAULT_QOS)
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node")
    client = AsyncParameterClient(ros, "hand_driver")
    try:
        assert client.wait_for_services(30)
        assert spin_until(ros, lambda: len(joints) > 20, 30), "no joint states"
        assert spin_until(ros, lambda: pub.get_subscription_count() >= 1, 30)
        pub.publish(Float32MultiArray(data=[1.0] * 5))
        assert spin_until(ros, lambda: min(joints[-1]) > 0.97, 20), joints[-1:]

        for name, value in (("gains.default.p", -5.0), ("gains.default.p", math.nan),
                            ("rate_hz", 0.0), ("backend", "xyz"),
                            ("limits.max", [0.3, 0.3, 0.3, 0.3]),
                            ("limits.min", [0.5] * 5 + [0.0])):
            result = set_remote(ros, client, name, value)
            assert not result.successful and result.reason, (name, value)
        assert set_remote(ros, client, "limits.min", [0.9] * 5).successful
        assert set_remote(ros, client, "limits.min", [0.0] * 5).successful
        result = set_remote(ros, client, "limits.max", [0.0] * 5)  # min < max violated
        assert not result.successful and "min < max" in result.reason

        assert set_remote(ros, client, "limits.max", [0.3] * 5).successful
        assert spin_until(ros, lambda: max(joints[-1]) < 0.33, 20), joints[-1:]
        assert spin_until(ros, lambda: states and max(states[-1].setpoint) <= 0.3 + 1e-6, 5)

        # a live output clamp: the actuators get at most 0.1, the plant (gain 1.25) settles
        # near 0.125, short of the 0.3 setpoint
        assert set_remote(ros, client, "gains.default.output_max", 0.1).successful
        assert spin_until(ros, lambda: max(states[-1].output) <= 0.1 + 1e-6
                          and max(joints[-1]) < 0.14, 20), joints[-1:]
        assert driver.poll() is None
    finally:
        log = stop_node(driver)
        stop_node(sim)
    assert "parameters set: limits.max=[0.3, 0.3, 0.3, 0.3, 0.3]" in log, log


def test_a_default_qos_publisher_moves_the_hand(ros):
    joints: list[list[float]] = []
    ros.create_subscription(JointState, "/hand/joint_states",
                            lambda m: joints.append(list(m.position)), 10)
    pub = ros.create_publisher(Float32MultiArray, "/hand/trajectory", DEFAULT_QOS)
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node")
    try:
        assert spin_until(ros, lambda: len(joints) > 20, 30), "no joint states"
        assert spin_until(ros, lambda: pub.get_subscription_count() >= 1, 30), \
            "the driver has no subscription a default-QoS publisher matches"
        pub.publish(Float32MultiArray(data=[1.0, 0.0, 1.0, 0.0, 1.0]))
        assert spin_until(ros, lambda: [round(x) for x in joints[-1]] == [1, 0, 1, 0, 1]
                          and min(abs(x - round(x)) for x in joints[-1]) < 0.03, 20), \
            joints[-1:]
    finally:
        log = stop_node(driver)
        stop_node(sim)
    assert "incompatible" not in log.lower(), log


LEASE_PUBLISHER = lease_publisher_script("lease_publisher", """
    while pub.get_subscription_count() < 2:  # the driver's data and liveliness readers
        rclpy.spin_once(node, timeout_sec=0.05)
    pub.publish(Float32MultiArray(data=[1.0] * 5))
    print("published", flush=True)
""")


def test_a_sigkilled_lease_publisher_is_detected_within_about_a_second(ros):
    states: list[tuple[float, list[float]]] = []
    ros.create_subscription(
        FingerControllerState, "/hand/controller_state",
        lambda m: states.append((time.monotonic(), list(m.trajectory))), 10)
    # A plain publisher alongside, as `ros2 topic pub` would be: it must not stop the rule.
    ros.create_publisher(Float32MultiArray, "/hand/trajectory", DEFAULT_QOS)
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node", "source_lost_hold_s:=0.0")
    source = subprocess.Popen([sys.executable, "-c", LEASE_PUBLISHER], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, start_new_session=True)
    try:
        assert spin_until(ros, lambda: states and states[-1][1] == [1.0] * 5, 60), \
            "the lease publisher's trajectory never reached the driver"
        spin_until(ros, lambda: False, 0.5)
        os.killpg(source.pid, signal.SIGKILL)
        killed = time.monotonic()
        assert spin_until(ros, lambda: states[-1][1] == [0.0] * 5, 10), "never relaxed"
        relaxed_after = next(t for t, traj in states if t > killed and traj == [0.0] * 5)
        assert relaxed_after - killed < 2.0, f"took {relaxed_after - killed:.2f} s"
    finally:
        source.wait()
        log = stop_node(driver)
        stop_node(sim)
    assert "trajectory source lost liveliness" in log, log
