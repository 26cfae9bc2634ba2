"""Record, replay and describe runs: `speech-hand bag record|play|info|reindex`, like `ros2 bag`.

  speech-hand bag record -a -o runs/today           # every topic, until Ctrl-C
  speech-hand bag record /audio/chunks /traj_cnn/utterance -o runs/words
  speech-hand bag info runs/words
  speech-hand bag play runs/words --topics /audio/chunks
  speech-hand bag reindex runs/today                # after a crash: make it complete

Bags are rosbag2 folders with MCAP storage (metadata.yaml + one .mcap file), readable by
`ros2 bag`, Foxglove and PlotJuggler. Recording stores the CDR bytes as delivered with
the publishers' QoS; playing republishes them with that QoS at the recorded pace. A
killed recorder loses at most the last ~0.5 s; a full disk stops `record` with status 1;
`reindex` makes such a bag complete. See docs/toolbox.md (Bags).
"""

from __future__ import annotations

import argparse
import datetime as dt
import re
import signal
import sys
import time
from pathlib import Path
from typing import Any

from speech_hand_cli.bag_io import (
    INFINITE_TIME,
    BagError,
    BagWriter,
    format_summary,
    read_messages,
    reindex,
    summarize,
)
from speech_hand_cli.graph_cli import GraphCliError, absolute_topic, cli_node, fail

PROGRESS_EVERY_S = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `bag`'s verbs."""
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    p = verbs.add_parser("record", help="record topics into a new bag")
    p.add_argument("topics", nargs="*", help="topics to record (or -a)")
    p.add_argument("-a", "--all", action="store_true", help="every topic, as they appear")
    p.add_argument("-x", "--exclude-regex", default="",
                   help="with -a: leave out topics matching this regular expression")
    p.add_argument("-o", "--output", type=Path,
                   help="new bag folder (default: rosbag2_YYYY_MM_DD-HH_MM_SS, as ros2 bag)")
    p.add_argument("--duration-s", type=float, default=0.0,
                   help="stop after this long (0 = until Ctrl-C)")
    p.add_argument("--max-messages", type=int, default=0,
                   help="stop after this many messages in all (0 = no limit)")
    p.add_argument("--quiet", action="store_true", help="print errors only")
    p = verbs.add_parser("play", help="publish a bag's messages at the recorded pace")
    p.add_argument("bag", type=Path)
    p.add_argument("--topics", nargs="+", default=[], help="only these topics")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="speed factor (2 = twice)")
    p.add_argument("-d", "--delay", type=float, default=0.0, help="seconds before playing")
    p.add_argument("--wait-for-subscribers-s", type=float, default=3.0,
                   help="wait up to this long for each topic to have --min-subscribers "
                        "matched subscribers")
    p.add_argument("--min-subscribers", type=int, default=1,
                   help="matched subscribers per topic to wait for (default 1): a node that "
                        "must hear the bag from its first message is counted")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p = verbs.add_parser("info", help="a bag's topics, counts and time span")
    p.add_argument("bag", type=Path)
    p = verbs.add_parser("reindex", help="rewrite a bag whose recorder did not finish (killed, "
                         "disk full) into a complete one: summary and metadata.yaml")
    p.add_argument("bag", type=Path)


def default_bag_name(now: dt.datetime | None = None) -> Path:
    """``rosbag2_2026_12_22-14_56_00``: the folder `ros2 bag record` writes without -o."""
    return Path(f"rosbag2_{(now or dt.datetime.now()):%Y_%m_%d-%H_%M_%S}")


def _compile_exclude(pattern: str) -> re.Pattern[str] | None:
    """-x as a regex, checked before the bag folder exists (a typo must leave nothing)."""
    if not pattern:
        return None
    try:
        return re.compile(pattern)
    except re.error as err:
        raise GraphCliError(f"-x/--exclude-regex {pattern!r} is not a regular expression: "
                            f"{err}") from None


