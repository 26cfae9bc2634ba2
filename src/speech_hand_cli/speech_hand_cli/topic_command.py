"""Inspect and feed topics: `speech-hand topic list|info|hz|echo|pub`, shaped like `ros2 topic`.

  speech-hand topic list [-t]
  speech-hand topic info /hand/joint_states [-v]
  speech-hand topic hz /hand/joint_states [--window 100] [--reports N]
  speech-hand topic echo /traj_cnn/utterance [--once]
  speech-hand topic pub /hand/motor_command std_msgs/msg/Float32MultiArray \\
      "{data: [0.8, 0.8, 0.8, 0.8, 0.8]}" --rate 20 --times 40

Only rclpy: the graph is what this process's own (hidden) node discovers.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from speech_hand_cli.graph_cli import (
    GraphCliError,
    absolute_topic,
    cli_node,
    fail,
    non_negative_float,
    non_negative_int,
    positive_int,
    settle,
    yaml_error_line,
)
from speech_hand_cli.qos_options import add_qos_arguments, describe_qos, qos_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `topic`'s verbs and their arguments."""
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    p = verbs.add_parser("list", help="the graph's topics")
    p.add_argument("-t", "--show-types", action="store_true", help="print each topic's type")
    p.add_argument("-a", "--include-hidden-topics", action="store_true")
    _spin_time(p)

    p = verbs.add_parser("info", help="a topic's type and its publishers and subscribers")
    p.add_argument("topic_name")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="each endpoint's node, GID and QoS")
    _spin_time(p)

    p = verbs.add_parser("hz", help="the rate a topic is published at")
    p.add_argument("topic_name")
    p.add_argument("-w", "--window", type=positive_int, default=10000,
                   help="number of intervals the statistics use (default 10000)")
    p.add_argument("--reports", type=non_negative_int, default=0,
                   help="exit after N once-a-second reports (0 = until Ctrl-C)")
    p.add_argument("--timeout-s", type=non_negative_float, default=0.0,
                   help="status 1 when no message arrived after this long (0 = wait)")

    p = verbs.add_parser("echo", help="print messages as YAML (same as `speech-hand echo`)")
    from speech_hand_cli import echo_command

    echo_command.add_arguments(p)

    p = verbs.add_parser("pub", help="publish a message given as YAML")
    p.add_argument("topic_name")
    p.add_argument("message_type", help="e.g. std_msgs/msg/Float32MultiArray")
    p.add_argument("values", nargs="?", default="{}",
                   help="the message as YAML, e.g. \"{data: [1, 1, 1, 1, 1]}\"")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="publishing rate (Hz)")
    p.add_argument("-1", "--once", action="store_true", help="publish one message and exit")
    p.add_argument("-t", "--times", type=non_negative_int, default=0,
                   help="publish this many messages and exit (0 = until Ctrl-C)")
    p.add_argument("-w", "--wait-matching-subscriptions", type=non_negative_int, default=None,
                   help="wait for this many matching subscriptions first "
                        "(default 1 with --once/--times, else 0)")
    p.add_argument("--max-wait-time-s", type=non_negative_float, default=10.0,
                   help="give up waiting for subscriptions after this long")
    p.add_argument("--keep-alive", type=non_negative_float, default=0.5,
                   help="seconds to keep the publisher after the last message")
    p.add_argument("-p", "--print", dest="print_nth", type=non_negative_int, default=1,
                   help="print every Nth message published (0 = none)")
    add_qos_arguments(p)


def _spin_time(p: argparse.ArgumentParser) -> None:
    p.add_argument("--spin-time", type=non_negative_float, default=3.0,
                   help="longest wait for DDS discovery (s)")


def _topics(node, include_hidden: bool = False) -> list[tuple[str, list[str]]]:
    out = []
    for name, types in node.get_topic_names_and_types():
        hidden = any(part.startswith("_") for part in name.split("/"))
        if include_hidden or not hidden:
            out.append((name, sorted(types)))
    return sorted(out)


