"""A stand-in for traj_cnn's trajectory publisher, driven line by line from stdin.

Offers the QoS traj_cnn's publisher does (RELIABLE, VOLATILE, KEEP_LAST 10, AUTOMATIC
liveliness with a 1 s lease), so the driver sees it exactly as it sees traj_cnn, and
lets a test say when to publish what, independent of the speech model:

- ``once V,V,V,V,V``: publish one trajectory (traj_cnn publishes once per word);
- ``repeat PERIOD_S V,V,V,V,V``: publish it every PERIOD_S until the next line;
- ``quiet``: stop repeating.

Each publish is printed as ``published <wall-clock time> <values>``, each change in the
number of matched subscriptions as ``subscribers <time> <n>``.
"""

from __future__ import annotations

import sys
import threading
import time


def trajectory_qos():
    """traj_cnn's TRAJECTORY_QOS (the test checks they are the same)."""
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE, liveliness=LivelinessPolicy.AUTOMATIC,
        liveliness_lease_duration=Duration(seconds=1.0), lifespan=Duration(seconds=1.0))


def main() -> None:
    """Publish as stdin says until it closes or SIGINT."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from std_msgs.msg import Float32MultiArray

    rclpy.init()
    node = rclpy.create_node("trajectory_source", start_parameter_services=False)
    pub = node.create_publisher(Float32MultiArray, "/hand/trajectory", trajectory_qos())
    lock = threading.Lock()
    repeat: dict = {"values": None, "period_s": 0.0, "next": 0.0}

    def publish(values: list[float]) -> None:
        pub.publish(Float32MultiArray(data=values))
        print(f"published {time.time():.6f} {values}", flush=True)

    def tick() -> None:
        with lock:
            if repeat["values"] is not None and time.monotonic() >= repeat["next"]:
                repeat["next"] = time.monotonic() + repeat["period_s"]
                publish(repeat["values"])

    def read_commands() -> None:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            with lock:
                if words[0] == "once":
                    repeat["values"] = None
                    publish([float(v) for v in words[1].split(",")])
                elif words[0] == "repeat":
                    repeat.update(values=[float(v) for v in words[2].split(",")],
                                  period_s=float(words[1]), next=0.0)
                elif words[0] == "quiet":
                    repeat["values"] = None
                else:
                    print(f"unknown command {line.strip()!r}", flush=True)
        rclpy.try_shutdown()

    seen = {"subscribers": -1}

    def watch() -> None:  # for the failure message when the hosts never meet
        n = pub.get_subscription_count()
        if n != seen["subscribers"]:
            seen["subscribers"] = n
            print(f"subscribers {time.time():.6f} {n}", flush=True)

    node.create_timer(0.01, tick)
    node.create_timer(0.25, watch)
    threading.Thread(target=read_commands, daemon=True).start()
    print("ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
