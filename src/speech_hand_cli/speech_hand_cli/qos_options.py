"""The `--qos-*` options of `ros2 topic pub`/`echo`, and a QoS profile printed the ros2 way.

A subscription (`echo`) adapts what the options leave unset to the topic's publishers,
as ros2cli does: reliable only when every publisher is, transient local only when
every publisher is, so it hears them all and still gets a latched message.
"""

from __future__ import annotations

import argparse
from typing import Any

PRESETS = ("system_default", "sensor_data", "services_default", "parameters",
           "parameter_events", "best_available")


def add_qos_arguments(parser: argparse.ArgumentParser, subscription: bool = False) -> None:
    """The same option names and choices as ros2cli's ``add_qos_arguments``."""
    default = ("depth 100; reliability and durability as the publishers offer"
               if subscription else "reliable, volatile, depth 1")
    parser.add_argument("--qos-profile", choices=PRESETS,
                        help=f"start from this preset (default: {default})")
    parser.add_argument("--qos-depth", type=int, help="queue size of the history")
    parser.add_argument("--qos-history", choices=("keep_last", "keep_all", "system_default"))
    parser.add_argument("--qos-reliability",
                        choices=("reliable", "best_effort", "system_default"))
    parser.add_argument("--qos-durability",
                        choices=("volatile", "transient_local", "system_default"))
    parser.add_argument("--qos-liveliness",
                        choices=("automatic", "manual_by_topic", "system_default"),
                        help="e.g. automatic with a lease to talk to hand_driver's "
                             "/hand/trajectory subscription")
    parser.add_argument("--qos-liveliness-lease-duration-seconds", type=float,
                        help="liveliness lease duration (s)")


def qos_from_args(args: argparse.Namespace, depth: int = 1) -> Any:
    """The profile the options describe (ros2 topic pub's default is reliable, depth 1)."""
    from rclpy.duration import Duration
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSPresetProfiles,
        QoSProfile,
        ReliabilityPolicy,
    )

    if args.qos_profile:
        base = QoSPresetProfiles.get_from_short_key(args.qos_profile)
        profile = QoSProfile(history=base.history, depth=base.depth,
                             reliability=base.reliability, durability=base.durability,
                             liveliness=base.liveliness,
                             liveliness_lease_duration=base.liveliness_lease_duration)
    else:
        profile = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
    if args.qos_history:
        profile.history = HistoryPolicy.get_from_short_key(args.qos_history)
    if args.qos_depth is not None:
        if args.qos_depth < 1:
            raise ValueError("--qos-depth must be at least 1")
        profile.depth = args.qos_depth
    if args.qos_reliability:
        profile.reliability = ReliabilityPolicy.get_from_short_key(args.qos_reliability)
    if args.qos_durability:
        profile.durability = DurabilityPolicy.get_from_short_key(args.qos_durability)
    if args.qos_liveliness:
        profile.liveliness = LivelinessPolicy.get_from_short_key(args.qos_liveliness)
    if args.qos_liveliness_lease_duration_seconds is not None:
        if args.qos_liveliness_lease_duration_seconds <= 0:
            raise ValueError("--qos-liveliness-lease-duration-seconds must be > 0")
        profile.liveliness_lease_duration = Duration(
            seconds=args.qos_liveliness_lease_duration_seconds)
    return profile


def subscription_qos(args: argparse.Namespace, publishers: list[Any]) -> tuple[Any, list[str]]:
    """(profile, notes): the options' profile, reliability and durability adapted.

    ``publishers`` are the topic's TopicEndpointInfo. A policy the options set is kept;
    the others follow ros2cli's adaptation. ``notes`` say when publishers disagree.
    """
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    profile = qos_from_args(args, depth=100)
    notes: list[str] = []
    if not publishers:
        return profile, notes
    # (policy, what the options set, strict value, loose value, note when they disagree)
    policies = (
        ("reliability", args.qos_reliability, ReliabilityPolicy.RELIABLE,
         ReliabilityPolicy.BEST_EFFORT, "RELIABLE; subscribing BEST_EFFORT, which matches "
         "them all"),
        ("durability", args.qos_durability, DurabilityPolicy.TRANSIENT_LOCAL,
         DurabilityPolicy.VOLATILE, "TRANSIENT_LOCAL; subscribing VOLATILE, which matches "
         "them all (no latched messages)"),
    )
    for name, given, strict, loose, note in policies:
        if given:
            continue
        offering = sum(getattr(p.qos_profile, name) == strict for p in publishers)
        everyone = offering == len(publishers)
        setattr(profile, name, strict if everyone else loose)
        if offering and not everyone:
            notes.append(f"some, but not all, publishers offer {note}")
    return profile, notes


def _duration_text(duration: Any) -> str:
    ns = duration.nanoseconds if hasattr(duration, "nanoseconds") else int(duration)
    # 0 (unset) and RMW_DURATION_INFINITE both mean no limit.
    return "Infinite" if ns == 0 or ns >= 0x7FFFFFFFFFFFFFFF else f"{ns} nanoseconds"


def describe_qos(profile: Any, indent: str = "  ") -> str:
    """A QoS profile as `ros2 topic info -v` prints it."""
    def short(policy: Any) -> str:
        return policy.name if hasattr(policy, "name") else str(policy)

    lines = [
        f"{indent}Reliability: {short(profile.reliability)}",
        f"{indent}History (Depth): {short(profile.history)} ({profile.depth})",
        f"{indent}Durability: {short(profile.durability)}",
        f"{indent}Lifespan: {_duration_text(profile.lifespan)}",
        f"{indent}Deadline: {_duration_text(profile.deadline)}",
        f"{indent}Liveliness: {short(profile.liveliness)}",
        f"{indent}Liveliness lease duration: {_duration_text(profile.liveliness_lease_duration)}",
    ]
    return "\n".join(lines)
