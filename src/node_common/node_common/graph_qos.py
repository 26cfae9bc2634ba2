"""The QoS every topic of the graph is published with, chosen once for all its nodes.

Each is compatible with ``ros2 topic echo``'s default (RELIABLE, volatile) so a user can
watch any topic with the ordinary tools.
"""

from __future__ import annotations

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

# Audio: 50 chunks (1 s at 20 ms) of slack for a subscriber that falls behind.
AUDIO_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)

# A command older than this is stale: a RELIABLE writer would otherwise keep one said
# while a network link was down and deliver it when the link returns, after the driver
# has relaxed for the lost source (tests/test/test_two_hosts.py). Lifespan is measured
# against the writer's clock: hosts need synchronised clocks (NTP), see docs/two_hosts.md.
TRAJECTORY_LIFESPAN_S = 1.0
# The 1 s liveliness lease lets the driver see the publisher die, even by SIGKILL.
TRAJECTORY_QOS = QoSProfile(
    depth=10, reliability=ReliabilityPolicy.RELIABLE,
    liveliness=LivelinessPolicy.AUTOMATIC, liveliness_lease_duration=Duration(seconds=1.0),
    lifespan=Duration(seconds=TRAJECTORY_LIFESPAN_S))

# Only the newest motor command matters to the plant.
COMMAND_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
STATE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
# Events and diagnostics: the rclpy default depth, kept explicit.
EVENT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
