"""GraphMonitor's spin thread: a Ctrl-C shutdown ends it quietly, whatever it was doing."""

from __future__ import annotations

import threading

import rclpy
from hand_bringup.graph_monitor import GraphMonitor


def _spin_failing_once_the_context_is_down(monitor: GraphMonitor, errors: list) -> None:
    """Stop the monitor's thread, then run its spin loop with a spin_once that fails the
    way rclpy's wait set does on a context shut down under it."""
    monitor._stop.set()
    monitor._thread.join(timeout=5)
    monitor._stop.clear()

    def failing(timeout_sec: float) -> None:
        raise RuntimeError("failed to initialize wait set: the given context is not valid")

    monitor._executor.spin_once = failing
    thread = threading.Thread(target=monitor._spin)
    previous = threading.excepthook
    threading.excepthook = lambda hook_args: errors.append(hook_args.exc_value)
    try:
        thread.start()
        thread.join(timeout=5)
    finally:
        threading.excepthook = previous


def test_a_wait_set_error_after_shutdown_ends_the_spin_quietly():
    monitor = GraphMonitor("graph_monitor_test", audio=False)
    errors: list = []
    try:
        rclpy.try_shutdown()  # what Ctrl-C does to the default context
        _spin_failing_once_the_context_is_down(monitor, errors)
    finally:
        monitor.close()
    assert errors == []


def test_the_same_error_while_the_context_is_alive_is_not_hidden():
    monitor = GraphMonitor("graph_monitor_test_alive", audio=False)
    errors: list = []
    try:
        _spin_failing_once_the_context_is_down(monitor, errors)
    finally:
        monitor.close()
    assert len(errors) == 1 and "wait set" in str(errors[0])


def test_joint_states_are_recorded_at_their_stamps_not_when_they_arrive():
    """A 200 Hz topic queues behind the monitor's executor on a busy machine; the demo
    plotted the fingers moving 0.8 s after the trajectory where their stamps say 0.1 s."""
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import JointState

    monitor = GraphMonitor("test_monitor_stamps", audio=False)
    try:
        late = JointState(position=[0.5] * 5)
        late.header.stamp = Time(sec=1000, nanosec=250_000_000)
        monitor._on_joints(late)
        monitor._on_joints(JointState(position=[0.6] * 5))  # unstamped: arrival time
        (first, _), (second, _) = monitor.rec.joint_states
        assert first == 1000.25 and second > 1.7e9
    finally:
        monitor.close()
