"""Who may move the hand (issue 40): hand_driver's trajectory publishers and accept_from.

Every publisher on /hand/trajectory is logged and counted on /diagnostics. With the
default accept_from ['*'] anyone's trajectory moves the hand; with names, a trajectory
from any other node is refused (the hand does not move, a counter rises, a log line
says who) and a refused publisher cannot keep the hand from relaxing when the accepted
source goes. Bad values are one FATAL line and exit 2 at start, refused with a reason
at run time.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from driver_testing import LEASE_QOS, lease_publisher_script, near, refused_start  # noqa: E402
from hand_driver.errors import HandDriverError  # noqa: E402
from hand_driver.hand_driver_node import HandDriverNode  # noqa: E402
from hand_msgs.msg import FingerControllerState  # noqa: E402
from node_common.parameters import ParameterError  # noqa: E402
from node_common.testing import get_remote, set_remote, start_node, stop_node  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float32MultiArray  # noqa: E402

os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

RELAX = [0.0] * 5


class Probe:
    """Test-side nodes, each named as a publisher would be, on one executor."""

    def __init__(self):
        rclpy.init()
        self.executor = SingleThreadedExecutor()
        self.node = self.add_node("accept_from_probe")
        self.joints, self.states, self.diags = [], [], []
        self.owners = {}
        self.node.create_subscription(JointState, "/hand/joint_states",
                                      lambda m: self.joints.append(list(m.position)), 10)
        self.node.create_subscription(FingerControllerState, "/hand/controller_state",
                                      self.states.append, 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 10)

    def add_node(self, name):
        node = rclpy.create_node(name)
        self.executor.add_node(node)
        return node

    def publisher(self, name, qos=LEASE_QOS):
        """A trajectory publisher in a node called ``name``."""
        node = self.add_node(name)
        pub = node.create_publisher(Float32MultiArray, "/hand/trajectory", qos)
        self.owners[pub] = node
        return pub

    def close_publisher(self, pub):
        """The publisher leaves the graph (its node stays)."""
        self.owners.pop(pub).destroy_publisher(pub)

    def _diag(self, msg):
        for s in msg.status:
            if s.name == "hand_driver":
                self.diags.append({kv.key: kv.value for kv in s.values})

    def diag(self, key, default=""):
        return self.diags[-1].get(key, default) if self.diags else default

    def spin_until(self, predicate, timeout_s):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not predicate():
            self.executor.spin_once(timeout_sec=0.02)
        return predicate()

    def close(self):
        for node in list(self.executor.get_nodes()):
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        rclpy.shutdown()


def send(pub, values):
    pub.publish(Float32MultiArray(data=[float(v) for v in values]))


def wait_for_the_driver(probe, pub, *nodes):
    """Joint states flow, ``pub`` is matched and the driver's graph lists ``nodes``."""
    assert probe.spin_until(lambda: len(probe.joints) > 20, 30), "no joint states"
    assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 30), "not matched"
    assert probe.spin_until(lambda: all(
        n in probe.diag("trajectory_publisher_nodes").split(", ") for n in nodes), 30), \
        f"the driver never listed {nodes}: {probe.diags[-1:]}"


def test_by_default_any_publisher_moves_the_hand_and_is_logged_and_counted(probe):
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node")
    pub = probe.publisher("intruder")
    try:
        wait_for_the_driver(probe, pub, "/intruder")
        assert probe.diag("accept_from") == "*"
        assert int(probe.diag("trajectory_publishers")) >= 1
        send(pub, [1, 0, 1, 0, 1])
        assert probe.spin_until(lambda: near(probe.joints[-1], [1, 0, 1, 0, 1], 0.03), 20), \
            probe.joints[-1:]
        assert probe.diag("trajectories_refused") == "0"
        probe.close_publisher(pub)
        assert probe.spin_until(lambda: "/intruder" not in probe.diag(
            "trajectory_publisher_nodes"), 30), "the driver never noticed it went"
        assert int(probe.diag("trajectory_publishers_gone")) >= 1
    finally:
        log = stop_node(driver)
        stop_node(sim)
    assert "trajectory publisher appeared: /intruder (accepted: accept_from is ['*'])" in log, \
        log
    assert "trajectory publisher gone: /intruder" in log, log


