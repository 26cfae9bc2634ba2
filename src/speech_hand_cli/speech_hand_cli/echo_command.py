"""Print each message on a topic as YAML: `speech-hand echo TOPIC [TYPE] [--once] [--count N]`.

Like `ros2 topic echo`: the type is discovered from the graph (or given as TYPE or
--type); a topic that is not published yet is waited for, with a warning; the
subscription's reliability and durability adapt to the publishers' (so best-effort
streams and latched topics such as /robot_description are heard) unless the --qos-*
options set them; messages are printed in block YAML and separated by `---`.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from speech_hand_cli.graph_cli import (
    GraphCliError,
    absolute_topic,
    cli_node,
    non_negative_float,
    non_negative_int,
)
from speech_hand_cli.message_yaml import dump_yaml, message_class, to_plain
from speech_hand_cli.qos_options import add_qos_arguments, subscription_qos

# A fresh process needs a moment of DDS discovery before "not there" means anything.
WARN_AFTER_S = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `echo`'s arguments (ros2cli's names where ros2cli has the option)."""
    parser.add_argument("topic", help="topic name, e.g. /hand/trajectory")
    parser.add_argument("message_type", nargs="?",
                        help="message type, e.g. std_msgs/msg/String (default: discovered)")
    parser.add_argument("--type", dest="type_name", help="the message type, as an option")
    parser.add_argument("--field", help="print only this field; '.' selects sub-fields, "
                                        "e.g. header.stamp")
    parser.add_argument("--once", action="store_true", help="print one message and exit")
    parser.add_argument("--count", type=non_negative_int, default=0,
                        help="exit after N messages (0 = never)")
    parser.add_argument(
        "--timeout-s", type=non_negative_float, default=0.0,
        help="give up with status 1 when nothing arrived after this long (0 = wait forever)")
    parser.add_argument("--no-arr", action="store_true",
                        help="print array fields as their length only")
    parser.add_argument("--flow-style", action="store_true",
                        help="print collections in YAML flow style ({a: 1}, [1, 2])")
    add_qos_arguments(parser, subscription=True)


def discover_type(node: Any, topic: str, deadline: float | None, command: str = "echo") -> str:
    """The topic's type from the graph; warns once, then waits, when it is not there yet."""
    import rclpy

    started, warned = time.monotonic(), False
    while True:
        for name, types in node.get_topic_names_and_types():
            if name == topic and types:
                return types[0]
        if deadline is not None and time.monotonic() >= deadline:
            raise GraphCliError(f"could not determine the type of {topic}: no node publishes "
                                "or subscribes to it; see `speech-hand topic list`")
        if not warned and time.monotonic() > started + WARN_AFTER_S:
            print(f"speech-hand {command}: WARNING: topic [{topic}] does not appear to be "
                  "published yet; waiting for it (Ctrl-C to stop)", file=sys.stderr, flush=True)
            warned = True
        rclpy.spin_once(node, timeout_sec=0.1)


def _wait_for_publishers(node: Any, topic: str, deadline: float | None) -> list[Any]:
    """The topic's publishers (ours excluded), once there is one; [] at the deadline."""
    import rclpy

    started, warned = time.monotonic(), False
    while True:
        infos = [i for i in node.get_publishers_info_by_topic(topic)
                 if i.node_name != node.get_name()]
        if infos or (deadline is not None and time.monotonic() >= deadline):
            return infos
        if not warned and time.monotonic() > started + WARN_AFTER_S:
            print(f"speech-hand echo: WARNING: topic [{topic}] does not appear to be "
                  "published yet; waiting for a publisher (Ctrl-C to stop)",
                  file=sys.stderr, flush=True)
            warned = True
        rclpy.spin_once(node, timeout_sec=0.1)


def _shorten_arrays(data: Any) -> Any:
    """Every array of numbers as its length, like `ros2 topic echo --no-arr` (any length)."""
    if isinstance(data, dict):
        return {k: _shorten_arrays(v) for k, v in data.items()}
    if isinstance(data, list):
        if data and all(isinstance(v, dict) for v in data):  # a sequence of messages
            return [_shorten_arrays(v) for v in data]
        return f"<array of length {len(data)}>"
    return data


def field_path(cls: type, field: str | None) -> list[str]:
    """``--field a.b`` as names, checked against ``cls`` before anything is subscribed."""
    if not field:
        return []
    parts = [p for p in field.split(".") if p]
    value: Any = cls()
    for i, part in enumerate(parts):
        fields = list(value.get_fields_and_field_types()) if hasattr(
            value, "get_fields_and_field_types") else []
        if part not in fields:
            where = ".".join(parts[:i]) or cls.__name__
            raise GraphCliError(f"invalid --field {field!r}: {where} has no field {part!r}"
                                + (f"; fields: {', '.join(fields)}" if fields else ""))
        value = getattr(value, part)
    return parts


def format_message(msg: Any, parts: list[str], no_arr: bool = False,
                   flow_style: bool = False) -> str:
    """The text echo prints for ``msg`` (before its ``---``)."""
    value = msg
    for part in parts:
        value = getattr(value, part)
    plain = to_plain(value)
    return dump_yaml(_shorten_arrays(plain) if no_arr else plain, flow_style)


def run(args: argparse.Namespace) -> int:
    """Subscribe and print until the count is reached, the timeout expires or Ctrl-C."""
    import rclpy

    limit = 1 if args.once else args.count
    topic = absolute_topic(args.topic)
    deadline = time.monotonic() + args.timeout_s if args.timeout_s > 0 else None
    if args.message_type and args.type_name and args.message_type != args.type_name:
        return _fail(f"two types given: {args.message_type} and --type {args.type_name}")
    received = 0
    try:
        with cli_node("echo") as node:
            type_name = args.message_type or args.type_name or discover_type(
                node, topic, deadline)
            cls = message_class(type_name)
            parts = field_path(cls, args.field)
            explicit = args.qos_reliability and args.qos_durability
            infos = [] if explicit else _wait_for_publishers(node, topic, deadline)
            qos, notes = subscription_qos(args, infos)
            for note in notes:
                print(f"speech-hand echo: {note}", file=sys.stderr, flush=True)

            def on_message(msg: Any) -> None:
                nonlocal received
                received += 1
                sys.stdout.write(format_message(msg, parts, args.no_arr, args.flow_style)
                                 + "---\n")
                sys.stdout.flush()

            node.create_subscription(cls, topic, on_message, qos)
            while limit == 0 or received < limit:
                if deadline is not None and received == 0 and time.monotonic() > deadline:
                    return _fail(f"no message on {topic} in {args.timeout_s} s")
                rclpy.spin_once(node, timeout_sec=0.1)
        return 0
    except (GraphCliError, ValueError) as err:
        return _fail(str(err))
    except KeyboardInterrupt:
        return 0


def _fail(message: str) -> int:
    print(f"speech-hand echo: {message}", file=sys.stderr)
    return 1
