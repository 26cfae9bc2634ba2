"""hand_driver_node as a process over real DDS: control, watchdogs and the I2C backend."""

from __future__ import annotations

import os
import random
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from driver_testing import LEASE_QOS, near  # noqa: E402
from node_common.testing import set_remote, start_node, stop_node  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float32MultiArray  # noqa: E402

os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")



class Probe:
    """Test-side node: publishes trajectories, records joints, commands and diagnostics."""

    def __init__(self):
        rclpy.init()
        self.node = rclpy.create_node("hand_driver_probe")
        self.joints, self.commands, self.diags = [], [], []
        self.node.create_subscription(JointState, "/hand/joint_states",
                                      lambda m: self.joints.append(list(m.position)), 10)
        self.node.create_subscription(Float32MultiArray, "/hand/motor_command",
                                      lambda m: self.commands.append(list(m.data)), 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 10)
        self.traj = self.node.create_publisher(Float32MultiArray, "/hand/trajectory", LEASE_QOS)

    def _diag(self, msg):
        for s in msg.status:
            if s.name == "hand_driver":
                self.diags.append((s.message, {kv.key: kv.value for kv in s.values}))

    def spin(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.01)

    def spin_until(self, predicate, timeout_s):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not predicate():
            rclpy.spin_once(self.node, timeout_sec=0.02)
        return predicate()

    def send(self, values):
        self.traj.publish(Float32MultiArray(data=[float(v) for v in values]))

    def close(self):
        self.node.destroy_node()
        rclpy.shutdown()


def test_sim_backend_tracks_a_step_and_rejects_malformed_trajectories(probe):
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node")
    try:
        assert probe.spin_until(lambda: len(probe.joints) > 20, 30), "no joint states"
        assert probe.spin_until(lambda: probe.node.count_subscribers("/hand/trajectory") >= 1, 30)
        probe.send([1, 0, 1, 1, 0.5])
        assert probe.spin_until(lambda: near(probe.joints[-1], [1, 0, 1, 1, 0.5], 0.02), 20)
        for bad in ([1, 1], [float("nan")] * 5, [1.5, 0, 0, 0, 0], [-0.1, 0, 0, 0, 0]):
            probe.send(bad)
        probe.spin(1.5)
        assert probe.joints[-1] == pytest.approx([1, 0, 1, 1, 0.5], abs=0.02)
        assert all(-1.0 <= u <= 1.0 for c in probe.commands for u in c)
        assert probe.spin_until(
            lambda: probe.diags and probe.diags[-1][1]["rejected_trajectories"] == "4", 5)
    finally:
        log = stop_node(driver)
        stop_node(sim)
    assert "rejected trajectory" in log


def test_stale_measurements_put_the_actuators_at_the_relax_command(probe):
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node")
    try:
        assert probe.spin_until(lambda: len(probe.joints) > 20, 30)
        assert probe.spin_until(lambda: probe.node.count_subscribers("/hand/trajectory") >= 1, 30)
        probe.send([1, 1, 1, 1, 1])
        assert probe.spin_until(lambda: probe.commands and min(probe.commands[-1]) > 0.3, 20)
        stop_node(sim)  # the plant (and its measurements) vanish
        assert probe.spin_until(lambda: probe.commands[-1] == [0.0] * 5, 10)
        assert probe.spin_until(lambda: probe.diags and
                                probe.diags[-1][0].startswith("safe state"), 5)
    finally:
        log = stop_node(driver)
        stop_node(sim)
    assert "safe state: no fresh position measurement" in log


def test_lost_trajectory_source_holds_then_relaxes(probe):
    sim = start_node("hand_sim.hand_sim_node", "adc_bits:=0")
    driver = start_node("hand_driver.hand_driver_node", "source_lost_hold_s:=1.0")
    try:
        assert probe.spin_until(lambda: len(probe.joints) > 20, 30)
        assert probe.spin_until(lambda: probe.node.count_subscribers("/hand/trajectory") >= 1, 30)
        probe.send([1, 1, 1, 1, 1])
        assert probe.spin_until(lambda: min(probe.joints[-1]) > 0.95, 20)
        probe.node.destroy_publisher(probe.traj)  # the source goes away
        gone = time.monotonic()
        probe.spin(0.3)
        if time.monotonic() - gone < 0.9:  # inside the hold (unless this process stalled)
            assert min(probe.joints[-1]) > 0.95  # still holding
        assert probe.spin_until(lambda: max(probe.joints[-1]) < 0.05, 15)  # relaxed
    finally:
        log = stop_node(driver)
        stop_node(sim)
    assert "holding for 1.0 s, then relaxing" in log