def test_accept_from_refuses_a_foreign_node_and_accepts_traj_cnn(probe):
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node", "accept_from:=[traj_cnn]")
    intruder = probe.publisher("intruder")
    traj_cnn = probe.publisher("traj_cnn")
    try:
        wait_for_the_driver(probe, intruder, "/intruder", "/traj_cnn")
        assert probe.diag("accept_from") == "/traj_cnn"
        send(intruder, [1] * 5)
        assert probe.spin_until(lambda: probe.diag("trajectories_refused") == "1", 20), \
            probe.diags[-1:]
        # the diagnostics came after the refusal: every state since shows it changed nothing
        seen = len(probe.states)
        assert probe.spin_until(lambda: len(probe.states) > seen + 10, 10)
        assert all(s.trajectory.tolist() == RELAX and max(s.setpoint) == 0.0
                   for s in probe.states[seen:]), probe.states[-1]
        assert max(probe.joints[-1]) < 0.05, probe.joints[-1]
        assert probe.diag("trajectories") == "0"

        send(traj_cnn, [1, 0, 1, 0, 1])
        assert probe.spin_until(lambda: near(probe.joints[-1], [1, 0, 1, 0, 1], 0.03), 20), \
            probe.joints[-1:]
        assert probe.spin_until(lambda: probe.diag("trajectories") == "1", 10)
        assert probe.diag("trajectories_refused") == "1"
    finally:
        log = stop_node(driver)
        stop_node(sim)
    assert "trajectory publisher appeared: /intruder (REFUSED: not in accept_from)" in log, log
    assert "trajectory publisher appeared: /traj_cnn (accepted)" in log, log
    assert "refused trajectory from /intruder: accept_from is ['/traj_cnn']" in log, log


@pytest.mark.parametrize("names", [[], [""], ["*", "traj_cnn"], ["traj cnn"], ["9lives"],
                                   ["/traj_cnn/"], ["/ns//traj_cnn"], ["~/traj_cnn"]])
def test_every_bad_accept_from_is_refused_at_start_in_one_sentence(names):
    rclpy.init()
    try:
        with pytest.raises((ParameterError, HandDriverError)) as refused:
            HandDriverNode(parameter_overrides=[Parameter("accept_from", value=names)]
                           ).destroy_node()
        assert "accept_from" in str(refused.value) and "\n" not in str(refused.value)
    finally:
        rclpy.shutdown()


@pytest.mark.parametrize("setting", ["accept_from:=[]", "accept_from:=['*',traj_cnn]",
                                     "accept_from:=['traj cnn']", "accept_from:=traj_cnn"])
def test_a_bad_accept_from_at_start_is_one_fatal_line_and_exit_2(setting):
    fatal, out = refused_start(setting)
    assert len(fatal) == 1 and "accept_from" in fatal[0], out


def test_a_live_accept_from_is_validated_then_applied(probe):
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node")
    # set_remote spins its node in rclpy's global executor: one apart from the probe's
    asker = rclpy.create_node("accept_from_param_client")
    client = AsyncParameterClient(asker, "hand_driver")
    pub = probe.publisher("intruder")
    try:
        assert client.wait_for_services(30), "hand_driver parameter services never came"
        wait_for_the_driver(probe, pub, "/intruder")
        for bad in ([""], ["*", "traj_cnn"], ["traj cnn"], ["/a//b"], [1.0], "traj_cnn"):
            result = set_remote(asker, client, "accept_from", bad)
            assert not result.successful and result.reason, bad
            assert get_remote(asker, client, "accept_from") == ["*"], bad
        result = set_remote(asker, client, "accept_from", ["traj_cnn"])
        assert result.successful, result.reason
        assert probe.spin_until(lambda: probe.diag("accept_from") == "/traj_cnn", 15)
        send(pub, [1] * 5)
        assert probe.spin_until(lambda: probe.diag("trajectories_refused") == "1", 20)
        assert max(probe.joints[-1]) < 0.05, probe.joints[-1]

        assert set_remote(asker, client, "accept_from", ["/traj_cnn", "intruder"]
                          ).successful
        send(pub, [1] * 5)
        assert probe.spin_until(lambda: min(probe.joints[-1]) > 0.95, 20), probe.joints[-1:]
        assert driver.poll() is None
    finally:
        log = stop_node(driver)
        stop_node(sim)
        asker.destroy_node()
    assert "parameters set: accept_from=['traj_cnn']" in log, log
    assert "trajectory publisher /intruder (REFUSED: not in accept_from)" in log, log


TRAJ_CNN = lease_publisher_script("traj_cnn", """
    # until the driver knows this node's name its trajectories are refused: repeat
    node.create_timer(0.2, lambda: pub.publish(Float32MultiArray(data=[1.0] * 5)))
""")