def run_list(args: argparse.Namespace) -> int:
    """`topic list`."""
    with cli_node("topic") as node:
        topics = settle(node, lambda: _topics(node, args.include_hidden_topics),
                        args.spin_time)
    for name, types in topics:
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


def _endpoint_text(info, kind: str) -> str:
    gid = ".".join(f"{b:02x}" for b in info.endpoint_gid)
    return "\n".join([
        f"Node name: {info.node_name}",
        f"Node namespace: {info.node_namespace}",
        f"Topic type: {info.topic_type}",
        f"Endpoint type: {kind}",
        f"GID: {gid}",
        "QoS profile:",
        describe_qos(info.qos_profile),
        "",
    ])


def run_info(args: argparse.Namespace) -> int:
    """`topic info`."""
    topic = absolute_topic(args.topic_name)
    with cli_node("topic") as node:
        def snap():
            types = dict(node.get_topic_names_and_types()).get(topic)
            pubs = [i for i in node.get_publishers_info_by_topic(topic)
                    if i.node_name != node.get_name()]
            subs = [i for i in node.get_subscriptions_info_by_topic(topic)
                    if i.node_name != node.get_name()]
            key = (tuple(types or ()), len(pubs), len(subs))
            return key, pubs, subs

        (types, n_pub, n_sub), pubs, subs = settle(
            node, snap, args.spin_time, ready=lambda s: bool(s[0][0]))
    if not types:
        raise GraphCliError(f"unknown topic {topic!r}; see `speech-hand topic list`")
    print(f"Type: {', '.join(types)}\n")
    print(f"Publisher count: {n_pub}\n")
    if args.verbose:
        for info in pubs:
            print(_endpoint_text(info, "PUBLISHER"))
    print(f"Subscription count: {n_sub}")
    if args.verbose:
        print()
        for info in subs:
            print(_endpoint_text(info, "SUBSCRIPTION"))
    return 0


class RateWindow:
    """Intervals between arrivals over the last ``window`` messages, like ros2 topic hz."""

    def __init__(self, window: int) -> None:
        self.window = max(2, window)
        self.times: list[float] = []

    def add(self, t: float) -> None:
        """Record one arrival at monotonic time ``t``."""
        self.times.append(t)
        if len(self.times) > self.window + 1:
            del self.times[0]

    def stats(self) -> tuple[float, float, float, float, int] | None:
        """(rate_hz, min_s, max_s, std_s, intervals) or None with fewer than two arrivals."""
        if len(self.times) < 2:
            return None
        deltas = [b - a for a, b in zip(self.times, self.times[1:], strict=False)]
        mean = sum(deltas) / len(deltas)
        if mean <= 0:
            return None
        std = math.sqrt(sum((d - mean) ** 2 for d in deltas) / len(deltas))
        return 1.0 / mean, min(deltas), max(deltas), std, len(deltas)


def run_hz(args: argparse.Namespace) -> int:
    """`topic hz`: print the rate once a second."""
    import rclpy
    from rclpy.qos import qos_profile_sensor_data

    from speech_hand_cli.echo_command import discover_type
    from speech_hand_cli.message_yaml import message_class

    topic = absolute_topic(args.topic_name)
    deadline = time.monotonic() + args.timeout_s if args.timeout_s > 0 else None
    window = RateWindow(args.window)
    with cli_node("topic") as node:
        try:
            cls = message_class(discover_type(node, topic, deadline, "topic hz"))
        except ValueError as err:
            raise GraphCliError(str(err)) from None
        # Best effort matches reliable and best-effort publishers alike; raw skips decoding.
        node.create_subscription(cls, topic, lambda _: window.add(time.monotonic()),
                                 qos_profile_sensor_data, raw=True)
        reports = 0
        next_report = time.monotonic() + 1.0
        while args.reports <= 0 or reports < args.reports:
            rclpy.spin_once(node, timeout_sec=0.02)
            if time.monotonic() < next_report:
                continue
            next_report += 1.0
            stats = window.stats()
            if stats is None:
                if deadline is not None and time.monotonic() > deadline:
                    raise GraphCliError(f"no message on {topic} in {args.timeout_s} s")
                continue
            rate, lo, hi, std, n = stats
            print(f"average rate: {rate:.3f}\n\tmin: {lo:.3f}s max: {hi:.3f}s "
                  f"std dev: {std:.5f}s window: {n}", flush=True)
            reports += 1
    return 0