def _subscription_qos(infos: list[Any]) -> Any:
    """Reliable unless a publisher is best effort; transient local only if all are."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    profiles = [i.qos_profile for i in infos]
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in profiles)
    latched = bool(profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(
        depth=1000,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class Recorder:
    """Subscribes (raw) to topics as they are discovered and writes every message."""

    def __init__(self, node: Any, writer: BagWriter, topics: list[str], record_all: bool,
                 exclude: re.Pattern[str] | None, quiet: bool = False) -> None:
        self.node, self.writer, self.quiet = node, writer, quiet
        self.wanted = [absolute_topic(t) for t in topics]
        self.record_all = record_all
        self.exclude = exclude
        self.subscriptions: dict[str, Any] = {}
        self.total = 0

    def discover(self) -> None:
        """Subscribe to every wanted topic that now has a type in the graph."""
        from speech_hand_cli.bag_io import qos_to_bag
        from speech_hand_cli.message_yaml import message_class

        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or not types:
                continue
            if self.record_all:
                hidden = any(part.startswith("_") for part in topic.split("/"))
                if hidden or (self.exclude and self.exclude.search(topic)):
                    continue
            elif topic not in self.wanted:
                continue
            infos = [i for i in self.node.get_publishers_info_by_topic(topic)
                     if i.node_name != self.node.get_name()]
            if not infos:
                continue  # only subscribers so far: nothing to record yet
            type_name = types[0]
            try:
                cls = message_class(type_name)
                self.writer.add_topic(topic, type_name, [qos_to_bag(i.qos_profile)
                                                         for i in infos])
            except (ValueError, BagError) as err:
                print(f"[bag] not recording {topic}: {err}", file=sys.stderr)
                self.subscriptions[topic] = None
                continue
            self.subscriptions[topic] = self.node.create_subscription(
                cls, topic, lambda data, t=topic: self._on_message(t, data),
                _subscription_qos(infos), raw=True)
            if not self.quiet:
                print(f"[bag] recording {topic} [{type_name}]", file=sys.stderr, flush=True)

    def _on_message(self, topic: str, data: bytes) -> None:
        self.writer.write(topic, time.time_ns(), data)
        self.total += 1

    def missing(self) -> list[str]:
        """Named topics not yet subscribed."""
        return [t for t in self.wanted if t not in self.subscriptions]


def run_record(args: argparse.Namespace) -> int:
    """`bag record`: until Ctrl-C, --duration-s or --max-messages."""
    import rclpy

    if not args.all and not args.topics:
        raise GraphCliError("name the topics to record, or -a for all of them")
    if not 0 <= args.duration_s < float("inf") or args.max_messages < 0:
        raise GraphCliError("--duration-s and --max-messages must be >= 0 (0 = no limit)")
    exclude = _compile_exclude(args.exclude_regex)
    args.output = args.output or default_bag_name()
    # Over a file size limit (`ulimit -f`) a write then fails with EFBIG, which ends the
    # recording cleanly, instead of SIGXFSZ killing the recorder mid-chunk.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    writer = BagWriter(args.output)
    try:
        with cli_node("bag") as node:
            rec = Recorder(node, writer, args.topics, args.all, exclude, args.quiet)
            start = time.monotonic()
            next_discovery = next_progress = start
            try:
                while True:
                    now = time.monotonic()
                    if now >= next_discovery:
                        rec.discover()
                        next_discovery = now + 0.5
                    if not args.quiet and now >= next_progress + PROGRESS_EVERY_S:
                        next_progress = now
                        waiting = rec.missing()
                        print(f"[bag] {now - start:.0f} s: {rec.total} messages on "
                              f"{sum(1 for s in rec.subscriptions.values() if s)} topics"
                              + (f"; waiting for {', '.join(waiting)}" if waiting else ""),
                              file=sys.stderr, flush=True)
                    if args.duration_s > 0 and now - start >= args.duration_s:
                        break
                    if args.max_messages > 0 and rec.total >= args.max_messages:
                        break
                    rclpy.spin_once(node, timeout_sec=0.05)
                    writer.poll()  # a chunk is on disk 0.5 s after its first message
            except KeyboardInterrupt:
                pass
    finally:
        writer.close()  # nothing more after a failed write: the bag keeps what is on disk
    counts = ", ".join(f"{t} {n}" for t, n in sorted(writer.counts.items()))
    if not args.quiet:
        print(f"[bag] wrote {sum(writer.counts.values())} messages to {args.output} "
              f"({counts})", file=sys.stderr)
    return 0


def _publisher_qos(offered: list[Any]) -> Any:
    """The first recorded publisher's QoS (what ros2 bag play offers), else reliable/100."""
    from rclpy.duration import Duration
    from rclpy.qos import (
        DurabilityPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    profile = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    if offered:
        q = offered[0]
        profile.reliability = ReliabilityPolicy(q.reliability.value)
        profile.durability = DurabilityPolicy(q.durability.value)
        profile.liveliness = LivelinessPolicy(q.liveliness.value)
        lease = q.liveliness_lease_duration
        lease_ns = lease.sec * 1_000_000_000 + lease.nsec
        if 0 < lease_ns and lease.sec < INFINITE_TIME[0]:  # a finite lease, e.g. traj_cnn's 1 s
            profile.liveliness_lease_duration = Duration(nanoseconds=lease_ns)
    return profile


def run_play(args: argparse.Namespace) -> int:
    """`bag play`: republish at the recorded pace (times ``1 / --rate``)."""
    import rclpy

    from speech_hand_cli.message_yaml import message_class

    if not 0 < args.rate < float("inf"):
        raise GraphCliError("--rate must be > 0")
    if args.min_subscribers < 0 or not 0 <= args.wait_for_subscribers_s < float("inf"):
        raise GraphCliError("--min-subscribers and --wait-for-subscribers-s must be >= 0")
    if not 0 <= args.delay < float("inf"):
        raise GraphCliError("--delay must be >= 0")
    summary = summarize(args.bag)
    if not summary.complete and not args.quiet:
        print(f"[bag] {args.bag} is not a complete bag: {'; '.join(summary.problems)}; "
              "playing what it holds", file=sys.stderr, flush=True)
    topics = [absolute_topic(t) for t in args.topics]
    chosen = [t for t in summary.topics if not topics or t.topic in topics]
    known = {t.topic for t in summary.topics}
    if [t for t in topics if t not in known]:
        raise GraphCliError(f"{args.bag} has no topic {', '.join(set(topics) - known)}; "
                            f"it has {', '.join(sorted(known))}")
    total = sum(t.count for t in chosen)
    with cli_node("bag") as node:
        pubs = {}
        for t in chosen:
            try:
                pubs[t.topic] = node.create_publisher(message_class(t.type_name), t.topic,
                                                      _publisher_qos(t.offered_qos))
            except ValueError as err:
                raise GraphCliError(f"cannot play {t.topic}: {err}") from None
        give_up = time.monotonic() + args.wait_for_subscribers_s
        while time.monotonic() < give_up and not all(
                p.get_subscription_count() >= args.min_subscribers for p in pubs.values()):
            rclpy.spin_once(node, timeout_sec=0.05)
        short = [t for t, p in pubs.items() if p.get_subscription_count() < args.min_subscribers]
        if short and not args.quiet:
            print(f"[bag] playing although {', '.join(short)} has fewer than "
                  f"{args.min_subscribers} subscribers after {args.wait_for_subscribers_s:g} s",
                  file=sys.stderr, flush=True)
        sent = 0
        try:
            end_delay = time.monotonic() + args.delay
            while time.monotonic() < end_delay:  # spinning, not sleeping: Ctrl-C is prompt
                rclpy.spin_once(node, timeout_sec=0.05)
            if not args.quiet:
                print(f"[bag] playing {total} messages of {len(pubs)} topics from {args.bag} "
                      f"({summary.duration_s / args.rate:.1f} s)", file=sys.stderr, flush=True)
            first_ns: int | None = None
            start = next_progress = time.monotonic()
            for msg in read_messages(args.bag, [t.topic for t in chosen]):
                if first_ns is None:
                    first_ns = msg.stamp_ns
                due = start + (msg.stamp_ns - first_ns) / 1e9 / args.rate
                while (wait := due - time.monotonic()) > 0:
                    rclpy.spin_once(node, timeout_sec=min(wait, 0.05))
                pubs[msg.topic].publish(msg.data)
                sent += 1
                if not args.quiet and time.monotonic() >= next_progress + PROGRESS_EVERY_S:
                    next_progress = time.monotonic()
                    print(f"[bag] {sent}/{total} messages", file=sys.stderr, flush=True)
            end = time.monotonic() + 0.5
            while time.monotonic() < end:  # reliable delivery of the last messages
                rclpy.spin_once(node, timeout_sec=0.05)
        except KeyboardInterrupt:  # SIGINT or SIGTERM: stop playing, report, status 0
            pass
    if not args.quiet:
        print(f"[bag] played {sent} messages", file=sys.stderr)
    return 0


def run_reindex(args: argparse.Namespace) -> int:
    """`bag reindex`: what was wrong, and the complete bag's message count."""
    problems, summary = reindex(args.bag)
    why = "; ".join(problems) if problems else "it was complete already"
    print(f"[bag] reindexed {args.bag} ({why}): {summary.messages} messages on "
          f"{len(summary.topics)} topics", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    """Dispatch to the verb; a user mistake is one line on stderr and status 1."""
    try:
        if args.verb == "info":
            print(format_summary(summarize(args.bag)))
            return 0
        if args.verb == "reindex":
            return run_reindex(args)
        return run_record(args) if args.verb == "record" else run_play(args)
    except (GraphCliError, BagError) as err:
        return fail(f"bag {args.verb}", err)
    except KeyboardInterrupt:
        return 0