def test_a_refused_publisher_cannot_keep_the_hand_from_relaxing_after_a_sigkill(probe):
    """traj_cnn SIGKILLed stays in the graph (its participant lease is long): only its
    liveliness says it died, and a lease-offering intruder still alive must not count."""
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node", "accept_from:=[traj_cnn]",
                        "source_lost_hold_s:=0.5")
    intruder = probe.publisher("intruder")
    probe.node.create_timer(0.2, lambda: send(intruder, [1] * 5))
    source = subprocess.Popen([sys.executable, "-c", TRAJ_CNN], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_for_the_driver(probe, intruder, "/intruder", "/traj_cnn")
        assert probe.spin_until(lambda: min(probe.joints[-1]) > 0.95, 30), probe.joints[-1:]
        os.killpg(source.pid, signal.SIGKILL)
        assert probe.spin_until(lambda: probe.states and
                                probe.states[-1].trajectory.tolist() == RELAX, 20), \
            "the intruder's trajectories kept the hand closed"
        assert probe.spin_until(lambda: max(probe.joints[-1]) < 0.05, 20), probe.joints[-1:]
        refused = int(probe.diag("trajectories_refused"))
        assert probe.spin_until(lambda: int(probe.diag("trajectories_refused")) > refused, 10)
        assert max(probe.joints[-1]) < 0.05  # still relaxed while the intruder talks
    finally:
        source.wait()
        log = stop_node(driver)
        stop_node(sim)
    assert "lost liveliness" in log, log  # "may have lost": the event does not say whose
    assert "trajectory source still gone: relaxing the hand" in log, log


def test_a_refused_publisher_cannot_keep_the_hand_from_relaxing_after_traj_cnn_leaves(probe):
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node", "accept_from:=[traj_cnn]",
                        "source_lost_hold_s:=0.5")
    intruder = probe.publisher("intruder")
    traj_cnn = probe.publisher("traj_cnn")
    try:
        wait_for_the_driver(probe, intruder, "/intruder", "/traj_cnn")
        send(traj_cnn, [1] * 5)
        assert probe.spin_until(lambda: min(probe.joints[-1]) > 0.95, 20), probe.joints[-1:]
        probe.node.create_timer(0.2, lambda: send(intruder, [1] * 5))
        probe.close_publisher(traj_cnn)  # traj_cnn closes; the intruder stays
        assert probe.spin_until(lambda: max(probe.joints[-1]) < 0.05, 20), probe.joints[-1:]
        assert int(probe.diag("trajectories_refused")) > 0
    finally:
        log = stop_node(driver)
        stop_node(sim)
    assert "trajectory source left the graph" in log, log


def test_a_publisher_whose_node_is_discovered_late_is_refused_then_logged_once_named():
    """Discovery can show an endpoint before its node's name: until then its trajectories
    are refused under names (the graph is read again first) and it is logged once, when
    its node is known."""
    from rclpy.topic_endpoint_info import TopicEndpointInfo

    gid = list(range(16))
    graph = [TopicEndpointInfo(node_name="_NODE_NAME_UNKNOWN_",
                               node_namespace="_NODE_NAMESPACE_UNKNOWN_", endpoint_gid=gid)]
    rclpy.init()
    node = HandDriverNode(parameter_overrides=[Parameter("accept_from", value=["traj_cnn"])])
    lines = []
    try:
        node.get_publishers_info_by_topic = lambda _topic: list(graph)
        node.get_logger = lambda: type("Log", (), {
            "info": lines.append, "warn": lines.append, "error": lines.append})()
        node.on_trajectory(Float32MultiArray(data=[1.0] * 5), bytes(gid))
        assert node.counters["trajectories_refused"] == 1 and node.target == RELAX
        assert node.counters["trajectory_publishers_appeared"] == 1
        assert not any("appeared" in line for line in lines), lines
        assert "refused trajectory from a publisher not (yet) in the graph" in lines[-1]

        graph[0] = TopicEndpointInfo(node_name="traj_cnn", node_namespace="/",
                                     endpoint_gid=gid)
        node.on_trajectory(Float32MultiArray(data=[1.0] * 5), bytes(gid))
        assert node.target == [1.0] * 5 and node.counters["trajectories"] == 1
        node.watch_trajectory_publishers()
        assert [line for line in lines if "appeared" in line] == [
            "trajectory publisher appeared: /traj_cnn (accepted); 1 now"]
        assert node.counters["trajectory_publishers_appeared"] == 1
    finally:
        node.destroy_node()
        rclpy.shutdown()