def run_pub(args: argparse.Namespace) -> int:
    """`topic pub`: publish the YAML message at ``--rate`` until done or Ctrl-C."""
    import rclpy
    import yaml
    from rclpy.event_handler import PublisherEventCallbacks

    from speech_hand_cli.message_yaml import from_plain, message_class, to_plain

    topic = absolute_topic(args.topic_name)
    if not 0 < args.rate < float("inf"):
        raise GraphCliError("--rate must be a number > 0")
    try:
        values = yaml.safe_load(args.values)
    except yaml.YAMLError as err:
        raise GraphCliError(f"the message is not valid YAML: {yaml_error_line(err)}") from None
    if values is not None and not isinstance(values, dict):
        raise GraphCliError(f"the message must be a YAML mapping of fields, got {values!r}")
    try:
        cls = message_class(args.message_type)
        msg = from_plain(cls, values)
        qos = qos_from_args(args)
    except ValueError as err:
        raise GraphCliError(str(err)) from None
    count = 1 if args.once else max(0, args.times)
    wait_for = args.wait_matching_subscriptions
    if wait_for is None:
        wait_for = 1 if count else 0

    def incompatible(event) -> None:
        print(f"speech-hand topic pub: a subscription on {topic} does not match this "
              f"publisher's QoS ({event.last_policy_kind.name}); see `speech-hand topic "
              f"info {topic} -v` and the --qos-* options", file=sys.stderr, flush=True)

    with cli_node("topic") as node:
        pub = node.create_publisher(cls, topic, qos, event_callbacks=PublisherEventCallbacks(
            incompatible_qos=incompatible))
        give_up = time.monotonic() + args.max_wait_time_s
        while pub.get_subscription_count() < wait_for:
            if time.monotonic() > give_up:
                raise GraphCliError(
                    f"{pub.get_subscription_count()} of {wait_for} matching subscriptions on "
                    f"{topic} after {args.max_wait_time_s} s; is the node running, and "
                    "does its QoS match (see --qos-*)?")
            rclpy.spin_once(node, timeout_sec=0.05)
        print("publisher: beginning loop", flush=True)
        period = 1.0 / args.rate
        sent = 0
        next_time = time.monotonic()
        while count == 0 or sent < count:
            pub.publish(msg)
            sent += 1
            if args.print_nth and sent % args.print_nth == 0:
                print(f"publishing #{sent}: {to_plain(msg)}", flush=True)
            next_time += period
            if count and sent >= count:
                break
            while time.monotonic() < next_time:
                rclpy.spin_once(node, timeout_sec=max(0.0, next_time - time.monotonic()))
        end = time.monotonic() + args.keep_alive
        while time.monotonic() < end:  # let reliable delivery finish before leaving
            rclpy.spin_once(node, timeout_sec=0.05)
    return 0


def run(args: argparse.Namespace) -> int:
    """Dispatch to the verb; a user mistake is one line on stderr and status 1."""
    if args.verb == "echo":
        from speech_hand_cli import echo_command

        return echo_command.run(args)
    handler = {"list": run_list, "info": run_info, "hz": run_hz, "pub": run_pub}[args.verb]
    try:
        return handler(args)
    except GraphCliError as err:
        return fail(f"topic {args.verb}", err)
    except KeyboardInterrupt:
        return 0
