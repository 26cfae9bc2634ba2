"""Print each message on a topic as YAML: `speech-hand echo TOPIC [--once] [--count N]`.

Like `ros2 topic echo`: the type is discovered from the graph (or given with --type),
the subscription's reliability matches the publishers' so best-effort streams are heard,
and messages are separated by `---`.
"""

from __future__ import annotations

import argparse
import sys
import time

from hand_bringup.message_yaml import message_class, to_yaml


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `echo`'s arguments."""
    parser.add_argument("topic", help="topic name, e.g. /hand/trajectory")
    parser.add_argument("--type", dest="type_name", help="message type, e.g. std_msgs/msg/String")
    parser.add_argument("--once", action="store_true", help="print one message and exit")
    parser.add_argument("--count", type=int, default=0, help="exit after N messages (0 = never)")
    parser.add_argument(
        "--timeout-s",
        type=float,
        default=0.0,
        help="give up with status 1 when nothing arrived after this long (0 = wait forever)",
    )
    parser.add_argument(
        "--no-arr", action="store_true", help="print array fields as their length only"
    )


def _discover_type(node, topic: str, deadline: float | None) -> str:
    import rclpy

    while deadline is None or time.monotonic() < deadline:
        for name, types in node.get_topic_names_and_types():
            if name == topic and types:
                return types[0]
        rclpy.spin_once(node, timeout_sec=0.1)
    raise TimeoutError(f"topic {topic!r} did not appear; is a publisher running?")


def _qos_for(node, topic: str):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    reliability = ReliabilityPolicy.RELIABLE
    for info in node.get_publishers_info_by_topic(topic):
        if info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT:
            reliability = ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(depth=100, reliability=reliability)


def _shorten_arrays(data):
    """Every array of numbers as its length, like `ros2 topic echo --no-arr` (any length)."""
    if isinstance(data, dict):
        return {k: _shorten_arrays(v) for k, v in data.items()}
    if isinstance(data, list):
        if data and all(isinstance(v, dict) for v in data):  # a sequence of messages
            return [_shorten_arrays(v) for v in data]
        return f"<array of length {len(data)}>"
    return data


def run(args: argparse.Namespace) -> int:
    """Subscribe and print until the count is reached, the timeout expires or Ctrl-C."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    limit = 1 if args.once else max(args.count, 0)
    topic = args.topic if args.topic.startswith("/") else "/" + args.topic
    rclpy.init()
    node = rclpy.create_node("speech_hand_echo", start_parameter_services=False)
    deadline = time.monotonic() + args.timeout_s if args.timeout_s > 0 else None
    received = 0
    try:
        type_name = args.type_name or _discover_type(node, topic, deadline)
        cls = message_class(type_name)
        # Give publishers a moment to be matched so their QoS can be read.
        if not args.type_name:
            rclpy.spin_once(node, timeout_sec=0.05)

        def on_message(msg) -> None:
            nonlocal received
            received += 1
            if args.no_arr:
                import yaml

                from hand_bringup.message_yaml import to_plain

                text = yaml.safe_dump(_shorten_arrays(to_plain(msg)), sort_keys=False)
            else:
                text = to_yaml(msg)
            sys.stdout.write(text + "---\n")
            sys.stdout.flush()

        node.create_subscription(cls, topic, on_message, _qos_for(node, topic))
        while limit == 0 or received < limit:
            if deadline is not None and received == 0 and time.monotonic() > deadline:
                print(f"speech-hand echo: no message on {topic} in {args.timeout_s} s",
                      file=sys.stderr)
                return 1
            rclpy.spin_once(node, timeout_sec=0.1)
        return 0
    except (TimeoutError, ValueError) as err:
        print(f"speech-hand echo: {err}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