def test_i2c_backend_on_emulated_boards_controls_and_survives_nacks(probe):
    # The NACK window is started by a run-time set once the fingers have converged, so
    # a slow start on a busy machine cannot overlap it with the step (issue 15, finding 7).
    driver = start_node("hand_driver.hand_driver_node", "backend:=i2c", "i2c_bus:=emulated",
                   "emulated_nack_for_s:=1.5")
    client = AsyncParameterClient(probe.node, "hand_driver")
    try:
        assert probe.spin_until(lambda: len(probe.joints) > 20, 30), "no joint states"
        assert probe.spin_until(lambda: probe.node.count_subscribers("/hand/trajectory") >= 1, 30)
        probe.send([1, 0, 1, 0, 1])
        assert probe.spin_until(lambda: near(probe.joints[-1], [1, 0, 1, 0, 1], 0.03), 20)
        assert client.wait_for_services(10)
        assert probe.spin_until(lambda: len(probe.diags) > 0, 30), "no diagnostics"

        def entries() -> int:
            return int(probe.diags[-1][1]["safe_state_entries"])

        before = entries()
        assert set_remote(probe.node, client, "emulated_nack_address", 12).successful
        # the counter, not the status message: the safe state lasts only while the 1.5 s
        # of NACKs do, and a 1 s diagnostics timer stalled by a busy machine can miss it
        assert probe.spin_until(lambda: entries() > before, 30), \
            "NACKs did not put the driver in the safe state"
        assert probe.spin_until(lambda: probe.diags[-1][0] == "control active", 15), \
            "driver did not recover after the NACKs stopped"
        # one entry for the window: it must not retry control (and flap) every cycle
        assert entries() == before + 1, (before, entries())
        probe.send([0, 1, 0, 1, 0])
        assert probe.spin_until(lambda: near(probe.joints[-1], [0, 1, 0, 1, 0], 0.03), 20)
        assert int(probe.diags[-1][1]["i2c.transfer_errors"]) > 0
    finally:
        log = stop_node(driver)
    assert "NACKing address 0x0C" in log
    assert log.count("safe state: I2C write failed") == 1, log


def test_a_driver_without_any_measurement_says_so():
    """Issue 15, finding 8: started without hand_sim, the driver logged nothing for a
    minute that no measurement ever came."""
    driver = start_node("hand_driver.hand_driver_node")
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = driver.stdout.readline().decode(errors="replace")
            lines.append(line)
            if "no position measurement in" in line:
                break
    finally:
        stop_node(driver)
    text = "".join(lines)
    assert "no position measurement in" in text and "is hand_sim on /hand/joint_states" \
        " running?" in text, text


@pytest.mark.parametrize("backend", ["sim", "i2c"])
def test_ctrl_c_under_the_running_control_loop_ends_it_without_a_traceback(backend):
    """Found by `make test` under load: Ctrl-C shuts the rclpy context down before main()
    stops the control thread; the next cycle's publish failed, and the fallback's own
    publish raised again out of the thread (a traceback, the loop dead, and an ERROR on
    an ordinary Ctrl-C). Now the loop ends quietly when the context is gone."""
    import threading

    from hand_driver.hand_driver_node import HandDriverNode
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    escaped = []
    previous_hook = threading.excepthook
    threading.excepthook = escaped.append
    context = Context()
    rclpy.init(context=context)
    overrides = [Parameter("backend", value=backend)]
    if backend == "i2c":
        overrides.append(Parameter("i2c_bus", value="emulated"))
    node = HandDriverNode(context=context, parameter_overrides=overrides)
    try:
        node.start()
        deadline = time.monotonic() + 30.0
        while node.counters.get("cycles", 0) < 5 and time.monotonic() < deadline:
            time.sleep(0.02)
        rclpy.shutdown(context=context)  # what the SIGINT handler does
        node._loop.join(timeout=30.0)
        assert not node._loop.is_alive(), "the control loop did not end after shutdown"
        assert escaped == [], [(e.exc_type.__name__, str(e.exc_value)) for e in escaped]
        assert node.counters["callback_errors"] == 0
    finally:
        threading.excepthook = previous_hook
        node.stop()
        node.relax_now()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_a_failing_cycle_whose_relax_send_fails_too_keeps_the_loop_alive():
    """A bug in a cycle goes to the safe state and sends the relax command; when that
    send fails as well (ROS still up), the error is counted and logged and the loop goes
    on: it must never die from the fallback."""
    import threading

    from hand_driver.hand_driver_node import HandDriverNode
    from rclpy.context import Context

    escaped = []
    previous_hook = threading.excepthook
    threading.excepthook = escaped.append
    context = Context()
    rclpy.init(context=context)
    node = HandDriverNode(context=context)
    relax_sends = []

    def broken_cycle():
        raise RuntimeError("a bug in the cycle")

    def broken_send(commands):
        relax_sends.append(list(commands))
        raise RuntimeError("the relax send failed too")

    node.on_cycle = broken_cycle
    node._apply = broken_send
    try:
        node.start()
        deadline = time.monotonic() + 30.0
        while node.counters["callback_errors"] < 6 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert node.counters["callback_errors"] >= 6  # two per failed cycle
        assert node._loop.is_alive()
        assert escaped == [], [(e.exc_type.__name__, str(e.exc_value)) for e in escaped]
        assert node.safe_reason == "control cycle failed: RuntimeError"
        assert relax_sends and all(c == [0.0] * 5 for c in relax_sends)
    finally:
        threading.excepthook = previous_hook
        node.stop()
        del node._apply  # the real relax for the shutdown path
        node.relax_now()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
