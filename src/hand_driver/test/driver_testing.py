"""What hand_driver's process tests share: the lease QoS, a tolerance check, a publisher
that offers a liveliness lease in a process of its own, and a refused start.

A plain module beside the tests (conftest has it rewrite its asserts), so the test
modules import it after their ``pytest.importorskip("rclpy")``.
"""

from __future__ import annotations

import textwrap

from node_common.testing import start_node, stop_node
from rclpy.duration import Duration
from rclpy.qos import LivelinessPolicy, QoSProfile

# What traj_cnn offers (and the README's `topic pub` with the liveliness options).
LEASE_QOS = QoSProfile(depth=10, liveliness=LivelinessPolicy.AUTOMATIC,
                       liveliness_lease_duration=Duration(seconds=1.0))

_LEASE_PUBLISHER_HEAD = textwrap.dedent("""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import LivelinessPolicy, QoSProfile
    from std_msgs.msg import Float32MultiArray
    rclpy.init()
    node = rclpy.create_node("NODE_NAME")
    qos = QoSProfile(depth=10, liveliness=LivelinessPolicy.AUTOMATIC,
                     liveliness_lease_duration=Duration(seconds=1.0))
    pub = node.create_publisher(Float32MultiArray, "/hand/trajectory", qos)
""")


def near(values: list[float], expected: list[float], tol: float) -> bool:
    """Same length and every value within ``tol`` of its expected one."""
    return len(values) == len(expected) and all(
        abs(v - e) <= tol for v, e in zip(values, expected, strict=True))


def lease_publisher_script(node_name: str, then: str) -> str:
    """``python -c`` source: node ``node_name`` with a lease-offering /hand/trajectory
    publisher ``pub``, then the lines ``then``, then spin; a process of its own, so that a
    test can SIGKILL it and see what only its liveliness tells."""
    return (_LEASE_PUBLISHER_HEAD.replace("NODE_NAME", node_name) + textwrap.dedent(then).lstrip()
            + "rclpy.spin(node)\n")


def refused_start(setting: str) -> tuple[list[str], str]:
    """The FATAL lines and the output of hand_driver started with ``setting``, checked to
    have exited 2 without a traceback (what a bad start value must do)."""
    proc = start_node("hand_driver.hand_driver_node", setting)
    try:
        rc = proc.wait(timeout=60)
    finally:
        out = stop_node(proc)
    assert rc == 2, out
    assert "Traceback" not in out, out
    return [line for line in out.splitlines() if "FATAL" in line], out
